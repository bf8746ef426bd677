"""Gaussian diffusion over action chunks: schedules, q_sample, DDPM and DDIM sampling, guidance.

Pure functions over a `Schedule` pytree. The noise predictor is any `eps_fn(x_t, t) -> eps` where `t`
is the *original* timestep index (0..train_steps-1), also after DDIM respacing.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

EpsFn = Callable[[jax.Array, jax.Array], jax.Array]


class Schedule(NamedTuple):
    betas: jax.Array  # (S,)
    alphas_cumprod: jax.Array  # (S,)
    timesteps: jax.Array  # (S,) the original index of each step (identity before respacing)


def beta_schedule(name: str, steps: int) -> np.ndarray:
    """float64 betas. `squaredcos_cap_v2`: the cosine schedule of Nichol & Dhariwal, capped at 0.999."""
    if name == "squaredcos_cap_v2":
        def alpha_bar(s: float) -> float:
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

        return np.array([min(1 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), 0.999)
                         for i in range(steps)], np.float64)
    if name == "linear":
        scale = 1000 / steps
        return np.linspace(scale * 1e-4, scale * 0.02, steps, dtype=np.float64)
    raise ValueError(f"beta schedule {name!r}; expected 'squaredcos_cap_v2' or 'linear'.")


def make_schedule(name: str = "squaredcos_cap_v2", steps: int = 100, sample_steps: int | None = None
                  ) -> Schedule:
    """The training schedule, or with `sample_steps` its DDIM respacing: the kept steps' alphas_cumprod
    are unchanged and their betas recomputed from them. Built in float64 on the host."""
    acp = np.cumprod(1.0 - beta_schedule(name, steps))
    timesteps = np.arange(steps)
    if sample_steps is not None:
        timesteps = respaced_timesteps(steps, sample_steps)
        acp = acp[timesteps]
    betas = 1.0 - acp / np.concatenate([[1.0], acp[:-1]])
    return Schedule(jnp.asarray(betas, jnp.float32), jnp.asarray(acp, jnp.float32),
                    jnp.asarray(timesteps, jnp.int32))


def respaced_timesteps(train_steps: int, sample_steps: int) -> np.ndarray:
    """The `ddimN` spacing: the smallest integer stride whose range(0, T, stride) has N entries."""
    for stride in range(1, train_steps + 1):
        if len(range(0, train_steps, stride)) == sample_steps:
            return np.arange(0, train_steps, stride)
    raise ValueError(f"cannot space {train_steps} diffusion steps into exactly {sample_steps} DDIM steps "
                     "with an integer stride.")


def _per_sample(values: jax.Array, index: jax.Array, like: jax.Array) -> jax.Array:
    return values[index].reshape((-1,) + (1,) * (like.ndim - 1))


def q_sample(schedule: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """x_t = sqrt(acp_t) x0 + sqrt(1 - acp_t) noise, with t (B,) indices into the schedule."""
    acp = _per_sample(schedule.alphas_cumprod, t, x0)
    return jnp.sqrt(acp) * x0 + jnp.sqrt(1.0 - acp) * noise


def predict_x0(schedule: Schedule, x_t: jax.Array, i: jax.Array, eps: jax.Array) -> jax.Array:
    acp = _per_sample(schedule.alphas_cumprod, i, x_t)
    return (x_t - jnp.sqrt(1.0 - acp) * eps) / jnp.sqrt(acp)


def guided(eps_cond: jax.Array, eps_uncond: jax.Array, scale: float) -> jax.Array:
    """Classifier-free guidance over the whole chunk: eps_u + s (eps_c - eps_u)."""
    return eps_uncond + scale * (eps_cond - eps_uncond)


def _acp_prev(schedule: Schedule, i: jax.Array) -> jax.Array:
    return jnp.where(i > 0, schedule.alphas_cumprod[jnp.maximum(i - 1, 0)], 1.0)


def ddim_step(schedule: Schedule, x: jax.Array, i: jax.Array, eps: jax.Array, eta: float = 0.0,
              noise: jax.Array | None = None, clip: float | None = None) -> jax.Array:
    """x at schedule step i -> step i - 1 (step -1 is the clean sample); `noise` is used when eta > 0. `clip`:
    the predicted clean sample is clipped to [-clip, clip] (diffusers' `clip_sample`), which bounds what an
    imprecise eps becomes at the noisiest steps, where x0 = (x - sqrt(1 - acp) eps) / sqrt(acp) amplifies it."""
    x0 = predict_x0(schedule, x, jnp.full((x.shape[0],), i, jnp.int32), eps)
    if clip is not None:
        x0 = jnp.clip(x0, -clip, clip)
    acp, acp_prev = schedule.alphas_cumprod[i], _acp_prev(schedule, i)
    sigma = eta * jnp.sqrt((1 - acp_prev) / (1 - acp)) * jnp.sqrt(1 - acp / acp_prev)
    out = jnp.sqrt(acp_prev) * x0 + jnp.sqrt(1 - acp_prev - sigma**2) * eps
    return out if noise is None else out + sigma * noise


def ddpm_step(schedule: Schedule, x: jax.Array, i: jax.Array, eps: jax.Array, noise: jax.Array) -> jax.Array:
    """Ancestral step i -> i - 1: the posterior mean plus its fixed small standard deviation times
    `noise` (no noise on the last step)."""
    x0 = predict_x0(schedule, x, jnp.full((x.shape[0],), i, jnp.int32), eps)
    acp, acp_prev, beta = schedule.alphas_cumprod[i], _acp_prev(schedule, i), schedule.betas[i]
    mean = beta * jnp.sqrt(acp_prev) / (1 - acp) * x0 + (1 - acp_prev) * jnp.sqrt(1 - beta) / (1 - acp) * x
    std = jnp.sqrt(beta * (1 - acp_prev) / (1 - acp))
    return mean + jnp.where(i > 0, std, 0.0) * noise


def is_row_keys(rng: jax.Array) -> bool:
    """Whether `rng` is a batch of keys (typed keys (B,), or raw uint32 keys (B, 2)) rather than one key."""
    typed = jnp.issubdtype(rng.dtype, jax.dtypes.prng_key)
    return rng.ndim == (1 if typed else 2)


def row_keys(rng: jax.Array, rows: int) -> jax.Array:
    """One key per row: `rng` itself if it is a batch of `rows` keys, else row i's key is `fold_in(rng, i)`.

    Per-row keys make a row's draws depend on its own key alone, never on the batch it sits in."""
    if is_row_keys(rng):
        if rng.shape[0] != rows:
            raise ValueError(f"{rng.shape[0]} row keys for {rows} rows; expected one key per row.")
        return rng
    return jax.vmap(lambda i: jax.random.fold_in(rng, i))(jnp.arange(rows))


def normal_rows(keys: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
    """(B,) row keys -> (B, *shape) standard normal draws, row i from key i only."""
    return jax.vmap(lambda k: jax.random.normal(k, shape, dtype))(keys)


def _sample(step, eps_fn: EpsFn, schedule: Schedule, noise: jax.Array, rng: jax.Array, unroll: bool = False
            ) -> jax.Array:
    """`rng`: one key, or one key per row (then each row's fresh noise depends on its key alone)."""
    b = noise.shape[0]
    keys = row_keys(rng, b)

    def body(x, i):
        eps = eps_fn(x, schedule.timesteps[jnp.full((b,), i, jnp.int32)])
        step_keys = jax.vmap(lambda k: jax.random.fold_in(k, i))(keys)
        fresh = normal_rows(step_keys, x.shape[1:], x.dtype)
        return step(schedule, x, i, eps, fresh), None

    x, _ = jax.lax.scan(body, noise, jnp.arange(int(schedule.betas.shape[0]) - 1, -1, -1), unroll=unroll)
    return x


def ddim_sample(eps_fn: EpsFn, schedule: Schedule, noise: jax.Array, eta: float = 0.0,
                rng: jax.Array | None = None, unroll: bool = False, clip: float | None = None) -> jax.Array:
    """DDIM from x_T = noise down through every step of `schedule` (build it with `sample_steps`); no clipping
    unless `clip` (see `ddim_step`). `unroll` writes the steps out as straight-line code instead of a while loop
    (same values; on the GPU a loop-free program can be captured whole as one CUDA graph)."""
    if eta > 0 and rng is None:
        raise ValueError("ddim_sample with eta > 0 needs an rng key.")
    step = lambda s, x, i, eps, fresh: ddim_step(s, x, i, eps, eta, fresh if eta > 0 else None, clip)  # noqa: E731
    return _sample(step, eps_fn, schedule, noise, jax.random.key(0) if rng is None else rng, unroll)


def ddpm_sample(eps_fn: EpsFn, schedule: Schedule, noise: jax.Array, rng: jax.Array) -> jax.Array:
    """Ancestral sampling with the fixed small (posterior) variance over every training step."""
    return _sample(ddpm_step, eps_fn, schedule, noise, rng)
