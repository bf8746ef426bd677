"""Named model sizes: `tiny` (CPU, seconds), `small` (one GPU, minutes), and the paper's two published variants.

Returned as plain dicts so that `configs/*.py` can wrap them in a ConfigDict and the command line can
override any field (`--config.model.llm.depth=4`). `CronusConfig.from_dict` validates them.
"""

from __future__ import annotations

import copy
from typing import Any

from cronus_jax.model.config import HALF_MEAN, HALF_STD, IMAGENET_MEAN, IMAGENET_STD, ConfigError

# SigLIP so400m/14 at 224 px and DINOv2 ViT-L/14 with 4 registers (the CronusVLA paper, appendix "Model Details").
_SIGLIP_SO400M = dict(width=1152, depth=27, heads=16, mlp_dim=4304, gelu_approximate=True,
                      attention_pool=True, pixel_mean=HALF_MEAN, pixel_std=HALF_STD)
_DINOV2_L_REG4 = dict(width=1024, depth=24, heads=16, mlp_dim=4096, class_token=True, num_registers=4,
                      layer_scale=1e-5, pixel_mean=IMAGENET_MEAN, pixel_std=IMAGENET_STD)

_PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(
        siglip=dict(width=32, depth=3, heads=2, mlp_dim=64, gelu_approximate=True, attention_pool=True,
                    pixel_mean=HALF_MEAN, pixel_std=HALF_STD),
        dino=dict(width=32, depth=3, heads=2, mlp_dim=64, class_token=True, num_registers=4,
                  layer_scale=1e-5, pixel_mean=IMAGENET_MEAN, pixel_std=IMAGENET_STD),
        projector="fused-gelu-mlp",
        # 259 byte-level ids (256 bytes + BOS/EOS/PAD) below the 256 action ids, rounded up to 528.
        llm=dict(vocab_size=528, width=64, depth=2, heads=4, kv_heads=2, mlp_dim=128, rope_theta=10_000.0,
                 norm_eps=1e-6, qkv_bias=True, tie_embeddings=True, family="qwen2"),
        decoder=dict(width=64, depth=2, heads=4, chunk_length=16, num_div_chunks=6),
        diffusion=dict(),
        num_past_frames=3,
    ),
    # Between tiny and the paper's 0.5B: the same parts and layout (two ViTs at 224 px, the fused projector, a
    # causal LM, the modulator, a cross-attention DiT), trained from scratch in minutes on one GPU. LayerScale
    # starts at 1, not DINOv2's 1e-5: from scratch, 1e-5 scales its blocks' gradients by 1e-5 too, and the
    # encoder stays a patch embedding for thousands of steps.
    "small": dict(
        siglip=dict(width=192, depth=6, heads=3, mlp_dim=768, gelu_approximate=True, attention_pool=True,
                    pixel_mean=HALF_MEAN, pixel_std=HALF_STD),
        dino=dict(width=192, depth=6, heads=3, mlp_dim=768, class_token=True, num_registers=4,
                  layer_scale=1.0, pixel_mean=IMAGENET_MEAN, pixel_std=IMAGENET_STD),
        projector="fused-gelu-mlp",
        llm=dict(vocab_size=528, width=384, depth=4, heads=6, kv_heads=2, mlp_dim=1024, rope_theta=10_000.0,
                 norm_eps=1e-6, qkv_bias=True, tie_embeddings=True, family="qwen2"),
        decoder=dict(width=256, depth=6, heads=4, chunk_length=16, num_div_chunks=6),
        diffusion=dict(),
        num_past_frames=3,
    ),
    "qwen05b": dict(
        siglip=_SIGLIP_SO400M,
        dino=_DINOV2_L_REG4,
        projector="fused-gelu-mlp",
        # The paper's 630M LLM count is Qwen2.5-0.5B's 494M plus a separate 136M output head, so this
        # variant keeps the head untied (importers copy the tied HF embedding into it).
        llm=dict(vocab_size=151_936, width=896, depth=24, heads=14, kv_heads=2, mlp_dim=4864,
                 rope_theta=1_000_000.0, norm_eps=1e-6, qkv_bias=True, tie_embeddings=False, family="qwen2"),
        decoder=dict(),
        diffusion=dict(),
        num_past_frames=3,
    ),
    "llama7b": dict(
        siglip=_SIGLIP_SO400M,
        dino=_DINOV2_L_REG4,
        projector="fused-gelu-mlp",
        llm=dict(vocab_size=32_000, width=4096, depth=32, heads=32, kv_heads=32, mlp_dim=11_008,
                 rope_theta=10_000.0, norm_eps=1e-5, qkv_bias=False, tie_embeddings=False, family="llama"),
        decoder=dict(),
        diffusion=dict(),
        num_past_frames=6,
    ),
}

VARIANTS = tuple(_PRESETS)


def model_preset(variant: str) -> dict[str, Any]:
    """A fresh, mutable copy of the named preset's model settings."""
    if variant not in _PRESETS:
        raise ConfigError(f"unknown config variant {variant!r}; expected one of {', '.join(VARIANTS)}.")
    return copy.deepcopy(_PRESETS[variant])
