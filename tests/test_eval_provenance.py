"""Evaluation results one can trust: 95% intervals against independent references, the digests of parameters,
statistics and executed actions, the provenance record, the trial-by-trial comparison a rerun makes, and the paired
comparison of two policies (McNemar's exact test against scipy). (The rerun and eval.py --compare themselves run in
tests/test_eval_loop.py, beside the evaluation they repeat.)"""

import hashlib
import importlib.metadata
import json
import os
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import binomtest

from cronus_jax.evaluation import compare, intervals, provenance, sweep
from cronus_jax.evaluation.report import scores_with_intervals, task_success, write_comparison, write_report
from cronus_jax.robustness import schedules as S
from cronus_jax.robustness.scores import TrialResult
from cronus_jax.sim import rollout


def test_wilson_interval_matches_scipy():
    for k, n in [(0, 10), (3, 10), (10, 10), (1, 2), (17, 96), (250, 2400)]:
        expected = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        np.testing.assert_allclose(intervals.wilson_interval(k, n), (expected.low, expected.high), atol=1e-6)
    assert intervals.wilson_interval(0, 0) == (0.0, 1.0)


def test_r_score_bootstrap_resamples_within_each_setting_and_task():
    # Every cell constant: resampling inside cells cannot move any rate, so the interval is the point itself,
    # where resampling the pooled disturbed trials (half successes) would spread it.
    clean = [np.ones(4, bool), np.ones(4, bool)]
    disturbed = [[np.ones(4, bool), np.zeros(4, bool)]]
    assert intervals.rate(disturbed) == 0.5
    assert intervals.r_score_interval(clean, disturbed) == (50.0, 50.0)
    pooled = intervals.r_score_interval(np.ones(8, bool), np.array([1, 0] * 4, bool))
    assert pooled[0] < 50.0 < pooled[1]
    # a group averages its settings, each of which averages its tasks
    group = [[np.array([1, 1, 0, 0], bool)], [np.array([1, 0, 0, 0], bool), np.array([1, 1, 1, 1], bool)]]
    assert intervals.rate(group) == pytest.approx((0.5 + (0.25 + 1.0) / 2) / 2)
    assert intervals.trial_count(group) == 12
    with pytest.raises(ValueError, match="expected a 1-D bool array or a non-empty list of them"):
        intervals.rate([True, False])


def _results(setting, successes_by_task):
    return [TrialResult(task, S.trial_id(task, setting, e), setting, bool(s), bool(s), e, {})
            for task, successes in successes_by_task.items() for e, s in enumerate(successes)]


RESULTS = (_results(S.CLEAN, {"spoon": [1, 1, 1, 0], "carrot": [1, 0, 0, 0]})
           + _results(S.Setting("blurring", "1:0"), {"spoon": [1, 1, 0, 0], "carrot": [0, 0, 0, 0]})
           + _results(S.Setting("full_occlusion", "1:1"), {"spoon": [1, 0, 0, 0], "carrot": [0, 1, 0, 0]}))


def test_every_sr_and_r_score_of_the_report_has_its_interval(tmp_path):
    scores = scores_with_intervals(RESULTS)
    clean = binomtest(4, 8).proportion_ci(method="wilson")  # 4 of the 8 clean trials
    np.testing.assert_allclose(scores["clean"]["sr_ci95"], [100 * clean.low, 100 * clean.high], atol=1e-6)
    total = binomtest(4, 16).proportion_ci(method="wilson")  # 4 of the 16 disturbed trials
    np.testing.assert_allclose(scores["total"]["sr_ci95"], [100 * total.low, 100 * total.high], atol=1e-6)
    entries = ([scores["settings"][n] for n in scores["settings"]] + list(scores["spatial"].values())
               + [scores["total"]] + [v for r in scores["by_ratio"].values() for v in (*r["categories"].values(),
                                                                                      r["avg"])])
    for entry in entries:
        low, high = entry["sr_ci95"]
        assert low <= entry["sr"] <= high
        low, high = entry["r_score_ci95"]
        assert low <= entry["r_score"] <= high
    assert scores["temporal"]["Cyclic (1:1)"]["r_score_ci95"] == scores["by_ratio"]["1:1"]["avg"]["r_score_ci95"]
    spoon = binomtest(3, 4).proportion_ci(method="wilson")
    np.testing.assert_allclose(task_success(RESULTS)["clean"]["spoon"]["ci95"], [spoon.low, spoon.high], atol=1e-9)

    paths = write_report(RESULTS, tmp_path, plots=False)
    saved = json.loads(paths["summary"].read_text())
    assert saved["simplerenv_or"]["settings"]["blurring@1:0"]["r_score_ci95"] is not None
    assert saved["task_success"]["blurring@1:0"]["carrot"]["ci95"][0] == 0.0
    markdown = paths["markdown"].read_text()
    ci = scores["total"]
    assert (f"| Total Avg. | 2 settings | {ci['sr']:.1f} | [{ci['sr_ci95'][0]:.1f}, {ci['sr_ci95'][1]:.1f}] | "
            f"{ci['r_score']:.1f} | [{ci['r_score_ci95'][0]:.1f}, {ci['r_score_ci95'][1]:.1f}] |") in markdown
    assert f"| clean | spoon | 4 | 75.0 | 75.0 | [{100 * spoon.low:.1f}, {100 * spoon.high:.1f}] |" in markdown


def test_digests_follow_their_definitions():
    params = {"dense": {"kernel": jnp.arange(6, dtype=jnp.float32).reshape(2, 3)}, "bias": jnp.ones(2, jnp.bfloat16)}
    reference = hashlib.sha256()
    for name, array in (("['bias']", np.ones(2, jnp.bfloat16)), ("['dense']['kernel']",
                                                                np.arange(6, dtype=np.float32).reshape(2, 3))):
        reference.update(f"{name}\0{array.dtype}\0{array.shape}\0".encode() + array.tobytes())
    assert provenance.params_digest(params) == reference.hexdigest()
    changed = jax.tree_util.tree_map(lambda x: x, params)
    changed["dense"]["kernel"] = changed["dense"]["kernel"].at[1, 2].add(1e-3)
    renamed = {"dense": {"weight": params["dense"]["kernel"]}, "bias": params["bias"]}
    assert len({provenance.params_digest(t) for t in (params, changed, renamed)}) == 3

    actions = np.random.default_rng(0).normal(size=(5, 7))
    assert provenance.actions_digest(actions) == hashlib.sha256(actions.astype(np.float32).tobytes()).hexdigest()
    a, b = {"q01": [0.0, 1.0], "mask": [True]}, {"mask": [True], "q01": [0.0, 1.0]}
    assert provenance.statistics_digest(a) == provenance.statistics_digest(b) != provenance.statistics_digest(
        {"q01": [0.0, 1.5], "mask": [True]})
    assert provenance.statistics_digest(None) is None


def test_a_trials_digest_covers_its_executed_actions_up_to_its_end():
    executed = np.random.default_rng(1).normal(size=(2, 6, 7)).astype(np.float32)
    result = {rollout.EXECUTED_ACTIONS: executed, "episode_steps": np.array([4, 6])}
    digests = sweep.actions_digests(result)
    assert digests == [provenance.actions_digest(executed[0, :4]), provenance.actions_digest(executed[1])]
    later = executed.copy()
    later[0, 5] += 1.0  # after the first trial's end: not part of it
    assert sweep.actions_digests({**result, rollout.EXECUTED_ACTIONS: later}) == digests


def test_the_rollout_keeps_every_rows_executed_actions():
    from test_eval_loop import StillEnv

    run = rollout.make_rollout(StillEnv(), rollout.random_policy(), 3, record=("actions",), keep_actions=True)
    trials = {"trial_id": jnp.arange(3), "episode_steps": jnp.full((3,), 3)}
    out = run(trials, 0, np.asarray([2]))  # frames of row 2 only; actions of every row
    assert out[rollout.EXECUTED_ACTIONS].shape == (3, 3, 7)
    np.testing.assert_array_equal(out[rollout.EXECUTED_ACTIONS][2], out["actions"][0])
    assert not np.array_equal(out[rollout.EXECUTED_ACTIONS][0], out[rollout.EXECUTED_ACTIONS][1])


def test_the_record_names_software_device_and_trials(monkeypatch, tmp_path):
    ids = ["carrot|clean|0", "carrot|clean|1"]
    record = provenance.provenance_record(suite="widowx_bridge", trial_ids=ids, seed=3, flags={"policy": "expert"})
    assert record["trial_ids"] == ids and record["seed"] == 3 and record["suite"] == "widowx_bridge"
    assert record["params_digest"] is None and record["inference"] is None  # a scripted baseline has no weights
    software = record["software"]
    assert software["jax"] == jax.__version__ and software["mujoco"] == importlib.metadata.version("mujoco")
    assert software["cronus_jax"] == importlib.metadata.version("cronus_jax")
    device = jax.devices()[0]
    assert record["device"] == {"platform": device.platform, "device_kind": device.device_kind,
                                "count": jax.device_count()}
    head = subprocess.run(["git", "-C", str(provenance.PACKAGE_ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    assert software["git_commit"] == (head.stdout.strip() if head.returncode == 0 else None)
    json.dumps(record)  # JSON as it is
    monkeypatch.setattr(provenance, "PACKAGE_ROOT", tmp_path)  # a copy of the package outside any checkout
    assert provenance.software_versions()["git_commit"] is None
    monkeypatch.setenv("PATH", str(tmp_path))  # no git at all
    assert provenance.software_versions()["git_commit"] is None


def test_the_record_of_a_loaded_policy(bundle):
    from cronus_jax.inference.policy import Policy
    from cronus_jax.inference.settings import InferenceSettings

    policy = Policy.load(bundle, settings=InferenceSettings(sample_steps=4))
    record = provenance.provenance_record(suite="widowx_bridge", trial_ids=[], seed=0, flags={}, policy=policy,
                                          checkpoint=str(bundle), unnorm_key_chosen_by=None)
    assert record["params_digest"] == provenance.params_digest(policy.params) == provenance.params_digest(
        Policy.load(bundle).params)  # the same checkpoint, loaded again
    assert record["params_dtype"] == "bfloat16" and record["checkpoint"] == os.path.abspath(bundle)
    assert record["inference"]["sample_steps"] == 4 and record["inference"]["attention"] == policy.attention
    assert record["unnorm_key"] is None and record["statistics_digest"] is None


def test_first_difference_names_the_first_trial_that_does_not_match():
    rows = [{"trial_id": "a|clean|0", "success": True, "actions_digest": "1"},
            {"trial_id": "a|clean|1", "success": False, "actions_digest": "2"}]
    assert provenance.first_difference(rows, list(reversed(rows))) is None  # order does not matter
    other = [rows[0], {**rows[1], "actions_digest": "3"}]
    assert provenance.first_difference(rows, other) == (
        "trial a|clean|1 differs in actions_digest: 2 in the record, 3 now")
    flipped = [{**rows[0], "success": False}, rows[1]]
    assert provenance.first_difference(rows, flipped).startswith("trial a|clean|0 differs in success")
    assert provenance.first_difference(rows, rows[:1]) == "trial a|clean|1 of the record was not run again"
    extra = rows + [{"trial_id": "a|clean|2", "success": True, "actions_digest": "4"}]
    assert provenance.first_difference(rows, extra) == "trial a|clean|2 ran again but is not in the record"

    at_delay = [{**row, "latency_steps": 2} for row in rows]  # a latency sweep runs each trial once per delay
    assert provenance.first_difference(rows + at_delay, at_delay + rows) is None
    assert provenance.first_difference(rows + at_delay, rows + [at_delay[0]]) == (
        "trial a|clean|1 at delay 2 of the record was not run again")


def test_mcnemar_exact_test_matches_scipy():
    rng = np.random.default_rng(0)
    for a_only, b_only in [(0, 0), (1, 0), (0, 1), (3, 7), (5, 5), (10, 2), (0, 12), (40, 61), (200, 240)]:
        concordant = rng.integers(0, 2, 9).astype(bool)  # pairs both policies agree on leave the test as it is
        a = np.concatenate([np.ones(a_only), np.zeros(b_only), concordant]).astype(bool)
        b = np.concatenate([np.zeros(a_only), np.ones(b_only), concordant]).astype(bool)
        order = rng.permutation(len(a))
        test = intervals.mcnemar_exact(a[order], b[order])
        expected = binomtest(a_only, a_only + b_only, 0.5).pvalue if a_only + b_only else 1.0
        assert (test["a_only"], test["b_only"]) == (a_only, b_only)
        assert test["p_value"] == pytest.approx(expected, rel=1e-12, abs=1e-300)
    with pytest.raises(ValueError, match="expected two 1-D arrays of one length"):
        intervals.mcnemar_exact(np.ones(3, bool), np.ones(4, bool))


def _rows(successes, setting="clean", delay=0):
    return [{"trial_id": f"carrot|{setting}|{e}", "setting": setting, "success": bool(s), "latency_steps": delay}
            for e, s in enumerate(successes)]


def test_a_comparison_pairs_every_trial_with_itself(tmp_path):
    a_clean, b_clean = [1, 1, 1, 1, 0, 1, 1, 0], [1, 0, 0, 1, 0, 0, 1, 0]
    a_occluded, b_occluded = [0, 1, 0, 0], [0, 0, 1, 1]
    rows_a = _rows(a_clean) + _rows(a_occluded, "full_occlusion@1:1")
    rows_b = list(reversed(_rows(b_clean) + _rows(b_occluded, "full_occlusion@1:1")))  # paired by id, not order
    groups = compare.comparison_groups(rows_a, rows_b)
    assert [(g["setting"], g["trials"]) for g in groups] == [("clean", 8), ("full_occlusion@1:1", 4), ("all", 12)]
    clean = groups[0]
    a, b = np.asarray(a_clean, bool), np.asarray(b_clean, bool)
    assert clean["a_success"] == 0.75 and clean["b_success"] == 0.375
    assert {k: clean[k] for k in ("difference", "ci95")} == intervals.paired_difference(a, b)
    assert (clean["a_only"], clean["b_only"]) == (3, 0)
    assert clean["mcnemar_p"] == pytest.approx(binomtest(3, 3, 0.5).pvalue)
    wilson = binomtest(6, 8).proportion_ci(method="wilson")
    np.testing.assert_allclose(clean["a_ci95"], [wilson.low, wilson.high], atol=1e-9)
    assert groups[2]["a_only"] == 4 and groups[2]["b_only"] == 2  # every setting's discordant pairs together

    delayed = compare.comparison_groups(_rows(a_clean) + _rows(a_clean, delay=2),
                                        _rows(b_clean) + _rows(a_clean, delay=2))
    assert [(g["latency_steps"], g["difference"], g["mcnemar_p"]) for g in delayed][1] == (2, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"trial carrot\|clean\|7 at delay 0 ran only for a; expected both"):
        compare.comparison_groups(_rows(a_clean), _rows(b_clean)[:-1])

    records = [provenance.provenance_record(suite="widowx_bridge", trial_ids=[], seed=0, flags={"checkpoint": name})
               for name in ("runs/one", "runs/two")]
    paths = write_comparison(groups, tmp_path, ["runs/one", "runs/two"], records)
    saved = json.loads(paths["summary"].read_text())
    assert saved["comparison"]["groups"] == json.loads(json.dumps(groups))
    assert saved["a"]["provenance"]["flags"] == {"checkpoint": "runs/one"} and saved["b"]["name"] == "runs/two"
    markdown = paths["markdown"].read_text()
    low, high = clean["ci95"]
    assert (f"| clean | 8 | 75.0 [{100 * clean['a_ci95'][0]:.1f}, {100 * clean['a_ci95'][1]:.1f}] | 37.5 "
            f"[{100 * clean['b_ci95'][0]:.1f}, {100 * clean['b_ci95'][1]:.1f}] | +37.5 | [{100 * low:.1f}, "
            f"{100 * high:.1f}] | 3 / 0 | {clean['mcnemar_p']:.3g} |") in markdown
    assert "## Provenance of a (runs/one)" in markdown and "## Provenance of b (runs/two)" in markdown
