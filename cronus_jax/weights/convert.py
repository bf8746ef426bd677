"""Convert published weights into a cronus_jax weights directory (orbax checkpoint + config.json).

    python -m cronus_jax.weights.convert --from official:PATH.pt --out DIR   # a whole CronusVLA
    python -m cronus_jax.weights.convert --from hf:DIR --out DIR             # Llama-2 / Qwen2(.5) LLM
    python -m cronus_jax.weights.convert --from timm:FILE --out DIR          # SigLIP / DINOv2-reg ViT

What shapes cannot tell (attention heads, RoPE theta, ...) defaults to the published models' values and
can be set with `--set llm.heads=14` (repeatable; values are JSON).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from typing import Any

import jax
import numpy as np

from cronus_jax.model.config import ConfigError, LLMConfig, ViTConfig
from cronus_jax.weights import files, hf_llm, official, store, timm_vit

DTYPES = ("keep", "float32", "bfloat16")


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """["llm.heads=14", "num_past_frames=3"] -> {"llm": {"heads": 14}, "num_past_frames": 3}."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}; expected KEY=VALUE such as llm.heads=14.")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = out
        *parents, leaf = key.split(".")
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return out


def cast(params: Any, dtype: str) -> Any:
    if dtype == "keep":
        return params
    import ml_dtypes

    target = np.float32 if dtype == "float32" else ml_dtypes.bfloat16
    return jax.tree_util.tree_map(lambda x: np.asarray(x).astype(target), params)


def convert(source: str, overrides: dict[str, Any], *, use_ema: bool = False, style: str | None = None
            ) -> tuple[str, dict[str, Any], Any]:
    """`KIND:PATH` -> (kind, model config dict, params)."""
    scheme, sep, path = source.partition(":")
    if not sep or scheme not in ("official", "hf", "timm"):
        raise ValueError(f"--from {source!r}; expected official:PATH.pt, hf:DIR or timm:FILE.")
    if scheme == "official":
        parts = official.read_checkpoint(path)
        config = official.infer_config(parts, overrides)
        return "cronus", config.to_dict(), official.params_from_official(parts, config, use_ema=use_ema)
    if scheme == "hf":
        hf_config, state = files.read_hf_dir(path)
        fields = {**hf_llm.llm_config_from_hf(hf_config), **overrides}
        config = LLMConfig(**fields)
        config.validate("llm")
        return "llm", dataclasses.asdict(config), hf_llm.llm_params_from_hf(state, config)
    state = files.read_state_dict(path)
    style = style or ("dinov2" if "reg_token" in state or "cls_token" in state else "siglip")
    inferred = timm_vit.vit_config_from_timm(state, style=style, heads=overrides.get("heads", 16),
                                             image_size=overrides.get("image_size"))
    config = ViTConfig(**{**inferred, **overrides})
    config.validate("vit")
    # a checkpoint made at another resolution (published DINOv2: 518 px) gets its position grid resized
    params = timm_vit.vit_params_from_timm(state, config, resize_pos_embed="image_size" in overrides)
    return "vit", dataclasses.asdict(config), params


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cronus_jax.weights.convert", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--from", dest="source", required=True, help="official:PATH.pt | hf:DIR | timm:FILE")
    parser.add_argument("--out", required=True, help="output directory (must not exist or be empty)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--dtype", choices=DTYPES, default="keep", help="parameter dtype to store")
    parser.add_argument("--ema", action="store_true", help="official: take the decoder from ema_diffusion")
    parser.add_argument("--style", choices=("siglip", "dinov2"), help="timm: the ViT family (else inferred)")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        store.check_output_dir(args.out, args.force)
        kind, model, params = convert(args.source, parse_overrides(args.overrides), use_ema=args.ema,
                                      style=args.style)
        params = cast(params, args.dtype)
        out = store.save_converted(args.out, kind, model, params, args.source, force=args.force)
    except (ValueError, FileNotFoundError, FileExistsError, ImportError, ConfigError, TypeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    count = sum(math.prod(np.shape(x)) for x in jax.tree_util.tree_leaves(params))
    print(json.dumps({"kind": kind, "out": str(out), "parameters": count,
                      "seconds": round(time.perf_counter() - start, 2)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
