"""How a policy's step compiles: XLA's GPU options, whether closed-over weights become prepared arguments, and
the backbone attention chosen for this process's device."""

from __future__ import annotations

import functools
from typing import Any, Sequence

import jax
import jax.numpy as jnp

from cronus_jax.inference.settings import DOTS, GEMMS, GRAPHS
from cronus_jax.model.config import ATTENTION_CHOICES, ConfigError
from cronus_jax.model.layers import resolve_attention


def gpu_compiler_options(gemms: str = "xla", graphs: str = "serial", dots: str = "separate") -> dict[str, Any]:
    """XLA options for how a step compiles on NVIDIA GPUs (other backends ignore them).
    `gemms`: the matmuls as "xla", its default (mostly Triton GEMMs, cuBLAS where autotuning picks it), or
    "cublaslt": every matmul a cuBLASLt call that takes its bias, GELU or residual add as epilogue. Compiled for
    an NVIDIA GPU, "cublaslt" makes a DiT block with the Pallas attention 11 kernels instead of 15, where XLA's
    Triton GEMMs split the small matmuls' contraction and add the epilogues as kernels of their own.
    `graphs`: how the kernels XLA captures as CUDA graphs are ordered. "serial", its default, makes each wait for
    the one before; "concurrent" orders them only by the buffers they share, so independent work (DINOv2's and
    SigLIP's layers) can run at once on a card that one small kernel leaves mostly idle. Buffer assignment then
    reuses fewer temporaries, so the step's scratch memory grows.
    `dots`: "separate" keeps matmuls that share an input apart; "merged" is XLA's default, whose dot merger joins
    them (the LLM's q, k and v projections; qwen05b's gate and up) by concatenating their weights. The weights
    are the step's arguments, so that concatenation copies them on every call: 3.0 GiB a llama7b step, read and
    written again, beside the 14 GiB it reads once (bench/gpu_compile.py)."""
    if gemms not in GEMMS:
        raise ConfigError(f"gemms={gemms!r}; expected one of {', '.join(GEMMS)}.")
    if graphs not in GRAPHS:
        raise ConfigError(f"graphs={graphs!r}; expected one of {', '.join(GRAPHS)}.")
    if dots not in DOTS:
        raise ConfigError(f"dots={dots!r}; expected one of {', '.join(DOTS)}.")
    options = {"xla_gpu_enable_triton_gemm": False, "xla_gpu_enable_cublaslt": True} if gemms == "cublaslt" else {}
    if graphs == "concurrent":
        options["xla_gpu_command_buffer_scheduling_mode"] = "CONCURRENT"
    if dots == "separate":
        options["xla_gpu_dot_merger_threshold_mb"] = 0
    return options


@functools.cache
def constants_are_hoisted() -> bool:
    """Whether this process's JAX hands an array that a jitted function closes over to the program as an argument
    prepared once, rather than embedding its values in the program, so that a step may close over its weights.
    It does where JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=1 was set when JAX was imported (JAX reads it then; JAX's
    announced default, docs.jax.dev internals/constants); `python -m cronus_jax.inference.server` and the benches set it."""
    probe = jnp.arange(16, dtype=jnp.float32)
    return "jax.const" in jax.jit(lambda x: x + probe).lower(jnp.float32(0)).as_text()


def check_cudnn_here(flag: str, value: str, instead: str) -> None:
    """`flag=value` where "cudnn" is named on a process without a GPU: a clear error, where compiling would fail
    with a lowering error that names neither."""
    if value == "cudnn" and jax.default_backend() != "gpu":
        raise ConfigError(f"{flag}='cudnn' needs an NVIDIA GPU (cuDNN); this process runs on "
                          f"{jax.default_backend()}, so use {instead}.")


def policy_attention(attention: str, dtype: Any, head_dims: Sequence[int]) -> str:
    """The implementation a policy's backbone attention (one of ATTENTION_CHOICES) runs as on this process's
    default device. cuDNN's, named, only where that is a GPU (`check_cudnn_here`)."""
    if attention not in ATTENTION_CHOICES:
        raise ConfigError(f"attention={attention!r}; expected one of {', '.join(ATTENTION_CHOICES)}.")
    check_cudnn_here("attention", attention, "attention='xla' or 'auto'")
    return resolve_attention(attention, jax.devices()[0], dtype, head_dims)
