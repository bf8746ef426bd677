"""The stage-1 action tokenizer: OpenVLA's 256 bins on the last vocabulary ids."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class ActionTokenizer(NamedTuple):
    """Each dimension is clipped to [-1, 1] and binned by `np.digitize` against `linspace(-1, 1, bins)`;
    bin k (1..bins) becomes vocabulary id `vocab_end - k`; decoding maps ids back to bin centres."""

    vocab_end: int
    bins: int = 256

    @property
    def edges(self) -> np.ndarray:
        return np.linspace(-1.0, 1.0, self.bins)

    @property
    def centers(self) -> np.ndarray:
        e = self.edges
        return (e[:-1] + e[1:]) / 2.0

    @property
    def first_id(self) -> int:
        """The smallest id an action can map to."""
        return self.vocab_end - self.bins

    def encode(self, actions: jax.Array) -> jax.Array:
        """Continuous actions (..., A) -> int32 token ids (..., A)."""
        x = jnp.clip(jnp.asarray(actions, jnp.float32), -1.0, 1.0)
        digitized = jnp.digitize(x, jnp.asarray(self.edges, jnp.float32))
        return (self.vocab_end - digitized).astype(jnp.int32)

    def decode(self, token_ids: jax.Array) -> jax.Array:
        """Token ids (..., A) -> bin-centre actions (..., A); ids outside the action range clamp to the ends."""
        digitized = self.vocab_end - jnp.asarray(token_ids, jnp.int32)
        index = jnp.clip(digitized - 1, 0, self.bins - 2)
        return jnp.asarray(self.centers, jnp.float32)[index]

    def is_action_token(self, token_ids: jax.Array) -> jax.Array:
        return (token_ids >= self.first_id) & (token_ids < self.vocab_end)
