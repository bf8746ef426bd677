"""Demonstration data apart from the test set: the Bridge suite's demonstration trials (never an evaluation
trial, spread over the evaluation grid plus a margin), the demonstrator styles, the diverse expert (records
its clean command, executes command + noise + pushes, and recovers), and expert_episodes' defaults.

Two tests compile an MJX rollout (about 30-60 s each on a CPU); the others are numpy only.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported

import dataclasses  # noqa: E402
import math  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from cronus_jax.sim import experts, rollout  # noqa: E402
from cronus_jax.sim.env import ManipulationEnv  # noqa: E402
from cronus_jax.sim.tasks import bridge, make_task  # noqa: E402


def test_demonstration_trials_never_equal_evaluation_trials_and_span_the_grid_plus_margin():
    evaluation = bridge.trials()
    demo = bridge.demonstration_trials(3000, seed=0)
    assert {k: v.dtype for k, v in demo.items()} == {k: v.dtype for k, v in evaluation.items()}
    assert all(v.shape[0] == 3000 for v in demo.values())
    np.testing.assert_array_equal(demo["task"], np.arange(3000) % len(bridge.TASKS))  # cycling over the tasks
    np.testing.assert_array_equal(demo["episode_steps"], np.asarray(bridge.EPISODE_STEPS)[demo["task"]])
    assert len(set(demo["trial_id"])) == 3000 and demo["trial_id"].min() >= bridge.DEMONSTRATION_ID_OFFSET
    # No initial state is an evaluation trial's: per task, the nearest (source xy, yaw, target xy) is far off.
    for t in range(len(bridge.TASKS)):
        d, e = (np.concatenate([x["source_xy"], x["source_yaw"][:, None], x["target_xy"]], -1)[x["task"] == t]
                for x in (demo, evaluation))
        assert np.abs(d[:, None] - e[None]).max(-1).min() > bridge.SAME_TRIAL_XY
    row = {k: v[40] for k, v in evaluation.items()}
    assert bridge.is_evaluation_trial(row["task"], row["source_xy"], row["source_yaw"], row["target_xy"], evaluation)
    assert not bridge.is_evaluation_trial(row["task"], row["source_xy"] + 0.002, row["source_yaw"],
                                          row["target_xy"], evaluation)
    # Uniform over the evaluation corners' square grown by the 3 cm margin: reaching within 5 mm of every edge.
    low = np.asarray(bridge.CENTER) - bridge.HALF_EDGE - 0.03
    high = np.asarray(bridge.CENTER) + bridge.HALF_EDGE + 0.03
    for xy in (demo["source_xy"], demo["target_xy"]):
        assert np.all(xy >= low - 1e-6) and np.all(xy <= high + 1e-6)
        assert np.all(xy.min(0) < low + 0.005) and np.all(xy.max(0) > high - 0.005)
    assert demo["source_yaw"].min() >= 0 and demo["source_yaw"].max() < math.pi
    assert np.histogram(demo["source_yaw"], bins=4, range=(0, math.pi))[0].min() > 600
    assert np.all(demo["target_yaw"] == 0)
    # Source and target footprints (the open fingers included) never come within MIN_CLEARANCE.
    gaps = [bridge.footprint_gap(s, y, bridge.SOURCE_FOOTPRINT[t], g, 0.0, bridge.TARGET_FOOTPRINT[t])
            for s, y, g, t in zip(demo["source_xy"], demo["source_yaw"], demo["target_xy"], demo["task"])]
    assert min(gaps) >= bridge.MIN_CLEARANCE
    # Trial i depends on (seed, i) alone; a task subset cycles over that subset.
    part = bridge.demonstration_trials(7, seed=0, start=100)
    for k in demo:
        np.testing.assert_array_equal(part[k], demo[k][100:107])
    assert not np.array_equal(bridge.demonstration_trials(7, seed=1, start=100)["source_xy"], part["source_xy"])
    np.testing.assert_array_equal(bridge.demonstration_trials(5, 0, tasks=(3, 1))["task"], [3, 1, 3, 1, 3])


def test_demonstration_styles_and_a_suite_without_demonstration_trials():
    styles = experts.demonstration_styles(2000, seed=0)
    assert set(styles) == set(experts.STYLE_KEYS)
    for key, (low, high) in (("expert_speed", experts.SPEED_RANGE), ("expert_hover", experts.HOVER_RANGE),
                             ("action_noise", experts.NOISE_RANGE), ("turn_noise", experts.TURN_NOISE_RANGE)):
        assert styles[key].min() >= low and styles[key].max() <= high and styles[key].std() > 0, key
    pushed = styles["push_start"] >= 0
    assert abs(pushed.mean() - experts.PUSH_FRACTION) < 0.04
    size = np.linalg.norm(styles["push"], axis=-1)
    assert np.all(size[pushed] >= experts.PUSH_SIZE[0] - 1e-6) and np.all(size[pushed] <= experts.PUSH_SIZE[1] + 1e-6)
    assert np.all(size[~pushed] == 0) and np.all(styles["push_steps"][~pushed] == 0)
    assert set(styles["push_steps"][pushed]) == set(range(experts.PUSH_STEPS[0], experts.PUSH_STEPS[1] + 1))
    later = experts.demonstration_styles(3, seed=0, start=10)
    for k in styles:
        np.testing.assert_array_equal(later[k], styles[k][10:13])

    task = make_task("widowx_bridge")
    np.testing.assert_array_equal(task.draw_demonstration_trials(4, 2, tasks=(2,))["source_xy"],
                                  bridge.demonstration_trials(4, 2, tasks=(2,))["source_xy"])
    with pytest.raises(ValueError, match=r"^suite 'widowx_bridge' has no demonstration trials; expected"):
        dataclasses.replace(task, demonstration_trials=None).draw_demonstration_trials(4, 0)


def _style(n, **overrides):
    """Neutral styles (the plain expert: full speed, default hover, no noise, no push) with per-row overrides."""
    style = {"expert_speed": np.ones(n, np.float32), "expert_hover": np.full(n, experts.HOVER, np.float32),
             "action_noise": np.zeros(n, np.float32), "turn_noise": np.zeros(n, np.float32),
             "push_start": np.full(n, -1, np.int32), "push_steps": np.zeros(n, np.int32),
             "push": np.zeros((n, 3), np.float32)}
    for key, rows in overrides.items():
        for i, value in rows.items():
            style[key][i] = value
    return style


@pytest.mark.slow
def test_diverse_expert_records_the_clean_command_and_recovers_from_pushes():
    """Four carrot and block demonstration trials through one compiled rollout (no rendering), one trial per call
    (batching slows XLA's CPU step down): row 0 plain, row 1 pushed without noise, rows 2-3 noisy and pushed,
    row 3 also slow and hovering high."""
    env = ManipulationEnv(make_task("widowx_bridge"), render_images=False)
    trials = bridge.demonstration_trials(4, seed=3, tasks=(1, 2))
    push = np.asarray([0.0, 0.025, 0.0], np.float32)
    trials.update(_style(4, push_start={1: 5, 2: 4, 3: 14}, push_steps={1: 3, 2: 2, 3: 3},
                         push={1: push, 2: [-0.02, 0.0, 0.01], 3: [0.0, -0.015, 0.02]},
                         action_noise={2: 0.004, 3: 0.002}, turn_noise={2: 0.01, 3: 0.005},
                         expert_speed={3: 0.6}, expert_hover={3: 0.08}))
    run = rollout.make_rollout(env, rollout.demonstration_policy(env), 60, ("actions", "commanded", "placed"))
    rows = [jax.device_get(run({k: jnp.asarray(v[i:i + 1]) for k, v in trials.items()}, jnp.int32(0)))
            for i in range(4)]
    out = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    executed, commanded = out["actions"], out["commanded"]
    np.testing.assert_array_equal(executed[0], commanded[0])  # the plain style executes what it commands
    diff = executed[1] - commanded[1]  # pushed, no noise: the push on its three steps, nothing elsewhere
    np.testing.assert_allclose(diff[5:8, :3], np.tile(push, (3, 1)), atol=1e-6)
    assert np.all(np.delete(diff, [5, 6, 7], axis=0) == 0) and np.all(diff[:, 3:] == 0)
    noise = executed[2, :, :6] - commanded[2, :, :6]  # noisy: every step differs, by about the style's std
    noise[4:6, :3] -= np.asarray([-0.02, 0.0, 0.01])
    assert np.all(np.abs(noise).max(-1) > 0) and 0.002 < noise[:, :3].std() < 0.006
    np.testing.assert_array_equal(executed[..., 6], commanded[..., 6])  # the gripper command is never perturbed
    # The recorded command is the expert's: within its (style's) step bound.
    assert np.abs(commanded[..., :3]).max() <= experts.MAX_STEP + 1e-6
    assert np.abs(commanded[3, :, :3]).max() <= 0.6 * experts.MAX_STEP + 1e-6
    # It recovers: every episode places its source, the pushed ones included.
    assert out["success"].all(), (out["success"], out["placed"].argmax(1))


@pytest.mark.slow
def test_diverse_demonstration_episodes_keep_the_episode_layout_and_mostly_succeed():
    seed = 2
    styles = experts.demonstration_styles(4, seed)
    assert (styles["push_start"] >= 0).any()  # this stream pushes at least one of the four
    episodes = list(rollout.expert_episodes("widowx_bridge", 4, seed=seed, image_size=16, batch_size=1,
                                            successful_only=False, tasks=("carrot_on_plate", "stack_cube"),
                                            max_steps=50, trials="demonstration", diverse=True))
    assert len(episodes) == 4 and sum(e["success"] for e in episodes) >= 3, [e["success"] for e in episodes]
    for i, e in enumerate(episodes):
        assert set(e) == {"images", "state", "action", "instruction", "task", "trial_id", "success"}
        length = len(e["action"])
        assert e["images"]["3rd_view"].shape == (length, 16, 16, 3) and e["state"].shape == (length, 7)
        assert e["trial_id"] == bridge.DEMONSTRATION_ID_OFFSET + i
        assert e["task"] == ("carrot_on_plate", "stack_cube")[i % 2]
        # the clean command: within the style's step bound even where the executed action was pushed
        assert np.abs(e["action"][:, :3]).max() <= experts.MAX_STEP * styles["expert_speed"][i] + 1e-6
        assert set(np.unique(e["action"][:, 6])) <= {0.0, 1.0}  # bridge_dataset's gripper convention


def test_expert_episodes_defaults_roll_out_the_evaluation_trials_with_the_plain_expert(monkeypatch):
    """The defaults give what they gave before demonstration trials existed: the evaluation trials interleaved
    over the tasks, seed + round per batch, the plain expert, and its executed (= commanded) actions."""
    calls = []

    def fake_make_rollout(env, policy, steps, record):
        calls.append({"policy": policy, "steps": steps, "record": record})

        def run(trials, seed):
            calls.append({"trials": jax.device_get(trials), "seed": int(seed)})
            b = trials["trial_id"].shape[0]
            actions = np.tile(np.asarray([0.01, 0, 0, 0, 0, 0, -1.0], np.float32), (b, steps, 1))
            placed = np.zeros((b, steps), bool)
            placed[:, 5] = True
            return {"actions": actions, "commanded": actions * 0, "placed": placed,
                    "proprio": np.zeros((b, steps, 8), np.float32),
                    "3rd_view": np.zeros((b, steps, 4, 4, 3), np.uint8)}

        return run

    monkeypatch.setattr(rollout, "make_rollout", fake_make_rollout)
    episodes = list(rollout.expert_episodes("widowx_bridge", 5, seed=4, image_size=8, batch_size=3,
                                            tasks=("carrot_on_plate", "stack_cube"), max_steps=30))
    made, first, second = calls
    assert made["policy"].record is None and made["steps"] == 30  # expert_policy: no demonstrator record
    assert made["record"] == ("actions", "proprio", "placed", "3rd_view")
    evaluation = bridge.trials()
    order = rollout.interleaved_trials(evaluation["task"], [1, 2])
    for call, rnd in ((first, 0), (second, 1)):
        assert call["seed"] == 4 + rnd and set(call["trials"]) == set(evaluation)
        for k, v in evaluation.items():
            np.testing.assert_array_equal(call["trials"][k], v[order[rnd * 3:rnd * 3 + 3]])
    assert [e["trial_id"] for e in episodes] == list(order[:5])
    assert all(len(e["action"]) == 8 and e["action"][0, 0] == np.float32(0.01) for e in episodes)
    with pytest.raises(ValueError, match=r"trials='test'; expected one of evaluation, demonstration"):
        next(rollout.expert_episodes("widowx_bridge", 1, trials="test"))


def test_generate_cli_and_config_pass_the_trial_set_and_diversity(monkeypatch, capsys):
    from cronus_jax.data import demos, generate
    from cronus_jax.model.config import ConfigError
    from cronus_jax.train.config import base_config

    seen = []
    monkeypatch.setattr(generate, "generate", lambda *a, **k: seen.append(k) or {"dataset": "d"})
    args = ["--suite", "widowx_bridge", "--episodes", "2", "--out", "/nowhere"]
    assert generate.main(args + ["--trials", "demonstration", "--diverse"]) == 0
    assert generate.main(args) == 0
    assert [(k["trials"], k["diverse"]) for k in seen] == [("demonstration", True), ("evaluation", False)]
    capsys.readouterr()
    data = base_config("post_train", "tiny").data
    assert (data.sim_trials, data.sim_diverse) == ("evaluation", False)
    # the defaults keep the cache names sets had before; the new settings name theirs
    assert demos.cache_key("widowx_bridge", (), 2, 32, 0, 30) == "widowx_bridge-all-2ep-32px-seed0-30steps"
    assert demos.cache_key("widowx_bridge", (), 2, 32, 0, 30, "demonstration", True).endswith("-demonstration-diverse")
    with pytest.raises(ConfigError, match=r"^data.sim_trials='test'; expected one of evaluation, demonstration\.$"):
        demos.ensure_demos("/nowhere", "widowx_bridge", (), 2, 32, trials="test")
    with pytest.raises(ConfigError, match=r"^data.sim_diverse='yes'; expected True or False\.$"):
        demos.ensure_demos("/nowhere", "widowx_bridge", (), 2, 32, diverse="yes")
