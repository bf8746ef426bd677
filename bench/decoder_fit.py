"""How precisely the action decoder (modulator, DiT, DDIM with guidance) reproduces conditioned chunks, against its
training steps, with the backbone taken out: fixed random feature chunks stand in for the frames' features.

    python bench/decoder_fit.py --variant tiny --lr 1e-3 --steps 4000 --states 256 --at 500 1000 2000 4000

Each of `--states` feature chunks (B, M, D) ~ N(0, 1) has its own target chunk in the normalised action range: a
linear motion per dim in [-1, 1] and a gripper (0 or 1) that switches at most once. The decoder trains on them with
the post-training loss (`cronus.diffusion_loss`) and AdamW; at each `--at` step it samples the first 64 states'
chunks with `cronus.sample_actions` (the evaluation sampler, guidance 1 and the config's) and reports the mean
absolute error of the motion dims, of the first action, and how often the gripper's open state is wrong. The loss at
which the samples become precise is what a closed-loop policy's training loss is read against.
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from report import print_table, write_result

from cronus_jax.model import cronus, presets
from cronus_jax.model.config import CronusConfig

SAMPLED_STATES = 64


def conditioned_chunks(states: int, frames: int, width: int, chunk: int, action_dim: int, seed: int = 0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(states, M, D) unit-normal feature chunks and (states, K, A) targets: linear motions clipped to [-1, 1]
    and a 0/1 gripper switching once somewhere in or after the chunk."""
    rng = np.random.default_rng(seed)
    features = rng.normal(size=(states, frames, width)).astype(np.float32)
    start = rng.uniform(-1, 1, (states, 1, action_dim - 1))
    slope = rng.uniform(-0.1, 0.1, (states, 1, action_dim - 1))
    motion = np.clip(start + slope * np.arange(chunk)[None, :, None], -1, 1)
    switch = rng.integers(0, 2 * chunk, (states, 1))
    first = rng.integers(0, 2, (states, 1))
    gripper = np.where(np.arange(chunk)[None] < switch, first, 1 - first)[..., None]
    return features, np.concatenate([motion, gripper], -1).astype(np.float32)


def sample_errors(sampled: np.ndarray, targets: np.ndarray) -> dict[str, float]:
    error = np.abs(sampled - targets)
    return {"motion_mae": float(error[..., :-1].mean()), "first_action_mae": float(error[:, 0, :-1].mean()),
            "gripper_wrong": float(np.mean((sampled[..., -1] > 0.5) != (targets[..., -1] > 0.5)))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--variant", default="tiny")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--states", type=int, default=256)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--at", type=int, nargs="+", default=[500, 1000, 2000, 4000], help="steps at which to sample")
    p.add_argument("--out", default=None, help="write the result here as JSON")
    args = p.parse_args(argv)
    if args.states < SAMPLED_STATES or args.steps < 1 or args.lr <= 0 or args.batch < 1:
        p.error(f"--states must be >= {SAMPLED_STATES}, --steps and --batch >= 1 and --lr > 0.")
    config = CronusConfig.from_dict(presets.model_preset(args.variant))
    model = cronus.CronusVLA(config)
    params = cronus.init_params(model, jax.random.key(0))
    features, targets = (jnp.asarray(x) for x in conditioned_chunks(
        args.states, config.num_frames, config.llm.width, config.decoder.chunk_length, config.decoder.action_dim))
    optimizer = optax.adamw(optax.warmup_cosine_decay_schedule(0.0, args.lr, min(200, args.steps // 10), args.steps),
                            weight_decay=0.0)
    opt_state = optimizer.init(params)

    @jax.jit
    def train_step(params, opt_state, key):
        pick, noise = jax.random.split(key)
        rows = jax.random.randint(pick, (args.batch,), 0, args.states)
        loss, grads = jax.value_and_grad(
            lambda p: cronus.diffusion_loss(model, p, features[rows], targets[rows], noise))(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    @jax.jit
    def sample(params, scale):
        return cronus.sample_actions(model, params, features[:SAMPLED_STATES], jax.random.key(1), guidance_scale=scale)

    rows, losses, start = [], [], time.perf_counter()
    for step in range(1, args.steps + 1):
        params, opt_state, loss = train_step(params, opt_state, jax.random.key(step))
        losses.append(float(loss))
        if step in args.at or step == args.steps:
            for scale in (1.0, config.diffusion.guidance_scale):
                rows.append({"step": step, "loss": float(np.mean(losses[-100:])), "guidance": scale,
                             **sample_errors(np.asarray(sample(params, scale)), np.asarray(targets[:SAMPLED_STATES]))})
    print_table(rows, [("step", "step", "6d"), ("loss (last 100)", "loss", "16.4f"), ("guidance", "guidance", "9.1f"),
                       ("motion MAE", "motion_mae", "11.3f"), ("first-action MAE", "first_action_mae", "17.3f"),
                       ("gripper wrong", "gripper_wrong", "14.3f")],
                title=f"{args.variant} decoder on {args.states} conditioned chunks, lr {args.lr:g}, batch {args.batch}")
    write_result(args.out, {"bench": "decoder_fit", "variant": args.variant, "lr": args.lr, "states": args.states,
                            "batch": args.batch, "seconds": time.perf_counter() - start, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
