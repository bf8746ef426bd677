"""Our schedule and DDPM/DDIM updates against diffusers' PyTorch schedulers (an independent reference)."""

import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

from cronus_jax.model import diffusion  # noqa: E402


def _eps(x, t, xp=np):
    """A fixed, nonlinear stand-in for a noise predictor, the same function on both sides."""
    return xp.tanh(1.3 * x + 0.01 * t) - 0.2 * xp.sin(x * (t + 1) / 50.0)


def test_cosine_betas_match_diffusers():
    ref = diffusers.DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    ours = diffusion.make_schedule("squaredcos_cap_v2", 100)
    np.testing.assert_allclose(np.asarray(ours.betas), ref.betas.numpy(), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(ours.alphas_cumprod), ref.alphas_cumprod.numpy(), rtol=1e-5, atol=1e-9)


def test_ddim_ten_steps_matches_diffusers():
    ref = diffusers.DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=False,
                                  set_alpha_to_one=True, prediction_type="epsilon", timestep_spacing="leading")
    ref.set_timesteps(10)
    ours = diffusion.make_schedule("squaredcos_cap_v2", 100, sample_steps=10)
    np.testing.assert_array_equal(ref.timesteps.numpy(), np.asarray(ours.timesteps)[::-1])

    x0 = np.random.default_rng(0).normal(size=(3, 16, 7)).astype(np.float32)
    x_ref = torch.from_numpy(x0.astype(np.float64))
    for t in ref.timesteps:
        eps = torch.from_numpy(_eps(x_ref.numpy(), int(t)))
        x_ref = ref.step(eps, t, x_ref, eta=0.0).prev_sample

    eps_fn = lambda x, t: _eps(x, t[:, None, None].astype(jnp.float32), jnp)  # noqa: E731
    for unroll in (False, True):  # the while loop and the straight-line form give the same chain
        out = diffusion.ddim_sample(eps_fn, ours, jnp.asarray(x0), unroll=unroll)
        np.testing.assert_allclose(np.asarray(out), x_ref.numpy(), rtol=1e-4, atol=1e-4, err_msg=f"unroll={unroll}")


def test_ddpm_step_matches_diffusers_with_the_same_noise():
    ref = diffusers.DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=False,
                                  variance_type="fixed_small", prediction_type="epsilon")
    ref.set_timesteps(100)
    ours = diffusion.make_schedule("squaredcos_cap_v2", 100)
    rng = np.random.default_rng(1)
    for t in (99, 57, 10, 1, 0):
        x = rng.normal(size=(2, 16, 7))
        eps = _eps(x, t)
        seed = 1234 + t
        want = ref.step(torch.from_numpy(eps), t, torch.from_numpy(x),
                        generator=torch.Generator().manual_seed(seed)).prev_sample.numpy()
        # diffusers draws its variance noise from the generator; draw the same numbers here
        noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64).numpy()
        got = diffusion.ddpm_step(ours, jnp.asarray(x, jnp.float32), jnp.asarray(t), jnp.asarray(eps, jnp.float32),
                                  jnp.asarray(noise, jnp.float32))
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-4, err_msg=f"t={t}")
