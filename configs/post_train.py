"""Stage 2: multi-frame post-training. `python train.py --config configs/post_train.py:tiny`.

Variants: tiny (CPU, embedded default), qwen05b (CronusVLA 0.5B: 3 past frames), llama7b (7B: 6 past).
"""

import ml_collections

from cronus_jax.model.presets import model_preset


def get_config(variant: str = "tiny") -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.variant = variant
    config.stage = "post_train"
    config.model = model_preset(variant)
    config.seed = 0
    return config
