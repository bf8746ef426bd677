"""The converted-weights directory: `config.json` plus an orbax checkpoint of the parameters.

    DIR/config.json   {"format": "cronus_jax.weights", "version": 1, "kind": "cronus" | "llm" | "vit",
                       "model": {...the config fields...}, "source": "official:/path.pt"}
    DIR/params/       orbax StandardCheckpointer tree

Written into a temporary sibling and renamed into place, so an interrupted conversion never leaves a
half-written DIR and never replaces an existing one.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import orbax.checkpoint as ocp

from cronus_jax.weights.files import read_json

FORMAT, VERSION = "cronus_jax.weights", 1
KINDS = ("cronus", "llm", "vit", "bundle")  # bundle: an exported inference bundle


def check_output_dir(out_dir: str | Path, force: bool) -> Path:
    """Refuse to replace a non-empty directory unless forced (checked before any slow work)."""
    out = Path(out_dir).absolute()
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
        raise FileExistsError(f"{out} already exists and is not empty; choose another --out or pass --force.")
    return out


def save_converted(out_dir: str | Path, kind: str, model: dict[str, Any], params: Any, source: str, *,
                   force: bool = False, extra: dict[str, Any] | None = None) -> Path:
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r}; expected one of {KINDS}.")
    out = check_output_dir(out_dir, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        checkpointer = ocp.StandardCheckpointer()
        checkpointer.save(staging / "params", params)
        checkpointer.wait_until_finished()  # the save is asynchronous: finish before the rename
        meta = {"format": FORMAT, "version": VERSION, "kind": kind, "model": model, "source": source,
                **(extra or {})}
        (staging / "config.json").write_text(json.dumps(meta, indent=1))
        if out.exists():
            shutil.rmtree(out)
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def read_meta(directory: str | Path) -> dict[str, Any]:
    path = Path(directory) / "config.json"
    meta = read_json(path, "a directory written by `python -m cronus_jax.weights.convert` or `python -m "
                     "cronus_jax.train.export`")
    if meta.get("format") != FORMAT or meta.get("kind") not in KINDS:
        raise ValueError(f"{path} is not a converted-weights config (format={meta.get('format')!r}, "
                         f"kind={meta.get('kind')!r}); expected format {FORMAT!r}.")
    return meta


def load_converted(directory: str | Path) -> tuple[dict[str, Any], Any]:
    """-> (config.json contents, parameter tree of numpy-backed jax arrays)."""
    meta = read_meta(directory)
    params_dir = Path(directory).absolute() / "params"
    if not params_dir.is_dir():
        raise FileNotFoundError(f"{params_dir} is missing; the conversion did not finish.")
    return meta, ocp.StandardCheckpointer().restore(params_dir)
