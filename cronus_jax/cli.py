"""Shared command-line plumbing: absl + ml_collections config flags, one-line errors for user mistakes."""

from __future__ import annotations

import atexit
import contextlib
import importlib.abc
import importlib.machinery
import io
import logging
import os
import re
import sys
import threading
from typing import Callable

from absl import app, flags

from cronus_jax.model.config import ConfigError


CACHE_ENV = "CRONUS_JAX_CACHE"
VERBOSE_ENV = "CRONUS_JAX_VERBOSE"  # set to 1 to keep every library's start-up lines (`quiet_startup`)

# Whole stderr records that native libraries print on every normal CPU run and that report no fault: absl's notice
# that C++ logging is not initialised yet, C++ INFO records (TensorFlow's probes for CUDA, its oneDNN notice), and
# two TensorFlow warnings: grappler's cost model not knowing an op, and a prefetched element waiting for its
# consumer (the training step, compiling). Python's log records and every other warning pass.
_NATIVE_NOISE = re.compile(
    rb"WARNING: All log messages before absl::InitializeLog\(\) is called are written to STDERR\n"
    rb"|I\d{4} \d\d:\d\d:\d+\.\d+ +\d+ [\w.]+\.cc:\d+\] [^\n]*\n"
    rb"|W\d{4} \d\d:\d\d:\d+\.\d+ +\d+ (?:op_level_cost_estimator\.cc:\d+\] Error in PredictCost\(\)"
    rb"|prefetch_dataset_op\.cc:\d+\] SEVERE STARVATION: Element UID \d+ in buffer '[^'\n]*' sat unconsumed)[^\n]*\n")
_RECORD_START = re.compile(rb"(?:WARNING: All log messages|[IW]\d{4} \d\d:\d\d:\d+\.\d+ )[^\n]*\Z")


class _QuietWarpImport(importlib.abc.MetaPathFinder):
    """Imports MJX's optional Warp backend without its printed notes that Warp is not installed (MJX then runs on
    JAX, as this project uses it); anything else the module prints is kept."""

    MODULE = "mujoco.mjx.warp"
    ABSENT = re.compile(r"Failed to import (mujoco_)?warp: No module named 'warp'")

    def find_spec(self, name, path, target=None):
        if name != self.MODULE:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        execute = spec.loader.exec_module

        def exec_module(module) -> None:
            printed = io.StringIO()
            try:
                with contextlib.redirect_stdout(printed):
                    execute(module)
            finally:
                sys.stdout.writelines(line for line in printed.getvalue().splitlines(keepends=True)
                                      if not self.ABSENT.match(line))

        spec.loader.exec_module = exec_module
        return spec


class _NoGpuPluginError(logging.Filter):
    """Drops JAX's report that its CUDA plugin could not start, on a machine with no NVIDIA device."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Jax plugin configuration error")


class _ReadOnlyRestoreNotes(logging.Filter):
    """Drops orbax's notes that a checkpoint opened to be read is opened read-only (every evaluation and every stage
    that starts from another run's checkpoint restores that way); its other warnings pass."""

    NOTES = ("CheckpointManagerOptions.read_only=True", "Given directory is read only")

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(self.NOTES)


def _filter_native_stderr() -> None:
    """Route file descriptor 2 through a thread that drops _NATIVE_NOISE records and passes everything else on as it
    comes (progress bars included); at exit the descriptor is restored and what is left is passed on."""
    try:
        original = os.dup(2)
        read_end, write_end = os.pipe()
    except OSError:
        return
    sys.stderr.flush()
    os.dup2(write_end, 2)
    os.close(write_end)

    def write(data: bytes) -> None:
        while data:
            data = data[os.write(original, data):]

    def pump() -> None:
        held = b""
        while chunk := os.read(read_end, 1 << 16):
            held = _NATIVE_NOISE.sub(b"", held + chunk)
            start = _RECORD_START.search(held)  # a record still being written: wait for its line end
            cut = start.start() if start else len(held)
            write(held[:cut])
            held = held[cut:]
        write(held)
        os.close(read_end)

    thread = threading.Thread(target=pump, name="stderr-filter", daemon=True)
    thread.start()

    def restore() -> None:
        sys.stderr.flush()
        os.dup2(original, 2)  # closes this process's write end of the pipe, so the thread reads to the end
        thread.join(timeout=2.0)

    _stderr_restores.append(restore)
    atexit.register(release_stderr)


_stderr_restores: list[Callable[[], None]] = []  # one per `_filter_native_stderr` still holding file descriptor 2


def release_stderr() -> None:
    """Give file descriptor 2 back from `quiet_startup`'s filters (the latest first), each once its thread has passed
    on everything written so far; nothing to do without one. At exit, and before `os._exit`, which runs no atexit
    hook."""
    while _stderr_restores:
        _stderr_restores.pop()()


def quiet_startup() -> None:
    """Keep a normal run's output to the progress bar, the results and real warnings: MJX's notes that its optional
    Warp backend is absent, TensorFlow's and absl's C++ start-up records (`_NATIVE_NOISE`), orbax's read-only restore
    notes and, where the machine
    has no NVIDIA device, JAX's traceback for its CUDA plugin are left out. Call before TensorFlow, MJX or JAX's
    backends are loaded. `CRONUS_JAX_VERBOSE=1` keeps everything."""
    if os.environ.get(VERBOSE_ENV, "") not in ("", "0"):
        return
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    if not any(isinstance(finder, _QuietWarpImport) for finder in sys.meta_path):
        sys.meta_path.insert(0, _QuietWarpImport())
    if not os.path.exists("/dev/nvidiactl"):
        logging.getLogger("jax._src.xla_bridge").addFilter(_NoGpuPluginError())
    logging.getLogger("absl").addFilter(_ReadOnlyRestoreNotes())
    _filter_native_stderr()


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
    """`app.run(main)` with the persistent compilation cache on and the start-up chatter of libraries left out
    (`quiet_startup`), printing a user's configuration mistake as one line instead of a traceback."""
    quiet_startup()

    def guarded(argv: list[str]) -> None:
        enable_compilation_cache()
        try:
            main(argv)
        except ConfigError as e:
            _fail(str(e))

    app.run(guarded, flags_parser=parse_flags)


def run_plain(main: Callable[[list[str] | None], int]) -> None:
    """`run` for an argparse entry point (`python -m ...`): the same quiet start, compilation cache and one-line
    configuration errors, then exit with main's status."""
    quiet_startup()
    enable_compilation_cache()
    try:
        status = main(sys.argv[1:])
    except ConfigError as e:
        _fail(str(e))
    sys.exit(status or 0)
