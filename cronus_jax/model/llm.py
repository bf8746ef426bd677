"""Causal decoder LLM covering Llama-2 and Qwen2/Qwen2.5.

RMSNorm, rotary embeddings (HF's half-split convention, so HF weights import unchanged), grouped-query
attention with optional qkv bias, SwiGLU MLP, optional tied input/output embeddings, padding masks.
Parameter names follow HF (`embed_tokens`, `layers_i/q_proj`, `layers_i/gate_proj`, `lm_head`); inference fuses
q/k/v and gate/up once at load (`fuse_projections`).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from cronus_jax.model.config import LLMConfig
from cronus_jax.model.layers import Dtype, Implementation, attention, dense_init, rematerialized, run_layers


class RMSNorm(nn.Module):
    eps: float
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        weight = self.param("weight", nn.initializers.ones, (x.shape[-1],))
        x32 = x.astype(jnp.float32)
        x32 = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
        return (x32.astype(self.dtype) * weight.astype(self.dtype))


def rotary_tables(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos/sin of shape (B, T, head_dim) for integer positions (B, T)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([angles, angles], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


def apply_rotary(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotate (B, T, heads, head_dim) by the tables; the first and second halves form the pairs."""
    half = x.shape[-1] // 2
    rotated = jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)
    cos, sin = cos[:, :, None, :], sin[:, :, None, :]
    return (x.astype(jnp.float32) * cos + rotated.astype(jnp.float32) * sin).astype(x.dtype)


class DecoderLayer(nn.Module):
    """`fused_projections`: q, k and v as one matmul (`qkv_proj`) and gate and up as another (`gate_up_proj`),
    the layout `fuse_projections` makes from HF's. One GPU kernel where there were three and two; the stored,
    trained and imported layout stays HF's, so only inference uses it (`cronus.inference_params`, `Policy`)."""

    config: LLMConfig
    dtype: Dtype = jnp.float32
    attention_impl: str = "xla"
    fused_projections: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, cos: jax.Array, sin: jax.Array, key_mask: jax.Array) -> jax.Array:
        c = self.config
        b, t, _ = x.shape

        def proj(features: int, name: str, bias: bool) -> nn.Dense:
            return nn.Dense(features, use_bias=bias, dtype=self.dtype, kernel_init=dense_init, name=name)

        q_width, kv_width = c.heads * c.head_dim, c.kv_heads * c.head_dim
        h = RMSNorm(c.norm_eps, self.dtype, name="input_layernorm")(x)
        if self.fused_projections:
            qk, v = jnp.split(proj(q_width + 2 * kv_width, "qkv_proj", c.qkv_bias)(h), [q_width + kv_width], axis=-1)
            # q and k rotated as one array: on the GPU one kernel (with v's slice), where two rotations took two.
            qk = apply_rotary(qk.reshape(b, t, c.heads + c.kv_heads, c.head_dim), cos, sin)
            q, k = qk[:, :, :c.heads], qk[:, :, c.heads:]
        else:
            q = proj(q_width, "q_proj", c.qkv_bias)(h).reshape(b, t, c.heads, c.head_dim)
            k = proj(kv_width, "k_proj", c.qkv_bias)(h).reshape(b, t, c.kv_heads, c.head_dim)
            q, k, v = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin), proj(kv_width, "v_proj", c.qkv_bias)(h)
        v = v.reshape(b, t, c.kv_heads, c.head_dim)
        attn = attention(q, k, v, mask=key_mask[:, None, None, :], is_causal=True, implementation=self.attention_impl)
        x = x + proj(c.width, "o_proj", False)(attn.reshape(b, t, c.heads * c.head_dim))

        h = RMSNorm(c.norm_eps, self.dtype, name="post_attention_layernorm")(x)
        if self.fused_projections:
            gate, up = jnp.split(proj(2 * c.mlp_dim, "gate_up_proj", False)(h), 2, axis=-1)
        else:
            gate, up = proj(c.mlp_dim, "gate_proj", False)(h), proj(c.mlp_dim, "up_proj", False)(h)
        return x + proj(c.width, "down_proj", False)(nn.silu(gate) * up)


class CausalLM(nn.Module):
    """`impl` (`layers.Implementation`): its `inference_layout` means fused projections (`DecoderLayer`)."""

    config: LLMConfig
    impl: Implementation = Implementation()

    @property
    def dtype(self) -> Dtype:
        return self.impl.dtype

    def setup(self):
        c = self.config
        self.embed_tokens = nn.Embed(c.vocab_size, c.width, embedding_init=dense_init, name="embed_tokens")
        layer = rematerialized(DecoderLayer, self.impl.remat)
        self.layers = [layer(c, self.dtype, self.impl.attention, self.impl.inference_layout, name=f"layers_{i}")
                       for i in range(c.depth)]
        self.norm = RMSNorm(c.norm_eps, self.dtype, name="norm")
        if not c.tie_embeddings:
            self.lm_head = nn.Dense(c.vocab_size, use_bias=False, dtype=self.dtype, kernel_init=dense_init,
                                    name="lm_head")

    def embed(self, token_ids: jax.Array) -> jax.Array:
        return self.embed_tokens(token_ids).astype(self.dtype)

    def __call__(self, embeds: jax.Array, mask: jax.Array) -> jax.Array:
        """embeds (B, T, D), mask (B, T) bool with True on real tokens -> final-norm hidden (B, T, D).

        Positions count real tokens only, so right padding leaves every real token's state unchanged.
        """
        mask = mask.astype(bool)
        length = embeds.shape[1]
        if self.impl.attention == "cudnn" and length % 2:
            # jax differentiates cuDNN's masked attention only over even lengths (the mask becomes a bias): one
            # more padding token, whose state is dropped, rather than a step that fails to compile.
            embeds, mask = jnp.pad(embeds, ((0, 0), (0, 1), (0, 0))), jnp.pad(mask, ((0, 0), (0, 1)))
        positions = jnp.maximum(jnp.cumsum(mask, axis=-1) - 1, 0)
        cos, sin = rotary_tables(positions, self.config.head_dim, self.config.rope_theta)
        x = embeds.astype(self.dtype)
        x = run_layers(self.layers, x, cos, sin, mask, scan=self.impl.scan_layers and not self.is_initializing())
        return self.norm(x)[:, :length]

    def logits(self, hidden: jax.Array) -> jax.Array:
        """(..., D) -> float32 logits (..., V), multiplied in the compute dtype: the tied head casts the (float32)
        embedding table to it, as the untied head does its kernel, so neither the product nor its gradient runs at
        float32's matmul rate."""
        if self.config.tie_embeddings:
            table = self.embed_tokens.embedding.astype(self.dtype)
            return jnp.dot(hidden.astype(self.dtype), table.T).astype(jnp.float32)
        return self.lm_head(hidden).astype(jnp.float32)


def fuse_projections(llm_params: dict) -> dict:
    """A `CausalLM`'s parameters in HF's layout -> the `fused_projections` layout: each layer's q, k and v kernels
    (and biases) concatenated along their output axis into `qkv_proj`, gate and up into `gate_up_proj`. Done once,
    outside the step: a concatenation inside it would copy the weights on every call."""
    fused = dict(llm_params)
    for name, layer in llm_params.items():
        if not name.startswith("layers_"):
            continue
        missing = [p for p in ("q_proj", "k_proj", "v_proj", "gate_proj", "up_proj") if p not in layer]
        if missing:
            raise ValueError(f"LLM parameters {name} lack {', '.join(missing)}; expected HF's separate projections.")
        layer = dict(layer)
        qkv = [layer.pop(p) for p in ("q_proj", "k_proj", "v_proj")]
        layer["qkv_proj"] = {key: jnp.concatenate([proj[key] for proj in qkv], axis=-1) for key in qkv[0]}
        gate_up = [layer.pop(p) for p in ("gate_proj", "up_proj")]
        layer["gate_up_proj"] = {"kernel": jnp.concatenate([proj["kernel"] for proj in gate_up], axis=-1)}
        fused[name] = layer
    return fused
