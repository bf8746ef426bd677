"""A trained policy in the rollout loop: equality with the serving Policy, chunked execution, history resets,
identical disturbed frames for different policies, the gripper post-processing, and eval.py end to end at two
delays, rerun from its record and compared with itself."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cronus_jax import robustness
from cronus_jax.evaluation import policy_loop
from cronus_jax.evaluation.provenance import params_digest
from cronus_jax.inference.compile import gpu_compiler_options
from cronus_jax.inference.policy import Policy
from cronus_jax.inference.settings import InferenceSettings
from cronus_jax.sim import rollout

ROOT = Path(__file__).resolve().parents[1]
CAMERA = "cam"


class FakeTask(NamedTuple):
    cameras: tuple
    instructions: tuple


class FakeController(NamedTuple):
    gripper_mode: str


class FakeEnv(NamedTuple):
    """What learned_policy reads of a ManipulationEnv; lets the loop run on chosen frames, no physics."""

    task: FakeTask
    controller: FakeController
    render_images: bool = True
    image_size: int = 224


class PS(NamedTuple):
    step: jax.Array
    trial: dict


class EnvState(NamedTuple):
    pipeline_state: PS
    info: dict
    obs: dict


def _env(instructions=("put the carrot on the plate",), mode="open_positive"):
    return FakeEnv(FakeTask((CAMERA,), instructions), FakeController(mode))


def _frames(steps, batch, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (steps, batch, 224, 224, 3), dtype=np.uint8)


def _run(policy, frames, steps, tasks, trial=None):
    """Drive policy.step over per-step frames; step counters restart where `steps` says. Returns the
    actions and the policy's recorded outputs (delivered frames, FIFO counts, chunks) per step."""
    b = frames.shape[1]
    step_fn = jax.jit(policy.step)
    ls = policy.init(b)
    out = []
    for i in range(frames.shape[0]):
        state = EnvState(PS(jnp.asarray(steps[i], jnp.int32), trial or {}), {"task": jnp.asarray(tasks[i])},
                         {CAMERA: jnp.asarray(frames[i])})
        action, ls = step_fn(policy.params, ls, state, jax.random.fold_in(jax.random.key(0), i))
        out.append((np.asarray(action), policy.record(ls)["delivered"], np.asarray(ls.act.fifo.count),
                    np.asarray(ls.act.chunk)))
    return out


@pytest.mark.parametrize("settings", [InferenceSettings(),
                                      InferenceSettings(execution="chunk", chunk_steps=2, crop_area=0.9)],
                         ids=["ensemble", "chunk_cropped"])
def test_loop_step_equals_the_serving_policy(bundle, settings):
    """The loop's step == Policy.step called per frame (same keys and settings), gripper mapped to +-1."""
    served = Policy.load(bundle, settings=settings)
    loop = policy_loop.learned_policy(Policy.load(bundle, settings=settings), _env())
    frames = _frames(3, 1)
    cropped = not np.array_equal(served.prepare(frames[0, 0])[0], frames[0, 0])
    assert cropped == (settings.crop_area < 1)  # so the equality below covers the loop's crop too
    out = _run(loop, frames, [[0], [1], [2]], [[0]] * 3)
    for i in range(3):
        expected = served.step(frames[i, 0], "put the carrot on the plate")
        got = out[i][0][0]
        np.testing.assert_allclose(got[:6], expected[:6], atol=2e-5)
        assert got[6] == (1.0 if expected[6] > 0.5 else -1.0)
    # ensemble: one feature enters the FIFO per step; chunk: only on the planning steps 0 and 2
    assert list(out[-1][2]) == ([3] if settings.execution == "ensemble" else [2])


def test_chunk_execution_replans_every_chunk_steps_and_history_resets(bundle):
    settings = InferenceSettings(execution="chunk", chunk_steps=3)
    loop = policy_loop.learned_policy(Policy.load(bundle, settings=settings), _env(("a", "b")))
    frames = _frames(7, 2)
    # row 0: one episode of 7 steps; row 1: its instruction changes at step 4 (a new history)
    out = _run(loop, frames, [[i, i] for i in range(7)], [[0, 0]] * 4 + [[0, 1]] * 3)
    actions = np.stack([o[0] for o in out])
    chunks = np.stack([o[3] for o in out])
    counts = np.stack([o[2] for o in out])
    for t in range(7):  # row 0 executes the chunk planned at the last multiple of 3
        np.testing.assert_allclose(actions[t, 0, :6], chunks[t, 0, t % 3, :6], atol=1e-6)
    assert np.array_equal(chunks[1, 0], chunks[0, 0]) and np.array_equal(chunks[2, 0], chunks[0, 0])
    assert not np.allclose(chunks[3, 0], chunks[0, 0])
    assert list(counts[:, 0]) == [1, 1, 1, 2, 2, 2, 3]  # a feature enters the FIFO only when planning
    assert list(counts[:, 1]) == [1, 1, 1, 2, 1, 1, 1]  # row 1 restarts at step 4 and replans at once
    np.testing.assert_allclose(actions[4, 1, :6], chunks[4, 1, 0, :6], atol=1e-6)


def test_two_policies_meet_identical_disturbed_frames(bundle):
    first = Policy.load(bundle)
    trials = [robustness.Trial("carrot_on_plate", robustness.make_setting("frame_dropping", "1:1"), 0),
              robustness.Trial("carrot_on_plate", robustness.make_setting("gaussian_noise", "1:0"), 0)]
    trial = {"disturbance": robustness.trial_configs(trials)}
    frames = _frames(4, 2, seed=1)
    steps, tasks = [[i, i] for i in range(4)], [[0, 0]] * 4
    loop = policy_loop.learned_policy(first, _env())
    other = dataclasses.replace(loop, params=jax.tree_util.tree_map(lambda x: x * 1.5, loop.params))  # another model
    runs = [_run(p, frames, steps, tasks, trial) for p in (loop, other)]
    assert not np.allclose(runs[0][-1][0], runs[1][-1][0])  # the two policies do act differently
    delivered = [np.stack([np.asarray(o[1]) for o in r]) for r in runs]
    np.testing.assert_array_equal(delivered[0], delivered[1])
    # frame dropping at 1:1 delivers the previous delivered frame on odd steps; noise touches every step
    for t in range(4):
        expected = frames[t - 1, 0] if t % 2 else frames[t, 0]
        np.testing.assert_array_equal(delivered[0][t, 0], expected)
        assert np.mean(delivered[0][t, 1] != frames[t, 1]) > 0.5


def _sticky_reference(gs):
    """SimplerEnv's Google-robot gripper rule, written as its stateful loop."""
    previous, on, repeat, held, out = None, False, 0, 0.0, []
    for g in gs:
        relative = 0.0 if previous is None else previous - g
        previous = g
        if abs(relative) > 0.5 and not on:
            on, held = True, relative
        if on:
            repeat += 1
            relative = held
        if repeat == policy_loop.STICKY_REPEATS:
            on, repeat, held = False, 0, 0.0
        out.append(relative)
    return out


class StillState(NamedTuple):
    obs: dict
    info: dict
    done: jax.Array


class StillEnv(NamedTuple):
    """The least make_rollout steps: nothing moves, nothing succeeds."""

    def reset(self, key, trial):
        false = jnp.zeros((), bool)
        return StillState({"proprio": jnp.zeros(7)}, dict.fromkeys(("placed", "grasped", "success", "grasp"), false),
                          false)

    def step(self, state, action):
        return state


def test_gemms_and_graphs_reach_the_rollout_compile(bundle):
    """`eval.py --gemms cublaslt --graphs concurrent`: the learned policy carries the Policy's compiler options,
    and the rollout's jit compiles with its policy's options (a bad value fails that compile; CPU compiles ignore
    good ones)."""
    loop = policy_loop.learned_policy(Policy.load(bundle, gemms="cublaslt", graphs="concurrent"), _env())
    assert loop.compiler_options == gpu_compiler_options("cublaslt", "concurrent") == {
        "xla_gpu_enable_triton_gemm": False, "xla_gpu_enable_cublaslt": True,
        "xla_gpu_command_buffer_scheduling_mode": "CONCURRENT", "xla_gpu_dot_merger_threshold_mb": 0}
    # cuBLASLt is the default (the fastest step measured on an H100); gemms="xla" leaves XLA its GEMMs.
    assert policy_loop.learned_policy(Policy.load(bundle), _env()).compiler_options == gpu_compiler_options("cublaslt")
    assert policy_loop.learned_policy(Policy.load(bundle, gemms="xla"), _env()).compiler_options == {
        "xla_gpu_dot_merger_threshold_mb": 0}
    trials = {"trial_id": jnp.arange(2), "episode_steps": jnp.full((2,), 3)}
    good = dataclasses.replace(rollout.random_policy(), compiler_options=loop.compiler_options)
    assert rollout.make_rollout(StillEnv(), good, 3)(trials, 0)["success"].shape == (2,)
    bad = dataclasses.replace(good, compiler_options={"xla_gpu_enable_triton_gemm": "maybe"})
    with pytest.raises(Exception, match="While setting option xla_gpu_enable_triton_gemm, 'maybe' is not a valid bool"):
        rollout.make_rollout(StillEnv(), bad, 3)(trials, 0)


def test_gripper_post_processing_matches_the_release_rules():
    g = jnp.asarray([0.9, 0.2, 0.5, 0.51])
    state = policy_loop.gripper_init(4)
    widowx, _ = policy_loop.gripper_command("open_positive", g, state, jnp.zeros(4, bool))
    franka, _ = policy_loop.gripper_command("close_positive", g, state, jnp.zeros(4, bool))
    np.testing.assert_array_equal(widowx, [1, -1, -1, 1])
    np.testing.assert_array_equal(franka, [-1, 1, 1, -1])
    gs = [1.0, 1.0, 0.0, 0.0, 1.0] + [0.0] * 10 + [1.0, 0.0] + [1.0] * 12  # changes inside a hold are ignored
    state, got = policy_loop.gripper_init(1), []
    for i, v in enumerate(gs):
        c, state = policy_loop.gripper_command("relative", jnp.asarray([v]), state, jnp.asarray([i == 0]))
        got.append(float(c[0]))
    np.testing.assert_allclose(got, _sticky_reference(gs))
    assert 1.0 in got and -1.0 in got


def test_bad_inference_settings_are_refused():
    from cronus_jax.model.config import ConfigError

    with pytest.raises(ConfigError, match="execution="):
        InferenceSettings(execution="chunky").check(16)
    with pytest.raises(ConfigError, match=r"chunk_steps=20 must be in \[1, 16\]"):
        InferenceSettings(chunk_steps=20).check(16)
    with pytest.raises(ConfigError, match=r"crop_area=0.0 must be in \(0, 1\]"):
        InferenceSettings(crop_area=0.0).check(16)
    with pytest.raises(ConfigError, match="no such file"):
        policy_loop.load_policy("/nonexistent/bundle")


@pytest.mark.slow
def test_eval_cli_runs_the_benchmark_with_a_trained_workdir_and_reruns_it(tiny_workdir, tmp_path):
    """eval.py --checkpoint <workdir> --benchmark simplerenv_or --latency_steps 0,1, cut short: report, success
    against latency, videos, JSON line, the provenance record; then --rerun from its summary.json reproduces every
    trial at both delays, and stops on a record that differs (one trial's actions, or the parameters); then
    --compare of the workdir with itself runs both sides on the very trials of the first run."""
    out = tmp_path / "or"
    relative = os.path.relpath(tiny_workdir, ROOT)  # as a user types it (orbax itself needs absolute paths)
    shared = ["--benchmark", "simplerenv_or", "--settings", "clean,full_occlusion:1:1", "--tasks", "carrot_on_plate",
              "--trials_per_task", "2", "--max_steps", "4", "--batch_size", "4", "--videos", "1", "--video_format",
              "gif", "--gemms", "cublaslt", "--graphs", "concurrent", "--progress=false"]
    cmd = [sys.executable, str(ROOT / "eval.py"), "--checkpoint", relative, *shared, "--latency_steps", "0,1",
           "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1200, cwd=ROOT,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr[-3000:]
    by_latency = json.loads(done.stdout.strip().splitlines()[-1])["by_latency"]
    assert list(by_latency) == ["0", "1"]
    assert all(s["carrot_on_plate"]["trials"] == 2 and "simplerenv_or" in s for s in by_latency.values())
    trials = json.loads((out / "trials.json").read_text())
    assert [t["latency_steps"] for t in trials] == [0] * 4 + [1] * 4
    assert sorted({t["setting"] for t in trials}) == ["clean", "full_occlusion@1:1"] and len(trials) == 8
    assert [t["trial_id"] for t in trials[:4]] == [t["trial_id"] for t in trials[4:]]  # every delay, the same trials
    for name in ("report.md", "summary.json", "success_by_latency.png"):
        assert (out / name).stat().st_size > 0
    assert sorted(p.name[:7] for p in (out / "videos").glob("*.gif")) == ["delay0_", "delay1_"]
    bad = subprocess.run(cmd[:2] + ["--checkpoint", str(tmp_path / "missing")], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].startswith("error: --checkpoint=")

    saved = json.loads((out / "summary.json").read_text())
    record = saved["provenance"]
    assert record["checkpoint"] == os.path.abspath(tiny_workdir) and record["suite"] == "widowx_bridge"
    assert record["trial_ids"] == [t["trial_id"] for t in trials[:4]] and record["seed"] == 0
    assert record["params_digest"] == params_digest(Policy.from_workdir(tiny_workdir).params)
    assert record["flags"]["batch_size"] == 4 and record["flags"]["gemms"] == "cublaslt"
    assert record["flags"]["latency_steps"] == ["0", "1"] and record["latency"]["latency_steps"] == [0, 1]
    assert record["latency"]["control_period_ms"] == 200.0  # WidowX's 5 Hz
    assert [(r["latency_steps"], r["setting"], r["trials"]) for r in saved["latency"]["success_by_latency"]] == [
        (0, "clean", 2), (0, "full_occlusion@1:1", 2), (1, "clean", 2), (1, "full_occlusion@1:1", 2)]
    assert all(len(t["actions_digest"]) == 64 for t in trials) and trials[0]["actions_digest"] != trials[1][
        "actions_digest"]
    assert trials[0]["actions_digest"] != trials[4]["actions_digest"]  # the same trial, its actions one step late
    report = (out / "report.md").read_text()
    assert "## Provenance" in report and record["params_digest"] in report and "## Success against latency" in report
    assert "## Delay 1: 95% intervals of every SR and R-Score" in report

    def rerun(directory):
        return subprocess.run([sys.executable, str(ROOT / "eval.py"), "--rerun", str(directory / "summary.json"),
                               "--progress=false"], capture_output=True, text=True, timeout=600, cwd=ROOT,
                              env={**os.environ, "JAX_PLATFORMS": "cpu"})

    again = rerun(out)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"rerun of {out / 'summary.json'}: all 8 trials match the record" in again.stdout
    other_weights = tmp_path / "other_weights"
    shutil.copytree(out, other_weights)
    (other_weights / "summary.json").write_text(json.dumps({"provenance": {**record, "params_digest": "0" * 64}}))
    stopped = rerun(other_weights)
    assert stopped.returncode == 2 and "trials in" not in stopped.stdout  # stopped before any rollout
    assert stopped.stderr.strip().splitlines()[-1] == (
        f"error: --rerun={other_weights / 'summary.json'}: the parameters of {record['checkpoint']} have digest "
        f"{record['params_digest']}, the record's {'0' * 64}; expected the checkpoint the recorded evaluation ran.")
    other_actions = tmp_path / "other_actions"
    shutil.copytree(out, other_actions)
    altered = [dict(t) for t in trials]
    altered[5]["actions_digest"] = "f" * 64
    (other_actions / "trials.json").write_text(json.dumps(altered))
    differs = rerun(other_actions)
    assert differs.returncode == 1
    assert differs.stderr.strip().splitlines()[-1] == (
        f"error: --rerun={other_actions / 'summary.json'}: trial {trials[5]['trial_id']} at delay 1 differs in "
        f"actions_digest: {'f' * 64} in the record, {trials[5]['actions_digest']} now.")

    compared = tmp_path / "compared"
    both = subprocess.run([sys.executable, str(ROOT / "eval.py"), "--compare", relative, str(tiny_workdir), *shared,
                           "--out", str(compared)], capture_output=True, text=True, timeout=900, cwd=ROOT,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert both.returncode == 0, both.stderr[-3000:]
    groups = json.loads(both.stdout.strip().splitlines()[-1])["comparison"]
    assert [(g["setting"], g["trials"]) for g in groups] == [("clean", 2), ("full_occlusion@1:1", 2), ("all", 4)]
    assert all(g["difference"] == 0.0 and g["ci95"] == [0.0, 0.0] and g["mcnemar_p"] == 1.0 for g in groups)
    sides = [json.loads((compared / side / "trials.json").read_text()) for side in "ab"]
    first = [t["actions_digest"] for t in trials[:4]]
    assert [t["actions_digest"] for t in sides[0]] == [t["actions_digest"] for t in sides[1]] == first
    comparison = json.loads((compared / "summary.json").read_text())
    assert [comparison[side]["provenance"]["params_digest"] for side in "ab"] == [record["params_digest"]] * 2
    assert comparison["a"]["provenance"]["flags"]["checkpoint"] == relative
    assert "McNemar p (exact)" in (compared / "report.md").read_text()


def test_compare_takes_two_paths_after_one_flag_and_names_a_missing_one(tmp_path):
    """`eval.py --compare A B` reaches the check of both paths, which stops on a missing one in one sentence before
    anything loads."""
    (tmp_path / "config.json").write_text("{}")  # a bundle, as far as the check of the path goes
    missing = tmp_path / "missing"
    done = subprocess.run([sys.executable, str(ROOT / "eval.py"), "--compare", str(tmp_path), str(missing),
                           "--progress=false"], capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1] == (
        f"error: --compare={missing}: no such file or directory; expected an exported bundle, a converted checkpoint "
        "or a training workdir.")


class FrameState(NamedTuple):
    pipeline_state: PS
    obs: dict
    info: dict
    done: jax.Array


class FrameEnv(NamedTuple):
    """A camera that shows each trial its own frames (drawn from its trial id and step), no physics: what a
    learned policy receives in make_rollout, so its per-trial draws can be compared across batches."""

    task: FakeTask
    controller: FakeController
    render_images: bool = True
    image_size: int = 224

    def _frame(self, trial_id, t):
        key = jax.random.fold_in(jax.random.fold_in(jax.random.key(5), trial_id), t)
        return jax.random.randint(key, (self.image_size, self.image_size, 3), 0, 256).astype(jnp.uint8)

    def reset(self, key, trial):
        false = jnp.zeros((), bool)
        info = {"task": jnp.zeros((), jnp.int32), **dict.fromkeys(("placed", "grasped", "success", "grasp"), false)}
        t = jnp.zeros((), jnp.int32)
        return FrameState(PS(t, trial), {CAMERA: self._frame(trial["trial_id"], t)}, info, false)

    def step(self, state, action):
        t = state.pipeline_state.step + 1
        return state._replace(pipeline_state=state.pipeline_state._replace(step=t),
                              obs={CAMERA: self._frame(state.pipeline_state.trial["trial_id"], t)})


def test_a_trials_actions_depend_on_its_id_not_on_its_batch(bundle):
    """The diffusion noise of a trial comes from (seed, trial id, step) alone: the same trials alone, together
    and in another order get the same actions, while two trials shown the same frames still draw apart."""
    env = FrameEnv(FakeTask((CAMERA,), ("put carrot on plate",)), FakeController("open_positive"))
    loop = policy_loop.learned_policy(Policy.load(bundle, dtype=jnp.float32), env)
    run = rollout.make_rollout(env, loop, 3, record=("actions",))

    def actions(ids):
        ids = jnp.asarray(ids, jnp.int32)
        trials = {"trial_id": ids, "episode_steps": jnp.full(ids.shape, 3, jnp.int32)}
        return np.asarray(run(trials, jnp.int32(7))["actions"])

    together = actions([3, 8, 12])
    np.testing.assert_allclose(actions([12, 3, 8]), together[[2, 0, 1]], atol=1e-5)
    np.testing.assert_allclose(actions([8, 8, 8])[0], together[1], atol=1e-5)
    alone = actions([8])
    np.testing.assert_allclose(alone[0], together[1], atol=1e-5)
    assert not np.allclose(actions([3])[0], actions([4])[0], atol=1e-3)  # other ids: other frames and noise
    keys = rollout.policy_step_keys(rollout.trial_keys(7, jnp.asarray([3, 8])), jnp.int32(0))
    assert not np.array_equal(np.asarray(keys[0]), np.asarray(keys[1]))
