"""Schedules, respacing and samplers, against closed forms and oracle noise predictors."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cronus_jax.model import diffusion


def _alpha_bar(s):
    return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


def test_cosine_schedule_telescopes_to_alpha_bar():
    s = diffusion.make_schedule("squaredcos_cap_v2", 100)
    expected = np.array([_alpha_bar((i + 1) / 100) / _alpha_bar(0) for i in range(100)])
    # every beta but the capped last one is uncapped, so the product telescopes exactly
    np.testing.assert_allclose(np.asarray(s.alphas_cumprod)[:-1], expected[:-1], rtol=1e-5)
    assert float(s.betas[-1]) == pytest.approx(0.999)
    assert np.all(np.diff(np.asarray(s.alphas_cumprod)) < 0)


def test_ddim_respacing_keeps_the_chosen_alphas():
    full = diffusion.make_schedule("squaredcos_cap_v2", 100)
    ddim = diffusion.make_schedule("squaredcos_cap_v2", 100, sample_steps=10)
    np.testing.assert_array_equal(np.asarray(ddim.timesteps), np.arange(0, 100, 10))
    np.testing.assert_allclose(np.asarray(ddim.alphas_cumprod), np.asarray(full.alphas_cumprod)[::10], rtol=1e-6)
    np.testing.assert_allclose(np.cumprod(1 - np.asarray(ddim.betas, np.float64)), np.asarray(ddim.alphas_cumprod),
                               rtol=1e-5)
    with pytest.raises(ValueError, match="cannot space 100 diffusion steps into exactly 45"):
        diffusion.respaced_timesteps(100, 45)


def test_q_sample_matches_closed_form():
    s = diffusion.make_schedule("squaredcos_cap_v2", 100)
    x0 = jnp.ones((3, 4, 2))
    noise = jnp.full((3, 4, 2), 2.0)
    t = jnp.array([0, 50, 99])
    xt = diffusion.q_sample(s, x0, t, noise)
    acp = np.asarray(s.alphas_cumprod)[[0, 50, 99]]
    np.testing.assert_allclose(np.asarray(xt)[:, 0, 0], np.sqrt(acp) + 2 * np.sqrt(1 - acp), rtol=1e-6)


def _oracle(schedule_full, x0):
    """The exact noise predictor for a point mass at x0, indexed by the original timestep."""

    def eps_fn(x, t):
        acp = schedule_full.alphas_cumprod[t].reshape(-1, 1, 1)
        return (x - jnp.sqrt(acp) * x0) / jnp.sqrt(1 - acp)

    return eps_fn


def test_ddim_with_oracle_recovers_the_target():
    full = diffusion.make_schedule("squaredcos_cap_v2", 100)
    x0 = jax.random.uniform(jax.random.key(0), (4, 16, 7), minval=-1, maxval=1)
    noise = jax.random.normal(jax.random.key(1), x0.shape)
    for steps in (10, 100):
        schedule = diffusion.make_schedule("squaredcos_cap_v2", 100, sample_steps=steps)
        out = jax.jit(lambda n: diffusion.ddim_sample(_oracle(full, x0), schedule, n))(noise)
        np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=2e-4)


def test_ddpm_with_oracle_recovers_the_target():
    full = diffusion.make_schedule("squaredcos_cap_v2", 100)
    x0 = jax.random.uniform(jax.random.key(2), (2, 16, 7), minval=-1, maxval=1)
    noise = jax.random.normal(jax.random.key(3), x0.shape)
    out = diffusion.ddpm_sample(_oracle(full, x0), full, noise, jax.random.key(4))
    np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=2e-4)


def test_ddim_with_a_wrong_predictor_does_not_recover():
    """Guards the oracle tests: a sampler that ignored the predictor would pass them trivially."""
    full = diffusion.make_schedule("squaredcos_cap_v2", 100)
    x0 = jnp.full((1, 16, 7), 0.5)
    schedule = diffusion.make_schedule("squaredcos_cap_v2", 100, sample_steps=10)
    out = diffusion.ddim_sample(_oracle(full, -x0), schedule, jnp.ones_like(x0))
    assert float(jnp.max(jnp.abs(out - x0))) > 0.5


def test_guidance_formula():
    c, u = jnp.array([1.0, 2.0]), jnp.array([0.5, -1.0])
    np.testing.assert_allclose(diffusion.guided(c, u, 1.0), c)
    np.testing.assert_allclose(diffusion.guided(c, u, 0.0), u)
    np.testing.assert_allclose(diffusion.guided(c, u, 1.5), u + 1.5 * (c - u))
