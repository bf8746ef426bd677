"""Stage 1: single-frame discrete pretraining (OpenVLA recipe: action tokens on the last 256 ids).

`python train.py --config configs/pretrain.py:tiny --workdir runs/stage1`
"""

from cronus_jax.train.config import base_config


def get_config(variant: str = "tiny"):
    config = base_config("pretrain", variant)
    config.model.num_past_frames = 0  # one frame per sample
    return config
