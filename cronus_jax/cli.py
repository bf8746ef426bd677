"""Shared command-line plumbing: absl + ml_collections config flags, one-line errors for user mistakes."""

from __future__ import annotations

import sys
from typing import Callable

from absl import app

from cronus_jax.model.config import ConfigError


def run(main: Callable[[list[str]], None]) -> None:
    """`app.run(main)`, printing a user's configuration mistake as one line instead of a traceback."""

    def guarded(argv: list[str]) -> None:
        try:
            main(argv)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)

    app.run(guarded)
