"""Data sources (`make_source`): the RLDS pipeline, simulator demonstrations and an in-memory synthetic source.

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


SOURCES = ("sim", "synthetic", "rlds", "lerobot")


def make_source(data: Any, stage: str, model_config: Any, process_index: int = 0, process_count: int = 1) -> Any:
    """The batch source (`batch(step, size)`) that a training config's `data` names: "synthetic" (procedural, in
    memory), "sim" (simulator demonstrations, generated once: as arrays batched on the accelerator, or as an RLDS
    dataset through tf.data), "rlds" or "lerobot" (datasets on disk through tf.data). Each process yields its own
    rows of every batch. Only the TensorFlow paths import TensorFlow."""
    if data.source not in SOURCES:
        raise ConfigError(f"data.source={data.source!r}; expected one of {SOURCES}.")
    from cronus_jax.data import resident  # TensorFlow-free

    reader = resident.check_sim_reader(str(data.get("sim_reader", "auto")))
    if data.source == "synthetic":
        from cronus_jax.data import synthetic

        return synthetic.source_from_config(data, stage, model_config, process_index, process_count)
    if data.source == "sim" and resident.resolve_sim_reader(reader) == "arrays":  # no TensorFlow
        return resident.source_from_config(data, stage, model_config, process_index, process_count)
    from cronus_jax.data.pipeline import source_from_config  # imports TensorFlow, so only when asked for

    if data.source == "sim":  # generated (once) MJX expert demonstrations, read as any RLDS dataset
        import ml_collections

        from cronus_jax.data.demos import ensure_demos

        tasks = tuple(t for t in str(data.sim_tasks).split(",") if t)
        root, name = ensure_demos(str(data.dir), str(data.sim_suite), tasks, int(data.episodes),
                                  int(data.sim_image_size), int(data.seed), int(data.sim_max_steps),
                                  data.sim_trials, data.sim_diverse)
        data = ml_collections.ConfigDict(data.to_dict())
        data.dir, data.datasets = root, f"{name}:1.0"
    return source_from_config(data, stage, model_config, process_index, process_count)
