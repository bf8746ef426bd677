"""Actions at inference: the adaptive ensemble over recent chunks, and (un)normalisation with dataset statistics."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp



class EnsembleState(NamedTuple):
    chunks: jax.Array  # (B, h, K, A): the chunks predicted 0..h-1 steps ago, newest first
    count: jax.Array  # (B,) how many of them are real


def ensemble_init(batch: int, horizon: int, chunk_length: int, action_dim: int) -> EnsembleState:
    return EnsembleState(jnp.zeros((batch, horizon, chunk_length, action_dim), jnp.float32),
                         jnp.zeros((batch,), jnp.int32))


def ensemble_reset(state: EnsembleState, done: jax.Array) -> EnsembleState:
    return state._replace(count=jnp.where(done, 0, state.count))


def ensemble_step(state: EnsembleState, chunk: jax.Array, alpha: float = 0.1
                  ) -> tuple[jax.Array, EnsembleState]:
    """Push this step's chunk (B, K, A); return the executed action (B, A): each stored chunk's action for
    the current step (a chunk made i steps ago contributes its i-th action), weighted by
    softmax(alpha * cosine(prediction, newest prediction))."""
    h = state.chunks.shape[1]
    chunks = jnp.concatenate([chunk[:, None].astype(jnp.float32), state.chunks[:, :-1]], axis=1)
    count = jnp.minimum(state.count + 1, h)
    age = jnp.arange(h)
    preds = chunks[:, age, jnp.minimum(age, chunk.shape[1] - 1)]  # (B, h, A)
    newest = preds[:, :1]
    cosine = jnp.sum(preds * newest, -1) / (jnp.linalg.norm(preds, axis=-1) * jnp.linalg.norm(newest, axis=-1) + 1e-7)
    logits = jnp.where(age[None] < count[:, None], alpha * cosine, -jnp.inf)
    weights = jax.nn.softmax(logits, axis=-1)
    return jnp.sum(weights[..., None] * preds, axis=1), EnsembleState(chunks, count)


def unnormalize(actions: jax.Array, q01: jax.Array, q99: jax.Array, mask: jax.Array) -> jax.Array:
    """The release's rule: clip to [-1, 1]; masked dims map back to [q01, q99]; unmasked ones (the
    gripper) are binarised at 0.5 to {0, 1}."""
    a = jnp.clip(actions, -1.0, 1.0)
    scaled = 0.5 * (a + 1.0) * (q99 - q01) + q01
    return jnp.where(mask, scaled, jnp.where(a > 0.5, 1.0, 0.0))


def normalize(actions: jax.Array, q01: jax.Array, q99: jax.Array, mask: jax.Array) -> jax.Array:
    """BOUNDS_Q99, the inverse of `unnormalize` on masked dims: clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1,
    -1, 1); unmasked dims (the gripper) pass through unchanged."""
    x = jnp.asarray(actions, jnp.float32)
    scaled = jnp.clip(2.0 * (x - q01) / (q99 - q01 + 1e-8) - 1.0, -1.0, 1.0)
    return jnp.where(mask, scaled, x)
