"""Data sources: the RLDS pipeline and an in-memory synthetic source.

Layout (one module per job): `writer.py` writes episodes as RLDS, `rlds.py` opens and checks a dataset,
`oxe.py` maps each dataset to the canonical form, `pipeline.py` turns trajectories into batches (its
TensorFlow-free half, windowing and model batches, is `windowing.py`), `resident.py` makes the same batches from
arrays on the accelerator, `stats.py` holds the normalisation statistics, `generate.py` writes simulator
demonstrations, `lerobot.py` and `lerobot_writer.py` read and write LeRobot datasets, `declared.py` reads a
dataset's standardisation from a declaration file, `convert.py` converts between the formats. TensorFlow is imported only by `tf_runtime.py` (hence only by `writer`, `rlds` and `pipeline`);
this file, `oxe.py`, `windowing.py` and `resident.py` stay free of it.
"""

from pathlib import Path
from typing import Any

from cronus_jax.model.config import ConfigError


class DatasetError(ConfigError):
    """A dataset on disk is missing or has the wrong schema; the message names the path or key and the expected
    form. (A ConfigError, so the command-line tools report it in one line.)"""


def publish(written: Path, target: Path, staging: Path, finish: Any = None) -> None:
    """Put a dataset written completely under `staging` in place at `target`: `finish(written)` first, then an
    existing target (there only with force) moved into `staging`, then one rename, so `target` never holds half."""
    if finish is not None:
        finish(written)
    if target.exists():  # only with force: the old one goes only once the new one is complete
        target.rename(staging / "replaced")
    written.rename(target)
