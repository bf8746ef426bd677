"""The stage-1 action tokenizer and the inference FIFO of past features."""

import jax.numpy as jnp
import numpy as np

from cronus_jax.model.action_tokens import ActionTokenizer
from cronus_jax.inference.step import FeatureFifo, fifo_chunk, fifo_push, fifo_reset
from cronus_jax.model import cronus


def test_action_tokenizer_matches_openvla_mapping():
    tok = ActionTokenizer(vocab_end=32000)
    x = np.array([-1.0, -0.3, 0.0, 0.41, 1.0, 2.5, -7.0], np.float32)
    bins = np.linspace(-1, 1, 256)
    expected = 32000 - np.digitize(np.clip(x, -1, 1), bins)  # OpenVLA's tokenizer
    np.testing.assert_array_equal(np.asarray(tok.encode(x)), expected)
    assert int(tok.encode(np.array([-1.0]))[0]) == 31999  # the last vocabulary id
    assert bool(jnp.all(tok.is_action_token(tok.encode(x))))


def test_action_tokenizer_round_trip_within_half_a_bin():
    tok = ActionTokenizer(vocab_end=528)
    x = np.random.default_rng(0).uniform(-1, 1, (1000, 7)).astype(np.float32)
    x[0] = [-1, 1, 0, -0.999, 0.999, 1 / 255, -1 / 255]
    decoded = np.asarray(tok.decode(tok.encode(x)))
    half_bin = 1.0 / 255  # bin width 2/255
    assert np.max(np.abs(decoded - x)) <= half_bin + 1e-6
    centers = tok.centers.astype(np.float32)
    np.testing.assert_allclose(np.asarray(tok.decode(tok.encode(centers))), centers, atol=1e-7)


def test_append_actions_writes_after_the_last_prompt_token():
    tok = ActionTokenizer(vocab_end=528)
    ids = jnp.array([[5, 6, 7, 0], [5, 6, 0, 0]], jnp.int32)
    mask = jnp.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool)
    actions = jnp.array([[0.0, 0.5], [-1.0, 1.0]])
    out_ids, out_mask, target = cronus.append_actions(ids, mask, actions, tok, pad_id=0)
    a = np.asarray(tok.encode(actions))
    np.testing.assert_array_equal(np.asarray(out_ids[0]), [5, 6, 7, a[0, 0], a[0, 1], 0])
    np.testing.assert_array_equal(np.asarray(out_ids[1]), [5, 6, a[1, 0], a[1, 1], 0, 0])
    np.testing.assert_array_equal(np.asarray(out_mask), [[1, 1, 1, 1, 1, 0], [1, 1, 1, 1, 0, 0]])
    np.testing.assert_array_equal(np.asarray(target), [[0, 0, 0, 1, 1, 0], [0, 0, 1, 1, 0, 0]])


def _fifo(past: int, width: int = 2, batch: int = 1) -> FeatureFifo:
    return FeatureFifo(jnp.zeros((batch, past, width)), jnp.zeros((batch,), jnp.int32))


def test_fifo_front_pads_with_the_current_then_the_oldest_feature():
    fifo = _fifo(3)
    f = [jnp.full((1, 2), float(i + 1)) for i in range(5)]
    seen = []
    for i in range(5):
        chunk = fifo_chunk(fifo, f[i])
        seen.append(np.asarray(chunk)[0, :, 0].tolist())
        fifo = fifo_push(fifo, f[i])
    assert seen == [
        [1, 1, 1, 1],  # first step: the current feature everywhere
        [1, 1, 1, 2],  # one stored: front-padded with the oldest stored (1)
        [1, 1, 2, 3],
        [1, 2, 3, 4],  # full
        [2, 3, 4, 5],  # first-in, first-out
    ]


def test_fifo_reset_is_per_row():
    fifo = _fifo(2, batch=2)
    for v in (1.0, 2.0, 3.0):
        fifo = fifo_push(fifo, jnp.full((2, 2), v))
    fifo = fifo_reset(fifo, jnp.array([True, False]))
    chunk = np.asarray(fifo_chunk(fifo, jnp.full((2, 2), 9.0)))[:, :, 0]
    np.testing.assert_array_equal(chunk, [[9, 9, 9], [2, 3, 9]])


def test_fifo_without_past_frames():
    fifo = _fifo(0)
    chunk = fifo_chunk(fifo, jnp.ones((1, 2)))
    assert chunk.shape == (1, 1, 2)
    assert fifo_push(fifo, jnp.ones((1, 2))).history.shape == (1, 0, 2)
