"""The train state pytree and the pure train step."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from cronus_jax.model import cronus

STAGES = ("pretrain", "post_train", "finetune")


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar
    params: Any  # float32 master weights
    opt_state: Any
    ema: Any  # EMA of params, or None
    rng: jax.Array  # raw uint32 key; each step folds in its step number, so a resume replays exactly


def init_state(model: cronus.CronusVLA, tx: optax.GradientTransformation, seed: int, use_ema: bool,
               params: Any | None = None) -> TrainState:
    rng = jax.random.PRNGKey(seed)
    if params is None:
        params = cronus.init_params(model, jax.random.fold_in(rng, 1))
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                      ema=jax.tree_util.tree_map(jnp.copy, params) if use_ema else None, rng=rng)


def loss_and_metrics(model: cronus.CronusVLA, stage: str, params: Any, batch: Any, rng: jax.Array):
    if stage == "pretrain":
        return cronus.pretrain_loss(model, params, batch)
    return cronus.post_train_loss(model, params, batch, rng)


def train_step(state: TrainState, batch: Any, *, model: cronus.CronusVLA, tx: optax.GradientTransformation,
               schedule: optax.Schedule, stage: str, ema_decay: float | None) -> tuple[TrainState, dict]:
    rng = jax.random.fold_in(state.rng, state.step)
    grad_fn = jax.value_and_grad(lambda p: loss_and_metrics(model, stage, p, batch, rng), has_aux=True)
    (_, metrics), grads = grad_fn(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ema = state.ema
    if ema is not None:
        ema = jax.tree_util.tree_map(lambda e, p: ema_decay * e + (1 - ema_decay) * p, ema, params)
    metrics = {**metrics, "grad_norm": optax.global_norm(grads), "lr": schedule(state.step)}
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema=ema), metrics
