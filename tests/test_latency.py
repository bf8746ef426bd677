"""Latency-aware evaluation without the simulator: a scripted policy whose action encodes the step it was computed at,
run through the delay wrapper in the real rollout loop on an env of one clock, pins what the robot executes and when
(ensemble and chunk execution, episode restarts, d = 0); then the delays' arithmetic, the flags, the step timing and
the table of success against latency."""

import json
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import binomtest

from cronus_jax.evaluation import latency
from cronus_jax.evaluation.report import success_by_latency, write_report
from cronus_jax.model.config import ConfigError
from cronus_jax.robustness import schedules as S
from cronus_jax.robustness.scores import TrialResult
from cronus_jax.sim import rollout

HOLD = latency.hold_action("open_positive")


class Clock(NamedTuple):
    step: jax.Array
    trial: dict


class ClockState(NamedTuple):
    pipeline_state: Clock
    obs: dict
    info: dict
    done: jax.Array


class ClockEnv(NamedTuple):
    """The least a rollout steps: a control step counter, nothing moves, nothing succeeds."""

    def reset(self, key, trial):
        false = jnp.zeros((), bool)
        return ClockState(Clock(jnp.zeros((), jnp.int32), trial), {},
                          dict.fromkeys(("placed", "grasped", "success", "grasp"), false), false)

    def step(self, state, action):
        return state._replace(pipeline_state=state.pipeline_state._replace(step=state.pipeline_state.step + 1))


def computed(frame_step, index=0):
    """The action a scripted policy computes: which frame it came from (step + 1) and, for a chunk, which of its
    actions it is (index + 1); the gripper closed, so that it never reads as the hold action."""
    return np.asarray([frame_step + 1, index + 1, 0, 0, 0, 0, -1], np.float32)


def clock_policy() -> rollout.BatchPolicy:
    """Ensemble-like: a new action from every step's frame."""
    def step(params, count, state, keys):
        t = state.pipeline_state.step.astype(jnp.float32)
        action = jnp.zeros((t.shape[0], 7)).at[:, 0].set(t + 1).at[:, 1].set(1.0).at[:, 6].set(-1.0)
        return action, count + 1

    return rollout.BatchPolicy(init=lambda b: jnp.zeros((b,), jnp.int32), step=step)


class ChunkState(NamedTuple):
    chunk: jax.Array  # (B, K, 7)
    age: jax.Array  # (B,) steps since planned


def chunk_policy(chunk_steps: int) -> rollout.BatchPolicy:
    """Chunk execution as `policy._chunk_step` does it: plan a chunk from the frame every `chunk_steps` steps, and
    execute its actions 0 .. chunk_steps-1 in turn."""
    def init(b):
        return ChunkState(jnp.zeros((b, chunk_steps, 7)), jnp.full((b,), chunk_steps, jnp.int32))

    def step(params, cs, state, keys):
        t = state.pipeline_state.step.astype(jnp.float32)
        replan = cs.age >= chunk_steps
        index = jnp.arange(chunk_steps, dtype=jnp.float32)
        planned = (jnp.zeros((t.shape[0], chunk_steps, 7)).at[:, :, 0].set(t[:, None] + 1)
                   .at[:, :, 1].set(index + 1).at[:, :, 6].set(-1.0))
        chunk = jnp.where(replan[:, None, None], planned, cs.chunk)
        age = jnp.where(replan, 0, cs.age)
        return jnp.take_along_axis(chunk, age[:, None, None], axis=1)[:, 0], ChunkState(chunk, age + 1)

    return rollout.BatchPolicy(init=init, step=step)


def executed(policy, steps, trials=2, seed=0):
    """(trials, steps, 7) the actions the env executed in the rollout loop."""
    run = rollout.make_rollout(ClockEnv(), policy, steps, record=("actions",))
    batch = {"trial_id": jnp.arange(trials), "episode_steps": jnp.full((trials,), steps)}
    return np.asarray(run(batch, jnp.int32(seed))["actions"])


def test_the_robot_executes_the_action_computed_d_steps_earlier_and_holds_before():
    got = executed(latency.delayed(clock_policy(), 2, HOLD), 6)
    for row in got:
        np.testing.assert_array_equal(row[0], HOLD)  # steps 0 and 1: nothing has arrived yet
        np.testing.assert_array_equal(row[1], HOLD)
        for t in range(2, 6):
            np.testing.assert_array_equal(row[t], computed(t - 2))
    np.testing.assert_array_equal(HOLD, [0, 0, 0, 0, 0, 0, 1])  # WidowX: still, gripper open (+1) as it starts


def test_delay_zero_is_the_policy_itself():
    policy = rollout.random_policy()
    assert latency.delayed(policy, 0, HOLD) is policy
    np.testing.assert_array_equal(executed(latency.delayed(policy, 0, HOLD), 5), executed(policy, 5))
    with pytest.raises(ValueError, match="steps=-1"):
        latency.delayed(policy, -1, HOLD)


def test_a_delayed_policy_meets_the_same_draws():
    """The wrapper hands the policy the step's own keys: the random baseline's draws arrive d steps late, unchanged."""
    plain = executed(rollout.random_policy(), 6)
    late = executed(latency.delayed(rollout.random_policy(), 3, HOLD), 6)
    np.testing.assert_array_equal(late[:, 3:], plain[:, :3])
    assert (late[:, :3] == HOLD).all()


@pytest.mark.parametrize("delay", [1, 2, 5])
def test_chunk_execution_continues_the_current_chunk_until_the_next_arrives(delay):
    """K = 3: the chunk planned from frame t_p executes its action i at t_p + d + i; meanwhile the one before runs."""
    k, steps = 3, 12
    got = executed(latency.delayed(chunk_policy(k), delay, HOLD), steps, trials=1)[0]
    for t in range(steps):
        if t < delay:
            np.testing.assert_array_equal(got[t], HOLD)
            continue
        frame = k * ((t - delay) // k)
        np.testing.assert_array_equal(got[t], computed(frame, t - delay - frame))
    if delay < k:  # the steps right after a new chunk's frame still run the previous chunk's last actions
        for t in range(k, k + delay):
            np.testing.assert_array_equal(got[t], computed(0, k - delay + t - k))
    undelayed = executed(chunk_policy(k), steps, trials=1)[0]
    np.testing.assert_array_equal(got[delay:], undelayed[:steps - delay])


def test_a_new_episode_waits_again_for_its_first_action():
    """A row whose env step counter restarts at 0 forgets what was on its way and holds until its new actions arrive."""
    policy = latency.delayed(clock_policy(), 2, HOLD)
    step = jax.jit(policy.step)
    ds = policy.init(2)
    clock = [[0, 0], [1, 1], [2, 2], [3, 0], [4, 1], [5, 2]]  # row 1 starts a new episode at the fourth step
    got = []
    for t in clock:
        state = ClockState(Clock(jnp.asarray(t, jnp.int32), {}), {}, {}, jnp.zeros(2, bool))
        action, ds = step(None, ds, state, jnp.zeros((2, 2), jnp.uint32))
        got.append(np.asarray(action))
    got = np.stack(got)
    np.testing.assert_array_equal(got[:, 0], [HOLD, HOLD] + [computed(t - 2) for t in range(2, 6)])
    np.testing.assert_array_equal(got[:, 1], [HOLD, HOLD, computed(0), HOLD, HOLD, computed(0)])


def test_hold_keeps_each_robots_gripper_as_it_starts():
    np.testing.assert_array_equal(latency.hold_action("close_positive"), [0, 0, 0, 0, 0, 0, -1])  # Franka: -1 open
    np.testing.assert_array_equal(latency.hold_action("relative"), np.zeros(7))  # Google: relative 0, no change
    with pytest.raises(ValueError, match="gripper_mode='sideways'"):
        latency.hold_action("sideways")


def test_delay_steps_is_the_ceiling_of_latency_over_the_control_period():
    for ms, hz, d in [(0, 5, 0), (1, 5, 1), (200, 5, 1), (200.5, 5, 2), (1000, 3, 3), (1001, 3, 4), (50, 20, 1),
                      (51, 20, 2)]:
        assert latency.delay_steps(ms, hz) == d, (ms, hz)


def test_latency_flags_are_parsed_and_bad_values_named():
    assert latency.parse_latency([], []) is None
    assert latency.plan_latency(None, 5.0) == latency.LatencyPlan((0,), None, 200.0, None)
    request = latency.parse_latency(["0", "1", "2", "4"], [])
    assert latency.plan_latency(request, 5.0).steps == (0, 1, 2, 4)
    plan = latency.plan_latency(latency.parse_latency([], ["0", "150", "auto"]), 5.0, measure=lambda: 450.0)
    assert plan.steps == (0, 1, 3) and plan.measured_step_ms == 450.0 and plan.requested_ms == (0.0, 150.0, "auto")
    assert latency.LatencyPlan.from_dict(json.loads(json.dumps(plan.to_dict()))) == plan  # as a record keeps it
    assert latency.plan_latency(latency.parse_latency([], ["300"]), 5.0, measure=None).measured_step_ms is None
    for steps, ms, message in [(["-1"], [], r"--latency_steps=-1; expected a comma list of integers >= 0"),
                               (["1.5"], [], "--latency_steps=1.5; expected"),
                               (["1", "1"], [], "--latency_steps=1,1 repeats a delay"),
                               ([], ["fast"], "--latency_ms=fast; expected a comma list of milliseconds >= 0 or auto"),
                               ([], ["-5"], "--latency_ms=-5; expected"), ([], ["nan"], "--latency_ms=nan; expected"),
                               (["1"], ["100"], "--latency_steps and --latency_ms are both given")]:
        with pytest.raises(ConfigError, match=message):
            latency.parse_latency(steps, ms)
    with pytest.raises(ConfigError, match=r"--latency_ms=100.0,150.0 gives delays of 100.0 -> 1, 150.0 -> 1 steps"):
        latency.plan_latency(latency.parse_latency([], ["100", "150"]), 5.0)


def test_the_step_time_is_measured_on_the_compiled_step_waited_for():
    """A policy whose step waits 40 ms on the host: the measurement sees the wait, which only a call waited for
    (not its dispatch) includes."""
    def step(params, ps, state, keys):
        def wait(x):
            time.sleep(0.04)
            return x

        action = jax.pure_callback(wait, jax.ShapeDtypeStruct((keys.shape[0], 7), jnp.float32),
                                   jnp.zeros((keys.shape[0], 7)))
        return action, ps

    trial = {"trial_id": jnp.zeros((1,), jnp.int32), "episode_steps": jnp.ones((1,), jnp.int32)}
    state = latency.zero_state(ClockEnv(), trial)
    assert int(state.pipeline_state.step[0]) == 0 and state.pipeline_state.step.shape == (1,)
    ms = latency.measure_step_ms(rollout.BatchPolicy(init=lambda b: jnp.zeros((b,)), step=step), state, calls=3)
    assert 40.0 <= ms < 1000.0
    assert latency.delay_steps(ms, 5.0) == 1


def test_success_against_latency_has_a_wilson_interval_per_delay(tmp_path):
    def results(successes):
        return [TrialResult("carrot", S.trial_id("carrot", S.CLEAN, e), S.CLEAN, bool(s), bool(s), e, {})
                for e, s in enumerate(successes)]

    by_delay = {0: [1, 1, 1, 0], 2: [1, 0, 0, 0]}
    records = [r for d in by_delay for r in results(by_delay[d])]
    delays = [d for d in by_delay for _ in by_delay[d]]
    rows = success_by_latency(records, delays)
    assert [(r["latency_steps"], r["successes"], r["trials"]) for r in rows] == [(0, 3, 4), (2, 1, 4)]
    for row in rows:
        ci = binomtest(row["successes"], row["trials"]).proportion_ci(method="wilson")
        np.testing.assert_allclose(row["ci95"], [ci.low, ci.high], atol=1e-9)

    plan = latency.LatencyPlan((0, 2), None, 200.0, None).to_dict()
    paths = write_report(records, tmp_path, latency_steps=delays, latency=plan,
                         actions_digests=[str(i) for i in range(8)])
    saved = json.loads(paths["summary"].read_text())
    assert saved["latency"]["success_by_latency"] == rows and saved["latency"]["control_period_ms"] == 200.0
    assert saved["by_latency"]["2"]["summary"]["carrot"]["success"] == 0.25  # each delay's own summary
    assert [t["latency_steps"] for t in json.loads(paths["trials"].read_text())] == delays
    low, high = rows[1]["ci95"]
    assert f"| 2 | 4 | 25.0 | [{100 * low:.1f}, {100 * high:.1f}] |" in paths["markdown"].read_text()
    assert paths["success_by_latency"].stat().st_size > 0
