"""The numeric side of the data pipeline, against hand-computed values: gripper conventions, per-dataset
standardisation, normalisation (equal to cronus_jax.inference.actions), and windows at episode starts and ends."""

import jax.numpy as jnp
import numpy as np
import pytest

from cronus_jax.inference.actions import normalize as jax_normalize, unnormalize
from cronus_jax.data import DatasetError, oxe
from cronus_jax.data.pipeline import Normalizer, action_chunks, normalize, numeric_windows, window_indices


def test_bridge_gripper_is_binarised_by_the_state_reached_after_transit():
    g = np.float32([1.0, 0.98, 0.5, 0.3, 0.02, 0.01, 0.6])
    np.testing.assert_array_equal(oxe.binarize_gripper(g), [1, 1, 0, 0, 0, 0, 1])


def test_rt1_relative_gripper_becomes_absolute_with_one_open():
    np.testing.assert_array_equal(oxe.relative_to_absolute_gripper(np.float32([0, 0, 1, 0, -1, 0])),
                                  [1, 1, 0, 0, 1, 1])  # closes at 2, opens at 4; open before the first close
    np.testing.assert_array_equal(oxe.relative_to_absolute_gripper(np.float32([0, -1, 0.05, 1])), [0, 1, 1, 0])
    np.testing.assert_array_equal(oxe.relative_to_absolute_gripper(np.zeros(3, np.float32)), [1, 1, 1])


def test_bridge_relabels_motion_from_reached_states_and_drops_the_last_step():
    state = np.zeros((4, 7), np.float32)
    state[:, 0] = [0.0, 0.1, 0.3, 0.3]
    state[:, 3] = [3.1, -3.1, -3.0, -3.0]  # roll across +-pi: the delta is small, not 2 pi
    action = np.zeros((4, 7), np.float32)
    action[:, 0] = 9.0  # the commanded deltas are ignored
    action[:, 6] = [1.0, 0.5, 0.0, 0.0]
    relabelled, proprio = oxe.bridge_transform({"observation/state": state, "action": action})
    assert relabelled.shape == (3, 7) and proprio.shape == (3, 7)
    np.testing.assert_allclose(relabelled[:, 0], [0.1, 0.2, 0.0], atol=1e-6)
    np.testing.assert_allclose(relabelled[:, 3], [2 * np.pi - 6.2, 0.1, 0.0], atol=1e-5)
    np.testing.assert_array_equal(relabelled[:, 6], [1, 0, 0])
    np.testing.assert_array_equal(proprio, state[:3])


def test_fractal_and_libero_standardisation():
    t = 3
    fields = {"action/world_vector": np.full((t, 3), 0.1, np.float32),
              "action/rotation_delta": np.full((t, 3), -0.2, np.float32),
              "action/gripper_closedness_action": np.float32([[0], [1], [0]]),
              "observation/base_pose_tool_reached": np.ones((t, 7), np.float32),
              "observation/gripper_closed": np.float32([[0], [1], [1]])}
    action, proprio = oxe.fractal_transform(fields)
    np.testing.assert_allclose(action[0], [0.1, 0.1, 0.1, -0.2, -0.2, -0.2, 1.0])
    np.testing.assert_array_equal(action[:, 6], [1, 0, 0])
    assert proprio.shape == (t, 8)
    native = np.zeros((t, 7), np.float32)
    native[:, 6] = [-1.0, 1.0, 0.3]
    action, proprio = oxe.libero_transform({"action": native, "observation/state": np.zeros((t, 8), np.float32)})
    np.testing.assert_allclose(action[:, 6], [1.0, 0.0, 0.7])  # 1 - clip(g, 0, 1)


def test_registry_names_real_and_generated_datasets():
    assert oxe.standardization("bridge_dataset") is oxe.BRIDGE
    assert oxe.standardization("fractal20220817_data") is oxe.FRACTAL
    for suite in ("spatial", "object", "goal", "10"):
        assert oxe.standardization(f"libero_{suite}_no_noops") is oxe.LIBERO
    assert oxe.standardization(oxe.generated_dataset_name("widowx_bridge")) is oxe.BRIDGE
    assert oxe.standardization("sim_google_pick_coke_can") is oxe.FRACTAL
    assert oxe.standardization("sim_libero_spatial") is oxe.LIBERO
    with pytest.raises(DatasetError, match="no standardisation is registered for dataset 'droid'"):
        oxe.standardization("droid")
    with pytest.raises(DatasetError, match="unknown suite 'franka'"):
        oxe.layout_for_suite("franka")


def test_numpy_normalize_equals_the_model_side_and_round_trips():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 0.05, (200, 6)), rng.integers(0, 2, (200, 1))], 1).astype(np.float32)
    q01, q99 = np.quantile(x, 0.01, axis=0).astype(np.float32), np.quantile(x, 0.99, axis=0).astype(np.float32)
    mask = np.array([True] * 6 + [False])
    ours = normalize(x, q01, q99, mask)
    np.testing.assert_allclose(ours, np.asarray(jax_normalize(jnp.asarray(x), q01, q99, mask)), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(ours[:, 6], x[:, 6])
    back = np.asarray(unnormalize(jnp.asarray(ours), q01, q99, mask))
    inside = np.all((x[:, :6] >= q01[:6]) & (x[:, :6] <= q99[:6]), axis=1)
    np.testing.assert_allclose(back[inside, :6], x[inside, :6], atol=1e-5)
    np.testing.assert_array_equal(back[:, 6], x[:, 6])


def test_window_indices_floor_at_the_start_and_clamp_at_the_end():
    obs, obs_real, act, act_real = window_indices(length=3, num_frames=3, chunk_length=4)
    np.testing.assert_array_equal(obs, [[0, 0, 0], [0, 0, 1], [0, 1, 2]])
    np.testing.assert_array_equal(obs_real, [[False, False, True], [False, True, True], [True, True, True]])
    np.testing.assert_array_equal(act, [[0, 1, 2, 2], [1, 2, 2, 2], [2, 2, 2, 2]])
    np.testing.assert_array_equal(act_real, [[True, True, True, False], [True, True, False, False],
                                             [True, False, False, False]])


# A LIBERO episode of three steps whose windows are written out by hand below. With q01 = -1 and q99 = 3 the
# normalised value of x is (x - 1) / 2, so raw zero normalises to -0.5 (distinct from 0).
HAND_ACTIONS = np.float32([[0.5, 1.0, -0.5, 0, 0, 0, -1],    # libero gripper -1 = open -> 1
                           [1.0, 0.5, 0.5, 0, 0, 0, -1],
                           [-0.5, 0.0, 1.0, 0, 0, 0, 1]])     # +1 = close -> 0
HAND_STATISTICS = {"action": {"q01": [-1.0] * 6 + [0.0], "q99": [3.0] * 6 + [1.0], "mask": [True] * 6 + [False]}}
_N = [[-0.25, 0.0, -0.75, -0.5, -0.5, -0.5, 1.0],
      [0.0, -0.25, -0.25, -0.5, -0.5, -0.5, 1.0],
      [-0.75, -0.5, 0.0, -0.5, -0.5, -0.5, 0.0]]
_PAST_END = [-0.5] * 6 + [0.0]  # no motion; the gripper repeats its last (closed) value
HAND_CHUNKS = np.float32([[_N[0], _N[1], _N[2], _PAST_END],
                          [_N[1], _N[2], _PAST_END, _PAST_END],
                          [_N[2], _PAST_END, _PAST_END, _PAST_END]])
HAND_OBSERVATIONS = [[0, 0, 0], [0, 0, 1], [0, 1, 2]]


def test_numeric_windows_equal_the_hand_computed_example():
    fields = {"action": HAND_ACTIONS, "observation/state": np.zeros((3, 8), np.float32)}
    obs, obs_real, chunks, act_real = numeric_windows(fields, oxe.LIBERO, Normalizer.from_statistics(HAND_STATISTICS),
                                                      num_frames=3, chunk_length=4)
    np.testing.assert_array_equal(obs, HAND_OBSERVATIONS)
    np.testing.assert_array_equal(chunks, HAND_CHUNKS)
    np.testing.assert_array_equal(act_real.sum(1), [3, 2, 1])
    np.testing.assert_array_equal(obs_real.sum(1), [1, 2, 3])


def test_action_chunks_pad_relative_dims_with_normalised_zero_only():
    actions = np.float32([[0.2, 1.0], [0.4, 0.0]])
    chunks, real = action_chunks(actions, 3, beyond_end=np.float32([-0.3, 9.0]), relative=np.array([True, False]))
    np.testing.assert_array_equal(chunks[1], np.float32([[0.4, 0.0], [-0.3, 0.0], [-0.3, 0.0]]))
    np.testing.assert_array_equal(real, [[True, True, False], [True, False, False]])


def test_opencv_saturation_and_hue_equal_tensorflows_ops():
    from cronus_jax.data.pipeline import saturation_and_hue
    from cronus_jax.data.tf_runtime import tf

    images = np.random.default_rng(0).random((2, 16, 16, 3), dtype=np.float32)
    images[0, 0, 0] = [0.5, 0.5, 0.5]  # grey: no hue at all
    for factor, delta in ((1.2, 0.05), (0.8, -0.05), (1.07, -0.013)):
        ours = saturation_and_hue(images, np.float32(factor), np.float32(delta))
        theirs = tf.clip_by_value(tf.image.adjust_saturation(images, factor), 0.0, 1.0)
        theirs = tf.clip_by_value(tf.image.adjust_hue(theirs, delta), 0.0, 1.0).numpy()
        np.testing.assert_allclose(ours, theirs, atol=1e-5)


def test_augment_draws_what_tensorflows_stateless_ops_draw_in_the_release_order():
    from cronus_jax.data.pipeline import augment, random_resized_crop
    from cronus_jax.data.tf_runtime import tf

    images = np.random.default_rng(1).integers(0, 256, (3, 40, 40, 3), dtype=np.uint8)
    seed = tf.constant([7, 11], tf.int64)
    s = tf.random.experimental.stateless_split(seed, 5)
    expected = random_resized_crop(images, s[0], 32)
    for op in (lambda x: tf.image.stateless_random_brightness(x, 0.2, s[1]),
               lambda x: tf.image.stateless_random_contrast(x, 0.8, 1.2, s[2]),
               lambda x: tf.image.stateless_random_saturation(x, 0.8, 1.2, s[3]),
               lambda x: tf.image.stateless_random_hue(x, 0.05, s[4])):
        expected = tf.clip_by_value(op(expected), 0.0, 1.0)
    ours = augment(tf.constant(images), seed, 32).numpy()
    assert ours.shape == (3, 32, 32, 3)
    np.testing.assert_allclose(ours, expected.numpy(), atol=1e-5)
    assert np.abs(ours - random_resized_crop(images, s[0], 32).numpy()).mean() > 1e-3  # the jitter did something
