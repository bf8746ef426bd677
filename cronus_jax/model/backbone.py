"""Vision-language backbone: image + prompt -> the learnable feature f_t (and stage-1 LM logits).

Sequence layout (Prismatic): [first text token, image patches, rest of prompt, cognition suffix]. The
feature is the last-layer hidden state at the last real (non-padding) position.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from cronus_jax.model.config import CronusConfig
from cronus_jax.model.layers import Dtype, Implementation, dense_init, gelu
from cronus_jax.model.llm import CausalLM
from cronus_jax.model.vision import FusedFeaturizer


class Projector(nn.Module):
    """Vision features -> LLM width: `linear`, `gelu-mlp` or Prismatic's `fused-gelu-mlp`."""

    kind: str
    out_width: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        def dense(features: int, name: str) -> nn.Dense:
            return nn.Dense(features, dtype=self.dtype, kernel_init=dense_init, name=name)

        if self.kind == "linear":
            return dense(self.out_width, "fc1")(x)
        if self.kind == "gelu-mlp":
            return dense(self.out_width, "fc2")(gelu(dense(self.out_width, "fc1")(x), approximate=False))
        if self.kind == "fused-gelu-mlp":  # the fused width is 4x the *vision* width
            x = gelu(dense(4 * x.shape[-1], "fc1")(x), approximate=False)
            x = gelu(dense(self.out_width, "fc2")(x), approximate=False)
            return dense(self.out_width, "fc3")(x)
        raise ValueError(f"projector kind {self.kind!r}; expected linear, gelu-mlp or fused-gelu-mlp.")


def last_true_index(mask: jax.Array) -> jax.Array:
    """Index of the last True along the last axis of a (N, T) mask (0 where there is none)."""
    t = mask.shape[-1]
    return jnp.max(jnp.where(mask, jnp.arange(t), 0), axis=-1)


class Backbone(nn.Module):
    config: CronusConfig
    impl: Implementation = Implementation()

    def setup(self):
        c = self.config
        self.vision = FusedFeaturizer(c.dino, c.siglip, self.impl, name="vision")
        self.projector = Projector(c.projector, c.llm.width, self.impl.dtype, name="projector")
        self.llm = CausalLM(c.llm, self.impl, name="llm")

    def hidden_states(self, pixels: jax.Array, token_ids: jax.Array, text_mask: jax.Array
                      ) -> tuple[jax.Array, jax.Array]:
        """pixels (N, H, W, 3) in [0, 1]; token_ids/text_mask (N, T), right-padded.

        Returns the multimodal hidden states (N, 1 + P + T - 1, D) and their mask.
        """
        patches = self.projector(self.vision(pixels))
        text = self.llm.embed(token_ids)
        n, p = patches.shape[:2]
        embeds = jnp.concatenate([text[:, :1], patches.astype(text.dtype), text[:, 1:]], axis=1)
        text_mask = text_mask.astype(bool)
        mask = jnp.concatenate([text_mask[:, :1], jnp.ones((n, p), bool), text_mask[:, 1:]], axis=1)
        return self.llm(embeds, mask), mask

    def __call__(self, pixels: jax.Array, token_ids: jax.Array, text_mask: jax.Array) -> jax.Array:
        """The learnable feature f_t: (N, D)."""
        hidden, mask = self.hidden_states(pixels, token_ids, text_mask)
        return jnp.take_along_axis(hidden, last_true_index(mask)[:, None, None], axis=1)[:, 0]

    def text_logits(self, pixels: jax.Array, token_ids: jax.Array, text_mask: jax.Array, columns: jax.Array
                    ) -> jax.Array:
        """Stage 1: LM logits (N, K, V) at the text columns (N, K) of `token_ids`.

        The logit at column t predicts token t + 1, as in any causal LM. Only the columns asked for reach the LM
        head: at stage 1 the loss needs 7 of them, and a (N, T, V) float32 array of every column's logits over a
        151,936-token vocabulary would be the step's largest.
        """
        hidden, _ = self.hidden_states(pixels, token_ids, text_mask)
        patches = hidden.shape[1] - token_ids.shape[1]  # the image's positions sit after the first token
        rows = jnp.where(columns > 0, columns + patches, 0)
        return self.llm.logits(jnp.take_along_axis(hidden, rows[..., None], axis=1))
