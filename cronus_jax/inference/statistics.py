"""Which dataset's statistics unnormalise a checkpoint's actions (`unnorm_key`), and their bounds."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cronus_jax.model.config import ConfigError


def action_bounds(statistics: dict | None, action_dim: int) -> tuple[jax.Array, jax.Array, jax.Array] | None:
    """(q01, q99, mask) of a bundle's action statistics, or None where it has none (identity)."""
    stats = (statistics or {}).get("action")
    if not stats:
        return None
    mask = stats.get("mask", [True] * (action_dim - 1) + [False])
    return (jnp.asarray(stats["q01"], jnp.float32), jnp.asarray(stats["q99"], jnp.float32), jnp.asarray(mask, bool))


UNNAMED_DATASET = "default"  # the key of statistics stored without a dataset name


def dataset_statistics(statistics: dict | None) -> dict[str, dict]:
    """Every dataset's statistics a checkpoint stores, by dataset name: its `datasets` entry, or else the one
    dataset's statistics at the top, under their `dataset` name (UNNAMED_DATASET without one); {} without any."""
    statistics = statistics or {}
    if statistics.get("datasets"):
        return dict(statistics["datasets"])
    if not statistics.get("action"):
        return {}
    return {statistics.get("dataset") or UNNAMED_DATASET: {k: v for k, v in statistics.items() if k != "dataset"}}


def select_statistics(statistics: dict | None, unnorm_key: str | None) -> tuple[str | None, dict | None]:
    """(key, that dataset's statistics) to unnormalise actions with: the dataset `unnorm_key` names, or the only
    one where it is None; (None, None) where the checkpoint stores none. A missing key among several datasets and
    an unknown key are ConfigErrors that list the stored keys."""
    stored = dataset_statistics(statistics)
    keys = ", ".join(repr(k) for k in sorted(stored))
    if unnorm_key is not None and not stored:
        raise ConfigError(f"unnorm_key={unnorm_key!r} names statistics, but the checkpoint holds none; expected no "
                          "unnorm_key (its actions are used as the model outputs them).")
    if unnorm_key is None:
        if len(stored) > 1:
            raise ConfigError(f"unnorm_key is not set and the checkpoint holds the statistics of {len(stored)} "
                              f"datasets; expected unnorm_key to name one of {keys}.")
        return next(iter(stored.items()), (None, None))
    if unnorm_key not in stored:
        raise ConfigError(f"unnorm_key={unnorm_key!r} is not among the checkpoint's statistics; expected one of "
                          f"{keys}.")
    return unnorm_key, stored[unnorm_key]
