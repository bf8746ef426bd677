"""Dataset statistics, their cache, and the normalise/unnormalise pair shared with inference."""

import jax.numpy as jnp
import numpy as np
import pytest

from cronus_jax.inference.actions import normalize, unnormalize
from cronus_jax.data.stats import cache_key, cached_statistics, dataset_statistics


def test_statistics_match_numpy_and_normalisation_round_trips():
    rng = np.random.default_rng(0)
    episodes = [np.concatenate([rng.normal(0, 0.02, (n, 6)), rng.integers(0, 2, (n, 1))], 1) for n in (30, 50)]
    stats = dataset_statistics(episodes, None, [True] * 6 + [False])
    flat = np.concatenate(episodes)
    a = stats["action"]
    np.testing.assert_allclose(a["q01"], np.quantile(flat, 0.01, axis=0), rtol=1e-5)
    np.testing.assert_allclose(a["q99"], np.quantile(flat, 0.99, axis=0), rtol=1e-5)
    np.testing.assert_allclose(a["mean"], flat.mean(0), rtol=1e-5, atol=1e-7)
    assert stats["num_transitions"] == 80 and stats["num_trajectories"] == 2 and a["mask"][-1] is False

    q01, q99, mask = (jnp.asarray(a[k]) for k in ("q01", "q99", "mask"))
    x = jnp.asarray(flat, jnp.float32)
    n = normalize(x, q01, q99, mask)
    expected = np.clip(2 * (flat[:, :6] - np.asarray(a["q01"])[:6]) / (np.asarray(a["q99"])[:6] - np.asarray(a["q01"])[:6] + 1e-8) - 1, -1, 1)
    np.testing.assert_allclose(np.asarray(n)[:, :6], expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(n)[:, 6], flat[:, 6])  # the gripper is not normalised
    back = np.asarray(unnormalize(n, q01, q99, mask))
    inside = np.all((flat[:, :6] >= np.asarray(a["q01"])[:6]) & (flat[:, :6] <= np.asarray(a["q99"])[:6]), axis=1)
    np.testing.assert_allclose(back[inside, :6], flat[inside, :6], atol=1e-5)
    np.testing.assert_array_equal(back[:, 6], flat[:, 6] > 0.5)


def test_statistics_are_cached_under_their_key(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"num_transitions": 3}

    key = cache_key("bridge_dataset", "1.0.0", {"relabel": True})
    assert key != cache_key("bridge_dataset", "1.0.0", {"relabel": False})
    assert cached_statistics(tmp_path, key, compute) == cached_statistics(tmp_path, key, compute)
    assert len(calls) == 1 and (tmp_path / f"dataset_statistics_{key}.json").is_file()


def test_bad_inputs_are_reported():
    with pytest.raises(ValueError, match=r"non-empty \(N, D\) array"):
        dataset_statistics([np.zeros((0, 7))], None, [True] * 7)
    with pytest.raises(ValueError, match="mask has 3 entries for 7 dims"):
        dataset_statistics([np.zeros((4, 7))], None, [True] * 3)
