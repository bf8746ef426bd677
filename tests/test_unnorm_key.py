"""Which dataset's statistics unnormalise a policy's actions: a checkpoint of several datasets needs `unnorm_key`
(or, in eval.py, a suite that mirrors exactly one of them), an unknown key is refused, both in one sentence that
lists the stored keys; a one-dataset checkpoint needs none; the chosen dataset's q01/q99 are the ones applied."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest

from cronus_jax.evaluation import policy_loop
from cronus_jax.model.config import ConfigError
from cronus_jax.inference.policy import Policy
from cronus_jax.inference.statistics import dataset_statistics
from cronus_jax.weights import store

ROOT = Path(__file__).resolve().parents[1]
MASK = [True] * 6 + [False]  # the gripper is binarised, not scaled


def _statistics(q01, q99):
    return {"action": {"q01": list(q01), "q99": list(q99), "mask": MASK, "mean": [0.0] * 7, "std": [1.0] * 7},
            "num_transitions": 10, "num_trajectories": 2}


BRIDGE = _statistics([-0.1, -0.2, -0.3, -0.4, -0.5, -0.6, 0.0], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0])
FRACTAL = _statistics([-1.0, -2.0, -3.0, -0.5, -0.5, -0.5, 0.0], [2.0, 1.0, 3.0, 0.5, 1.5, 0.25, 1.0])
KEYS = "'bridge_dataset', 'fractal20220817_data'"


def _stored(datasets: dict) -> dict:
    """The layout training writes (RLDSSource.assets): the first dataset at the top, every one under `datasets`."""
    first = next(iter(datasets))
    return {**datasets[first], "dataset": first, "datasets": datasets}


def _bundle_with(bundle: Path, out: Path, statistics: dict) -> Path:
    """A copy of the tiny bundle whose config.json stores `statistics`."""
    shutil.copytree(bundle, out)
    meta = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**meta, "statistics": statistics}))
    return out


@pytest.fixture(scope="module")
def two_datasets(bundle, tmp_path_factory):
    return _bundle_with(bundle, tmp_path_factory.mktemp("unnorm") / "two",
                        _stored({"bridge_dataset": BRIDGE, "fractal20220817_data": FRACTAL}))


def test_a_checkpoint_of_several_datasets_needs_a_key_and_lists_them(two_datasets):
    with pytest.raises(ConfigError) as missing:
        Policy.load(two_datasets)
    assert str(missing.value) == ("unnorm_key is not set and the checkpoint holds the statistics of 2 datasets; "
                                  f"expected unnorm_key to name one of {KEYS}.")
    with pytest.raises(ConfigError) as unknown:
        Policy.load(two_datasets, unnorm_key="libero_10_no_noops")
    assert str(unknown.value) == ("unnorm_key='libero_10_no_noops' is not among the checkpoint's statistics; "
                                  f"expected one of {KEYS}.")


def _unnormalised(normalised: np.ndarray, statistics: dict) -> np.ndarray:
    """The release's rule written out: clip to [-1, 1], scale the masked dims to [q01, q99], binarise the gripper."""
    a = np.clip(normalised.astype(np.float64), -1.0, 1.0)
    q01, q99 = (np.asarray(statistics["action"][k]) for k in ("q01", "q99"))
    return np.where(MASK, 0.5 * (a + 1.0) * (q99 - q01) + q01, (a > 0.5).astype(np.float64))


def test_the_named_datasets_bounds_unnormalise_the_actions(two_datasets):
    policy = Policy.load(two_datasets, unnorm_key="fractal20220817_data")
    assert policy.unnorm_key == "fractal20220817_data" and policy.unnorm_statistics == FRACTAL
    frame = np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    action = policy.step(frame, "put the carrot on the plate")
    normalised = np.asarray(policy.last_chunk, np.float64)[0, 0]  # the ensemble of one chunk is its first action
    np.testing.assert_allclose(action, _unnormalised(normalised, FRACTAL), atol=1e-5)
    assert not np.allclose(action[:6], _unnormalised(normalised, BRIDGE)[:6], atol=1e-3)  # the other bounds differ


def test_a_one_dataset_checkpoint_needs_no_key(bundle, tmp_path):
    one = _bundle_with(bundle, tmp_path / "one", _stored({"fractal20220817_data": FRACTAL}))
    policy = Policy.load(one)
    assert policy.unnorm_key == "fractal20220817_data"
    np.testing.assert_array_equal(np.asarray(policy.bounds[0]), np.float32(FRACTAL["action"]["q01"]))
    np.testing.assert_array_equal(np.asarray(policy.bounds[1]), np.float32(FRACTAL["action"]["q99"]))
    # statistics stored before `datasets` existed: the one dataset at the top, under its name
    assert dataset_statistics({**BRIDGE, "dataset": "bridge_dataset"}) == {"bridge_dataset": BRIDGE}
    plain = Policy.load(bundle)  # the tiny bundle stores no statistics: actions pass as the model makes them
    assert plain.unnorm_key is None and plain.bounds is None
    with pytest.raises(ConfigError, match=r"unnorm_key='bridge_dataset' names statistics, but the checkpoint holds "
                                          r"none"):
        Policy.load(bundle, unnorm_key="bridge_dataset")


def test_from_workdir_takes_the_key_too(bundle, tmp_path):
    meta, params = store.load_converted(bundle)
    assets = {"model": meta["model"], "tokenizer": {"kind": "bytes"}, "prompt_format": "bytes",
              "statistics": _stored({"bridge_dataset": BRIDGE, "fractal20220817_data": FRACTAL})}
    mgr = ocp.CheckpointManager(tmp_path / "run" / "checkpoints", item_names=("params", "assets"),
                                options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False))
    mgr.save(1, args=ocp.args.Composite(params=ocp.args.StandardSave(params), assets=ocp.args.JsonSave(assets)))
    mgr.wait_until_finished()
    mgr.close()
    with pytest.raises(ConfigError, match=f"expected unnorm_key to name one of {KEYS}"):
        Policy.from_workdir(tmp_path / "run")
    policy = Policy.from_workdir(tmp_path / "run", unnorm_key="bridge_dataset")
    np.testing.assert_array_equal(np.asarray(policy.bounds[1]), np.float32(BRIDGE["action"]["q99"]))
    assert policy_loop.stored_statistics(str(tmp_path / "run")) == assets["statistics"]  # read without the params


def test_eval_chooses_the_dataset_its_suite_mirrors_only_when_exactly_one_does():
    both = _stored({"bridge_dataset": BRIDGE, "fractal20220817_data": FRACTAL})
    assert policy_loop.choose_unnorm_key(both, "widowx_bridge", None) == ("bridge_dataset", "suite")
    assert policy_loop.choose_unnorm_key(both, "widowx_bridge", "fractal20220817_data") == (
        "fractal20220817_data", "flag")
    assert policy_loop.choose_unnorm_key(_stored({"fractal20220817_data": FRACTAL}), "widowx_bridge", None) == (
        "fractal20220817_data", "only dataset")
    assert policy_loop.choose_unnorm_key({}, "widowx_bridge", None) == (None, None)
    two_bridges = _stored({"bridge_dataset": BRIDGE, "sim_widowx_bridge": BRIDGE, "fractal20220817_data": FRACTAL})
    with pytest.raises(ConfigError) as ambiguous:
        policy_loop.choose_unnorm_key(two_bridges, "widowx_bridge", None)
    assert str(ambiguous.value) == (
        "--unnorm_key is not set and the checkpoint holds the statistics of 3 datasets (bridge_dataset, "
        "fractal20220817_data, sim_widowx_bridge), 2 of which the suite widowx_bridge mirrors; expected "
        "--unnorm_key to name one of them.")


def test_eval_cli_stops_in_one_sentence_where_no_dataset_matches(bundle, tmp_path):
    """eval.py on a checkpoint of fractal and LIBERO statistics, no key: one line naming both, before any rollout."""
    other = _bundle_with(bundle, tmp_path / "other", _stored({"fractal20220817_data": FRACTAL,
                                                              "libero_10_no_noops": BRIDGE}))
    done = subprocess.run([sys.executable, str(ROOT / "eval.py"), "--checkpoint", str(other), "--progress=false"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1] == (
        "error: --unnorm_key is not set and the checkpoint holds the statistics of 2 datasets (fractal20220817_data, "
        "libero_10_no_noops), none of which the suite widowx_bridge mirrors; expected --unnorm_key to name one of "
        "them.")
