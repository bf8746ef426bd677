"""Stage 2: multi-frame post-training. `python train.py --config configs/post_train.py:tiny --workdir runs/x`.

Variants: tiny (CPU, embedded default), qwen05b (CronusVLA 0.5B: 3 past frames), llama7b (7B: 6 past).
Start from a stage-1 run with `--config.init.checkpoint=runs/stage1` (takes its backbone).
"""

from cronus_jax.train.config import base_config


def get_config(variant: str = "tiny"):
    config = base_config("post_train", variant)
    config.init.parts = ("backbone",)  # from stage 1: the backbone; the decoder starts fresh
    return config
