"""95% intervals of evaluation numbers: Wilson score intervals for success rates, percentile bootstraps over
trials for R-Scores and paired differences, and McNemar's exact test of two policies on the same trials. eval.py's
report and comparison and the closed-loop experiment use these."""

from __future__ import annotations

import math
from typing import Sequence, Union

import numpy as np

Z95 = 1.959964  # the standard normal's 97.5% quantile
BOOTSTRAP_DRAWS = 2000

# Trial outcomes of a rate: one bool array (its mean), or a list of such (nested) parts whose rates are averaged,
# as SimplerEnv-OR averages a setting's per-task rates and a group's per-setting rates.
Outcomes = Union[np.ndarray, Sequence["Outcomes"]]


def wilson_interval(successes: float, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval (95% by default) of a success rate successes / trials, as fractions in [0, 1].
    `successes` may be fractional (rate x trials) for a mean of per-task rates; (0, 1) when there are no trials."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(max(p * (1 - p), 0.0) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return (max(0.0, centre - half), min(1.0, centre + half))


def outcome_cells(outcomes: Outcomes, weight: float = 1.0) -> list[tuple[np.ndarray, float]]:
    """The (bool array, weight) cells of `outcomes` whose weighted means sum to its rate: a nested list gives
    each of its parts an equal share of its weight."""
    if isinstance(outcomes, np.ndarray):
        if outcomes.ndim != 1 or len(outcomes) == 0:
            raise ValueError(f"trial outcomes have shape {outcomes.shape}; expected a non-empty 1-D array.")
        return [(outcomes.astype(bool), weight)]
    if not isinstance(outcomes, (list, tuple)) or len(outcomes) == 0:
        raise ValueError(f"trial outcomes are a {type(outcomes).__name__}; expected a 1-D bool array or a "
                         "non-empty list of them.")
    return [cell for part in outcomes for cell in outcome_cells(part, weight / len(outcomes))]


def rate(outcomes: Outcomes) -> float:
    """The success rate (0-1) of `outcomes`: the mean, or the average of its parts' rates."""
    return float(sum(w * cell.mean() for cell, w in outcome_cells(outcomes)))


def trial_count(outcomes: Outcomes) -> int:
    return sum(len(cell) for cell, _ in outcome_cells(outcomes))


def _resampled_rates(outcomes: Outcomes, rng: np.random.Generator, draws: int) -> np.ndarray:
    """(draws,) rates of `outcomes` with each cell's trials resampled with replacement."""
    return sum(w * rng.choice(cell, (draws, len(cell))).mean(1) for cell, w in outcome_cells(outcomes))


def r_score_interval(clean: Outcomes, disturbed: Outcomes, seed: int = 0, draws: int = BOOTSTRAP_DRAWS
                     ) -> tuple[float, float] | None:
    """95% percentile bootstrap of the R-Score 100 x SR_disturbed / SR_clean, trials resampled within each cell
    (a setting's task, or the whole setting for one array); None where most draws have no clean success."""
    rng = np.random.default_rng(seed)
    c = _resampled_rates(clean, rng, draws)
    d = _resampled_rates(disturbed, rng, draws)
    ok = c > 0
    if ok.sum() < draws // 2:
        return None
    ratios = 100 * d[ok] / c[ok]
    return (float(np.percentile(ratios, 2.5)), float(np.percentile(ratios, 97.5)))


def paired_difference(a: np.ndarray, b: np.ndarray, seed: int = 0, draws: int = BOOTSTRAP_DRAWS) -> dict[str, float]:
    """Mean success difference a - b over the same trials, with its 95% paired bootstrap interval."""
    rng = np.random.default_rng(seed)
    diff = a.astype(float) - b.astype(float)
    idx = rng.integers(0, len(diff), (draws, len(diff)))
    boot = diff[idx].mean(1)
    ci95 = [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]
    return {"difference": float(diff.mean()), "ci95": ci95}


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> dict[str, float | int]:
    """McNemar's exact test of paired successes a, b (bool, the same trials): of the n discordant pairs, `a_only`
    succeeded for a alone and `b_only` for b alone; under equal success probabilities a_only ~ Binomial(n, 1/2),
    and the two-sided p-value is min(1, 2 P(X <= min(a_only, b_only))) (1 without discordant pairs)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired outcomes of shapes {a.shape} and {b.shape}; expected two 1-D arrays of one length.")
    a_only, b_only = int(np.sum(a & ~b)), int(np.sum(~a & b))
    n = a_only + b_only
    tail = sum(math.comb(n, i) for i in range(min(a_only, b_only) + 1)) / 2 ** n  # exact integers, one rounding
    return {"a_only": a_only, "b_only": b_only, "p_value": min(1.0, 2.0 * tail)}


__all__ = ["BOOTSTRAP_DRAWS", "Outcomes", "Z95", "mcnemar_exact", "outcome_cells", "paired_difference",
           "r_score_interval", "rate", "trial_count", "wilson_interval"]
