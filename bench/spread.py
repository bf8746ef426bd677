"""The median and the 10th/90th percentiles of a list of timings, one definition for every bench."""

from __future__ import annotations

import statistics


def spread(times: list[float], scale: float = 1.0) -> tuple[float, float, float]:
    """(median, p10, p90) of `times` times `scale`; nearest-rank percentiles, valid for one timing too."""
    ordered = sorted(times)
    tenth = len(ordered) // 10
    return (scale * statistics.median(ordered), scale * ordered[tenth], scale * ordered[len(ordered) - 1 - tenth])
