"""One pure control step of a batch of episodes: the FIFO of past frames' features, DDIM with guidance, and the
adaptive ensemble over recent chunks or chunked execution. `Policy` and the evaluation loop both run `act_step`."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from cronus_jax.inference import actions as act
from cronus_jax.inference.settings import InferenceSettings
from cronus_jax.model.config import CronusConfig
from cronus_jax.model.cronus import CronusVLA, Params, check_frames, sample_actions, to_unit_pixels


class FeatureFifo(NamedTuple):
    """The last M - 1 features per episode, newest at the end; `count` of them are real."""

    history: jax.Array  # (B, M - 1, D)
    count: jax.Array  # (B,) int32


def fifo_init(batch: int, config: CronusConfig, dtype=jnp.float32) -> FeatureFifo:
    return FeatureFifo(jnp.zeros((batch, config.num_past_frames, config.llm.width), dtype),
                       jnp.zeros((batch,), jnp.int32))


def fifo_reset(fifo: FeatureFifo, done: jax.Array) -> FeatureFifo:
    """Forget the history of rows where `done` (episode reset or a new instruction)."""
    return fifo._replace(count=jnp.where(done, 0, fifo.count))


def fifo_chunk(fifo: FeatureFifo, current: jax.Array) -> jax.Array:
    """(B, M, D) chunk for the decoder: missing past slots are front-padded with the oldest stored
    feature, or with the current one when nothing is stored yet."""
    p = fifo.history.shape[1]
    if p == 0:
        return current[:, None]
    slot = jnp.arange(p)
    first_real = p - fifo.count  # (B,)
    oldest_index = jnp.minimum(first_real, p - 1)
    oldest = jnp.take_along_axis(fifo.history, oldest_index[:, None, None], axis=1)[:, 0]
    oldest = jnp.where((fifo.count > 0)[:, None], oldest, current)
    past = jnp.where((slot[None] >= first_real[:, None])[..., None], fifo.history, oldest[:, None])
    return jnp.concatenate([past, current[:, None].astype(past.dtype)], axis=1)


def fifo_push(fifo: FeatureFifo, current: jax.Array) -> FeatureFifo:
    p = fifo.history.shape[1]
    if p == 0:
        return fifo
    history = jnp.concatenate([fifo.history[:, 1:], current[:, None].astype(fifo.history.dtype)], axis=1)
    return FeatureFifo(history, jnp.minimum(fifo.count + 1, p))


def policy_step(model: CronusVLA, params: Params, fifo: FeatureFifo, images: jax.Array, token_ids: jax.Array,
                text_mask: jax.Array, rng: jax.Array, **sample_kwargs) -> tuple[jax.Array, FeatureFifo]:
    """One control step: a backbone pass on the current frame only, past features from the FIFO, DDIM +
    guidance -> (normalised action chunk (B, K, A), updated FIFO)."""
    check_frames(images, model.config, None)
    current = model.apply(params, to_unit_pixels(images), token_ids, text_mask, method=CronusVLA.features)
    chunk = fifo_chunk(fifo, current)
    actions = sample_actions(model, params, chunk, rng, **sample_kwargs)
    return actions, fifo_push(fifo, current)


class ActState(NamedTuple):
    """A batch of episodes' history: past features, recent chunks (ensemble), the chunk being executed."""

    fifo: FeatureFifo
    ensemble: act.EnsembleState
    chunk: jax.Array  # (B, K, A) the newest planned chunk, normalised
    chunk_age: jax.Array  # (B,) int32 steps since it was planned


def act_init(batch: int, config: CronusConfig, horizon: int, settings: InferenceSettings) -> ActState:
    k, a = config.decoder.chunk_length, config.decoder.action_dim
    return ActState(fifo_init(batch, config, jnp.float32), act.ensemble_init(batch, horizon, k, a),
                    jnp.zeros((batch, k, a)), jnp.full((batch,), settings.chunk_steps, jnp.int32))


def act_reset(state: ActState, new: jax.Array, settings: InferenceSettings) -> ActState:
    """Forget the history of the rows where `new` (episode reset, changed instruction)."""
    return ActState(fifo_reset(state.fifo, new), act.ensemble_reset(state.ensemble, new), state.chunk,
                    jnp.where(new, settings.chunk_steps, state.chunk_age))


def act_step(model: CronusVLA, params: Any, state: ActState, images: jax.Array, ids: jax.Array,
             mask: jax.Array, rng: jax.Array, settings: InferenceSettings, bounds: tuple | None = None,
             **sample_kwargs) -> tuple[jax.Array, ActState]:
    """One pure control step on frames at the model's size -> (action (B, A), state); the action is
    unnormalised by `bounds` (`action_bounds`) where given, its gripper left in the dataset convention.

    Ensemble execution: every step runs the backbone on the current frame with the FIFO, samples a chunk
    (DDIM + guidance) and executes the adaptive ensemble of recent chunks. Chunk execution: `chunk_steps`
    actions of each chunk are executed, and the model runs only on steps where some row must replan (a
    real `cond`: rows usually replan together), so the FIFO holds the planning frames' features.
    `sample_kwargs` override the settings' (`unroll` for benchmarks)."""
    sample_kwargs = {**settings.sample_kwargs(model.config), **sample_kwargs}
    if settings.execution == "ensemble":
        chunk, fifo = policy_step(model, params, state.fifo, images, ids, mask, rng, **sample_kwargs)
        action, ensemble = act.ensemble_step(state.ensemble, chunk, settings.alpha)
        state = ActState(fifo, ensemble, chunk, jnp.zeros_like(state.chunk_age))
    else:
        action, state = _chunk_step(model, params, state, images, ids, mask, rng, settings, sample_kwargs)
    return (action if bounds is None else act.unnormalize(action, *bounds)), state


def _chunk_step(model, params, state: ActState, images, ids, mask, rng, settings: InferenceSettings,
                sample_kwargs: dict) -> tuple[jax.Array, ActState]:
    replan = state.chunk_age >= settings.chunk_steps

    def plan(_):
        chunk, fifo = policy_step(model, params, state.fifo, images, ids, mask, rng, **sample_kwargs)
        keep = lambda n, o: jnp.where(replan.reshape(replan.shape + (1,) * (o.ndim - 1)), n, o)  # noqa: E731
        return keep(chunk, state.chunk), jax.tree_util.tree_map(keep, fifo, state.fifo)

    chunk, fifo = jax.lax.cond(jnp.any(replan), plan, lambda _: (state.chunk, state.fifo), None)
    age = jnp.where(replan, 0, state.chunk_age)
    action = jnp.take_along_axis(chunk, age[:, None, None], axis=1)[:, 0]
    return action, ActState(fifo, state.ensemble, chunk, age + 1)
