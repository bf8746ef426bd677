"""Shared command-line plumbing: absl + ml_collections config flags, one-line errors for user mistakes."""

from __future__ import annotations

import os
import sys
from typing import Callable

from absl import app

from cronus_jax.model.config import ConfigError


CACHE_ENV = "CRONUS_JAX_CACHE"


def enable_compilation_cache(min_compile_time_s: float = 1.0) -> str | None:
    """Keep compiled programs on disk across runs, so a rerun, a resume or a second evaluation skips XLA
    compilation (minutes for a 0.5B training step). The directory is JAX's own JAX_COMPILATION_CACHE_DIR
    if set, else $CRONUS_JAX_CACHE, else ~/.cache/cronus_jax/jax; CRONUS_JAX_CACHE=off turns it off.
    Returns the directory in use, or None."""
    import jax

    directory = (os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.environ.get(CACHE_ENV)
                 or os.path.expanduser("~/.cache/cronus_jax/jax"))
    if directory == "off":
        return None
    jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time_s)
    return directory


def run(main: Callable[[list[str]], None]) -> None:
    """`app.run(main)` with the persistent compilation cache on, printing a user's configuration mistake as
    one line instead of a traceback."""

    def guarded(argv: list[str]) -> None:
        enable_compilation_cache()
        try:
            main(argv)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)

    app.run(guarded)
