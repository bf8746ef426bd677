"""Batched rollouts: every trial of a batch in one jitted program (``vmap`` over trials, ``lax.scan`` over
control steps); nothing returns to the host per step.

A policy here is a pair of pure functions over a batch, plus the arrays it reads::

    init(batch_size) -> policy_state
    step(params, policy_state, env_state, keys) -> (actions (B, 7), policy_state)

``keys`` holds one key per trial, (B, 2) uint32, drawn from (seed, trial id, control step) alone: a trial's
draws (a learned policy's diffusion noise, the random baseline's actions) never depend on the batch size or
on the trial's place in the batch.

``params`` (a learned policy's weights; None for the baselines) enter the jitted rollout as an argument,
never as constants folded into the program.

``env_state`` is the batched brax ``State`` (observations in ``obs``, flags in ``info``); scripted experts
read privileged state through ``env.privileged``. ``expert_policy`` and ``random_policy`` are the
baselines; learned policies come from the evaluation package.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cronus_jax.sim import experts
from cronus_jax.sim.env import ManipulationEnv


@dataclasses.dataclass(frozen=True)
class BatchPolicy:
    init: Callable[[int], Any]
    step: Callable[[Any, Any, Any, jax.Array], tuple[jax.Array, Any]]
    record: Callable[[Any], dict] | None = None  # policy state after a step -> arrays make_rollout may record
    params: Any = None
    compiler_options: dict | None = None  # the rollout's jit compiles with these (a learned policy's `gemms`)


def expert_policy(env: ManipulationEnv) -> BatchPolicy:
    mode = env.controller.gripper_mode
    open_cmd, close_cmd = {"open_positive": (1.0, -1.0), "close_positive": (-1.0, 1.0)}.get(mode, (-1.0, 1.0))

    def step(params, es, state, key):
        info = jax.vmap(env.privileged)(state)
        offset = env.task.robot.grasp_offset
        return jax.vmap(lambda i, e: experts.expert_step(i, e, offset, open_cmd, close_cmd))(info, es)

    return BatchPolicy(init=lambda b: jax.vmap(lambda _: experts.expert_init())(jnp.arange(b)), step=step)


class DemonstratorState(NamedTuple):
    expert: experts.ExpertState  # (B,) each
    commanded: jax.Array  # (B, 7): the last step's commanded actions, which ``record`` hands to the rollout


def demonstration_policy(env: ManipulationEnv) -> BatchPolicy:
    """The scripted expert in each trial's demonstrator style (``experts.demonstration_styles``, whose keys the
    trials must carry): it executes the command plus the style's noise and push, and ``record`` gives
    ``"commanded"`` (B, 7), the clean command at the visited state that demonstration data stores as the
    action (``"actions"`` stays the executed one). Noise comes from each trial's own key of the step."""
    mode = env.controller.gripper_mode
    open_cmd, close_cmd = {"open_positive": (1.0, -1.0), "close_positive": (-1.0, 1.0)}.get(mode, (-1.0, 1.0))
    offset = env.task.robot.grasp_offset

    def init(b):
        return DemonstratorState(expert=jax.vmap(lambda _: experts.expert_init())(jnp.arange(b)),
                                 commanded=jnp.zeros((b, env.action_size), jnp.float32))

    def step(params, ps, state, keys):
        trial = state.pipeline_state.trial
        missing = [k for k in experts.STYLE_KEYS if k not in trial]
        if missing:
            raise ValueError(f"the demonstration policy's trials lack {', '.join(missing)}; expected each trial to "
                             "carry a style from experts.demonstration_styles.")
        style = {k: trial[k] for k in experts.STYLE_KEYS}
        info = jax.vmap(env.privileged)(state)
        one = lambda i, e, st, t, k: experts.styled_step(i, e, st, t, k, offset, open_cmd, close_cmd)  # noqa: E731
        executed, commanded, es = jax.vmap(one)(info, ps.expert, style, state.pipeline_state.step,
                                                keys)
        return executed, DemonstratorState(expert=es, commanded=commanded)

    return BatchPolicy(init=init, step=step, record=lambda ps: {"commanded": ps.commanded})


def random_policy(max_step: float = 0.03, max_turn: float = 0.1) -> BatchPolicy:
    """Uniform deltas within the expert's bounds and a random open/close command: the floor."""
    def one(key):
        k1, k2, k3 = jax.random.split(key, 3)
        xyz = jax.random.uniform(k1, (3,), minval=-max_step, maxval=max_step)
        rpy = jax.random.uniform(k2, (3,), minval=-max_turn, maxval=max_turn)
        grip = jnp.where(jax.random.bernoulli(k3, 0.5, (1,)), 1.0, -1.0)
        return jnp.concatenate([xyz, rpy, grip], -1)

    def step(params, ps, state, keys):
        return jax.vmap(one)(keys), ps

    return BatchPolicy(init=lambda b: jnp.zeros((b,)), step=step)


def default_batch_size(elsewhere: int) -> int:
    """Trials per compiled batch: 1 on CPU, where batching slows the MJX step down (BENCHMARKS.md), else
    `elsewhere`."""
    return 1 if jax.default_backend() == "cpu" else elsewhere


def trial_keys(seed: int, trial_ids: jax.Array) -> jax.Array:
    """One key per trial from (seed, trial id): a rerun, or another policy, meets the same draws."""
    return jax.vmap(lambda t: jax.random.fold_in(jax.random.PRNGKey(seed), t))(trial_ids)


POLICY_STREAM = 1  # folded into a trial's key for its policy's draws, apart from the env's reset draws
EXECUTED_ACTIONS = "executed_actions"  # make_rollout's every-row actions under keep_actions


def policy_step_keys(trial_key: jax.Array, t: jax.Array) -> jax.Array:
    """(B, 2) trial keys, control step t -> the policy's keys for that step, one per trial."""
    return jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, POLICY_STREAM), t))(trial_key)


def make_rollout(env: ManipulationEnv, policy: BatchPolicy, steps: int, record: tuple[str, ...] = (),
                 keep_actions: bool = False):
    """A jitted ``run(trials, seed) -> result`` for a batch of trials (a pytree of (B, ...) arrays).

    ``result`` holds per-trial ``success`` and ``grasp`` (bool (B,)) and, per step, the arrays named in
    ``record``: any of ``actions``, ``proprio``, ``placed``, ``grasped``, the camera names, and the names
    the policy's own ``record`` gives (a learned policy's ``delivered`` frames), as (R, steps, ...) for the
    batch rows ``rows`` (R,) int (default: all B, in order). Recording a few rows of a large batch films
    them in the same rollout, without keeping every trial's frames. ``keep_actions`` adds
    ``executed_actions`` (B, steps, 7): every row's actions as the env executed them, whatever ``rows``.

    The loop is a ``lax.while_loop`` that stops once every trial of the batch has reached its own episode
    length (at most ``steps``), so one compiled program serves 60- and 120-step trials without simulating
    the short ones to 120; recorded steps past a batch's end stay zero.
    """

    def run(trials: dict, seed: jax.Array, rows: jax.Array, params: Any) -> dict:
        keys = trial_keys(seed, trials["trial_id"])
        state = jax.vmap(env.reset)(keys, trials)
        b = trials["trial_id"].shape[0]
        limit = jnp.minimum(jnp.max(trials["episode_steps"]), steps)

        def decide(state, ps, t):
            """The policy's actions and the step's recorded rows, before the physics moves on."""
            actions, ps = policy.step(params, ps, state, policy_step_keys(keys, t))
            out = {"actions": actions, **state.obs, "placed": state.info["placed"], "grasped": state.info["grasped"],
                   **(policy.record(ps) if policy.record else {})}
            kept = {EXECUTED_ACTIONS: actions} if keep_actions else {}
            return actions, ps, {**{k: out[k][rows] for k in record}, **kept}

        ps = policy.init(b)
        # The buffers' shapes come from tracing the policy alone: tracing the physics and the renderer a second
        # time only for them took about 12 s of every rollout's lowering on the CPU.
        shapes = jax.eval_shape(lambda: decide(state, ps, jnp.int32(0))[2]) if record or keep_actions else {}
        buffers = {k: jnp.zeros((steps,) + v.shape, v.dtype) for k, v in shapes.items()}

        def body(carry):
            t, state, ps, buffers = carry
            actions, ps, out = decide(state, ps, t)
            state = jax.vmap(env.step)(state, actions)
            return t + 1, state, ps, {k: buffers[k].at[t].set(out[k]) for k in buffers}

        _, state, _, buffers = jax.lax.while_loop(lambda c: c[0] < limit, body, (jnp.int32(0), state, ps, buffers))
        per_step = {k: jnp.swapaxes(v, 0, 1) for k, v in buffers.items()}  # (B, T, ...)
        return {"success": state.info["success"], "grasp": state.info["grasp"], **per_step}

    compiled = jax.jit(run, compiler_options=policy.compiler_options)

    def all_rows(trials: dict, rows: np.ndarray | None) -> jax.Array:
        return jnp.asarray(np.arange(np.shape(trials["trial_id"])[0]) if rows is None else rows, jnp.int32)

    def call(trials: dict, seed: jax.Array, rows: np.ndarray | None = None) -> dict:
        return compiled(trials, seed, all_rows(trials, rows), policy.params)

    def compile_for(trials: dict, rows: np.ndarray | None = None):
        """Ahead of time, for trials of these shapes: (the optimised HLO text, ``run(trials, seed)`` on that
        same executable), so a caller can inspect what XLA kept without compiling twice."""
        rows = all_rows(trials, rows)
        executable = compiled.lower(trials, jnp.int32(0), rows, policy.params).compile()
        return executable.as_text(), lambda t, seed: executable(t, jnp.asarray(seed, jnp.int32), rows, policy.params)

    call.compile_for = compile_for
    return call


def run_suite(env: ManipulationEnv, policy: BatchPolicy, seed: int = 0, batch_size: int | None = None,
              trial_ids: np.ndarray | None = None, record: tuple[str, ...] = (), progress: Callable | None = None,
              extra: dict | None = None, max_steps: int | None = None,
              record_runs: np.ndarray | None = None, keep_actions: bool = False) -> dict[str, np.ndarray]:
    """Runs the suite's trials (all, or `trial_ids`, repeats allowed) in batches; returns per-trial numpy
    arrays, ``episode_steps`` among them (the control steps each run executed). `extra` adds per-run entries to
    each trial (a pytree of arrays with a leading axis aligned with `trial_ids`, such as each run's
    ``"disturbance"``), which the policy reads from the env state.
    `max_steps` cuts every episode short (smoke runs); success counts only what happened before.
    The per-step arrays of `record` cover every run, or only the runs `record_runs` (indices into the
    runs, in that order): a sweep films a few of its trials in the same rollout. `keep_actions` adds every
    run's ``executed_actions`` (N, steps, 7), zero past the run's ``episode_steps``."""
    ids = np.arange(env.num_trials) if trial_ids is None else np.asarray(trial_ids)
    steps = int(np.max(np.asarray(env.task.trials["episode_steps"])[ids]))
    steps = min(steps, max_steps) if max_steps else steps
    batch_size = batch_size or len(ids)
    filmed = np.arange(len(ids)) if record_runs is None else np.asarray(record_runs, int).reshape(-1)
    if record_runs is not None and (len(filmed) == 0 or filmed.min() < 0 or filmed.max() >= len(ids)):
        raise ValueError(f"record_runs={filmed.tolist()}; expected indices of runs in [0, {len(ids)}).")
    slots = min(len(filmed), batch_size) if record else 0  # recorded rows per batch: one shape for all
    rollout = make_rollout(env, policy, steps, record, keep_actions)
    per_run = ("success", "grasp") + ((EXECUTED_ACTIONS,) if keep_actions else ())
    chunks, recorded = [], {}
    for start in range(0, len(ids), batch_size):
        part = ids[start:start + batch_size]
        pad = batch_size - len(part)  # keep one compiled shape: pad the last batch with repeats
        padded = np.concatenate([part, np.repeat(part[-1:], pad)])
        trials = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[padded]), env.task.trials)
        if extra:
            rows = np.concatenate([np.arange(start, start + len(part)), np.full(pad, start + len(part) - 1)])
            trials.update(jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[rows]), extra))
        here = [int(i) for i in filmed if start <= i < start + len(part)][:slots]
        film_rows = np.asarray([i - start for i in here] + [0] * (slots - len(here)))
        out = jax.device_get(rollout(trials, jnp.int32(seed), film_rows))
        chunks.append({k: out[k][:len(part)] for k in per_run})
        for slot, run in enumerate(here):
            recorded[run] = {k: out[k][slot] for k in record}
        if progress is not None:
            progress(len(part))
    result = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    for k in record:
        result[k] = np.stack([recorded[int(i)][k] for i in filmed])
    result["trial_id"] = ids
    result["task"] = np.asarray(env.task.trials["task"])[ids]
    result["episode_steps"] = np.minimum(np.asarray(env.task.trials["episode_steps"])[ids], steps)
    return result


def summarize(env: ManipulationEnv, result: dict) -> dict[str, dict]:
    """{task name: {"success": rate, "grasp": rate, "trials": n}} over the trials in `result`."""
    out = {}
    for t, name in enumerate(env.task.task_names):
        sel = result["task"] == t
        if sel.any():
            out[name] = {"success": float(np.mean(result["success"][sel])),
                         "grasp": float(np.mean(result["grasp"][sel])), "trials": int(sel.sum())}
    return out


def interleaved_trials(task_of_trial: np.ndarray, task_ids: list[int]) -> np.ndarray:
    """The trials of the given tasks, alternating between tasks (so any prefix mixes them)."""
    per_task = [np.flatnonzero(task_of_trial == t) for t in task_ids]
    longest = max(len(p) for p in per_task)
    return np.asarray([p[i] for i in range(longest) for p in per_task if i < len(p)])


def dataset_actions(actions: np.ndarray, gripper_mode: str) -> np.ndarray:
    """Commanded actions (T, 7) -> the convention of the dataset the suite mirrors. Only WidowX differs:
    its controller takes +1 open / -1 close, bridge_dataset stores an absolute gripper in [0, 1] with
    1 = open. The Google robot's relative command and the Franka's +1 close are already fractal's and
    LIBERO's."""
    if gripper_mode != "open_positive":
        return actions
    return np.concatenate([actions[:, :6], (actions[:, 6:] + 1.0) / 2.0], axis=-1)


TRIAL_SETS = ("evaluation", "demonstration")


def expert_episodes(suite: str, episodes: int, seed: int = 0, image_size: int = 224, batch_size: int = 16,
                    successful_only: bool = True, tail_steps: int = 3, tasks: tuple[str, ...] | None = None,
                    max_steps: int | None = None, trials: str = "evaluation", diverse: bool = False
                    ) -> Iterator[dict]:
    """Scripted-expert demonstrations for the data writer, as canonical episode dicts::

        {"images": {camera: (T, H, W, 3) uint8}, "state": (T, 7) xyz, rpy (from home), gripper opening (1 open),
         "action": (T, 7) the commanded delta actions, in the mirrored dataset's convention (`dataset_actions`),
         "instruction": str, "task": str, "trial_id": int, "success": bool}

    Trials cycle through the suite's tasks (or `tasks`), alternating between them; each episode stops
    `tail_steps` control steps after its first success (as a teleoperator stops), and failed ones are
    skipped unless `successful_only` is False. `max_steps` simulates fewer steps than the episode length
    (the experts finish in about 20), which makes generation proportionally cheaper.

    `trials` picks the layouts: "evaluation", the suite's own trials (those a policy is measured on), or
    "demonstration", the suite's stream of demonstration trials `seed` (``Task.draw_demonstration_trials``),
    none of which is an evaluation trial. `diverse` gives every episode a demonstrator style
    (``experts.demonstration_styles`` of stream `seed`: speed, hover height, a shaky hand, in some episodes a
    push the expert recovers from) through ``demonstration_policy``; the episode's action is then the clean
    command at each visited state, not the executed one. (The bridge layout's reader, as OpenVLA's, relabels
    the motion as the difference of consecutive reached states, which carries the executed noise and pushes.)
    """
    from cronus_jax.sim.tasks import make_task

    if trials not in TRIAL_SETS:
        raise ValueError(f"trials={trials!r}; expected one of {', '.join(TRIAL_SETS)}.")
    env = ManipulationEnv(make_task(suite), render_images=True, image_size=image_size)
    names = env.task.task_names
    unknown = sorted(set(tasks or ()) - set(names))
    if unknown:
        raise ValueError(f"tasks {', '.join(unknown)} are not in suite {suite!r}; expected some of {', '.join(names)}.")
    task_ids = [i for i, n in enumerate(names) if not tasks or n in tasks]
    batches = episode_batches(env, trials, task_ids, seed, batch_size, diverse)
    policy = demonstration_policy(env) if diverse else expert_policy(env)
    action_key = "commanded" if diverse else "actions"
    cams = env.task.cameras
    record = (action_key, "proprio", "placed", *cams)
    steps = int(np.max(batches.episode_steps))
    steps = min(steps, max_steps) if max_steps else steps
    rollout = make_rollout(env, policy, steps, record)
    made, rnd = 0, 0
    while made < episodes:
        batch = batches.draw(rnd)
        out = jax.device_get(rollout(jax.tree_util.tree_map(jnp.asarray, batch), jnp.int32(seed + rnd)))
        rnd += 1
        for i, tid in enumerate(batch["trial_id"]):
            if made >= episodes:
                break
            placed = np.asarray(out["placed"][i])
            ok = bool(placed.any())
            if successful_only and not ok:
                continue
            length = min(int(batch["episode_steps"][i]), steps)
            if ok:
                length = min(length, int(np.argmax(placed)) + tail_steps)
            proprio = np.asarray(out["proprio"][i, :length])
            task = int(batch["task"][i])
            yield {"images": {c: np.asarray(out[c][i, :length]) for c in cams},
                   "state": np.concatenate([proprio[:, :6], 1.0 - proprio[:, 6:7]], -1).astype(np.float32),
                   "action": dataset_actions(np.asarray(out[action_key][i, :length], np.float32),
                                             env.controller.gripper_mode),
                   "instruction": env.task.instructions[task], "task": env.task.task_names[task],
                   "trial_id": int(tid), "success": ok}
            made += 1


@dataclasses.dataclass(frozen=True)
class EpisodeBatches:
    """Where ``expert_episodes`` takes its trials from: ``draw(round)`` -> that round's batch (a dict of numpy
    (batch_size, ...) arrays in the suite's trial keys, plus the style keys when diverse); ``episode_steps``
    bounds the episode lengths of every round."""

    draw: Callable[[int], dict]
    episode_steps: np.ndarray


def episode_batches(env: ManipulationEnv, trials: str, task_ids: list[int], seed: int, batch_size: int,
                    diverse: bool) -> EpisodeBatches:
    """Round r holds the suite's trials interleaved over `task_ids` from position r * batch_size on (cycling:
    "evaluation"), or the demonstration stream's trials r * batch_size onwards ("demonstration"); with
    `diverse`, each also gets the style of its position in the stream of styles `seed`."""
    suite = env.task.trials
    order = interleaved_trials(np.asarray(suite["task"]), task_ids)

    def layouts(r: int) -> dict:
        if trials == "evaluation":
            return {k: np.asarray(v)[order[(np.arange(batch_size) + r * batch_size) % len(order)]]
                    for k, v in suite.items()}
        return env.task.draw_demonstration_trials(batch_size, seed, tasks=tuple(task_ids), start=r * batch_size)

    def draw(r: int) -> dict:
        batch = layouts(r)
        if diverse:
            batch.update(experts.demonstration_styles(batch_size, seed, start=r * batch_size))
        return batch

    # A task's episode length is the suite's, whichever set its layout comes from.
    lengths = np.asarray(suite["episode_steps"])[order]
    return EpisodeBatches(draw=draw, episode_steps=lengths)
