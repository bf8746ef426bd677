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

On the CPU the physics steps one trial at a time (``batched_step``) and the loop runs in chunks of
``CHUNK_STEPS`` control steps, each a call of the same compiled loop; a ``Watchdog`` watches the driver's
``Heartbeat`` and stops a run that neither moves on nor computes (docs/simulation.md, "Stalls on the CPU").
"""

from __future__ import annotations

import dataclasses
import faulthandler
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cronus_jax.model.config import ConfigError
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


CHUNK_STEPS = 10  # control steps per call of the compiled loop on the CPU: the watchdog sees each chunk end


def steps_one_by_one() -> bool:
    """Whether the physics steps each trial on its own (``batched_step``): on the CPU."""
    return jax.default_backend() == "cpu"


def batched_step(env: ManipulationEnv, one_by_one: bool) -> Callable:
    """``(states (B, ...), actions (B, 7)) -> states``: the env step vmapped over the batch, or with `one_by_one`
    each trial's step in turn (``lax.map``). One by one, every LAPACK call of the physics (the Cholesky factors of
    MJX's mass matrix and Newton step) gets a single matrix, which jaxlib factors inline: a batched call of 19 or
    more 32x32 factors is split over XLA's CPU thread pool by a pool thread that then blocks until the pieces
    finish, and with every pool thread so blocked nothing runs them (jaxlib 0.10.2; docs/simulation.md). On 2 CPU
    cores one by one is also the faster step: 89 against 12 env steps/s for 24 trials (bench/sim.py)."""
    if not one_by_one:
        return jax.vmap(env.step)
    return lambda states, actions: jax.lax.map(lambda pair: env.step(*pair), (states, actions))


def chunk_bounds(limit: int, chunk: int) -> list[tuple[int, int]]:
    """The (start, stop) control steps of each call of the loop that runs steps 0 .. limit in chunks."""
    return [(start, min(start + chunk, limit)) for start in range(0, limit, chunk)]


def episode_limit(trials: dict, steps: int) -> int:
    """The control steps a batch runs: until its longest episode ends, at most `steps`."""
    return min(int(np.max(np.asarray(trials["episode_steps"]))), steps)


class LoopCarry(NamedTuple):
    t: jax.Array  # the next control step
    state: Any  # the batched env state
    policy_state: Any
    buffers: dict  # recorded arrays, (steps, R or B, ...)
    keys: jax.Array  # (B, 2) trial keys
    rows: jax.Array  # (R,) the recorded batch rows


class Programs(NamedTuple):
    begin: Callable | None  # (trials, seed, rows, params) -> LoopCarry at step 0
    advance: Callable | None  # (carry, stop, params) -> the carry at step `stop` (the carry is donated)
    finish: Callable | None  # carry -> result
    whole: Callable | None  # (trials, seed, rows, params) -> result: the three in one program


def make_rollout(env: ManipulationEnv, policy: BatchPolicy, steps: int, record: tuple[str, ...] = (),
                 keep_actions: bool = False, chunk_steps: int | None = None, one_by_one: bool | None = None):
    """A ``run(trials, seed, rows=None, label=None, heartbeat=None) -> result`` for a batch of trials (a pytree of
    (B, ...) arrays).

    ``result`` holds per-trial ``success`` and ``grasp`` (bool (B,)) and, per step, the arrays named in
    ``record``: any of ``actions``, ``proprio``, ``placed``, ``grasped``, the camera names, and the names
    the policy's own ``record`` gives (a learned policy's ``delivered`` frames), as (R, steps, ...) for the
    batch rows ``rows`` (R,) int (default: all B, in order). Recording a few rows of a large batch films
    them in the same rollout, without keeping every trial's frames. ``keep_actions`` adds
    ``executed_actions`` (B, steps, 7): every row's actions as the env executed them, whatever ``rows``.

    The loop is a ``lax.while_loop`` that stops once every trial of the batch has reached its own episode
    length (at most ``steps``), so one compiled program serves 60- and 120-step trials without simulating
    the short ones to 120; recorded steps past a batch's end stay zero. With `chunk_steps` (default:
    ``CHUNK_STEPS`` on the CPU) under ``steps`` the loop runs in calls of that many control steps, each of the
    same compiled loop, after a compiled reset and before a compiled read-out; otherwise reset, loop and
    read-out are one program, which nothing leaves before the end (and XLA drops renders nobody reads).
    `one_by_one` (default: ``steps_one_by_one()``) is ``batched_step``'s. ``run`` beats ``heartbeat``
    (default: a fresh one) at each of those stages, naming it after `label` (default: "a batch of B trials"),
    and a ``Watchdog`` watches it for ``stall_seconds()``.
    """
    one_by_one = steps_one_by_one() if one_by_one is None else one_by_one
    chunk = chunk_steps or (CHUNK_STEPS if jax.default_backend() == "cpu" else steps)
    step_all = batched_step(env, one_by_one)

    def decide(state, ps, t, keys, rows, params):
        """The policy's actions and the step's recorded rows, before the physics moves on."""
        actions, ps = policy.step(params, ps, state, policy_step_keys(keys, t))
        out = {"actions": actions, **state.obs, "placed": state.info["placed"], "grasped": state.info["grasped"],
               **(policy.record(ps) if policy.record else {})}
        kept = {EXECUTED_ACTIONS: actions} if keep_actions else {}
        return actions, ps, {**{k: out[k][rows] for k in record}, **kept}

    def begin(trials: dict, seed: jax.Array, rows: jax.Array, params: Any) -> LoopCarry:
        keys = trial_keys(seed, trials["trial_id"])
        state = jax.vmap(env.reset)(keys, trials)
        ps = policy.init(trials["trial_id"].shape[0])
        # The buffers' shapes come from tracing the policy alone: tracing the physics and the renderer a second
        # time only for them took about 12 s of every rollout's lowering on the CPU.
        shapes = (jax.eval_shape(lambda: decide(state, ps, jnp.int32(0), keys, rows, params)[2])
                  if record or keep_actions else {})
        buffers = {k: jnp.zeros((steps,) + v.shape, v.dtype) for k, v in shapes.items()}
        return LoopCarry(jnp.int32(0), state, ps, buffers, keys, rows)

    def advance(carry: LoopCarry, stop: jax.Array, params: Any) -> LoopCarry:
        def body(c: LoopCarry) -> LoopCarry:
            actions, ps, out = decide(c.state, c.policy_state, c.t, c.keys, c.rows, params)
            state = step_all(c.state, actions)
            return c._replace(t=c.t + 1, state=state, policy_state=ps,
                              buffers={k: c.buffers[k].at[c.t].set(out[k]) for k in c.buffers})

        return jax.lax.while_loop(lambda c: c.t < stop, body, carry)

    def finish(carry: LoopCarry) -> dict:
        per_step = {k: jnp.swapaxes(v, 0, 1) for k, v in carry.buffers.items()}  # (B, T, ...)
        return {"success": carry.state.info["success"], "grasp": carry.state.info["grasp"], **per_step}

    def whole(trials: dict, seed: jax.Array, rows: jax.Array, params: Any) -> dict:
        limit = jnp.minimum(jnp.max(trials["episode_steps"]), steps)
        return finish(advance(begin(trials, seed, rows, params), limit, params))

    options = {"compiler_options": policy.compiler_options}
    chunked = chunk < steps
    programs = (Programs(begin=jax.jit(begin, **options), advance=jax.jit(advance, donate_argnums=0, **options),
                         finish=jax.jit(finish, **options), whole=None) if chunked else
                Programs(begin=None, advance=None, finish=None, whole=jax.jit(whole, **options)))
    first_call = [True]  # the first run of these programs compiles them

    def drive(run_with: Programs, trials: dict, seed: jax.Array, rows: jax.Array, label: str | None,
              heartbeat: "Heartbeat | None") -> dict:
        heartbeat = heartbeat or Heartbeat()
        where = label or f"a batch of {np.shape(trials['trial_id'])[0]} trials"
        compiling = " (its first run compiles it)" if first_call[0] else ""
        first_call[0] = False
        limit = episode_limit(trials, steps)
        with Watchdog(heartbeat, stall_seconds()) as watchdog:
            if run_with.whole is not None:
                heartbeat.beat(f"{where}: control steps 0-{limit} of {limit} in one program{compiling}")
                result = run_with.whole(trials, seed, rows, policy.params)
                if watchdog.armed:
                    jax.block_until_ready(result)
                heartbeat.beat(f"{where}: done")
                return result
            heartbeat.beat(f"{where}: the reset{compiling}")
            carry = run_with.begin(trials, seed, rows, policy.params)
            for start, stop in chunk_bounds(limit, chunk):
                heartbeat.beat(f"{where}: control steps {start}-{stop} of {limit}{compiling if start == 0 else ''}")
                carry = run_with.advance(carry, jnp.int32(stop), policy.params)
                if watchdog.armed:  # a chunk counts once it has run, not once it is queued
                    jax.block_until_ready(carry.t)
            heartbeat.beat(f"{where}: reading out the results{compiling}")
            result = run_with.finish(carry)
            if watchdog.armed:
                jax.block_until_ready(result)
            heartbeat.beat(f"{where}: done")
        return result

    def all_rows(trials: dict, rows: np.ndarray | None) -> jax.Array:
        return jnp.asarray(np.arange(np.shape(trials["trial_id"])[0]) if rows is None else rows, jnp.int32)

    def call(trials: dict, seed: jax.Array, rows: np.ndarray | None = None, label: str | None = None,
             heartbeat: "Heartbeat | None" = None) -> dict:
        return drive(programs, trials, jnp.asarray(seed, jnp.int32), all_rows(trials, rows), label, heartbeat)

    def compile_for(trials: dict, rows: np.ndarray | None = None):
        """Ahead of time, for trials of these shapes: (the optimised HLO text of the program holding the loop,
        ``run(trials, seed)`` on those same executables), so a caller can inspect what XLA kept without compiling
        twice."""
        rows = all_rows(trials, rows)
        seed = jnp.int32(0)
        first_call[0] = False
        if not chunked:
            executable = programs.whole.lower(trials, seed, rows, policy.params).compile()
            compiled = programs._replace(whole=executable)
        else:
            carry = jax.eval_shape(programs.begin, trials, seed, rows, policy.params)
            compiled = Programs(begin=programs.begin.lower(trials, seed, rows, policy.params).compile(),
                                advance=programs.advance.lower(carry, jnp.int32(0), policy.params).compile(),
                                finish=programs.finish.lower(carry).compile(), whole=None)
            executable = compiled.advance
        return executable.as_text(), lambda t, s: drive(compiled, t, jnp.asarray(s, jnp.int32), rows, None, None)

    call.compile_for = compile_for
    return call


# ----------------------------------------------------------------------------------------------------
# The stall watchdog

STALL_ENV = "CRONUS_JAX_STALL_S"  # seconds a CPU rollout may neither move on nor compute; 0 turns the watchdog off
DEFAULT_STALL_S = 300.0
STALL_EXIT_STATUS = 3
IDLE_CPU_SHARE = 0.05  # of one core: a deadlocked process uses about none, a computing one far more, even sharing


def stall_seconds() -> float | None:
    """How long a rollout on the CPU may neither move on nor compute before the watchdog stops it: $CRONUS_JAX_STALL_S,
    default 300; None where it is 0, and off the CPU, where the host normally waits while the accelerator computes."""
    raw = os.environ.get(STALL_ENV, "").strip()
    try:
        seconds = float(raw) if raw else DEFAULT_STALL_S
    except ValueError:
        raise ConfigError(f"{STALL_ENV}={raw!r}; expected a number of seconds (0 turns the watchdog off).") from None
    if seconds < 0:
        raise ConfigError(f"{STALL_ENV}={raw!r}; expected a number of seconds >= 0 (0 turns the watchdog off).")
    return seconds if seconds > 0 and jax.default_backend() == "cpu" else None


class Heartbeat:
    """The stages a run has entered, in order, and when it entered the last: the driver beats at every stage, any
    thread reads it."""

    def __init__(self):
        self._lock = threading.Lock()
        self.stages: list[str] = []
        self.at = time.monotonic()

    def beat(self, stage: str) -> None:
        with self._lock:
            self.stages.append(stage)
            self.at = time.monotonic()

    def read(self) -> tuple[str, float]:
        """(the current stage, the time it began)."""
        with self._lock:
            return (self.stages[-1] if self.stages else "the start"), self.at


def quiet_since(since: float, before: tuple[float, float], now: tuple[float, float], beat_at: float,
                poll_s: float) -> float:
    """The time from which a run has neither beaten nor computed, given the last such time `since`, the last beat at
    `beat_at`, and the (wall, process CPU) seconds at the previous poll `before` and at this one `now`: an interval
    in which the process used over IDLE_CPU_SHARE of a core moves it to `now`, and so does one over 3 polls long,
    in which the process itself did not run (suspended, or starved of CPU), so nothing is known of it."""
    (wall0, cpu0), (wall1, cpu1) = before, now
    busy = cpu1 - cpu0 > IDLE_CPU_SHARE * (wall1 - wall0) or wall1 - wall0 > 3 * poll_s
    return max(since, beat_at, wall1 if busy else since)


def resident_gib() -> float | None:
    """This process's resident memory in GiB (Linux), else None."""
    try:
        fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
        return int(fields["VmRSS"].split()[0]) / 2 ** 20
    except (OSError, KeyError, ValueError):
        return None


def native_threads() -> str:
    """One line per thread of this process, native ones included: name, state, CPU seconds and the kernel function
    it waits in (Linux /proc; empty elsewhere). Python's own stacks do not show XLA's or LAPACK's threads."""
    lines, ticks, tasks = [], os.sysconf("SC_CLK_TCK"), Path("/proc/self/task")
    for task in sorted(tasks.glob("*"), key=lambda p: int(p.name)) if tasks.is_dir() else ():
        try:
            stat = (task / "stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            wchan = (task / "wchan").read_text().strip().strip("0") or "nothing (running)"
            name = (task / "comm").read_text().strip()
        except (OSError, ValueError):
            continue
        cpu = (int(fields[11]) + int(fields[12])) / ticks
        lines.append(f"  thread {task.name} {name}: state {fields[0]}, {cpu:.1f} s CPU, waiting in {wchan}\n")
    return "Threads of this process (Linux /proc):\n" + "".join(lines) if lines else ""


def exit_stalled(message: str) -> None:
    """Every Python thread's stack and every thread's state to stderr, then `message` as its last line, and exit with
    STALL_EXIT_STATUS at once: the stalled main thread never returns to Python to raise anything."""
    sys.stderr.flush()
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    sys.stderr.write(native_threads())
    print(f"error: {message}", file=sys.stderr, flush=True)
    from cronus_jax.cli import release_stderr

    release_stderr()
    os._exit(STALL_EXIT_STATUS)


def stall_message(stage: str, quiet_s: float, rss_gib: float | None) -> str:
    """The watchdog's one sentence: the stage, how long it has been quiet, and the memory it holds."""
    memory = f", resident memory {rss_gib:.1f} GiB" if rss_gib is not None else ""
    return (f"the rollout stalled: {stage} has neither finished nor used CPU for {quiet_s:.0f} s (every thread waiting"
            f"{memory}); expected it to finish or to compute ({STALL_ENV} sets the limit, 0 turns the watchdog off).")


class Watchdog:
    """While entered, a daemon thread polls `heartbeat` and this process's CPU time every `poll_s` seconds; once the
    run has neither beaten nor used over IDLE_CPU_SHARE of a core for `stall_s` seconds, it calls `on_stall` with a
    one-sentence message naming the stage (default ``exit_stalled``: stacks to stderr, exit status 3) and stops
    watching. A busy run, however slow, is never stopped. With `stall_s` None nothing is watched."""

    def __init__(self, heartbeat: Heartbeat, stall_s: float | None, on_stall: Callable[[str], None] = exit_stalled,
                 poll_s: float | None = None):
        self.heartbeat, self.stall_s, self.on_stall = heartbeat, stall_s, on_stall
        self.poll_s = poll_s or (min(10.0, stall_s / 5) if stall_s else None)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def armed(self) -> bool:
        return self.stall_s is not None

    def __enter__(self) -> "Watchdog":
        if self.armed:
            self._thread = threading.Thread(target=self._watch, name="rollout-watchdog", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _watch(self) -> None:
        before = (time.monotonic(), time.process_time())  # process time: every thread's CPU, XLA's included
        since = before[0]
        while not self._stop.wait(self.poll_s):
            now = (time.monotonic(), time.process_time())
            stage, beat_at = self.heartbeat.read()
            since = quiet_since(since, before, now, beat_at, self.poll_s)
            before = now
            if now[0] - since >= self.stall_s and not self._stop.is_set():
                self.on_stall(stall_message(stage, now[0] - since, resident_gib()))
                return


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
        label = f"batch {start // batch_size + 1} of {-(-len(ids) // batch_size)} ({batch_size} trials)"
        out = jax.device_get(rollout(trials, jnp.int32(seed), film_rows, label=label))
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
