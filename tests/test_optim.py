"""The optimiser's options on a toy parameter tree: freezing by path, accumulation, schedules, EMA, remat."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cronus_jax.model.config import ConfigError
from cronus_jax.model.layers import Implementation
from cronus_jax.train.config import base_config
from cronus_jax.train.optim import make_optimizer

PARAMS = {"params": {"backbone": {"vision": {"w": jnp.ones((3,))}, "llm": {"w": jnp.ones((3,))}},
                     "dit": {"w": jnp.ones((3,))}}}


def _optim(**overrides):
    optim = base_config("post_train", "qwen05b").optim
    optim.update(overrides)
    return optim


def _grads(scale=1.0):
    return jax.tree_util.tree_map(lambda x: scale * jnp.arange(1.0, 4.0), PARAMS)


def test_release_defaults_are_adamw_with_clipping():
    optim = _optim()
    assert (optim.lr, optim.schedule, optim.clip, optim.weight_decay, optim.warmup_steps) == (4e-5, "constant", 1.0, 0.0, 0)
    tx, schedule = make_optimizer(optim, 100, PARAMS)
    state = tx.init(PARAMS)
    updates, _ = tx.update(_grads(100.0), state, PARAMS)
    # the first AdamW step moves every coordinate by lr (the normalised moment is +-1), whatever the clip
    np.testing.assert_allclose(np.asarray(updates["params"]["dit"]["w"]), -4e-5, rtol=1e-4)
    assert float(schedule(0)) == float(schedule(99)) == pytest.approx(4e-5)


def test_freezing_by_path_leaves_matching_parameters_untouched():
    tx, _ = make_optimizer(_optim(freeze=("params/backbone/vision",)), 10, PARAMS)
    updates, _ = tx.update(_grads(), tx.init(PARAMS), PARAMS)
    assert np.all(np.asarray(updates["params"]["backbone"]["vision"]["w"]) == 0)
    assert np.all(np.asarray(updates["params"]["backbone"]["llm"]["w"]) != 0)
    with pytest.raises(ConfigError, match="freezes every parameter"):
        make_optimizer(_optim(freeze=("params",)), 10, PARAMS)
    with pytest.raises(ConfigError, match="not a valid regular expression"):
        make_optimizer(_optim(freeze=("params/(",)), 10, PARAMS)


def test_gradient_accumulation_equals_one_step_on_the_mean_gradient():
    acc, _ = make_optimizer(_optim(grad_accum=2, clip=1e9), 10, PARAMS)
    one, _ = make_optimizer(_optim(clip=1e9), 10, PARAMS)
    state = acc.init(PARAMS)
    g1, g2 = _grads(1.0), _grads(3.0)
    u1, state = acc.update(g1, state, PARAMS)
    assert all(np.all(np.asarray(x) == 0) for x in jax.tree_util.tree_leaves(u1))  # nothing until k grads
    u2, _ = acc.update(g2, state, PARAMS)
    mean = jax.tree_util.tree_map(lambda a, b: (a + b) / 2, g1, g2)
    ref, _ = one.update(mean, one.init(PARAMS), PARAMS)
    for a, b in zip(jax.tree_util.tree_leaves(u2), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


def test_linear_and_warmup_schedules():
    _, linear = make_optimizer(_optim(schedule="linear"), 100, PARAMS)
    assert float(linear(0)) == pytest.approx(4e-5) and float(linear(50)) == pytest.approx(2e-5)
    _, warm = make_optimizer(_optim(schedule="constant", warmup_steps=10), 100, PARAMS)
    assert float(warm(0)) == 0.0 and float(warm(5)) == pytest.approx(2e-5) and float(warm(50)) == pytest.approx(4e-5)


def test_ema_tracks_the_params():
    from cronus_jax.train.state import TrainState, train_step

    class Toy:
        config = None

    params = {"params": {"w": jnp.array([1.0, -2.0])}}
    tx = optax.sgd(0.5)
    state = TrainState(jnp.zeros((), jnp.int32), params, tx.init(params), params, jax.random.PRNGKey(0))

    import cronus_jax.train.state as st

    original = st.loss_and_metrics
    st.loss_and_metrics = lambda model, stage, p, batch, rng: (jnp.sum(p["params"]["w"] ** 2),
                                                                {"loss": jnp.sum(p["params"]["w"] ** 2)})
    try:
        new, metrics = train_step(state, None, model=Toy(), tx=tx, schedule=optax.constant_schedule(0.5),
                                  stage="post_train", ema_decay=0.9)
    finally:
        st.loss_and_metrics = original
    np.testing.assert_allclose(np.asarray(new.params["params"]["w"]), [0.0, 0.0])  # w - 0.5 * 2w
    np.testing.assert_allclose(np.asarray(new.ema["params"]["w"]), [0.9, -1.8])
    assert int(new.step) == 1 and float(metrics["grad_norm"]) == pytest.approx(np.sqrt(4 + 16))


def test_remat_changes_nothing_but_memory(tiny_config):
    """Every remat setting gives the unrematerialised gradients (what each recomputes:
    tests/test_bench.py, from the matmuls it executes)."""
    from cronus_jax.model import cronus
    from cronus_jax.model.layers import REMAT_POLICIES

    plain = cronus.CronusVLA(tiny_config)
    params = cronus.run_once(lambda r: cronus.init_params(plain, r), jax.random.key(0))
    chunk = jax.random.normal(jax.random.key(1), (2, tiny_config.num_frames, tiny_config.llm.width))
    actions = jax.random.uniform(jax.random.key(2), (2, 16, 7))

    def grads(model):
        return jax.jit(jax.grad(lambda p: cronus.diffusion_loss(model, p, chunk, actions, jax.random.key(3))))(params)

    expected = jax.tree_util.tree_leaves(grads(plain))
    for remat in (True,) + REMAT_POLICIES[1:]:
        for a, b in zip(expected, jax.tree_util.tree_leaves(grads(cronus.CronusVLA(tiny_config, Implementation(remat=remat))))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match=r"remat 'dots'; expected True, False or one of \('nothing_saveable'"):
        jax.eval_shape(lambda: cronus.init_params(cronus.CronusVLA(tiny_config, Implementation(remat="dots")), jax.random.key(0)))


def test_fused_attention_policy_keeps_cudnn_attention_forward_out_of_the_backward_pass(tiny_config):
    """remat "dots_and_fused_attention_saveable" with cuDNN's attention, traced on the CPU: the step runs cuDNN's
    attention forward kernel as often as without remat, where "dots_with_no_batch_dims_saveable" reruns it once more
    in every backbone layer's backward pass (compiled for an H100, BENCHMARKS.md counts the same)."""
    import sys
    from pathlib import Path

    from cronus_jax.model import cronus
    from cronus_jax.model.layers import FUSED_ATTENTION_FORWARD
    from cronus_jax.train.state import loss_and_metrics

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from train_step import synthetic_batch

    batch = jax.eval_shape(lambda: synthetic_batch("pretrain", tiny_config, 2))

    def forward_kernels(remat):
        model = cronus.CronusVLA(tiny_config, Implementation(jnp.bfloat16, remat=remat, attention="cudnn"))
        params = jax.eval_shape(lambda: cronus.init_params(model, jax.random.key(0)))
        loss = lambda p, b: loss_and_metrics(model, "pretrain", p, b, jax.random.key(1))[0]  # noqa: E731
        return str(jax.make_jaxpr(jax.grad(loss))(params, batch)).count(f" {FUSED_ATTENTION_FORWARD}[")

    plain = forward_kernels(False)
    assert plain > 0
    assert forward_kernels("dots_and_fused_attention_saveable") == plain
    assert forward_kernels("dots_with_no_batch_dims_saveable") > plain


def test_lr_scales_by_path_scale_each_parts_first_step():
    """'backbone/vision=0.1,dit=0': AdamW's first step moves each coordinate by lr x its part's scale; unmatched
    parts keep the lr, and the clip's norm stays global (the same gradients clipped together)."""
    tx, _ = make_optimizer(_optim(lr_scales="backbone/vision=0.1,dit=0"), 10, PARAMS)
    updates, _ = tx.update(_grads(100.0), tx.init(PARAMS), PARAMS)
    np.testing.assert_allclose(np.asarray(updates["params"]["backbone"]["vision"]["w"]), -4e-6, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(updates["params"]["backbone"]["llm"]["w"]), -4e-5, rtol=1e-4)
    assert np.all(np.asarray(updates["params"]["dit"]["w"]) == 0)
    frozen, _ = make_optimizer(_optim(lr_scales="llm=0.5", freeze=("params/dit",)), 10, PARAMS)
    updates, _ = frozen.update(_grads(), frozen.init(PARAMS), PARAMS)
    assert np.all(np.asarray(updates["params"]["dit"]["w"]) == 0)
    np.testing.assert_allclose(np.asarray(updates["params"]["backbone"]["llm"]["w"]), -2e-5, rtol=1e-4)
    for bad in ("backbone", "backbone=fast", "=0.1", "backbone=-1", "(=0.1"):
        with pytest.raises(ConfigError, match="optim.lr_scales"):
            make_optimizer(_optim(lr_scales=bad), 10, PARAMS)
