"""The feature modulator: M learnable features -> the decoder's condition tokens.

Past features each go through one shared Linear to the decoder width. The current feature goes through
DIV: a Linear to n * (D // n) channels and GELU, split into n chunks, and one Linear shared by the
chunks to the decoder width (as the release does). A learnable positional embedding covers the
(M - 1) + n tokens.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from cronus_jax.model.layers import Dtype

# Variance-preserving (1 / fan_in): the condition's feature-dependent part keeps the feature's scale at any width.
# With N(0, 0.02) weights it shrinks by 0.02 sqrt(fan_in) per Linear, 25x below the positional embedding at
# width 64, and the decoder learns to ignore it (docs/closed_loop.md).
feature_init = nn.initializers.lecun_normal()


class Modulator(nn.Module):
    num_chunks: int
    width: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        """features (B, M, D), oldest first, current last -> condition tokens (B, M - 1 + n, width)."""
        b, m, d = features.shape
        n = self.num_chunks
        chunk = d // n
        current = nn.Dense(n * chunk, dtype=self.dtype, kernel_init=feature_init, name="div")(features[:, -1])
        current = nn.gelu(current, approximate=False).reshape(b, n, chunk)
        tokens = nn.Dense(self.width, dtype=self.dtype, kernel_init=feature_init, name="chunk_proj")(current)
        # Built even when M = 1 (zero past tokens), as in the release, so the parameter tree is the same.
        past = nn.Dense(self.width, dtype=self.dtype, kernel_init=feature_init, name="past_proj")(features[:, :-1])
        tokens = jnp.concatenate([past, tokens], axis=1)
        pos = self.param("pos_embed", nn.initializers.normal(self.width**-0.5), (tokens.shape[1], self.width))
        return tokens + pos.astype(tokens.dtype)
