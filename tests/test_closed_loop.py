"""The closed-loop experiment: its statistics against textbook values, its argument checks, and the whole
pipeline end to end at tiny size on CPU, split across two invocations the way a GPU run is (it asserts that
the pipeline ran, not that the policy succeeded)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cronus_jax.experiments import closed_loop
from cronus_jax.model.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_wilson_interval_matches_textbook_values():
    # Wilson score intervals at 95%: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634], 9/10 -> [0.5958, 0.9821]
    for (k, n), expected in {(0, 10): (0.0, 0.2775), (5, 10): (0.2366, 0.7634), (9, 10): (0.5958, 0.9821)}.items():
        np.testing.assert_allclose(closed_loop.wilson_interval(k, n), expected, atol=1e-4)


def test_bootstrap_intervals_cover_the_point_estimate_and_pair_trials():
    clean = np.array([1] * 8 + [0] * 2, bool)
    disturbed = np.array([1] * 4 + [0] * 6, bool)
    low, high = closed_loop.r_score_interval(clean, disturbed)
    assert low < 100 * 0.4 / 0.8 < high
    assert closed_loop.r_score_interval(np.zeros(10, bool), disturbed) is None  # no clean success: undefined
    same = closed_loop.paired_difference(clean, clean)
    assert same == {"difference": 0.0, "ci95": [0.0, 0.0]}
    better = closed_loop.paired_difference(clean, disturbed)
    assert better["difference"] == pytest.approx(0.4) and better["ci95"][0] > 0


@pytest.mark.parametrize("flag, message", [("--stages=demos,fly", "--stages has fly"),
                                           ("--frames=1", "--frames=1 must be >= 2"),
                                           ("--demos=0", "--demos=0 must be >= 1"),
                                           ("--backbone_lr_scale=-1", "--backbone_lr_scale=-1.0 must be >= 0"),
                                           ("--image_size=100", "--image_size=100 must be 0"),
                                           ("--snapshots=5000", r"--snapshots has \[5000\]"),
                                           ("--snapshots=a", "--snapshots='a'")])
def test_bad_arguments_are_one_sentence(flag, message, tmp_path):
    with pytest.raises(ConfigError, match=message):
        closed_loop.parse_args(["--out", str(tmp_path), flag])


def _run(out, *extra):
    args = [sys.executable, "-m", "cronus_jax.experiments.closed_loop", "--out", str(out), "--variant", "tiny",
            "--tasks", "carrot_on_plate", "--demos", "2", "--pretrain_steps", "2", "--post_train_steps", "2",
            "--trials_per_task", "1", "--max_steps", "3", "--settings", "clean,full_occlusion:1:1", "--videos", "1",
            "--image_size", "56", *extra]  # 4 x 4 patches: the pipeline at its smallest frame, compiled quickly
    done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=900,
                          env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stderr


@pytest.mark.slow
def test_the_experiment_runs_end_to_end_and_resumes(tmp_path):
    out = tmp_path / "cl"
    first = _run(out, "--stages", "demos,pretrain")
    assert "pretrain done" in first and not (out / "multi_frame").exists()
    second = _run(out, "--snapshots", "1")
    assert "pretrain: already trained (2 steps" in second  # taken from the first invocation, not trained again
    summary = json.loads((out / "summary.json").read_text())
    for name in ("multi_frame", "single_frame"):
        row = summary[name]
        assert row["trials"] == 1 and 0.0 <= row["clean_success"] <= 1.0
        assert len(row["ci95"]) == 2 and row["ci95"][0] <= row["clean_success"] <= row["ci95"][1]
        assert set(row["r_score"]) == {"full_occlusion@1:1"}
    assert summary["training"]["multi_frame"]["step"] == summary["training"]["single_frame"]["step"] == 2
    # success against training steps: the kept snapshot and the last step, each on the clean trials
    assert [r["step"] for r in summary["multi_frame"]["by_step"]] == [1, 2]
    assert (out / "eval" / "multi_frame@1" / "trials.json").is_file()
    # open-loop error on training and held-out demonstrations, for both policies
    for name in ("multi_frame", "single_frame"):
        for which in ("training", "held_out"):
            row = summary["open_loop"][name][which]
            assert np.isfinite(row["first_action_mae"]) and 0.0 <= row["first_gripper_agreement"] <= 1.0
    report = (out / "report.md").read_text()
    assert "| carrot_on_plate |" in report and "full_occlusion@1:1" in report
    assert (out / "success_by_setting.png").stat().st_size > 0 and list((out / "videos").glob("multi_frame_*.mp4"))
    # both policies met the same trials and disturbances
    trials = [json.loads((out / "eval" / n / "trials.json").read_text()) for n in ("multi_frame", "single_frame")]
    ids = [sorted((t["setting"], t["trial_id"], json.dumps(t["parameters"], sort_keys=True)) for t in ts)
           for ts in trials]
    assert ids[0] == ids[1]
