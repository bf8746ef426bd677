"""Every bench's one way to show and keep what it measured: `print_table` for the rows a person reads, and
`write_result` for the whole result as one JSON object, with the environment it was measured in, printed as
the last line (what tests/test_bench.py and bench/gpu_jobs.sh read) and written to the bench's --out file."""

from __future__ import annotations

import json
import platform
import re
from pathlib import Path
from typing import Any, Callable, Sequence

# (header, the row's value: a key of the row or a function of it, the value's format spec: "8", "9.2f", ">9", ...)
Column = tuple[str, "str | Callable[[dict], Any]", str]
_NUMBER_FORMATS = frozenset("bcdeEfFgGnoxX%")


def gib(value: float | None) -> str:
    """GiB to two decimals, or "n/a" where the backend keeps no memory statistics (CPU)."""
    return "n/a" if value is None else f"{value:.2f}"


def jax_environment() -> dict[str, str]:
    """Where a JAX bench ran: the first device's kind and platform, the jax and python versions."""
    import jax  # here, not at import: the PyTorch bench uses this module without starting JAX on the card

    device = jax.devices()[0]
    return {"device": device.device_kind, "platform": device.platform, "jax": jax.__version__,
            "python": platform.python_version()}


def print_table(rows: Sequence[dict], columns: Sequence[Column], title: str | None = None) -> None:
    """A blank line, `title` where given, a header line, then one line per row. Each column's values are
    formatted with its spec and its header padded to the same width and side (numbers right, text left)."""
    print()
    if title:
        print(title)
    print(" ".join(_header(header, spec) for header, _, spec in columns))
    for row in rows:
        print(" ".join(format(value(row) if callable(value) else row[value], spec) for _, value, spec in columns))


def _header(header: str, spec: str) -> str:
    align, width = re.match(r"([<>^]?)(\d*)", spec).groups()
    return format(header, f"{align or ('>' if spec[-1:] in _NUMBER_FORMATS else '<')}{width}")


def write_result(path: str | Path | None, payload: dict, environment: dict | None = None) -> dict:
    """`environment` (default `jax_environment()`) and then `payload` as one JSON object: written, indented, to
    `path` where given, and printed as one line, flushed. Returns the object."""
    result = {**(jax_environment() if environment is None else environment), **payload}
    if path:
        Path(path).write_text(json.dumps(result, indent=1))
    print(json.dumps(result), flush=True)
    return result
