"""Shared command-line plumbing: absl + ml_collections config flags, one-line errors for user mistakes."""

from __future__ import annotations

import os
import re
import sys
from typing import Callable

from absl import app, flags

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


def _fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def _root_message(error: BaseException) -> str:
    """The last line of the innermost exception of a chain: the cause, without the loaders' tracebacks."""
    while (error.__cause__ or error.__context__) is not None:
        error = error.__cause__ or error.__context__
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[-1] if lines else type(error).__name__


def _unknown_field(error: LookupError | AttributeError, argv: list[str]) -> str:
    """The message for a `--config.a.b=...` override of a field the config does not have."""
    field = _root_message(error).strip("'\"")  # a KeyError's text is the key's repr
    override = next((name for name in (a.split("=", 1)[0] for a in argv) if field in name.split(".")[1:]),
                    "a --config override")
    hint = re.search(r'Did you mean "([^"]+)"', str(error))
    return (f"{override}: the config has no field '{field}'" + (f"; did you mean '{hint.group(1)}'?" if hint else "."))


def parse_flags(argv: list[str]) -> list[str]:
    """absl's flag parsing, with a bad flag, config file or config override reported as one line that names
    it (ml_collections otherwise prints the config loader's traceback, or defers a missing file's error to
    the first use of the config)."""
    try:
        remaining = flags.FLAGS(argv)
    except flags.Error as e:
        caused = (e.__cause__ or e.__context__) is not None
        _fail(f"{str(e).split(': ', 1)[0].removeprefix('flag ')}: {_root_message(e)}" if caused
              else str(e).splitlines()[0])
    except (LookupError, AttributeError) as e:
        _fail(_unknown_field(e, argv))
    if len(remaining) > 1:  # absl would pass it to main, which takes none: it was meant as a flag's value
        _fail(f"unexpected argument {remaining[1]!r}; every option is a --flag, its value after it or after '='.")
    from ml_collections.config_flags import config_flags

    for name in flags.FLAGS:
        flag = flags.FLAGS[name]
        if flag.present and isinstance(flag.value, str) and flag.value.startswith("--"):  # `--workdir --workdir x`
            _fail(f"--{name}={flag.value!r} is a flag, not a value; expected a value after --{name}.")
        if config_flags.is_config_flag(flag) and flag.value is not None:
            try:
                flag.value.get  # noqa: B018 (a config file that failed to load raises on first access)
            except OSError as e:
                _fail(f"--{name}={config_flags.get_config_filename(flag)}: {_root_message(e)}; expected a config "
                      "file and variant such as configs/post_train.py:tiny.")
    return remaining


def run(main: Callable[[list[str]], None]) -> None:
    """`app.run(main)` with the persistent compilation cache on, printing a user's configuration mistake as
    one line instead of a traceback."""

    def guarded(argv: list[str]) -> None:
        enable_compilation_cache()
        try:
            main(argv)
        except ConfigError as e:
            _fail(str(e))

    app.run(guarded, flags_parser=parse_flags)
