"""Export a training run as an inference bundle: bf16 params, model config, dataset statistics, tokenizer.

    python -m cronus_jax.train.export --workdir runs/x --out bundle/

The bundle is a weights directory (`config.json` + orbax params) of kind "bundle", which
`cronus_jax.inference.Policy.load` and `python -m cronus_jax.inference.server` read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import ml_dtypes
import numpy as np

from cronus_jax.train import checkpoint
from cronus_jax.weights import store


def export(workdir: str | Path, out: str | Path, *, force: bool = False, dtype: str = "bfloat16") -> Path:
    store.check_output_dir(out, force)
    params, assets = checkpoint.restore_params(workdir)
    target = ml_dtypes.bfloat16 if dtype == "bfloat16" else np.float32
    params = jax.tree_util.tree_map(lambda x: np.asarray(x).astype(target), params)
    extra = {"statistics": assets.get("statistics", {}), "tokenizer": assets.get("tokenizer", {"kind": "bytes"}),
             "prompt_format": assets.get("prompt_format", "bytes")}
    return store.save_converted(out, "bundle", assets["model"], params, f"workdir:{Path(workdir).absolute()}",
                                force=force, extra=extra)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cronus_jax.train.export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    parser.add_argument("--force", action="store_true")
    args = parser.parse_args(argv)
    try:
        out = export(args.workdir, args.out, force=args.force, dtype=args.dtype)
    except (FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"bundle": str(out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
