"""A trained CronusVLA in the rollout loop: a `rollout.BatchPolicy` whose step is pure and jittable, so a
whole batch of trials runs as one program (vmap over trials, lax.scan over control steps).

Per control step and trial: the camera image the env rendered, the trial's SimplerEnv-OR disturbance
(none for clean trials), one backbone pass on the delivered frame with the FIFO of past features, DDIM
with guidance, then either the adaptive ensemble over recent chunks or chunked execution, the
unnormalisation of the checkpoint's statistics, and the robot's gripper post-processing. History (FIFO,
ensemble, chunk, gripper, last delivered frame) resets where a trial's episode restarts (env step 0) or
its instruction changes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from cronus_jax import robustness
from cronus_jax.data import DatasetError, oxe
from cronus_jax.model.config import ConfigError
from cronus_jax.inference.frames import model_frames
from cronus_jax.inference.policy import Policy
from cronus_jax.inference.statistics import dataset_statistics
from cronus_jax.inference.step import ActState, act_init, act_reset, act_step
from cronus_jax.sim.rollout import BatchPolicy
from cronus_jax.weights import store

STICKY_REPEATS = 10  # Google robot: a gripper change is held for this many steps (SimplerEnv)
DEFAULT_HORIZON = {"open_positive": 7, "relative": 2, "close_positive": 7}


# ----------------------------------------------------------------------------------------------------
# Gripper post-processing: dataset convention (1 = open, 0 = closed) -> the robot's command


class GripperState(NamedTuple):
    previous: jax.Array  # (B,) last dataset-convention gripper value
    sticky: jax.Array  # (B,) the relative command being held
    sticky_left: jax.Array  # (B,) int32 steps it is still held


def gripper_init(batch: int) -> GripperState:
    return GripperState(jnp.ones((batch,)), jnp.zeros((batch,)), jnp.zeros((batch,), jnp.int32))


def gripper_command(mode: str, g: jax.Array, state: GripperState, first: jax.Array
                    ) -> tuple[jax.Array, GripperState]:
    """g (B,) in the dataset convention -> the robot's command (B,), as the official release's
    SimplerEnv evaluation converts it (https://github.com/InternRobotics/CronusVLA).

    WidowX: absolute, 2 (g > 0.5) - 1 (+1 open). Franka (LIBERO): absolute, +1 closes. Google robot:
    relative, previous - current (+1 closes), and a change beyond 0.5 is repeated for 10 steps.
    """
    opened = (g > 0.5).astype(jnp.float32)
    if mode == "open_positive":
        return 2.0 * opened - 1.0, state._replace(previous=g)
    if mode == "close_positive":
        return 1.0 - 2.0 * opened, state._replace(previous=g)
    relative = jnp.where(first, 0.0, state.previous - g)
    start = (state.sticky_left == 0) & (jnp.abs(relative) > 0.5)
    sticky = jnp.where(start, relative, state.sticky)
    left = jnp.where(start, STICKY_REPEATS, state.sticky_left)
    held = left > 0
    command = jnp.where(held, sticky, relative)
    return command, GripperState(g, sticky, jnp.where(held, left - 1, 0))


# ----------------------------------------------------------------------------------------------------
# The policy state carried through the rollout


class LoopState(NamedTuple):
    act: ActState
    gripper: GripperState
    frames: robustness.DisturbanceState
    task: jax.Array  # (B,) the instruction id of the previous step (-1: none yet)


def prompt_table(policy: Policy, instructions: tuple[str, ...]) -> tuple[jax.Array, jax.Array]:
    """Token ids and masks of every instruction of a suite, (num_instructions, T)."""
    ids, mask = policy.prompt(list(instructions))
    return jnp.asarray(ids), jnp.asarray(mask, bool)


def learned_policy(policy: Policy, env: Any, camera: str | None = None) -> BatchPolicy:
    """The BatchPolicy of a loaded `Policy` on `env` (a ManipulationEnv rendering `camera`), acting by the
    policy's `settings`; an unset ensemble horizon becomes the robot's.

    Trials may carry a `"disturbance"` entry (a `robustness.DisturbanceConfig` per trial); without it
    every frame is delivered clean.
    """
    config, settings = policy.config, policy.settings
    camera = camera or env.task.cameras[0]
    if camera not in env.task.cameras:
        raise ConfigError(f"camera={camera!r}; expected one of the suite's cameras {env.task.cameras}.")
    if not env.render_images:
        raise ConfigError("the env renders no images; build ManipulationEnv(render_images=True) for a learned policy.")
    mode = env.controller.gripper_mode
    horizon = settings.horizon or DEFAULT_HORIZON[mode]
    ids_table, mask_table = prompt_table(policy, env.task.instructions)
    frame_shape = (env.image_size, env.image_size, 3)
    model, bounds = policy.model, policy.bounds

    def init(batch: int) -> LoopState:
        return LoopState(act=act_init(batch, config, horizon, settings), gripper=gripper_init(batch),
                         frames=robustness.init_state(frame_shape, batch), task=jnp.full((batch,), -1, jnp.int32))

    def restart(ls: LoopState, new: jax.Array) -> LoopState:
        """Forget every row's history where `new`."""
        where = lambda fresh, old: jnp.where(new.reshape(new.shape + (1,) * (old.ndim - 1)), fresh, old)  # noqa: E731
        fresh = init(new.shape[0])
        return LoopState(act=act_reset(ls.act, new, settings),
                         gripper=jax.tree_util.tree_map(where, fresh.gripper, ls.gripper),
                         frames=jax.tree_util.tree_map(where, fresh.frames, ls.frames), task=ls.task)

    def step(params: Any, ls: LoopState, state: Any, keys: jax.Array) -> tuple[jax.Array, LoopState]:
        ps = state.pipeline_state
        task = state.info["task"].astype(jnp.int32)
        t = ps.step
        new = (t == 0) | (task != ls.task)
        ls = restart(ls, new)
        images = state.obs[camera]
        disturbance = ps.trial.get("disturbance")
        if disturbance is not None:
            images, frames = jax.vmap(robustness.disturb)(images, disturbance, ls.frames, t)  # per-trial step
        else:
            frames = robustness.DisturbanceState(images, jnp.ones_like(ls.frames.has_frame))
        images = model_frames(images, config.image_size, settings.crop_area)
        ids, mask = ids_table[task], mask_table[task]
        action, act_state = act_step(model, params, ls.act, images, ids, mask, keys, settings, bounds)  # = serving's
        grip, gripper = gripper_command(mode, action[:, -1], ls.gripper, t == 0)
        action = jnp.concatenate([action[:, :-1], grip[:, None]], axis=-1)
        return action, LoopState(act_state, gripper, frames, task)

    return BatchPolicy(init=init, step=step, record=lambda ls: {"delivered": ls.frames.last_frame},
                       params=policy.params, compiler_options=policy.compiler_options)


def checkpoint_kind(path: str, flag: str = "--checkpoint") -> str:
    """"bundle" (config.json: an exported bundle or a converted checkpoint) or "workdir" (checkpoints/: a training
    workdir) for `path` as `flag` gave it; a ConfigError naming `flag` for anything else."""
    root = Path(path)
    if not root.exists():
        raise ConfigError(f"{flag}={path}: no such file or directory; expected an exported bundle, a "
                          "converted checkpoint or a training workdir.")
    if (root / "config.json").is_file():
        return "bundle"
    if (root / "checkpoints").is_dir():
        return "workdir"
    raise ConfigError(f"{flag}={path} holds neither config.json (a bundle or converted checkpoint) nor "
                      "checkpoints/ (a training workdir).")


def load_policy(path: str, **kwargs) -> Policy:
    """An exported bundle, a converted official checkpoint, or a training workdir -> Policy."""
    if checkpoint_kind(path) == "bundle":
        return Policy.load(Path(path), **kwargs)
    return Policy.from_workdir(Path(path), **kwargs)


def stored_statistics(path: str) -> dict | None:
    """The statistics a checkpoint stores (`Policy`'s `statistics`), read without its parameters."""
    if checkpoint_kind(path) == "bundle":
        return store.read_meta(path).get("statistics")
    import orbax.checkpoint as ocp

    mgr = ocp.CheckpointManager(Path(path).absolute() / "checkpoints", item_names=("assets",),
                                options=ocp.CheckpointManagerOptions(read_only=True))
    step = mgr.latest_step()
    if step is None:
        raise ConfigError(f"--checkpoint={path} holds no checkpoint; expected a training workdir with a saved step.")
    return mgr.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore()))["assets"].get("statistics")


def mirrors(dataset: str, suite: str) -> bool:
    """Whether a dataset's statistics are of the robot layout that `suite` mirrors (bridge for widowx_bridge)."""
    try:
        return oxe.standardization(dataset).layout == oxe.layout_for_suite(suite)
    except DatasetError:  # a dataset of no registered layout mirrors no suite
        return False


def choose_unnorm_key(statistics: dict | None, suite: str, unnorm_key: str | None) -> tuple[str | None, str | None]:
    """(the key to load the policy with, how it was chosen) for an evaluation on `suite`: `unnorm_key` where given
    ("flag"); the only stored dataset ("only dataset"); among several, the one dataset `suite` mirrors ("suite");
    (None, None) where none is stored. Several datasets of which not exactly one matches are a ConfigError that lists
    them."""
    if unnorm_key is not None:
        return unnorm_key, "flag"
    stored = dataset_statistics(statistics)
    if len(stored) <= 1:
        return next(iter(stored), None), "only dataset" if stored else None
    matching = [name for name in sorted(stored) if mirrors(name, suite)]
    if len(matching) == 1:
        return matching[0], "suite"
    raise ConfigError(f"--unnorm_key is not set and the checkpoint holds the statistics of {len(stored)} datasets "
                      f"({', '.join(sorted(stored))}), {len(matching) or 'none'} of which the suite {suite} mirrors; "
                      "expected --unnorm_key to name one of them.")


__all__ = ["GripperState", "LoopState", "checkpoint_kind", "choose_unnorm_key", "gripper_command", "gripper_init",
           "learned_policy", "load_policy", "mirrors", "prompt_table", "stored_statistics"]
