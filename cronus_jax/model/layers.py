"""Building blocks shared by the ViTs, the LLM and the DiT."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from cronus_jax.model import dit_kernels
from cronus_jax.model.config import ATTENTION_CHOICES, ATTENTION_IMPLEMENTATIONS, DIT_KERNELS

Dtype = Any
dense_init = nn.initializers.truncated_normal(stddev=0.02)




def resolve_attention(choice: str, device: jax.Device, dtype: Any, head_dims: Sequence[int] = ()) -> str:
    """The backbone attention `choice` ("auto" or one of ATTENTION_IMPLEMENTATIONS) names for a model computing
    in `dtype` on `device` with attention heads of `head_dims`. "auto" is cuDNN's fused kernel on an NVIDIA GPU in
    bf16/fp16 where every head dimension is one it takes on any card (a multiple of 8, at most 128), and XLA's
    elsewhere, where each was measured the faster, in training (cuDNN's keeps no probabilities for the backward
    pass, so twice the batch fits without remat) and at inference (BENCHMARKS.md, Training and Inference). A named
    implementation is returned as it is (the caller checks that it can run)."""
    if choice not in ATTENTION_CHOICES:
        raise ValueError(f"attention {choice!r}; expected one of {ATTENTION_CHOICES}.")
    if choice != "auto":
        return choice
    nvidia = device.platform == "gpu" and device.device_kind.upper().startswith("NVIDIA")
    half = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
    heads_fit = all(d % 8 == 0 and d <= 128 for d in head_dims)
    return "cudnn" if nvidia and half and heads_fit else "xla"

# What a rematerialised layer keeps for the backward pass: "nothing_saveable" (what `remat=True` means)
# recomputes the whole layer; "dots_with_no_batch_dims_saveable" keeps its weight matmuls' outputs and recomputes
# norms, activations and attention; "dots_and_fused_attention_saveable" also keeps cuDNN's fused attention's
# outputs (below); "dots_saveable" keeps every matmul's, the attention ones of XLA's attention too.
REMAT_POLICIES = ("nothing_saveable", "dots_with_no_batch_dims_saveable", "dots_and_fused_attention_saveable",
                  "dots_saveable")
# The primitive cuDNN's attention runs forward (jax.nn.dot_product_attention, implementation="cudnn").
FUSED_ATTENTION_FORWARD = "dot_product_attention_fwd_wrapper"


def dots_and_fused_attention_saveable(primitive: Any, *args: Any, **params: Any) -> bool:
    """A `jax.checkpoint` policy: keep the weight matmuls' outputs and cuDNN's fused attention forward's (its
    output and softmax statistics, which its backward kernel reads). Otherwise the backward pass reruns that
    forward kernel in every layer; keeping its output costs one activation per layer, for a faster step
    (BENCHMARKS.md, Training, "Measurements behind the settings"). With XLA's attention it is
    "dots_with_no_batch_dims_saveable"."""
    return (primitive.name == FUSED_ATTENTION_FORWARD
            or jax.checkpoint_policies.dots_with_no_batch_dims_saveable(primitive, *args, **params))


def remat_policy(remat: bool | str) -> Any:
    """The `jax.checkpoint` policy a `remat` setting (True or a name in REMAT_POLICIES) names; None keeps nothing."""
    if remat in (True, "nothing_saveable"):
        return None
    if remat == "dots_and_fused_attention_saveable":
        return dots_and_fused_attention_saveable
    return getattr(jax.checkpoint_policies, remat)


def check_remat(remat: bool | str) -> None:
    if not isinstance(remat, bool) and remat not in REMAT_POLICIES:
        raise ValueError(f"remat {remat!r}; expected True, False or one of {REMAT_POLICIES}.")


@dataclasses.dataclass(frozen=True)
class Implementation:
    """How the networks compute, never what: the parameters are the same under every choice and the results equal up
    to rounding. One value, handed from `CronusVLA` down every stack (backbone, ViTs, LLM, DiT).

    `dtype`: the computation's (parameters stay float32). `remat`: every ViT, LLM and DiT layer recomputed in the
    backward pass (True), or keeping what a policy of REMAT_POLICIES names. `attention`: the backbone's, "xla" or
    "cudnn" (cuDNN's fused kernel; NVIDIA GPUs, bf16). `scan_layers`: every layer stack as a `lax.scan` over its
    stacked parameters (`run_layers`). `dit_kernels`: how the DiT's attentions compile (`dit.DiT`; one of
    DIT_KERNELS). `inference_layout`: the parameters `cronus.inference_params` makes (the LLM's q/k/v and gate/up
    one matmul each, DINOv2's layer scales inside its weights). `split_projection_rows`: from this many rows (tokens x
    sequences) on, a self-attention's q, k and v come from one matmul each (`BlockwiseDense`), as separate arrays that
    cuDNN's attention takes without a copy; None, the default, never (the split step was measured slower:
    BENCHMARKS.md, Inference, "Measurements behind the defaults")."""

    dtype: Any = jnp.float32
    remat: bool | str = False
    attention: str = "xla"
    scan_layers: bool = False
    dit_kernels: str = "xla"
    inference_layout: bool = False
    split_projection_rows: int | None = None

    def check(self) -> "Implementation":
        if self.attention not in ATTENTION_IMPLEMENTATIONS:
            raise ValueError(f"attention {self.attention!r}; expected one of {ATTENTION_IMPLEMENTATIONS}.")
        if self.dit_kernels not in DIT_KERNELS:
            raise ValueError(f"dit_kernels {self.dit_kernels!r}; expected one of {DIT_KERNELS}.")
        check_remat(self.remat)
        if self.split_projection_rows is not None and self.split_projection_rows < 1:
            raise ValueError(f"split_projection_rows {self.split_projection_rows}; expected None or at least 1.")
        return self


def rematerialized(layer: type[nn.Module], remat: bool | str, static_argnums: tuple[int, ...] = ()
                   ) -> type[nn.Module]:
    """`layer`, or with `remat` (True, or a name in REMAT_POLICIES) the same layer recomputed in the backward
    pass instead of kept in memory. `static_argnums`: its call's arguments that are Python values, not arrays
    (1 is the first after the module)."""
    check_remat(remat)
    if remat is False:
        return layer
    return nn.remat(layer, policy=remat_policy(remat), static_argnums=static_argnums)


def layer_norm(eps: float, dtype: Dtype, name: str, affine: bool = True) -> nn.LayerNorm:
    """The model's LayerNorm. Its variance is the mean of squared deviations from the mean (two passes), not
    flax's default E[x^2] - E[x]^2: that form is one Triton normalization kernel on the GPU where flax's
    takes two (bench/gpu_compile.py: 98 fewer kernels in a qwen05b step's ViTs), and it is PyTorch's."""
    return nn.LayerNorm(eps, dtype=dtype, use_bias=affine, use_scale=affine, use_fast_variance=False, name=name)


def attention(q: jax.Array, k: jax.Array, v: jax.Array, *, mask: jax.Array | None = None,
              is_causal: bool = False, implementation: str = "xla", key_length: int | None = None) -> jax.Array:
    """Scaled dot-product attention on (B, T, heads, head_dim) arrays; K/V may have fewer heads (GQA).

    `implementation`: "xla" (any backend; the softmax runs in float32) or "cudnn" (NVIDIA GPUs only,
    bf16/fp16: cuDNN's fused flash-attention kernel). `jax.nn.dot_product_attention` itself defaults to
    XLA's, so the fused kernel is only used when asked for. `key_length`: the keys from it on are padding
    (given to both implementations as every sequence's length, not as a mask).
    """
    if implementation == "cudnn" and mask is not None:
        # cuDNN takes the mask as a bias spanning both sequence axes; a key-padding mask (B, 1, 1, S) was
        # refused ("Bias must have same seq length as QKV", jax 0.11.2).
        mask = jnp.broadcast_to(mask, mask.shape[:-2] + (q.shape[1], k.shape[1]))
    lengths = None
    if key_length is not None and key_length < k.shape[1]:
        lengths = jnp.full((k.shape[0],), key_length, jnp.int32)
    return jax.nn.dot_product_attention(q, k, v, mask=mask, is_causal=is_causal, key_value_seq_lengths=lengths,
                                        implementation=implementation)


def reduced_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, key_length: int | None = None) -> jax.Array:
    """`attention` of (B, T, heads, head_dim) arrays written as broadcast products and sums, in float32, rather
    than as batched matmuls; keys from `key_length` on are padding. For a few dozen tokens (the DiT's), compiled
    for an NVIDIA GPU, XLA fuses the whole attention (and the split-K sum and bias of the projection before it) into
    one Triton kernel that reads the heads where they lie; the matmul form is five or six kernels with the head
    transposes (bench/gpu_compile.py). The softmax runs over the last axis, which is what lets it fuse. Each
    product is fused into its sum, never stored, so it is for short sequences only: T x S x head_dim terms
    per head."""
    dtype = q.dtype
    q, k, v = (a.astype(jnp.float32).transpose(0, 2, 1, 3) for a in (q, k, v))  # (B, heads, T or S, head_dim)
    scores = jnp.sum(q[:, :, :, None] * k[:, :, None], axis=-1) * q.shape[-1] ** -0.5  # (B, heads, T, S)
    if key_length is not None and key_length < k.shape[2]:
        scores = jnp.where(jnp.arange(k.shape[2]) < key_length, scores, -jnp.inf)
    probs = jax.nn.softmax(scores, axis=-1)
    out = jnp.sum(probs[..., None] * v[:, :, None], axis=3)  # (B, heads, T, head_dim)
    return out.transpose(0, 2, 1, 3).astype(dtype)


def run_layers(layers: Sequence[nn.Module], x: jax.Array, *args: Any, scan: bool) -> jax.Array:
    """x through `layers` (submodules of one type and configuration) in order, each called once; or, with
    `scan`, as one `lax.scan` over their stacked parameters.

    Scanning puts one copy of the layer in the compiled program instead of one per layer. The parameter
    tree keeps its per-layer layout (importers and checkpoints are unchanged): the stacking, and the
    unstacking of gradients, happen inside the jitted function. On CPU that makes a forward's compile time
    flat in depth but not a training step's. The parameters must exist, so not while
    initialising. `args` are the same for every layer.
    """
    if not scan or not layers:
        for layer in layers:
            x = layer(x, *args)
        return x
    template = layers[0].clone(parent=None)  # unbound: applied to each layer's slice of `stacked`
    compute_dtype = getattr(template, "dtype", None)

    def stack(path, *leaves):
        # Matmul kernels are stacked in the compute dtype, to which each layer's Dense casts them anyway: the
        # backward pass keeps the stack, and in bf16 it takes half the memory.
        if compute_dtype is not None and getattr(path[-1], "key", None) == "kernel":
            leaves = [leaf.astype(compute_dtype) for leaf in leaves]
        return jnp.stack(leaves)

    stacked = jax.tree_util.tree_map_with_path(stack, *[layer.variables["params"] for layer in layers])

    def body(h: jax.Array, params: Any) -> tuple[jax.Array, None]:
        return template.apply({"params": params}, h, *args), None

    return jax.lax.scan(body, x, stacked)[0]


def gelu(x: jax.Array, *, approximate: bool) -> jax.Array:
    """GELU; the exact (erf) form computed in float32 as PyTorch computes it for bf16 inputs. `nn.gelu`'s
    exact form runs in the input's dtype and compiles for an NVIDIA GPU as two kernels where this is one."""
    if approximate:
        return nn.gelu(x, approximate=True)
    x32 = x.astype(jnp.float32)
    return (0.5 * x32 * (1.0 + jax.lax.erf(x32 * (1.0 / math.sqrt(2.0))))).astype(x.dtype)


class Mlp(nn.Module):
    """Linear -> GELU -> Linear, the MLP of every ViT and DiT block."""

    hidden: int
    approximate_gelu: bool
    dtype: Dtype = jnp.float32
    kernel_init: Any = dense_init

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        out = x.shape[-1]
        x = nn.Dense(self.hidden, dtype=self.dtype, kernel_init=self.kernel_init, name="fc1")(x)
        x = gelu(x, approximate=self.approximate_gelu)
        return nn.Dense(out, dtype=self.dtype, kernel_init=self.kernel_init, name="fc2")(x)


def split_keys_values(kv: jax.Array, heads: int) -> tuple[jax.Array, jax.Array]:
    """A fused key-value projection (B, C, 2 x width) -> keys and values, each (B, C, heads, head_dim)."""
    b, c, double_width = kv.shape
    return tuple(jnp.split(kv.reshape(b, c, 2 * heads, double_width // (2 * heads)), 2, axis=2))


class BlockwiseDense(nn.Dense):
    """`nn.Dense` (same parameters, same values) whose output comes as `blocks` equal column blocks, each from a
    matmul of its own."""

    blocks: int = 3

    @nn.compact
    def __call__(self, inputs: jax.Array) -> tuple[jax.Array, ...]:
        kernel = self.param("kernel", self.kernel_init, (inputs.shape[-1], self.features), self.param_dtype)
        bias = self.param("bias", self.bias_init, (self.features,), self.param_dtype)
        x, kernel, bias = nn.dtypes.promote_dtype(inputs, kernel, bias, dtype=self.dtype)
        return tuple(jnp.dot(x, k) + b for k, b in zip(jnp.split(kernel, self.blocks, axis=1),
                                                           jnp.split(bias, self.blocks), strict=True))


class MultiHeadAttention(nn.Module):
    """Fused-qkv self-attention (timm layout: `qkv`, `proj`), or cross-attention (`q`, `kv`, `proj`). From
    `split_rows` rows on (if set; `Implementation.split_projection_rows`), the self-attention's q, k and v come from
    one matmul each (`BlockwiseDense`).

    `attention_impl`: as `attention`'s; "reduce" (the DiT's `kernels="reduce"`): `reduced_attention`; or "pallas"
    (the DiT's `kernels="pallas"`): one Pallas kernel reading the heads from the fused projections
    (`dit_kernels.head_attention`; inference, power-of-two token counts).
    """

    heads: int
    dtype: Dtype = jnp.float32
    kernel_init: Any = dense_init
    attention_impl: str = "xla"
    split_rows: int | None = None

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array | None = None, keys_values: Any = None,
                 key_length: int | None = None) -> jax.Array:
        """Cross-attention when given `context` tokens, or their keys and values already projected by `kv` (a
        sampler's step-invariant condition, see `dit.DiT.cross_keys_values`): (keys, values), each (B, C, heads,
        head_dim), or for "pallas" the fused (B, C, 2 x width). `key_length`: for "reduce" and "pallas", the keys
        past it are padding (for "xla" and "cudnn" too)."""
        b, t, width = x.shape
        head_dim = width // self.heads

        def dense(features: int, name: str) -> nn.Dense:
            return nn.Dense(features, dtype=self.dtype, kernel_init=self.kernel_init, name=name)

        if self.attention_impl == "pallas":
            if context is None and keys_values is None:
                queries = keys_values = dense(3 * width, "qkv")(x)
                offsets = (0, self.heads, 2 * self.heads)
            else:
                queries, offsets = dense(width, "q")(x), (0, 0, self.heads)
                if keys_values is None:
                    key_length = context.shape[1]
                    keys_values = dit_kernels.pad_tokens(dense(2 * width, "kv")(context))
            out = dit_kernels.head_attention(queries, keys_values, heads=self.heads, head_dim=head_dim,
                                             head_offsets=offsets, key_length=key_length)
            return dense(width, "proj")(out)
        if context is None and keys_values is None:
            if self.split_rows is not None and b * t >= self.split_rows:
                blocks = BlockwiseDense(3 * width, dtype=self.dtype, kernel_init=self.kernel_init, name="qkv")(x)
                q, k, v = (block.reshape(b, t, self.heads, head_dim) for block in blocks)
            else:
                qkv = dense(3 * width, "qkv")(x)
                q, k, v = jnp.split(qkv.reshape(b, t, 3 * self.heads, head_dim), 3, axis=2)
        else:
            q = dense(width, "q")(x).reshape(b, t, self.heads, head_dim)
            if keys_values is None:
                keys_values = split_keys_values(dense(2 * width, "kv")(context), self.heads)
            k, v = keys_values
        if self.attention_impl == "reduce":
            out = reduced_attention(q, k, v, key_length=key_length)
        else:
            out = attention(q, k, v, implementation=self.attention_impl, key_length=key_length)
        out = out.reshape(b, t, width)
        return dense(width, "proj")(out)


class LayerScale(nn.Module):
    init_value: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        gamma = self.param("gamma", nn.initializers.constant(self.init_value), (x.shape[-1],))
        return x * gamma.astype(x.dtype)
