"""Cross-attention DiT: denoises a K x action_dim chunk conditioned on the modulated features.

Sequence: [timestep embedding, K embedded noisy actions] + learnable positions. Each block: pre-LN
self-attention, pre-LN cross-attention (keys/values from the condition tokens), pre-LN tanh-GELU MLP,
residual around each; LayerNorms have no affine, eps 1e-6. Initialisation follows the release: Xavier-
uniform attention/MLP weights, N(0, 0.02) embedders, N(0, width^-0.5) positions, and a zero final Linear,
so an untrained decoder predicts zero noise.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from cronus_jax.model import dit_kernels
from cronus_jax.model.config import DecoderConfig
from cronus_jax.model.layers import (Dtype, Implementation, Mlp, MultiHeadAttention, dense_init, layer_norm,
                                     rematerialized, run_layers, split_keys_values)

xavier = nn.initializers.xavier_uniform()

def timestep_sinusoid(t: jax.Array, dim: int = 256, max_period: float = 10_000.0) -> jax.Array:
    """(B,) timesteps -> (B, dim) [cos | sin] features, DiT's convention."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None]
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


class TimestepEmbedder(nn.Module):
    width: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, t: jax.Array) -> jax.Array:
        x = timestep_sinusoid(t).astype(self.dtype)
        x = nn.silu(nn.Dense(self.width, dtype=self.dtype, kernel_init=dense_init, name="fc1")(x))
        return nn.Dense(self.width, dtype=self.dtype, kernel_init=dense_init, name="fc2")(x)


class SummedDense(nn.Dense):
    """`nn.Dense` (same parameters, same result) as a broadcast product and a sum in float32: the action embedder
    under `kernels="reduce"`. Compiled for an NVIDIA GPU, its matmul over the 7 action dimensions is a cuBLAS call and
    two kernels padding the actions and the weights to 8, every DDIM step; the sum fuses into the token
    assembly instead (bench/gpu_compile.py: 30 fewer kernels a step of the sampler's 10). The final layer, a sum
    over the width into 7, keeps its matmul: as a sum, XLA fuses it with the DDIM update into one Triton kernel
    that no longer takes the schedule's gathers, and the step gains kernels."""

    @nn.compact
    def __call__(self, inputs: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (inputs.shape[-1], self.features), self.param_dtype)
        bias = self.param("bias", self.bias_init, (self.features,), self.param_dtype)
        x = inputs.astype(self.dtype).astype(jnp.float32)
        y = jnp.sum(x[..., :, None] * kernel.astype(self.dtype).astype(jnp.float32), axis=-2)
        return (y + bias.astype(self.dtype).astype(jnp.float32)).astype(self.dtype)


class DiTBlock(nn.Module):
    config: DecoderConfig
    dtype: Dtype = jnp.float32
    attention_impl: str = "xla"
    split_rows: int | None = None  # `layers.MultiHeadAttention`'s

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array | None, keys_values: Any = None,
                 token_length: int | None = None, context_length: int | None = None) -> jax.Array:
        """`keys_values`: the condition's cross-attention keys and values, projected once (`DiT.cross_keys_values`)
        in place of `context`. `token_length`, `context_length`: for the Pallas attention, the tokens and condition
        tokens before their padding."""
        c = self.config

        def norm(name: str) -> nn.LayerNorm:
            return layer_norm(c.norm_eps, self.dtype, name, affine=False)

        def attn(name: str) -> MultiHeadAttention:
            return MultiHeadAttention(c.heads, self.dtype, xavier, self.attention_impl, self.split_rows, name=name)

        x = x + attn("attn")(norm("norm1")(x), key_length=token_length)
        x = x + attn("cross_attn")(norm("norm2")(x), context, keys_values, key_length=context_length)
        hidden = int(c.width * c.mlp_ratio)
        return x + Mlp(hidden, True, self.dtype, xavier, name="mlp")(norm("norm3")(x))


# Off a GPU, "auto" runs "reduce" up to this many DiT sequences (a policy batch of 8 with guidance's two rows each),
# "xla" past it, where each was measured the faster (BENCHMARKS.md, Inference, "Measurements behind the defaults"):
# reduce's fused products and sums save launches, but its kernels grow with the rows, where matmuls take a fraction.
REDUCE_MAX_SEQUENCES = 16


def resolved_kernels(kernels: str, sequences: int, head_dim: int, dtype: Dtype) -> str:
    """The kernels a DiT call on `sequences` rows of heads of `head_dim` in `dtype` compiles: `kernels`, with "auto"
    resolved. Where Pallas lowers to Triton (a GPU) and takes the heads, in bf16 or fp16 (in float32 Triton's dots
    may round to TF32), "auto" is "pallas", the fastest of the four at every batch measured (BENCHMARKS.md,
    Inference). Elsewhere (Pallas's interpreter is slow) it is "reduce" up to REDUCE_MAX_SEQUENCES, "xla" past it.
    "pallas" has no gradient, so "auto" is for inference."""
    if kernels != "auto":
        return kernels
    if dit_kernels.lowers_to_triton() and dit_kernels.takes_head_dim(head_dim) and jnp.dtype(dtype).itemsize == 2:
        return "pallas"
    return "reduce" if sequences <= REDUCE_MAX_SEQUENCES else "xla"


def padded_tokens(tokens: int, kernels: str) -> int:
    """The token count the blocks run on. "pallas": a power of two (`dit_kernels.padded_length`). "reduce": a
    multiple of 8, the row multiple cuBLAS takes bf16 matmuls in; on 17 tokens XLA pads each cuBLAS matmul's
    input (and residual) in a kernel of its own (bench/gpu_compile.py)."""
    if kernels == "pallas":
        return dit_kernels.padded_length(tokens)
    return -(-tokens // 8) * 8 if kernels == "reduce" else tokens


class DiT(nn.Module):
    """`impl.dit_kernels` (`layers.Implementation`): the blocks' attentions as XLA's batched matmuls ("xla"); as XLA's
    fused products and sums, with the tokens padded to a multiple of 8 ("reduce", `layers.reduced_attention`: a block
    is 13 kernels a DDIM step compiled for a GPU, not 22); or as Pallas kernels ("pallas", `dit_kernels`; inference
    only, no gradient; interpreted off the GPU); "auto": "pallas" on a GPU, elsewhere "reduce" for a few sequences
    and "xla" for many, each call by its batch (`resolved_kernels`); or "cudnn": XLA's blocks with cuDNN's attention,
    one kernel each on the unpadded tokens. The backbone's `impl.attention` does not apply: the DiT's short sequences
    keep XLA's, measured faster there (BENCHMARKS.md, Inference)."""

    config: DecoderConfig
    impl: Implementation = Implementation()

    @property
    def dtype(self) -> Dtype:
        return self.impl.dtype

    @property
    def kernels(self) -> str:
        """The kernels by name, before "auto" is resolved: cuDNN's attention runs in XLA's blocks."""
        return "xla" if self.impl.dit_kernels == "cudnn" else self.impl.dit_kernels

    @property
    def attention_impl(self) -> str:
        """The attention of XLA's blocks."""
        return "cudnn" if self.impl.dit_kernels == "cudnn" else "xla"

    def kernels_for(self, sequences: int) -> str:
        """The kernels a call on `sequences` rows compiles (`resolved_kernels`)."""
        return resolved_kernels(self.kernels, sequences, self.config.width // self.config.heads, self.dtype)

    def cross_keys_values(self, context: jax.Array) -> tuple:
        """Each block's cross-attention keys and values of the condition tokens (B, C, width), in the layout
        its attention takes: (keys, values), each (B, C, heads, head_dim), for XLA's; the fused (B, C', 2 x width)
        with C padded to C' for the Pallas kernel. They depend on the condition alone, so a sampler projects
        them once for all its DDIM steps (`cronus.sample_actions`) rather than leave that to XLA, which kept
        the bias add, split and padding inside the loop (bench/gpu_compile.py)."""
        c = self.config
        pallas = self.kernels_for(context.shape[0]) == "pallas"
        if pallas:
            context = dit_kernels.pad_tokens(context)
        kv = nn.Dense(2 * c.width, dtype=self.dtype, parent=None)
        params = self.variables["params"]
        fused = [kv.apply({"params": params[f"blocks_{i}"]["cross_attn"]["kv"]}, context.astype(self.dtype))
                 for i in range(c.depth)]
        return tuple(fused) if pallas else tuple(split_keys_values(f, c.heads) for f in fused)

    def timestep_table(self, steps: int) -> jax.Array:
        """(steps, width): the embedding of every timestep 0..steps-1. A sampler embeds them once and each DDIM
        step gathers its row (`step_embeddings`), where each step would run the sinusoid and the MLP again."""
        embedder = TimestepEmbedder(self.config.width, self.dtype, parent=None)
        return embedder.apply({"params": self.variables["params"]["timestep_embedder"]}, jnp.arange(steps))

    @nn.compact
    def __call__(self, noisy_actions: jax.Array, t: jax.Array, context: jax.Array,
                 keys_values: tuple[Any, ...] | None = None, step_embeddings: jax.Array | None = None
                 ) -> jax.Array:
        """noisy_actions (B, K, A), t (B,) int, context (B, C, width) -> predicted noise (B, K, A). With the
        context's `keys_values` (`cross_keys_values`) the blocks use those and run unscanned; with
        `step_embeddings` (B, width), t's rows of `timestep_table`, t is not embedded again."""
        c = self.config
        kernels = self.kernels_for(noisy_actions.shape[0])
        padded = kernels != "xla" and not self.is_initializing()
        if kernels == "pallas":
            dit_kernels.check_head_dim(c.width, c.heads)
        action_dense = SummedDense if kernels == "reduce" else nn.Dense
        actions = action_dense(c.width, dtype=self.dtype, kernel_init=dense_init, name="action_embedder")(
            noisy_actions.astype(self.dtype))
        if step_embeddings is None:
            step_embeddings = TimestepEmbedder(c.width, self.dtype, name="timestep_embedder")(t)
        step = step_embeddings.astype(self.dtype)
        x = jnp.concatenate([step[:, None], actions], axis=1)
        pos = self.param("pos_embed", nn.initializers.normal(c.width**-0.5), (x.shape[1], c.width))
        x = x + pos.astype(x.dtype)
        block = rematerialized(DiTBlock, self.impl.remat)
        blocks = [block(c, self.dtype, kernels if padded else self.attention_impl, self.impl.split_projection_rows,
                        name=f"blocks_{i}") for i in range(c.depth)]
        tokens = x.shape[1]
        if padded:
            # Padded once (padding rows are never attended to), cut at the output, where the slice joins the
            # sampler's next fusion instead of being a kernel of its own.
            keys_values = keys_values or self.cross_keys_values(context)
            x = jnp.pad(x, ((0, 0), (0, padded_tokens(tokens, kernels) - tokens), (0, 0)))
        if keys_values is not None:
            for block, block_keys_values in zip(blocks, keys_values, strict=True):
                x = block(x, None, block_keys_values, tokens, context.shape[1])
        else:
            x = run_layers(blocks, x, context.astype(self.dtype), scan=self.impl.scan_layers and not self.is_initializing())
        x = layer_norm(c.norm_eps, self.dtype, "final_norm", affine=False)(x)
        out = nn.Dense(c.action_dim, dtype=self.dtype, kernel_init=nn.initializers.zeros, name="final")(x)
        return out[:, 1:tokens].astype(jnp.float32)
