"""Training entry point: stage 1 (discrete pretraining), stage 2 (multi-frame post-training), finetuning.

The training loop (optimiser, sharded train step, checkpoints) is not built yet; until it is, this
command says so and exits with status 2 rather than pretending to train.
"""

import sys

MESSAGE = """train.py: the training loop is not implemented yet (it is the open "Training" issue).
What exists today is the complete model: run it end to end on generated frames with
    python -m cronus_jax.tools.forward --config configs/post_train.py:tiny
and count a config's parameters with
    python -m cronus_jax.tools.params --config configs/post_train.py:qwen05b"""

if __name__ == "__main__":
    print(MESSAGE, file=sys.stderr)
    sys.exit(2)
