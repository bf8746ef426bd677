"""What an evaluation result came from: the weights, the statistics, the settings, the trials, the software and the
machine, as one JSON-able record (`provenance_record`), and the digests that let two runs be compared trial by
trial (`actions_digest`, `first_difference`). eval.py and the closed-loop experiment write the record into
summary.json and report.md; `eval.py --rerun DIR/summary.json` reruns an evaluation from it."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import os
import subprocess
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import numpy as np

PACKAGE_ROOT = Path(__file__).resolve().parents[2]  # the checkout that holds cronus_jax/, when it is one


def params_digest(params: Any) -> str:
    """sha256 over every leaf of a parameter pytree, in flattening order: its path, dtype and shape, then its bytes
    (C order). Stable across runs and machines of one byte order; any changed weight, name or layout changes it."""
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        array = np.ascontiguousarray(jax.device_get(leaf))
        digest.update(f"{jax.tree_util.keystr(path)}\0{array.dtype}\0{array.shape}\0".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def statistics_digest(statistics: Mapping[str, Any] | None) -> str | None:
    """sha256 of one dataset's statistics as canonical JSON (sorted keys); None where there are none."""
    if statistics is None:
        return None
    return hashlib.sha256(json.dumps(statistics, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def actions_digest(actions: np.ndarray) -> str:
    """sha256 of a trial's executed actions (T, A) as float32 bytes in C order: equal digests, equal actions."""
    return hashlib.sha256(np.ascontiguousarray(actions, np.float32).tobytes()).hexdigest()


def _package_version() -> str | None:
    try:
        return importlib.metadata.version("cronus_jax")
    except importlib.metadata.PackageNotFoundError:
        return None


def _distribution_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    """A git command's output in the checkout holding this package; None where there is no git or no checkout."""
    try:
        done = subprocess.run(["git", "-C", str(PACKAGE_ROOT), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def software_versions() -> dict[str, Any]:
    """cronus_jax's version and, in a git checkout, its commit and whether tracked files differ from it; the
    versions of jax, jaxlib and mujoco."""
    commit = _git("rev-parse", "HEAD")
    changes = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"cronus_jax": _package_version(), "git_commit": commit,
            "git_modified": None if changes is None else bool(changes),
            "jax": jax.__version__, "jaxlib": _distribution_version("jaxlib"),
            "mujoco": _distribution_version("mujoco"), "mujoco_mjx": _distribution_version("mujoco-mjx")}


def device_description() -> dict[str, Any]:
    """The first device's platform and kind, and how many devices the process sees."""
    device = jax.devices()[0]
    return {"platform": device.platform, "device_kind": device.device_kind, "count": jax.device_count()}


def policy_description(policy: Any) -> dict[str, Any]:
    """A loaded `Policy`'s weights (digest of the parameters it acts with, their dtype), statistics (key and
    digest) and every inference setting, the resolved attention and DiT kernels and compiler options included."""
    leaves = jax.tree_util.tree_leaves(policy.params)
    return {"params_digest": params_digest(policy.params), "params_dtype": str(leaves[0].dtype) if leaves else None,
            "unnorm_key": policy.unnorm_key, "statistics_digest": statistics_digest(policy.unnorm_statistics),
            "inference": {**dataclasses.asdict(policy.settings), "attention": policy.attention,
                          "dit_kernels": policy.model.impl.dit_kernels, "compiler_options": policy.compiler_options}}


def provenance_record(*, suite: str, trial_ids: Sequence[str], seed: int, flags: Mapping[str, Any],
                      policy: Any = None, checkpoint: str | None = None,
                      unnorm_key_chosen_by: str | None = None, latency: Mapping[str, Any] | None = None
                      ) -> dict[str, Any]:
    """The record of one evaluation: the checkpoint (absolute path) and `policy_description` of its loaded
    `Policy` (None fields for a scripted baseline), how the statistics' key was chosen ("flag", "suite", "only
    dataset", or None without statistics), the seed, the suite and its trial ids in run order, `flags` (every
    setting the run was made with, as the command took them), `latency` (the delays it ran, as
    `latency.LatencyPlan.to_dict()` gives them, a measured step time included), `software_versions` and
    `device_description`."""
    described = policy_description(policy) if policy is not None else {
        "params_digest": None, "params_dtype": None, "unnorm_key": None, "statistics_digest": None, "inference": None}
    return {"checkpoint": None if checkpoint is None else os.path.abspath(checkpoint),
            "params_digest": described["params_digest"], "params_dtype": described["params_dtype"],
            "unnorm_key": described["unnorm_key"], "unnorm_key_chosen_by": unnorm_key_chosen_by,
            "statistics_digest": described["statistics_digest"], "seed": int(seed),
            "inference": described["inference"], "suite": suite, "flags": dict(flags),
            "latency": None if latency is None else dict(latency), "software": software_versions(), "device": device_description(), "trial_ids": list(trial_ids)}


def run_key(row: Mapping[str, Any]) -> tuple[str, int]:
    """What names one run of a trials.json row: its trial id and its delay in control steps (0 where the row
    records none), since a latency sweep runs every trial once per delay."""
    return row["trial_id"], int(row.get("latency_steps", 0))


def _run_name(key: tuple[str, int]) -> str:
    trial, delay = key
    return f"trial {trial}" + (f" at delay {delay}" if delay else "")


def first_difference(recorded: Sequence[Mapping[str, Any]], rerun: Sequence[Mapping[str, Any]]) -> str | None:
    """The clause naming the first run (in the record's order; a trial at a delay) whose success or
    actions_digest a rerun does not reproduce, or that only one of the two ran; None when both ran the same runs
    with the same results."""
    by_key = {run_key(row): row for row in rerun}
    for row in recorded:
        again = by_key.get(run_key(row))
        if again is None:
            return f"{_run_name(run_key(row))} of the record was not run again"
        for key in ("success", "actions_digest"):
            if row.get(key) != again.get(key):
                return (f"{_run_name(run_key(row))} differs in {key}: {row.get(key)} in the record, "
                        f"{again.get(key)} now")
    recorded_keys = {run_key(row) for row in recorded}
    extra = next((run_key(row) for row in rerun if run_key(row) not in recorded_keys), None)
    return None if extra is None else f"{_run_name(extra)} ran again but is not in the record"


__all__ = ["actions_digest", "device_description", "first_difference", "params_digest", "policy_description",
           "provenance_record", "run_key", "software_versions", "statistics_digest"]
