"""Latency-aware evaluation: the robot acts on what the policy computed some control steps ago, as a real robot
does while its policy computes, instead of a simulator that waits for the policy.

`delayed(policy, d, hold)` wraps any `rollout.BatchPolicy` (a learned policy, the scripted expert, the random
baseline). The policy still receives the frame of every step t and computes its action a_t from it, with the same
per-step keys as undelayed; the robot executes at step t the newest action that has reached it, a_{t-d}. Before the
first one arrives, steps 0 .. d-1 of every episode, it holds still: `hold_action`, no motion and the gripper as it
starts (open), which for the Google robot's relative gripper is the command 0, "keep as it is". So:

* ensemble execution: every step's ensembled action takes effect d steps after its frame, for one step, the
  actions of the d frames before it running in between;
* chunk execution (replan every K = `chunk_steps` steps): the chunk planned from frame t_p executes its action i at
  step t_p + d + i, i = 0 .. K-1; during steps t_p .. t_p + d - 1 the robot continues the chunk before it, whose
  last d actions run then (for d > K, whichever earlier chunk's actions fall due, by the same rule).

d = 0 is the policy itself. `delay_steps` turns a latency in milliseconds into d = ceil(latency / control period);
`measure_step_ms` times a policy's compiled step on this machine (`eval.py --latency_ms auto`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cronus_jax.model.config import ConfigError
from cronus_jax.sim.rollout import BatchPolicy, policy_step_keys, trial_keys

AUTO = "auto"  # --latency_ms auto: the policy's own measured step time
TIMED_CALLS = 5
# The gripper command that keeps the gripper as it starts an episode (open): absolute WidowX +1 open, Franka -1
# open, the Google robot's relative command 0 (no change).
HOLD_GRIPPER = {"open_positive": 1.0, "close_positive": -1.0, "relative": 0.0}


def hold_action(gripper_mode: str, action_size: int = 7) -> np.ndarray:
    """The action a robot holds before any of its policy's actions has arrived: zero motion, gripper as it starts."""
    if gripper_mode not in HOLD_GRIPPER:
        raise ValueError(f"gripper_mode={gripper_mode!r}; expected one of {', '.join(HOLD_GRIPPER)}.")
    hold = np.zeros(action_size, np.float32)
    hold[-1] = HOLD_GRIPPER[gripper_mode]
    return hold


class DelayedState(NamedTuple):
    inner: Any  # the wrapped policy's state
    pending: jax.Array  # (B, d, A) actions computed and not yet executed, oldest first


def delayed(policy: BatchPolicy, steps: int, hold: np.ndarray) -> BatchPolicy:
    """`policy` whose action computed at step t is executed at step t + `steps`; steps 0 .. steps-1 of an episode
    (env step counter 0 restarts it) execute `hold` (A,). `steps` = 0 returns `policy` itself."""
    if steps < 0:
        raise ValueError(f"steps={steps}; expected a delay of >= 0 control steps.")
    if steps == 0:
        return policy
    hold = jnp.asarray(hold, jnp.float32)

    def init(batch: int) -> DelayedState:
        return DelayedState(policy.init(batch), jnp.broadcast_to(hold, (batch, steps) + hold.shape))

    def step(params: Any, ds: DelayedState, env_state: Any, keys: jax.Array) -> tuple[jax.Array, DelayedState]:
        restarted = env_state.pipeline_state.step == 0  # a new episode: nothing is on its way to the robot yet
        pending = jnp.where(restarted[:, None, None], hold, ds.pending)
        action, inner = policy.step(params, ds.inner, env_state, keys)
        in_flight = jnp.concatenate([pending[:, 1:], action[:, None].astype(pending.dtype)], axis=1)
        return pending[:, 0], DelayedState(inner, in_flight)

    record = None if policy.record is None else (lambda ds: policy.record(ds.inner))
    return dataclasses.replace(policy, init=init, step=step, record=record)


def delay_steps(latency_ms: float, control_hz: float) -> int:
    """ceil(latency / control period): the control steps after its frame at which an action computed in
    `latency_ms` first takes effect (0 for no latency); a latency within 1e-9 periods of a whole number of periods
    counts as that number, so that 1000 ms at 3 Hz is 3 steps despite rounding."""
    return max(0, math.ceil(latency_ms * control_hz / 1000.0 - 1e-9))


def zero_state(env: Any, trial: dict) -> Any:
    """A batch of one env state at step 0 of `trial` ((1, ...) arrays), every array zero: the shapes a policy step
    takes, without compiling the reset (a learned policy's work does not depend on the values)."""
    shapes = jax.eval_shape(lambda: jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 1), trial))
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def measure_step_ms(policy: BatchPolicy, env_state: Any, calls: int = TIMED_CALLS) -> float:
    """The median wall time in ms of `calls` calls of `policy`'s compiled step on `env_state`, each waited for,
    after one call that compiles it. Every call starts from the policy's initial state, so under chunk execution
    each one plans a chunk: the time from a frame to its first action."""
    batch = jax.tree_util.tree_leaves(env_state)[0].shape[0]
    step = jax.jit(policy.step, compiler_options=policy.compiler_options)
    state = policy.init(batch)
    keys = policy_step_keys(trial_keys(0, jnp.arange(batch)), jnp.int32(0))
    jax.block_until_ready(step(policy.params, state, env_state, keys))
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        jax.block_until_ready(step(policy.params, state, env_state, keys))
        times.append(time.perf_counter() - start)
    return 1000.0 * float(np.median(times))


# ----------------------------------------------------------------------------------------------------
# The delays an evaluation runs: eval.py's --latency_steps and --latency_ms


class LatencyRequest(NamedTuple):
    steps: tuple[int, ...] | None  # --latency_steps
    ms: tuple[float | str, ...] | None  # --latency_ms: milliseconds, or AUTO


class LatencyPlan(NamedTuple):
    """The delays an evaluation ran, each over the same trials, and where they came from."""

    steps: tuple[int, ...]  # d of each evaluation, in order
    requested_ms: tuple[float | str, ...] | None  # the latency each d was asked as (ms or AUTO); None: in steps
    control_period_ms: float
    measured_step_ms: float | None  # the policy's measured step time, where AUTO was asked

    def to_dict(self) -> dict[str, Any]:
        return {"latency_steps": list(self.steps),
                "latency_ms": None if self.requested_ms is None else list(self.requested_ms),
                "control_period_ms": self.control_period_ms, "measured_step_ms": self.measured_step_ms}

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> "LatencyPlan":
        ms = record["latency_ms"]
        return cls(tuple(int(d) for d in record["latency_steps"]), None if ms is None else tuple(ms),
                   float(record["control_period_ms"]), record["measured_step_ms"])


def _step_count(item: str, given: str) -> int:
    try:
        steps = int(item)
    except ValueError:
        steps = -1
    if steps < 0:
        raise ConfigError(f"--latency_steps={given}; expected a comma list of integers >= 0 (control steps).")
    return steps


def _milliseconds(item: str, given: str) -> float | str:
    if item == AUTO:
        return AUTO
    try:
        ms = float(item)
    except ValueError:
        ms = -1.0
    if not (math.isfinite(ms) and ms >= 0):
        raise ConfigError(f"--latency_ms={given}; expected a comma list of milliseconds >= 0 or {AUTO}.")
    return ms


def parse_latency(steps: Sequence[str], ms: Sequence[str]) -> LatencyRequest | None:
    """--latency_steps and --latency_ms (comma lists, as absl splits them) -> what they ask for; None where
    neither is given (no latency)."""
    if steps and ms:
        raise ConfigError("--latency_steps and --latency_ms are both given; expected one of them.")
    if steps:
        given = ",".join(steps)
        counts = tuple(_step_count(item, given) for item in steps)
        if len(set(counts)) < len(counts):
            raise ConfigError(f"--latency_steps={given} repeats a delay; expected each delay once.")
        return LatencyRequest(counts, None)
    if ms:
        given = ",".join(ms)
        return LatencyRequest(None, tuple(_milliseconds(item, given) for item in ms))
    return None


def plan_latency(request: LatencyRequest | None, control_hz: float,
                 measure: Callable[[], float] | None = None) -> LatencyPlan:
    """The delays of `request` at a control rate of `control_hz`: as given in steps, or ceil(ms / period) per
    latency, `measure()` (the policy's step time in ms) standing in for AUTO; no request is the single delay 0.
    Two latencies that come to the same delay are a ConfigError."""
    period = 1000.0 / control_hz
    if request is None:
        return LatencyPlan((0,), None, period, None)
    if request.steps is not None:
        return LatencyPlan(request.steps, None, period, None)
    measured = measure() if AUTO in request.ms else None
    steps = tuple(delay_steps(measured if ms == AUTO else ms, control_hz) for ms in request.ms)
    if len(set(steps)) < len(steps):
        asked = ", ".join(f"{ms} -> {d}" for ms, d in zip(request.ms, steps))
        raise ConfigError(f"--latency_ms={','.join(map(str, request.ms))} gives delays of {asked} steps at a "
                          f"{period:.1f} ms control period; expected latencies of different delays.")
    return LatencyPlan(steps, request.ms, period, measured)


__all__ = ["AUTO", "DelayedState", "HOLD_GRIPPER", "LatencyPlan", "LatencyRequest", "delay_steps", "delayed",
           "hold_action", "measure_step_ms", "parse_latency", "plan_latency", "zero_state"]
