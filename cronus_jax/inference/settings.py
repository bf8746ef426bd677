"""How a policy acts (`InferenceSettings`) and how it compiles, and the one set of command-line flags that
`eval.py` and the policy server define them with."""

from __future__ import annotations

import dataclasses
from typing import Any

from absl import flags

from cronus_jax.model.config import ATTENTION_CHOICES, DIT_KERNELS, ConfigError, CronusConfig

EXECUTIONS = ("ensemble", "chunk")
GEMMS = ("xla", "cublaslt")  # how the step's matmuls compile on NVIDIA GPUs (`compile.gpu_compiler_options`)
GRAPHS = ("serial", "concurrent")
DOTS = ("separate", "merged")


@dataclasses.dataclass(frozen=True)
class InferenceSettings:
    """How the policy acts; the defaults are the paper's SimplerEnv evaluation settings. Serving and the
    evaluation loop take the same settings."""

    sample_steps: int = 10
    guidance_scale: float = 1.5
    release_guidance: bool = False  # guide only the first action_dim chunk steps, as the release does
    execution: str = "ensemble"  # "ensemble" (SimplerEnv) or "chunk" (LIBERO: execute chunk_steps, then replan)
    horizon: int | None = None  # ensemble horizon; None: the robot's (7 WidowX, 2 Google robot; 7 when serving)
    alpha: float = 0.1
    chunk_steps: int = 8
    crop_area: float = 1.0  # centre crop keeping this fraction of the frame (LIBERO evaluation: 0.9)
    clip_denoised: bool = False  # clip each DDIM step's predicted clean chunk to [-1, 1] (the release does not)

    def check(self, chunk_length: int) -> "InferenceSettings":
        if self.execution not in EXECUTIONS:
            raise ConfigError(f"execution={self.execution!r}; expected one of {EXECUTIONS}.")
        if self.sample_steps < 1:
            raise ConfigError(f"sample_steps={self.sample_steps} must be >= 1.")
        if self.horizon is not None and self.horizon < 1:
            raise ConfigError(f"horizon={self.horizon} must be >= 1.")
        if not 1 <= self.chunk_steps <= chunk_length:
            raise ConfigError(f"chunk_steps={self.chunk_steps} must be in [1, {chunk_length}] (the model's chunk).")
        if not 0.0 < self.crop_area <= 1.0:
            raise ConfigError(f"crop_area={self.crop_area} must be in (0, 1] (the fraction of the frame kept).")
        return self

    def sample_kwargs(self, config: CronusConfig) -> dict[str, Any]:
        from cronus_jax.model import cronus  # here: the flags are defined before JAX is imported

        return dict(sample_steps=self.sample_steps, guidance_scale=self.guidance_scale,
                    guided_steps=cronus.release_guided_steps(config) if self.release_guidance else None,
                    clip_denoised=self.clip_denoised)


@dataclasses.dataclass(frozen=True)
class PolicyOptions:
    """Everything a loaded policy takes beside its checkpoint: how it acts, the dataset whose statistics unnormalise
    its actions, and how its step compiles (`Policy`'s keyword arguments)."""

    settings: InferenceSettings = InferenceSettings()
    unnorm_key: str | None = None
    dit_kernels: str = "auto"
    attention: str = "auto"
    gemms: str = "cublaslt"
    graphs: str = "serial"

    def policy_kwargs(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


# The inference flags: (kind, name, default, help). Values are checked where the policy is built (`Policy`,
# `InferenceSettings.check`), so that a bad one gets the same one-sentence error from every entry point.
INFERENCE_FLAGS = (
    ("integer", "sample_steps", 10, "DDIM steps"),
    ("float", "guidance_scale", 1.5, "classifier-free guidance scale"),
    ("bool", "release_guidance", False, "guide only the first action_dim chunk steps, as the official release"),
    ("bool", "clip_denoised", False, "clip each DDIM step's predicted clean chunk to [-1, 1] (the release does not)"),
    ("string", "execution", "ensemble", "'ensemble' (the adaptive ensemble, SimplerEnv) or 'chunk' (execute "
                                        "--chunk_steps actions of each chunk, then replan: LIBERO)"),
    ("integer", "horizon", 0, "ensemble horizon (0: the robot's: 7 for WidowX, 2 for the Google robot; 7 serving)"),
    ("integer", "chunk_steps", 8, "actions executed per chunk with --execution=chunk"),
    ("float", "crop_area", 1.0, "centre-crop each frame to this fraction of its area first (LIBERO-style: 0.9)"),
    ("string", "unnorm_key", None, "the dataset whose statistics unnormalise the actions; needed where the "
                                   "checkpoint holds several"),
    ("string", "dit_kernels", "auto", f"how the DiT's attentions compile, one of {', '.join(DIT_KERNELS)}: XLA's "
                                      "matmuls, XLA's fused products and sums, Pallas kernels (NVIDIA GPUs), auto "
                                      "(Pallas on a GPU; elsewhere the sums up to 8 rows, the matmuls past it), or "
                                      "cuDNN's kernel (NVIDIA GPUs)"),
    ("string", "attention", "auto", f"the backbone's attention, one of {', '.join(ATTENTION_CHOICES)}: auto is "
                                    "cuDNN's on an NVIDIA GPU in bf16, else XLA's"),
    ("string", "gemms", "cublaslt", f"one of {', '.join(GEMMS)}: the matmuls as XLA's Triton GEMMs or cuBLASLt calls "
                                    "with their epilogues (NVIDIA GPUs; no effect elsewhere)"),
    ("string", "graphs", "serial", f"one of {', '.join(GRAPHS)}: CUDA-graph kernels one after another, or ordered "
                                   "only by the buffers they share (NVIDIA GPUs)"),
)
INFERENCE_FLAG_NAMES = tuple(name for _, name, _, _ in INFERENCE_FLAGS)


def define_flags(flag_values: flags.FlagValues) -> None:
    """Define the inference flags on `flag_values` (absl's global FLAGS for eval.py, the server's own)."""
    for kind, name, default, help_text in INFERENCE_FLAGS:
        getattr(flags, f"DEFINE_{kind}")(name, default, help_text, flag_values=flag_values)


def from_flags(flag_values: flags.FlagValues) -> PolicyOptions:
    """The parsed inference flags -> PolicyOptions (the settings unchecked: `Policy` checks them)."""
    v = {name: flag_values[name].value for name in INFERENCE_FLAG_NAMES}
    settings = InferenceSettings(
        sample_steps=v["sample_steps"], guidance_scale=v["guidance_scale"], release_guidance=v["release_guidance"],
        execution=v["execution"], horizon=v["horizon"] or None, chunk_steps=v["chunk_steps"],
        crop_area=v["crop_area"], clip_denoised=v["clip_denoised"])
    return PolicyOptions(settings, v["unnorm_key"], v["dit_kernels"], v["attention"], v["gemms"], v["graphs"])
