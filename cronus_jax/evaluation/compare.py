"""Two policies evaluated on the same trials (`eval.py --compare A B`), compared trial by trial: per setting and
delay, each one's success rate with its Wilson interval, the paired difference a - b with its 95% paired bootstrap
interval (`intervals.paired_difference`) and McNemar's exact test (`intervals.mcnemar_exact`)."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from cronus_jax.evaluation.intervals import mcnemar_exact, paired_difference, wilson_interval
from cronus_jax.evaluation.provenance import run_key

ALL_SETTINGS = "all"  # the group that pools every setting of a delay


def paired_successes(rows_a: Sequence[dict[str, Any]], rows_b: Sequence[dict[str, Any]]
                     ) -> list[tuple[dict[str, Any], bool, bool]]:
    """(a's row, a's success, b's success) for every run, in a's order; a ValueError naming a run that only one of
    the two evaluations holds, since a paired comparison needs the same trials on both sides."""
    by_key = {run_key(row): row for row in rows_b}
    only_a = next((run_key(row) for row in rows_a if run_key(row) not in by_key), None)
    keys_a = {run_key(row) for row in rows_a}
    only_b = next((run_key(row) for row in rows_b if run_key(row) not in keys_a), None)
    if only_a or only_b:
        side, (trial, delay) = ("a", only_a) if only_a else ("b", only_b)
        raise ValueError(f"trial {trial} at delay {delay} ran only for {side}; expected both evaluations to run the "
                         "same trials.")
    return [(row, bool(row["success"]), bool(by_key[run_key(row)]["success"])) for row in rows_a]


def compare_outcomes(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """Paired successes a, b (bool, the same trials) -> both rates and Wilson intervals, the difference a - b with
    its paired bootstrap interval, the discordant pairs and McNemar's exact p-value."""
    test = mcnemar_exact(a, b)
    return {"trials": len(a), "a_success": float(a.mean()), "a_ci95": list(wilson_interval(int(a.sum()), len(a))),
            "b_success": float(b.mean()), "b_ci95": list(wilson_interval(int(b.sum()), len(b))),
            **paired_difference(a, b), "a_only": test["a_only"], "b_only": test["b_only"],
            "mcnemar_p": test["p_value"]}


def comparison_groups(rows_a: Sequence[dict[str, Any]], rows_b: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One group per (delay, setting) in a's order, and per delay one over all its settings (`ALL_SETTINGS`) where
    there are several: {"latency_steps", "setting", **compare_outcomes}."""
    cells: dict[tuple[int, str], list[tuple[bool, bool]]] = {}
    for row, a, b in paired_successes(rows_a, rows_b):
        cells.setdefault((run_key(row)[1], row["setting"]), []).append((a, b))
    groups = []
    for delay in dict.fromkeys(d for d, _ in cells):
        mine = {setting: pairs for (d, setting), pairs in cells.items() if d == delay}
        if len(mine) > 1:
            mine[ALL_SETTINGS] = [pair for pairs in mine.values() for pair in pairs]
        for setting, pairs in mine.items():
            a, b = (np.asarray(side, bool) for side in zip(*pairs))
            groups.append({"latency_steps": delay, "setting": setting, **compare_outcomes(a, b)})
    return groups


__all__ = ["ALL_SETTINGS", "compare_outcomes", "comparison_groups", "paired_successes"]
