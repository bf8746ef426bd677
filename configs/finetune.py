"""Finetuning a post-trained (or converted official) model: the release's LIBERO recipe, lr 2e-5 constant,
chunk length 8, 3 past frames, batch 256.

`python train.py --config configs/finetune.py:tiny --workdir runs/ft --config.init.checkpoint=runs/stage2`
"""

from cronus_jax.train.config import base_config


def get_config(variant: str = "tiny"):
    config = base_config("finetune", variant)
    config.optim.lr = 2e-5 if variant != "tiny" else config.optim.lr
    config.model.num_past_frames = 3
    config.model.decoder.chunk_length = 8
    if variant != "tiny":
        config.data.batch_size = 256
    # a new chunk length changes the action positions, so by default the backbone and modulator transfer
    config.init.parts = ("backbone", "modulator")
    return config
