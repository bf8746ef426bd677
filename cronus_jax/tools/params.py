"""Parameter counts of a config, from shapes alone (nothing is allocated).

    python -m cronus_jax.tools.params --config configs/post_train.py:qwen05b
prints {"vision": N, "projector": N, "llm": N, "decoder": N, "total": N}.
"""

from __future__ import annotations

import json
import math

import jax
from absl import app
from ml_collections import config_flags

from cronus_jax.cli import run
from cronus_jax.model.config import CronusConfig
from cronus_jax.model.cronus import CronusVLA, abstract_params

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file and variant, e.g. configs/post_train.py:tiny.")


def count_by_part(params) -> dict[str, int]:
    """Sizes of the vision encoders, projector, LLM and action decoder (modulator + DiT + uncondition)."""
    counts = {"vision": 0, "projector": 0, "llm": 0, "decoder": 0}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        keys = [getattr(k, "key", str(k)) for k in path]
        part = keys[2] if len(keys) > 2 and keys[1] == "backbone" else "decoder"
        counts[part] += math.prod(leaf.shape)
    counts["total"] = sum(counts.values())
    return counts


def main(argv):
    del argv
    config = _CONFIG.value
    if config is None:
        raise app.UsageError("--config is required, e.g. --config configs/post_train.py:qwen05b")
    model = CronusVLA(CronusConfig.from_dict(config.model))
    print(json.dumps(count_by_part(abstract_params(model))))


if __name__ == "__main__":
    run(main)
