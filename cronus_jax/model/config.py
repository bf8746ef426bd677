"""Typed, frozen model configuration, built from the plain dicts that `configs/*.py` hold.

The ml_collections configs stay plain so the command line can override any field; the model only ever
sees these validated dataclasses, so a typo or a bad value fails here, before anything is compiled.
"""

from __future__ import annotations

import dataclasses
import math
from numbers import Integral, Real
from typing import Any, Mapping

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HALF_MEAN = (0.5, 0.5, 0.5)
HALF_STD = (0.5, 0.5, 0.5)

PROJECTOR_KINDS = ("linear", "gelu-mlp", "fused-gelu-mlp")
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
# How the DiT's attentions compile: XLA's batched matmuls, XLA's fused products and sums, Pallas kernels, "auto" (the
# Pallas kernels on a GPU, elsewhere by batch size the faster of the first two: `dit.resolved_kernels`), or cuDNN's
# fused attention (NVIDIA GPUs).
DIT_KERNELS = ("xla", "reduce", "pallas", "auto", "cudnn")
ATTENTION_IMPLEMENTATIONS = ("xla", "cudnn")  # the backbone's attention (`layers.attention`)
# What a config or flag may name: an implementation, or "auto" for `layers.resolve_attention`'s choice.
ATTENTION_CHOICES = ("auto",) + ATTENTION_IMPLEMENTATIONS


class ConfigError(ValueError):
    """A configuration value a user wrote is wrong; the message names it and what was expected."""


@dataclasses.dataclass(frozen=True)
class Domain:
    """The values a numeric config field may take: integers, or finite numbers (never NaN or Inf), between `low`
    and `high` (each bound included unless marked open); with `none_means` set, also None (the text says what None
    does); with `count` set, a sequence of that many such values."""

    integer: bool = False
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    none_means: str = ""
    count: int | None = None

    def holds(self, value: Any) -> bool:
        if value is None:
            return bool(self.none_means)
        if self.count is not None:
            return (isinstance(value, (tuple, list)) and len(value) == self.count
                    and all(self._holds_one(v) for v in value))
        return self._holds_one(value)

    def _holds_one(self, value: Any) -> bool:
        if isinstance(value, bool) or not isinstance(value, Integral if self.integer else Real):
            return False  # True is an int to Python, never a count or a rate to a config
        if not math.isfinite(value):
            return False
        above = self.low is None or (value > self.low if self.low_open else value >= self.low)
        below = self.high is None or (value < self.high if self.high_open else value <= self.high)
        return above and below

    def describe(self) -> str:
        """E.g. '> 0 (a finite number)', 'in [0, 1) (a finite number)', '>= 1 (an integer, or None: ...)'."""
        if self.low is not None and self.high is not None:
            bounds = (f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}"
                      f"{')' if self.high_open else ']'}")
        elif self.low is not None:
            bounds = f"{'>' if self.low_open else '>='} {self.low:g}"
        elif self.high is not None:
            bounds = f"{'<' if self.high_open else '<='} {self.high:g}"
        else:
            bounds = ""
        kind = "an integer" if self.integer else "a finite number"
        if self.count is not None:
            kinds = "integers" if self.integer else "finite numbers"
            return f"{self.count} {kinds}" + (f", each {bounds}" if bounds else "")
        kind += f", or None: {self.none_means}" if self.none_means else ""
        return f"{bounds} ({kind})" if bounds else kind


POSITIVE_INT = Domain(integer=True, low=1)
NON_NEGATIVE_INT = Domain(integer=True, low=0)
POSITIVE = Domain(low=0, low_open=True)
NON_NEGATIVE = Domain(low=0)
PROBABILITY = Domain(low=0, high=1)


def check_domain(name: str, value: Any, domain: Domain) -> None:
    """Raise a one-sentence ConfigError naming the field `name` (its dotted path) unless `domain` holds `value`."""
    if not domain.holds(value):
        raise ConfigError(f"{name}={value!r} must be {domain.describe()}.")


def check_fields(prefix: str, settings: Any, domains: Mapping[str, Domain]) -> None:
    """`check_domain` for each named field of `settings` (a dataclass or a ConfigDict), named `prefix.field`."""
    for key, domain in domains.items():
        check_domain(f"{prefix}.{key}" if prefix else key, getattr(settings, key), domain)


# The domain of every numeric field of the model's settings (the checks across fields are in each `validate`).
VIT_DOMAINS = {
    "width": POSITIVE_INT, "depth": POSITIVE_INT, "heads": POSITIVE_INT, "mlp_dim": POSITIVE_INT,
    "patch_size": POSITIVE_INT, "image_size": POSITIVE_INT, "num_registers": NON_NEGATIVE_INT,
    "layer_scale": Domain(low=0, low_open=True, none_means="no LayerScale"), "norm_eps": POSITIVE,
    "pixel_mean": Domain(count=3), "pixel_std": Domain(low=0, low_open=True, count=3),
    "feature_block": Domain(integer=True),
}
LLM_DOMAINS = {
    "vocab_size": POSITIVE_INT, "width": POSITIVE_INT, "depth": POSITIVE_INT, "heads": POSITIVE_INT,
    "kv_heads": POSITIVE_INT, "mlp_dim": POSITIVE_INT, "rope_theta": POSITIVE, "norm_eps": POSITIVE,
}
DECODER_DOMAINS = {
    "width": POSITIVE_INT, "depth": POSITIVE_INT, "heads": POSITIVE_INT, "mlp_ratio": POSITIVE,
    "action_dim": POSITIVE_INT, "chunk_length": POSITIVE_INT,
    "num_div_chunks": Domain(integer=True, low=1, none_means="one chunk per past frame"), "norm_eps": POSITIVE,
}
DIFFUSION_DOMAINS = {
    "train_steps": POSITIVE_INT, "repeated_steps": POSITIVE_INT, "sample_steps": POSITIVE_INT,
    "guidance_scale": NON_NEGATIVE,  # 0: the unconditional prediction, 1: the conditional one, above: guided
    "cfg_dropout": Domain(low=0, high=1, high_open=True), "ddim_eta": PROBABILITY,
}
CRONUS_DOMAINS = {
    "num_past_frames": NON_NEGATIVE_INT, "action_bins": POSITIVE_INT,
    "action_vocab_end": Domain(integer=True, low=1, none_means="the LLM's vocabulary size"),
}


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    width: int
    depth: int
    heads: int
    mlp_dim: int
    patch_size: int = 14
    image_size: int = 224
    class_token: bool = False
    num_registers: int = 0
    layer_scale: float | None = None  # initial LayerScale value; None disables LayerScale
    gelu_approximate: bool = False  # True: tanh-GELU (SigLIP); False: exact erf GELU (DINOv2)
    attention_pool: bool = False  # SigLIP's MAP head; kept so published weights round-trip
    norm_eps: float = 1e-6
    pixel_mean: tuple[float, float, float] = IMAGENET_MEAN
    pixel_std: tuple[float, float, float] = IMAGENET_STD
    feature_block: int = -2  # which block's output is the feature: -2 = the second-to-last

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_prefix_tokens(self) -> int:
        return int(self.class_token) + self.num_registers

    def validate(self, name: str) -> None:
        check_fields(name, self, VIT_DOMAINS)
        if self.width % self.heads:
            raise ConfigError(f"{name}.width={self.width} must be divisible by {name}.heads={self.heads}.")
        if self.image_size % self.patch_size:
            raise ConfigError(f"{name}.image_size={self.image_size} must be a multiple of "
                              f"{name}.patch_size={self.patch_size}.")
        if not -self.depth <= self.feature_block < self.depth:
            raise ConfigError(f"{name}.feature_block={self.feature_block} must index one of the "
                              f"{self.depth} blocks.")


@dataclasses.dataclass(frozen=True)
class LLMConfig:
    vocab_size: int
    width: int
    depth: int
    heads: int
    kv_heads: int
    mlp_dim: int
    rope_theta: float = 10_000.0
    norm_eps: float = 1e-5
    qkv_bias: bool = False
    tie_embeddings: bool = False
    family: str = "llama"  # "llama" or "qwen2": only the prompt format and importers look at it

    @property
    def head_dim(self) -> int:
        return self.width // self.heads

    def validate(self, name: str) -> None:
        check_fields(name, self, LLM_DOMAINS)
        if self.width % self.heads:
            raise ConfigError(f"{name}.width={self.width} must be divisible by {name}.heads={self.heads}.")
        if self.heads % self.kv_heads:
            raise ConfigError(f"{name}.heads={self.heads} must be a multiple of {name}.kv_heads={self.kv_heads} "
                              "(grouped-query attention).")
        if self.head_dim % 2:
            raise ConfigError(f"{name}: RoPE needs an even head dimension, got {self.head_dim}.")
        if self.family not in ("llama", "qwen2"):
            raise ConfigError(f"{name}.family={self.family!r}; expected 'llama' or 'qwen2'.")


DIT_SIZES = {  # width, depth, heads, as the release defines DiT-S/B/L
    "S": (384, 6, 4),
    "B": (768, 12, 12),
    "L": (1024, 24, 16),
}


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    size: str = "B"  # DiT-S/B/L; any of width/depth/heads given explicitly overrides the size's value
    width: int | None = None
    depth: int | None = None
    heads: int | None = None
    mlp_ratio: float = 4.0
    action_dim: int = 7
    chunk_length: int = 16  # K future actions predicted per step
    num_div_chunks: int | None = 6  # DIV splits the current feature into this many tokens; None = M - 1
    norm_eps: float = 1e-6

    def __post_init__(self):
        if self.size not in DIT_SIZES:
            raise ConfigError(f"model.decoder.size={self.size!r}; expected one of {sorted(DIT_SIZES)}.")
        for key, value in zip(("width", "depth", "heads"), DIT_SIZES[self.size]):
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)

    def validate(self, name: str) -> None:
        check_fields(name, self, DECODER_DOMAINS)
        if self.width % self.heads:
            raise ConfigError(f"{name}.width={self.width} must be divisible by {name}.heads={self.heads}.")


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    train_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    repeated_steps: int = 4  # independent (noise, timestep) draws per sample in one training step
    sample_steps: int = 10  # DDIM steps after respacing
    guidance_scale: float = 1.5
    cfg_dropout: float = 0.1  # probability a sample's whole condition becomes the learned uncondition
    ddim_eta: float = 0.0

    def validate(self, name: str) -> None:
        check_fields(name, self, DIFFUSION_DOMAINS)
        if self.beta_schedule not in BETA_SCHEDULES:
            raise ConfigError(f"{name}.beta_schedule={self.beta_schedule!r}; expected one of {BETA_SCHEDULES}.")
        if self.sample_steps > self.train_steps:
            raise ConfigError(f"{name}.sample_steps={self.sample_steps} exceeds "
                              f"{name}.train_steps={self.train_steps}.")


@dataclasses.dataclass(frozen=True)
class CronusConfig:
    siglip: ViTConfig
    dino: ViTConfig
    llm: LLMConfig
    decoder: DecoderConfig = DecoderConfig()
    diffusion: DiffusionConfig = DiffusionConfig()
    projector: str = "fused-gelu-mlp"
    num_past_frames: int = 3  # M - 1
    action_bins: int = 256
    action_vocab_end: int | None = None  # action ids end here (the tokenizer's vocab size); None = llm vocab

    @property
    def num_frames(self) -> int:
        return self.num_past_frames + 1

    @property
    def vision_width(self) -> int:
        return self.siglip.width + self.dino.width

    @property
    def num_div_chunks(self) -> int:
        n = self.decoder.num_div_chunks
        return max(self.num_past_frames, 1) if n is None else n

    @property
    def num_condition_tokens(self) -> int:
        return self.num_past_frames + self.num_div_chunks

    @property
    def backbone_head_dims(self) -> tuple[int, ...]:
        """The head dimensions of SigLIP's, DINOv2's and the LLM's attentions (cuDNN's fused kernel limits them)."""
        return self.siglip.width // self.siglip.heads, self.dino.width // self.dino.heads, self.llm.head_dim

    @property
    def action_token_end(self) -> int:
        return self.llm.vocab_size if self.action_vocab_end is None else self.action_vocab_end

    def validate(self) -> "CronusConfig":
        self.siglip.validate("model.siglip")
        self.dino.validate("model.dino")
        self.llm.validate("model.llm")
        self.decoder.validate("model.decoder")
        self.diffusion.validate("model.diffusion")
        if self.siglip.num_patches != self.dino.num_patches:
            raise ConfigError("model.siglip and model.dino must produce the same number of patches, got "
                              f"{self.siglip.num_patches} and {self.dino.num_patches}.")
        if self.siglip.image_size != self.dino.image_size:
            raise ConfigError("model.siglip.image_size and model.dino.image_size must match.")
        if self.projector not in PROJECTOR_KINDS:
            raise ConfigError(f"model.projector={self.projector!r}; expected one of {PROJECTOR_KINDS}.")
        check_fields("model", self, CRONUS_DOMAINS)
        if self.llm.width < self.num_div_chunks:
            raise ConfigError(f"model.llm.width={self.llm.width} is smaller than the "
                              f"{self.num_div_chunks} DIV chunks.")
        end = self.action_token_end
        if not self.action_bins <= end <= self.llm.vocab_size:
            raise ConfigError(f"model.action_vocab_end={end} must lie in [{self.action_bins}, "
                              f"{self.llm.vocab_size}] so the {self.action_bins} action ids are real vocabulary ids.")
        return self

    @property
    def image_size(self) -> int:
        return self.siglip.image_size

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CronusConfig":
        d = _plain(d)
        fields = {f.name for f in dataclasses.fields(cls)}
        _reject_unknown("model", d, fields)
        for key in ("siglip", "dino", "llm"):
            if key not in d:
                raise ConfigError(f"model.{key} is missing; expected a dict of its settings.")
        kwargs = dict(d)
        kwargs["siglip"] = _build(ViTConfig, d["siglip"], "model.siglip")
        kwargs["dino"] = _build(ViTConfig, d["dino"], "model.dino")
        kwargs["llm"] = _build(LLMConfig, d["llm"], "model.llm")
        kwargs["decoder"] = _build(DecoderConfig, d.get("decoder", {}), "model.decoder")
        kwargs["diffusion"] = _build(DiffusionConfig, d.get("diffusion", {}), "model.diffusion")
        return cls(**kwargs).validate()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _plain(d: Any) -> Any:
    """ConfigDict / FrozenConfigDict / Mapping -> nested plain dicts; tuples stay tuples."""
    if hasattr(d, "to_dict"):
        d = d.to_dict()
    if isinstance(d, Mapping):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, list):
        return tuple(d)
    return d


def _reject_unknown(name: str, d: Mapping[str, Any], fields: set[str]) -> None:
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ConfigError(f"{name} has unknown keys {unknown}; expected only {sorted(fields)}.")


def _build(cls, d: Any, name: str):
    if not isinstance(d, Mapping):
        raise ConfigError(f"{name} must be a dict of settings, got {type(d).__name__}.")
    _reject_unknown(name, d, {f.name for f in dataclasses.fields(cls)})
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
    except TypeError as e:  # a required field is missing
        raise ConfigError(f"{name}: {e}") from None

