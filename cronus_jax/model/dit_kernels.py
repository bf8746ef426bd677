"""The DiT's attention as one Pallas (Triton) kernel per attention, for inference on NVIDIA GPUs.

Why: at batch 1 a control step is bound by the number of kernels, not by bytes or FLOPs (BENCHMARKS.md,
Inference: a few microseconds per DiT kernel, run 10 times per step by DDIM). XLA compiles each of a DiT block's two
attentions to five or six kernels: the head split and transposes around the two batched matmuls and the
softmax (bench/gpu_compile.py). Here each is one kernel that reads its heads straight from the fused
projections (self-attention from qkv (S, T, 3W), cross-attention from q (S, T, W) and the condition's fused
keys and values (S, C, 2W)) and writes (S, T, W), the layout the output projection takes. One program per
(sample, head): its q, k and v tiles are a few KiB, so 2 x 12 programs at batch 1 finish together. The
projections, LayerNorms and MLP stay XLA's (cuBLAS or Triton GEMMs with their epilogues).

An earlier version fused whole blocks into six kernels (LayerNorm + matmul, attention + projection +
residual, ...). Those were measured slower than the XLA blocks: each program read a 16-column strip of the
weights and each attention program recomputed every head. The kernels here do no matmul with the weights at all.

Layout: the token axes are powers of two, at least 16 (Triton's rule for matmul sides): the DiT pads its
17 tokens to 32 once and the condition's keys and values once per sampling (`padded_length`); keys past
`key_length` are padding, never attended to. Off the GPU the kernel runs in Pallas's interpreter, which is
how the tests compare it with XLA's attention.
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pallas_triton


def padded_length(n: int) -> int:
    """Tokens as the kernel takes them: a power of two, at least 16 (Triton's smallest matmul side)."""
    return max(16, 1 << max(n - 1, 0).bit_length())


def pad_tokens(x: jax.Array) -> jax.Array:
    """(B, N, ...) -> (B, padded_length(N), ...), zeros after the N tokens."""
    pad = [(0, 0)] * x.ndim
    pad[1] = (0, padded_length(x.shape[1]) - x.shape[1])
    return jnp.pad(x, pad)


_lowering_for_gpu = False


@contextlib.contextmanager
def lowering_for_gpu():
    """Within it, kernels left to choose (`interpret=None`) lower for Triton although JAX's default backend is
    not a GPU: for tracing a program that is compiled for a GPU this machine lacks (bench/gpu_compile.py)."""
    global _lowering_for_gpu
    previous, _lowering_for_gpu = _lowering_for_gpu, True
    try:
        yield
    finally:
        _lowering_for_gpu = previous


def lowers_to_triton() -> bool:
    """Whether kernels left to choose compile for Triton here: on a GPU, or within `lowering_for_gpu`."""
    return jax.default_backend() == "gpu" or _lowering_for_gpu


def _mode(interpret: bool | None) -> dict[str, Any]:
    """pallas_call's execution arguments: Triton on the GPU, Pallas's interpreter elsewhere, unless forced."""
    if interpret is None:
        interpret = not lowers_to_triton()
    if interpret:
        return {"interpret": True}
    return {"compiler_params": pallas_triton.CompilerParams(num_warps=4, num_stages=1)}


def takes_head_dim(head_dim: int) -> bool:
    """Whether the kernel can take heads of this size (Triton's power-of-two and >= 16 rules)."""
    return head_dim >= 16 and not head_dim & (head_dim - 1)


def check_head_dim(width: int, heads: int) -> None:
    """Raise if the kernel cannot take heads of this size (`takes_head_dim`)."""
    head_dim = width // heads
    if not takes_head_dim(head_dim):
        raise ValueError(f"dit_kernels='pallas' cannot run this DiT: head_dim {head_dim} (width {width} / heads "
                         f"{heads}) must be a power of two >= 16.")


def _head_attention_kernel(q_ref, k_ref, v_ref, o_ref, *, key_length: int, scale: float):
    # Rounding as XLA's attention (`layers.attention`): logits and softmax in float32, the probabilities cast
    # to the values' dtype, the weighted sum accumulated in float32 and cast back.
    logits = jnp.dot(q_ref[...], k_ref[...].T, preferred_element_type=jnp.float32) * scale
    valid = jax.lax.broadcasted_iota(jnp.int32, logits.shape, 1) < key_length
    logits = jnp.where(valid, logits, -jnp.inf)
    probs = jnp.exp(logits - jnp.max(logits, axis=1, keepdims=True))
    probs = probs / jnp.sum(probs, axis=1, keepdims=True)
    v = v_ref[...]
    o_ref[...] = jnp.dot(probs.astype(v.dtype), v, preferred_element_type=jnp.float32).astype(o_ref.dtype)


def head_attention(queries: jax.Array, keys_values: jax.Array, *, heads: int, head_dim: int,
                   head_offsets: tuple[int, int, int], key_length: int | None = None,
                   interpret: bool | None = None) -> jax.Array:
    """Softmax attention of every head, -> (S, T, heads x head_dim) in the queries' dtype.

    `queries` (S, T, *) holds head h's query at columns (head_offsets[0] + h) x head_dim; `keys_values`
    (S, L, *) its key and value at head_offsets[1] + h and head_offsets[2] + h, in head_dim units (for
    self-attention both are the fused qkv: offsets (0, heads, 2 x heads)). T and L must be padded
    (`padded_length`); keys at or past `key_length` (default L) are padding.

    The projections' biases stay XLA's: taken into the kernel they saved no kernel, because without
    autotuning XLA splits these small matmuls' contraction and the reduction that joins the parts adds the
    bias anyway (bench/gpu_compile.py).
    """
    s, t, _ = queries.shape
    keys = keys_values.shape[1]
    for name, n in (("queries", t), ("keys", keys)):
        if n != padded_length(n):
            raise ValueError(f"head_attention: {n} {name}; expected a power of two >= 16 (pad with `pad_tokens`).")
    q_offset, k_offset, v_offset = head_offsets

    def head_tile(rows: int, offset: int) -> pl.BlockSpec:
        return pl.BlockSpec((None, rows, head_dim), lambda i, h: (i, 0, offset + h))

    body = functools.partial(_head_attention_kernel, key_length=keys if key_length is None else key_length,
                             scale=head_dim ** -0.5)
    return pl.pallas_call(
        body, out_shape=jax.ShapeDtypeStruct((s, t, heads * head_dim), queries.dtype), grid=(s, heads),
        in_specs=[head_tile(t, q_offset), head_tile(keys, k_offset), head_tile(keys, v_offset)],
        out_specs=head_tile(t, 0), name="dit_attention", **_mode(interpret),
    )(queries, keys_values, keys_values)
