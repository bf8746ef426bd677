"""`eval.py --rerun DIR/summary.json`: read an evaluation's record, check that the checkpoint is the recorded one
before anything runs, and compare the rerun's trials with the record's, trial by trial."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from cronus_jax.evaluation.provenance import first_difference
from cronus_jax.model.config import ConfigError

# Result flags added after records were first written, with the value every earlier evaluation ran with.
LATER_FLAGS = {"clip_denoised": False}


def read_record(path: str, out: str | None) -> tuple[dict, list[dict]]:
    """(the provenance record, the trial rows) of an evaluation's summary.json and the trials.json beside it, for a
    rerun that writes to `out` (another directory)."""
    summary_path = Path(path)
    if not summary_path.is_file():
        raise ConfigError(f"--rerun={path}: no such file; expected the summary.json that eval.py --out wrote.")
    if out and Path(out).resolve() == summary_path.parent.resolve():
        raise ConfigError(f"--out={out} is the record's own directory; expected another one for the rerun.")
    trials_path = summary_path.parent / "trials.json"
    try:
        summary = json.loads(summary_path.read_text())
    except ValueError as e:
        raise ConfigError(f"--rerun={path}: {type(e).__name__} reading it; expected the JSON that eval.py --out "
                          "wrote.") from None
    if isinstance(summary, dict) and "comparison" in summary:
        raise ConfigError(f"--rerun={path} is the summary of a --compare; expected its a/summary.json or "
                          "b/summary.json, the record of one side's evaluation.")
    if not trials_path.is_file():
        raise ConfigError(f"--rerun={path}: {trials_path} is missing; expected the trials.json written beside it.")
    try:
        record, rows = summary.get("provenance"), json.loads(trials_path.read_text())
    except (ValueError, AttributeError) as e:
        raise ConfigError(f"--rerun={path}: {type(e).__name__} reading it or {trials_path.name}; expected the JSON "
                          "files that eval.py --out wrote.") from None
    if not isinstance(record, dict) or not isinstance(record.get("flags"), dict):
        raise ConfigError(f"--rerun={path} holds no provenance record; expected the summary.json that eval.py --out "
                          "wrote.")
    return record, rows


def check_params(record: dict, provenance: dict, path: str, checkpoint: str) -> None:
    """Stop a rerun before it evaluates where the checkpoint's parameters are not those of the record."""
    if record.get("params_digest") != provenance["params_digest"]:
        raise ConfigError(f"--rerun={path}: the parameters of {checkpoint} have digest "
                          f"{provenance['params_digest']}, the record's {record.get('params_digest')}; expected the "
                          "checkpoint the recorded evaluation ran.")


def check_rerun(record: dict, recorded_rows: list[dict], rows: list[dict], device: dict, path: str) -> None:
    """Exit with status 1 and one sentence naming the first trial the rerun does not reproduce."""
    difference = first_difference(recorded_rows, rows)
    if difference is None:
        print(f"rerun of {path}: all {len(rows)} trials match the record (success and actions_digest)")
        return
    where = "" if record.get("device") == device else f" (the record ran on {record.get('device')}, this on {device})"
    print(f"error: --rerun={path}: {difference}{where}.", file=sys.stderr)
    sys.exit(1)
