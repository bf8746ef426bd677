"""Scripted pick-and-place experts with privileged state (object and target poses), one per task.

Every task of the Bridge suite is "pick the source, put it on/in the target", so one finite-state
machine serves them all, parametrised per task by the privileged dict the suite gives (source
pose, its resting height, the target's top, the release height). The expert is a pure function of
(privileged state, expert state), batched with ``jax.vmap``, so experts roll out inside the same jitted
scan as learned policies. Phases: approach above the source (turning the gripper across the
source's long axis), descend, close, lift, carry above the target, lower, open, retreat.

Actions are the robot's 7-D delta end-effector actions (see ``control``), with the translation
clipped to ``MAX_STEP`` per control step, the size of the motions in the Bridge data.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT = range(8)
MAX_STEP = 0.03  # metres per control step
MAX_TURN = 0.3  # radians per control step
HOVER, CARRY_HEIGHT = 0.06, 0.10
CLOSE_STEPS, RELEASE_STEPS = 2, 2
REACHED, ALIGNED = 0.006, 0.05


class ExpertState(NamedTuple):
    phase: jax.Array  # int32
    timer: jax.Array  # int32 control steps spent in the phase


def expert_init() -> ExpertState:
    return ExpertState(phase=jnp.zeros((), jnp.int32), timer=jnp.zeros((), jnp.int32))


def _wrap_half_turn(angle):
    """Wrap to [-pi/2, pi/2): a parallel gripper is the same after half a turn."""
    return (angle + jnp.pi / 2) % jnp.pi - jnp.pi / 2


def grasp_yaw_error(info: dict) -> jax.Array:
    """How far (rad, about world z) the closing axis is from across the source's long axis."""
    long_axis = info["source_rot"][:, 0]
    want = jnp.arctan2(long_axis[1], long_axis[0]) + jnp.pi / 2
    closing = info["tool_rot"][:, 1]
    have = jnp.arctan2(closing[1], closing[0])
    return _wrap_half_turn(want - have)


def expert_step(info: dict, es: ExpertState, grasp_offset: float, open_cmd: float = 1.0, close_cmd: float = -1.0,
                max_step=MAX_STEP, hover=HOVER) -> tuple[jax.Array, ExpertState]:
    """One action from the privileged `info` (see ``ManipulationEnv.privileged``) for one environment;
    `grasp_offset` is the robot's tool height above the object centre in a centred top-down grasp. `max_step`
    (m per step) and `hover` (the approach height above the grasp, m) may be traced: a demonstrator's style."""
    src, tgt = info["source_pos"], info["target_pos"]
    tool = info["target_tool_pos"]  # the commanded pose: the controller tracks it to well under a mm
    grasp_z = jnp.maximum(src[2] + grasp_offset, 0.004)
    grasp_offset = grasp_z - src[2]
    place_z = tgt[2] + info["target_top"] + info["source_rest"] + info["drop_height"] + grasp_offset
    goals = jnp.stack([
        jnp.stack([src[0], src[1], grasp_z + hover]),  # APPROACH
        jnp.stack([src[0], src[1], grasp_z]),  # DESCEND
        tool,  # CLOSE: hold still
        jnp.stack([tool[0], tool[1], CARRY_HEIGHT]),  # LIFT
        jnp.stack([tgt[0], tgt[1], CARRY_HEIGHT]),  # CARRY
        jnp.stack([tgt[0], tgt[1], place_z]),  # LOWER
        tool,  # RELEASE
        jnp.stack([tool[0], tool[1], CARRY_HEIGHT]),  # RETREAT
    ])
    goal = goals[es.phase]
    delta = jnp.clip(goal - tool, -max_step, max_step)
    yaw_err = grasp_yaw_error(info)
    turn = jnp.where(es.phase <= DESCEND, jnp.clip(yaw_err, -MAX_TURN, MAX_TURN), 0.0)
    closed = (es.phase >= CLOSE) & (es.phase < RELEASE)
    gripper = jnp.where(closed, close_cmd, open_cmd)
    action = jnp.concatenate([delta, jnp.stack([0.0, 0.0, turn]), gripper[None]]).astype(jnp.float32)

    # Phase transitions look at where this action leaves the commanded pose.
    remaining = jnp.linalg.norm(goal - (tool + delta))
    aligned = jnp.abs(yaw_err - turn) < ALIGNED
    reached = remaining < REACHED
    done = jnp.select(
        [es.phase == APPROACH, es.phase == DESCEND, es.phase == CLOSE, es.phase == RELEASE, es.phase == RETREAT],
        [reached & aligned, reached, es.timer + 1 >= CLOSE_STEPS, es.timer + 1 >= RELEASE_STEPS, False],
        reached)
    phase = jnp.where(done, es.phase + 1, es.phase)
    timer = jnp.where(done, 0, es.timer + 1)
    return action, ExpertState(phase=phase.astype(jnp.int32), timer=timer.astype(jnp.int32))


# --- demonstrators' styles -----------------------------------------------------------------------------------
# Teleoperated data varies from episode to episode: speed, how high the hand hovers, a shaky hand, and now and
# then a slip that the operator corrects. Each demonstration draws its style (``demonstration_styles``): a
# pytree of per-trial arrays that rides in the trial dict, so the same trial replays the same style.
SPEED_RANGE = (0.6, 1.0)  # x MAX_STEP
HOVER_RANGE = (0.04, 0.08)  # m above the grasp
NOISE_RANGE = (0.0, 0.004)  # m: std of the Gaussian noise on each executed translation axis
TURN_NOISE_RANGE = (0.0, 0.01)  # rad: the same on each rotation axis (roll and pitch drift is never undone)
PUSH_FRACTION = 0.3  # of episodes with one perturbation (DART: recovering from off-path states)
PUSH_SIZE = (0.02, 0.03)  # m per step, for PUSH_STEPS steps in one direction
PUSH_STEPS = (2, 3)
PUSH_START = (2, 16)  # control steps: within the approach, grasp and carry of a 20-40 step episode
PUSH_ELEVATION = (-0.35, 0.8)  # rad above the horizontal: mostly sideways and up, less into the table
STYLE_STREAM = 1  # the styles' generators are seeded (seed, index, STYLE_STREAM): apart from the layouts'
STYLE_KEYS = ("expert_speed", "expert_hover", "action_noise", "turn_noise", "push_start", "push_steps", "push")


def demonstration_styles(count: int, seed: int, start: int = 0, push_fraction: float = PUSH_FRACTION
                         ) -> dict[str, np.ndarray]:
    """Styles of demonstrations ``start .. start + count`` of stream `seed` (each from its own generator, so a
    trial's style does not depend on `count`): ``expert_speed`` (x MAX_STEP), ``expert_hover`` (m),
    ``action_noise`` and ``turn_noise`` (std per axis, m and rad), and a push of ``push_steps`` control steps
    from step ``push_start`` (-1: none, in 1 - `push_fraction` of them) adding ``push`` (3,) m to each."""
    rows = []
    for index in range(start, start + count):
        rng = np.random.default_rng([seed, index, STYLE_STREAM])
        speed, hover = rng.uniform(*SPEED_RANGE), rng.uniform(*HOVER_RANGE)
        noise, turn = rng.uniform(*NOISE_RANGE), rng.uniform(*TURN_NOISE_RANGE)
        pushed = rng.uniform() < push_fraction
        begin = int(rng.integers(PUSH_START[0], PUSH_START[1] + 1))
        steps = int(rng.integers(PUSH_STEPS[0], PUSH_STEPS[1] + 1))
        size, heading, elevation = rng.uniform(*PUSH_SIZE), rng.uniform(0, 2 * np.pi), rng.uniform(*PUSH_ELEVATION)
        push = size * np.asarray([np.cos(elevation) * np.cos(heading), np.cos(elevation) * np.sin(heading),
                                  np.sin(elevation)])
        rows.append((speed, hover, noise, turn, begin if pushed else -1, steps if pushed else 0,
                     push if pushed else np.zeros(3)))
    column = lambda i, dtype: np.asarray([r[i] for r in rows], dtype)  # noqa: E731
    return {"expert_speed": column(0, np.float32), "expert_hover": column(1, np.float32),
            "action_noise": column(2, np.float32), "turn_noise": column(3, np.float32),
            "push_start": column(4, np.int32), "push_steps": column(5, np.int32),
            "push": column(6, np.float32).reshape(count, 3)}


def styled_step(info: dict, es: ExpertState, style: dict, step: jax.Array, key: jax.Array, grasp_offset: float,
                open_cmd: float = 1.0, close_cmd: float = -1.0) -> tuple[jax.Array, jax.Array, ExpertState]:
    """One environment's (executed action, commanded action, expert state) under `style` (one row of
    ``demonstration_styles``) at control step `step`, with the noise drawn from `key`.

    The commanded action is the expert's at the visited state: what a teleoperator's data records. The
    executed one adds the hand's noise to the rotation and translation and, on a push step, the push. A push
    also holds the expert's phase where it was: its waypoint test assumed the command alone would be
    executed, so the expert re-reaches the waypoint from where the push left it before moving on."""
    commanded, moved = expert_step(info, es, grasp_offset, open_cmd, close_cmd,
                                   max_step=MAX_STEP * style["expert_speed"], hover=style["expert_hover"])
    k_move, k_turn = jax.random.split(key)
    pushed = (step >= style["push_start"]) & (step < style["push_start"] + style["push_steps"])
    move = (commanded[:3] + style["action_noise"] * jax.random.normal(k_move, (3,))
            + jnp.where(pushed, style["push"], 0.0))
    turn = commanded[3:6] + style["turn_noise"] * jax.random.normal(k_turn, (3,))
    executed = jnp.concatenate([move, turn, commanded[6:]]).astype(commanded.dtype)
    es = jax.tree_util.tree_map(lambda held, new: jnp.where(pushed, held, new), es, moved)
    return executed, commanded, es
