"""Run the model once end to end on generated frames and print what comes out.

    python -m cronus_jax.tools.forward --config configs/post_train.py:tiny

Builds random parameters for the config, draws M synthetic 224x224 frames of a block moving on a
table, and runs: the stage-1 logits and loss, the stage-2 diffusion loss and its gradient, and three
policy steps (one backbone pass each, FIFO of past features, DDIM with guidance).
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from ml_collections import config_flags

from cronus_jax.cli import run
from cronus_jax.inference.step import fifo_init, policy_step
from cronus_jax.model import cronus
from cronus_jax.model.config import ConfigError, CronusConfig
from cronus_jax.text import ByteTokenizer, encode_prompt, pad_batch

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file and variant, e.g. configs/post_train.py:tiny.")


def synthetic_frames(frames: int, size: int, seed: int = 0) -> np.ndarray:
    """(frames, size, size, 3) uint8: a wooden table with a red block sliding right, frame by frame."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size]
    table = np.stack([150 + 30 * np.sin(x / 9.0), 110 + 20 * np.sin(x / 9.0), 70 + 0 * x], -1)
    out = np.empty((frames, size, size, 3), np.uint8)
    for f in range(frames):
        img = table + rng.normal(0, 4, table.shape)
        x0 = size // 4 + f * size // 16
        img[size // 2: size // 2 + size // 8, x0: x0 + size // 8] = (200, 30, 30)
        out[f] = np.clip(img, 0, 255)
    return out


def main(argv):
    del argv
    config = _CONFIG.value
    model_config = CronusConfig.from_dict(config.model)
    model = cronus.CronusVLA(model_config)
    m, s = model_config.num_frames, model_config.image_size
    tok = ByteTokenizer()
    if cronus.action_tokenizer(model_config).first_id < tok.vocab_size:
        raise ConfigError(f"model.llm.vocab_size={model_config.llm.vocab_size} is too small for the byte-level "
                          f"prompt: it needs {tok.vocab_size} text ids below the {model_config.action_bins} action ids.")
    prompt = encode_prompt("put the carrot on the plate", tok)
    ids, mask = pad_batch([prompt], tok.pad_id, len(prompt) + 4)
    ids = jnp.asarray(ids)
    mask = jnp.asarray(mask)
    frames = jnp.asarray(synthetic_frames(m, s))[None]  # (1, M, S, S, 3)

    t0 = time.perf_counter()
    params = cronus.run_once(lambda r: cronus.init_params(model, r), jax.random.key(config.seed))
    report = {"config": config.variant, "init_s": round(time.perf_counter() - t0, 2)}

    action_tok = cronus.action_tokenizer(model_config)
    target_actions = jnp.linspace(-0.9, 0.9, model_config.decoder.action_dim)[None]
    s1_ids, s1_mask, s1_target = cronus.append_actions(ids, mask, target_actions, action_tok, tok.pad_id)
    s1 = cronus.PretrainBatch(frames[:, -1], s1_ids, s1_mask, s1_target)
    s1_loss, s1_metrics = jax.jit(lambda p: cronus.pretrain_loss(model, p, s1))(params)
    report["stage1"] = {"input_ids": list(s1_ids.shape), "loss": float(s1_loss),
                        "token_accuracy": float(s1_metrics["token_accuracy"])}

    actions = jnp.zeros((1, model_config.decoder.chunk_length, model_config.decoder.action_dim))
    batch = cronus.PostTrainBatch(frames, ids, mask, actions)
    loss_fn = lambda p: cronus.post_train_loss(model, p, batch, jax.random.key(1))[0]  # noqa: E731
    loss, grads = jax.jit(jax.value_and_grad(loss_fn))(params)
    grad_norm = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree_util.tree_leaves(grads)))
    report["stage2"] = {"images": list(frames.shape), "loss": float(loss), "grad_norm": float(grad_norm)}

    step = jax.jit(lambda p, fifo, img, r: policy_step(model, p, fifo, img, ids, mask, r))
    fifo = fifo_init(1, model_config)
    steps = []
    for i in range(3):
        t0 = time.perf_counter()
        chunk, fifo = step(params, fifo, frames[:, min(i, m - 1)], jax.random.key(10 + i))
        chunk.block_until_ready()
        steps.append({"action_chunk": list(chunk.shape), "fifo_count": int(fifo.count[0]),
                      "seconds": round(time.perf_counter() - t0, 3)})
    report["policy_steps"] = steps
    for key, value in report.items():
        print(f"{key}: {json.dumps(value)}")


if __name__ == "__main__":
    run(main)
