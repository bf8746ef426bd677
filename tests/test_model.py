"""Behaviour of the tiny CronusVLA model: causality, padding, stop-gradient history, guidance, stage 1."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cronus_jax.inference.step import fifo_init, policy_step
from cronus_jax.model import cronus, diffusion
from cronus_jax.model.layers import Implementation
from cronus_jax.model.llm import CausalLM

B, T = 2, 12


@pytest.fixture(scope="module")
def model(tiny_config):
    return cronus.CronusVLA(tiny_config)


@pytest.fixture(scope="module")
def params(model):
    params = cronus.run_once(lambda r: cronus.init_params(model, r), jax.random.key(0))
    # The final DiT layer is zero-initialised (an untrained decoder predicts zero noise); give it
    # weights so that tests can see the decoder respond to its inputs.
    final = params["params"]["dit"]["final"]
    final["kernel"] = 0.1 * jax.random.normal(jax.random.key(1), final["kernel"].shape)
    return params


@pytest.fixture(scope="module")
def prompt():
    ids = jax.random.randint(jax.random.key(2), (B, T), 0, 259)
    return ids, jnp.ones((B, T), bool)


@pytest.fixture(scope="module")
def images(tiny_config):
    return jax.random.uniform(jax.random.key(3), (B, tiny_config.num_frames, 224, 224, 3))


# ---------------------------------------------------------------------------------------------------
# LLM: causality and padding


@pytest.fixture(scope="module")
def llm(tiny_config):
    module = CausalLM(tiny_config.llm)
    embeds = jax.random.normal(jax.random.key(4), (B, T, tiny_config.llm.width))
    variables = module.init(jax.random.key(5), embeds, jnp.ones((B, T), bool))
    return jax.jit(lambda e, m: module.apply(variables, e, m)), embeds


def test_changing_a_later_token_leaves_earlier_states_unchanged(llm):
    apply, embeds = llm
    mask = jnp.ones((B, T), bool)
    base = apply(embeds, mask)
    changed = apply(embeds.at[:, 7].add(3.0), mask)
    np.testing.assert_array_equal(np.asarray(base[:, :7]), np.asarray(changed[:, :7]))
    assert float(jnp.max(jnp.abs(base[:, 7:] - changed[:, 7:]))) > 1e-3


def test_right_padding_leaves_real_tokens_unchanged(llm):
    apply, embeds = llm
    real = 8
    mask = jnp.arange(T)[None].repeat(B, 0) < real
    junk = embeds.at[:, real:].set(jax.random.normal(jax.random.key(6), (B, T - real, embeds.shape[-1])))
    padded = apply(junk, mask)
    junk2 = embeds.at[:, real:].set(-5.0)
    padded2 = apply(junk2, mask)
    np.testing.assert_allclose(np.asarray(padded[:, :real]), np.asarray(padded2[:, :real]), atol=1e-5)
    # and equal to the unpadded sequence at the real positions (causality makes the tail irrelevant)
    np.testing.assert_allclose(np.asarray(padded[:, :real]),
                               np.asarray(apply(embeds, jnp.ones((B, T), bool))[:, :real]), atol=1e-5)


# ---------------------------------------------------------------------------------------------------
# Backbone: the learnable feature


def test_right_padding_does_not_change_the_learnable_feature(model, params, prompt, images):
    ids, _ = prompt
    features = jax.jit(lambda p, x, i, m: model.apply(p, x, i, m, method=cronus.CronusVLA.features))
    frame = images[:, -1]
    real = 9
    short_mask = jnp.arange(T)[None].repeat(B, 0) < real
    padded_ids = jnp.where(short_mask, ids, 258)
    f_pad = features(params, frame, padded_ids, short_mask)
    # whatever sits in the padded slots, the feature is the same
    f_junk = features(params, frame, jnp.where(short_mask, ids, 7), short_mask)
    np.testing.assert_allclose(np.asarray(f_pad), np.asarray(f_junk), atol=1e-5)
    f_full = features(params, frame, ids, jnp.ones((B, T), bool))
    assert float(jnp.max(jnp.abs(f_full - f_pad))) > 1e-4  # the feature sits at the last *real* token
    assert f_pad.shape == (B, model.config.llm.width)


# ---------------------------------------------------------------------------------------------------
# Stage 2: multi-frame regularisation


def _post_train_loss(model, prompt):
    ids, mask = prompt
    actions = jax.random.uniform(jax.random.key(7), (B, 16, 7), minval=-1, maxval=1)

    def loss(p, imgs):
        batch = cronus.PostTrainBatch(imgs, ids, mask, actions)
        return cronus.post_train_loss(model, p, batch, jax.random.key(8))[0]

    return loss, actions


@pytest.fixture(scope="module")
def loss_and_grads(model, params, prompt):
    ids, mask = prompt
    loss, actions = _post_train_loss(model, prompt)

    def reference(p, imgs, past_features):
        """The same loss with past features computed elsewhere and passed in as constants."""
        current = model.apply(p, imgs[:, -1], ids, mask, method=cronus.CronusVLA.features)
        chunk = jnp.concatenate([past_features, current[:, None]], axis=1)
        return cronus.diffusion_loss(model, p, chunk, actions, jax.random.key(8))

    return (jax.jit(jax.value_and_grad(loss, argnums=(0, 1))),
            jax.jit(jax.value_and_grad(reference, argnums=(0, 1))))


def test_past_frames_get_no_gradient_and_backbone_gradient_equals_constant_history(
        model, params, prompt, images, loss_and_grads):
    grad_fn, reference_fn = loss_and_grads
    ids, mask = prompt
    loss, (g_params, g_images) = grad_fn(params, images)
    g_images = np.asarray(g_images)
    assert np.all(g_images[:, :-1] == 0.0), "past frames must receive exactly zero gradient"
    assert np.abs(g_images[:, -1]).max() > 0.0, "the current frame must train the backbone"

    m = model.config.num_frames
    past_pixels = images[:, :-1].reshape((-1,) + images.shape[2:])
    rep = lambda x: jnp.repeat(x, m - 1, axis=0)  # noqa: E731
    past = model.apply(params, past_pixels, rep(ids), rep(mask), method=cronus.CronusVLA.features)
    ref_loss, (ref_params, _) = reference_fn(params, images, past.reshape(B, m - 1, -1))
    np.testing.assert_allclose(float(loss), float(ref_loss), rtol=1e-6)
    flat = jax.tree_util.tree_leaves_with_path(g_params)
    ref_flat = dict(jax.tree_util.tree_leaves_with_path(ref_params))
    for path, g in flat:
        ref = np.asarray(ref_flat[path])
        np.testing.assert_allclose(np.asarray(g), ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max() + 1e-12,
                                   err_msg=jax.tree_util.keystr(path))
    backbone_norm = sum(float(jnp.sum(g**2)) for g in jax.tree_util.tree_leaves(g_params["params"]["backbone"]))
    assert backbone_norm > 0.0


def test_scanned_layers_give_the_unrolled_loss_and_gradients(model, params, prompt, images, loss_and_grads):
    """scan_layers runs every layer stack (both ViTs, split at the feature block, the LLM and the DiT) as
    one lax.scan over stacked parameters, here under remat too: same parameter tree, loss and gradients."""
    scanned = cronus.CronusVLA(model.config, Implementation(remat=True, scan_layers=True))
    assert (jax.tree_util.tree_structure(cronus.abstract_params(scanned))
            == jax.tree_util.tree_structure(params))
    ids, mask = prompt

    def scans(m):
        jaxpr = jax.make_jaxpr(lambda p: m.apply(p, images[:, -1], ids, mask, method=cronus.CronusVLA.features))(params)
        return str(jaxpr).count(" scan[")

    assert (scans(model), scans(scanned)) == (0, 5)  # each ViT in two parts (split at the feature block), the LLM
    loss, (g_params, g_images) = loss_and_grads[0](params, images)
    scanned_loss, (scanned_params, scanned_images) = jax.jit(
        jax.value_and_grad(_post_train_loss(scanned, prompt)[0], argnums=(0, 1)))(params, images)
    np.testing.assert_allclose(float(scanned_loss), float(loss), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(scanned_images), np.asarray(g_images), rtol=1e-4,
                               atol=1e-4 * float(jnp.abs(g_images).max()))
    ref_flat = dict(jax.tree_util.tree_leaves_with_path(g_params))
    for path, g in jax.tree_util.tree_leaves_with_path(scanned_params):
        ref = np.asarray(ref_flat[path])
        np.testing.assert_allclose(np.asarray(g), ref, rtol=1e-4, atol=1e-4 * np.abs(ref).max() + 1e-12,
                                   err_msg=jax.tree_util.keystr(path))


def test_scanned_bf16_layers_stack_their_kernels_in_bf16_and_compute_the_same(tiny_config):
    """Under scan_layers the backward keeps the stacked weights; run_layers stacks the matmul kernels in the
    compute dtype, which each Dense casts them to anyway. Against a scan over the float32 stack: the same
    loss and gradients, bit for bit, and under remat the kept kernels are bf16, half the bytes."""
    import contextlib
    import io

    import flax.linen as nn
    import jax.ad_checkpoint

    from cronus_jax.model.layers import rematerialized, run_layers
    from cronus_jax.model.vision import ViTBlock

    c, bf16 = tiny_config.siglip, jnp.bfloat16
    block = rematerialized(ViTBlock, True)

    class Stack(nn.Module):
        @nn.compact
        def __call__(self, x):
            blocks = [block(c, bf16, "xla", name=f"blocks_{i}") for i in range(3)]
            return run_layers(blocks, x, scan=not self.is_initializing())

    def float32_stack_scan(params, x):  # the scan as it was: every leaf stacked as stored
        stacked = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *params["params"].values())
        template = block(c, bf16, "xla")
        return jax.lax.scan(lambda h, p: (template.apply({"params": p}, h), None), x, stacked)[0]

    x = jax.random.normal(jax.random.key(0), (2, 17, c.width), bf16)
    params = Stack().init(jax.random.key(1), x)
    assert {str(k.dtype) for k in jax.tree_util.tree_leaves(params)} == {"float32"}

    def loss(forward):
        return jax.jit(jax.value_and_grad(lambda p: jnp.sum(forward(p, x).astype(jnp.float32) ** 2)))

    value, grads = loss(Stack().apply)(params)
    ref_value, ref_grads = loss(float32_stack_scan)(params)
    np.testing.assert_array_equal(np.asarray(value), np.asarray(ref_value))
    for a, b in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(ref_grads)):
        assert a.dtype == b.dtype == jnp.float32
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    def kept(forward):
        printed = io.StringIO()
        with contextlib.redirect_stdout(printed):
            jax.ad_checkpoint.print_saved_residuals(lambda p: jnp.sum(forward(p, x).astype(jnp.float32)), params)
        return printed.getvalue()

    qkv = f"[3,{c.width},{3 * c.width}]"  # the stacked fused-qkv kernel
    kept_by_run_layers = kept(Stack().apply)
    assert f"bf16{qkv}" in kept_by_run_layers and f"f32{qkv}" not in kept_by_run_layers
    assert f"f32{qkv}" in kept(float32_stack_scan)


def test_decoder_output_depends_on_past_frames(model, params, prompt, images):
    ids, mask = prompt
    chunk_fn = jax.jit(lambda p, x: cronus.frame_features(model, p, x, ids, mask))
    eps_fn = jax.jit(lambda p, c: model.apply(p, jnp.zeros((B, 16, 7)), jnp.full((B,), 30), c,
                                              jnp.zeros((B,), bool), method=cronus.CronusVLA.predict_noise))
    perturbed = images.at[:, 0].set(1.0 - images[:, 0])
    base, moved = chunk_fn(params, images), chunk_fn(params, perturbed)
    np.testing.assert_array_equal(np.asarray(base[:, 1:]), np.asarray(moved[:, 1:]))
    assert float(jnp.max(jnp.abs(base[:, 0] - moved[:, 0]))) > 1e-4
    assert float(jnp.max(jnp.abs(eps_fn(params, base) - eps_fn(params, moved)))) > 1e-5


# ---------------------------------------------------------------------------------------------------
# Sampling


def test_guidance_scale_one_equals_the_conditional_prediction(model, params):
    c = model.config
    chunk = jax.random.normal(jax.random.key(9), (B, c.num_frames, c.llm.width))
    rng = jax.random.key(10)
    guided = cronus.sample_actions(model, params, chunk, rng, guidance_scale=1.0)

    schedule = diffusion.make_schedule(c.diffusion.beta_schedule, c.diffusion.train_steps, c.diffusion.sample_steps)
    cond = lambda x, t: model.apply(params, x, t, chunk, jnp.zeros((B,), bool),  # noqa: E731
                                    method=cronus.CronusVLA.predict_noise)
    noise, _ = cronus.sampler_draws(c, rng, B)
    conditional = diffusion.ddim_sample(cond, schedule, noise)
    np.testing.assert_allclose(np.asarray(guided), np.asarray(conditional), atol=1e-5)

    stronger = cronus.sample_actions(model, params, chunk, rng, guidance_scale=3.0)
    assert float(jnp.max(jnp.abs(stronger - guided))) > 1e-4  # guidance does act when scale != 1
    assert guided.shape == (B, c.decoder.chunk_length, c.decoder.action_dim)


def test_policy_step_fills_the_fifo_and_returns_a_chunk(model, params, prompt, images):
    ids, mask = prompt
    step = jax.jit(lambda p, f, x, r: policy_step(model, p, f, x, ids, mask, r))
    fifo = fifo_init(B, model.config)
    for i in range(model.config.num_frames + 1):
        actions, fifo = step(params, fifo, images[:, min(i, model.config.num_frames - 1)], jax.random.key(i))
    assert actions.shape == (B, 16, 7)
    np.testing.assert_array_equal(np.asarray(fifo.count), [model.config.num_past_frames] * B)
    assert np.all(np.isfinite(np.asarray(actions)))


def test_untrained_decoder_predicts_zero_noise(model):
    fresh = cronus.run_once(lambda r: cronus.init_params(model, r), jax.random.key(0))
    c = model.config
    chunk = jnp.ones((1, c.num_frames, c.llm.width))
    eps = model.apply(fresh, jnp.ones((1, 16, 7)), jnp.array([5]), chunk, jnp.array([False]),
                      method=cronus.CronusVLA.predict_noise)
    np.testing.assert_array_equal(np.asarray(eps), 0.0)


# ---------------------------------------------------------------------------------------------------
# Stage 1


def test_pretrain_loss_is_cross_entropy_on_action_tokens_only(model, params, prompt, images):
    ids, mask = prompt
    tok = cronus.action_tokenizer(model.config)
    actions = jnp.array([[0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 1.0], [0.0] * 7])
    s1_ids, s1_mask, target = cronus.append_actions(ids, mask, actions, tok, pad_id=258)
    loss_fn = jax.jit(lambda p, t: cronus.pretrain_loss(model, p, cronus.PretrainBatch(images[:, -1], s1_ids,
                                                                                       s1_mask, t)))

    def every_text_logit(m, pixels, ids, mask):  # the LM head on every text position, the image's dropped
        hidden, _ = m.backbone.hidden_states(pixels, ids, mask)
        patches = hidden.shape[1] - ids.shape[1]
        return m.backbone.llm.logits(jnp.concatenate([hidden[:, :1], hidden[:, 1 + patches:]], axis=1))

    logits = np.asarray(model.apply(params, images[:, -1], s1_ids, s1_mask, method=every_text_logit), np.float64)
    assert logits.shape == s1_ids.shape + (model.config.llm.vocab_size,)
    every_column = jnp.broadcast_to(jnp.arange(s1_ids.shape[1]), s1_ids.shape)
    gathered = model.apply(params, images[:, -1], s1_ids, s1_mask, every_column, method=cronus.CronusVLA.text_logits)
    np.testing.assert_allclose(np.asarray(gathered), logits, rtol=1e-5, atol=1e-5)
    ids_np = np.asarray(s1_ids)

    def reference(target_np):  # every column's logits, in float64
        nll, hits = [], []
        for b in range(B):
            for t in np.nonzero(target_np[b])[0]:
                row = logits[b, t - 1]  # logit t-1 predicts token t
                log_z = np.log(np.sum(np.exp(row - row.max()))) + row.max()
                nll.append(log_z - row[ids_np[b, t]])
                hits.append(np.argmax(row) == ids_np[b, t])
        return np.mean(nll), np.mean(hits), len(nll)

    # The batch append_actions builds, then one whose second row has three of its targets masked out (the
    # gathered columns are padded there), then a row with the first prompt token as an eighth target.
    fewer = np.asarray(target).copy()
    fewer[1, np.nonzero(fewer[1])[0][[0, 3, 6]]] = False
    more = np.asarray(target).copy()
    more[0, 1] = True
    for target_np, count in ((np.asarray(target), B * 7), (fewer, B * 7 - 3)):
        loss, metrics = loss_fn(params, jnp.asarray(target_np))
        want_loss, want_accuracy, n = reference(target_np)
        assert n == count
        np.testing.assert_allclose(float(loss), want_loss, rtol=1e-5)
        np.testing.assert_allclose(float(metrics["token_accuracy"]), want_accuracy, atol=1e-6)
        assert 0.0 <= float(metrics["action_l1"]) <= 2.0
    loss, _ = loss_fn(params, jnp.asarray(more))
    assert np.isnan(float(loss)), "a row with more targets than action_dim must not have some silently dropped"


# ---------------------------------------------------------------------------------------------------
# Errors a user can cause


def test_wrong_image_size_is_reported(model, params, prompt):
    ids, mask = prompt
    bad = jnp.zeros((B, model.config.num_frames, 256, 256, 3))
    batch = cronus.PostTrainBatch(bad, ids, mask, jnp.zeros((B, 16, 7)))
    with pytest.raises(ValueError, match=r"expected \('B', 4, 224, 224, 3\).*resize to 224x224"):
        cronus.post_train_loss(model, params, batch, jax.random.key(0))


def test_mismatched_frame_count_is_reported(model, params, prompt):
    ids, mask = prompt
    bad = jnp.zeros((B, 2, 224, 224, 3))
    batch = cronus.PostTrainBatch(bad, ids, mask, jnp.zeros((B, 16, 7)))
    with pytest.raises(ValueError, match=r"images carry 2 frames but the model takes 4 \(num_past_frames=3"):
        cronus.post_train_loss(model, params, batch, jax.random.key(0))


def test_single_frame_step_rejects_a_frame_stack(model, params, prompt, images):
    ids, mask = prompt
    with pytest.raises(ValueError, match=r"expected \('B', 224, 224, 3\)"):
        policy_step(model, params, fifo_init(B, model.config), images, ids, mask, jax.random.key(0))


def test_release_guidance_guides_only_the_first_action_dim_chunk_steps(model, params):
    """The release's split on the chunk axis: steps [0, action_dim) get u + s (c - u), the rest c alone."""
    c = model.config
    chunk = jax.random.normal(jax.random.key(11), (B, c.num_frames, c.llm.width))
    rng = jax.random.key(12)
    span = cronus.release_guided_steps(c)
    assert span == c.decoder.action_dim == 7
    partial = cronus.sample_actions(model, params, chunk, rng, guidance_scale=1.5, guided_steps=span)

    schedule = diffusion.make_schedule(c.diffusion.beta_schedule, c.diffusion.train_steps, c.diffusion.sample_steps)
    predict = lambda x, t, u: model.apply(params, x, t, chunk, jnp.full((B,), u), method=cronus.CronusVLA.predict_noise)  # noqa: E731

    def release_eps(x, t):  # written from the release's rule, one model call per branch
        cond, uncond = predict(x, t, False), predict(x, t, True)
        return jnp.concatenate([uncond[:, :span] + 1.5 * (cond[:, :span] - uncond[:, :span]), cond[:, span:]], 1)

    noise, _ = cronus.sampler_draws(c, rng, B)
    np.testing.assert_allclose(np.asarray(partial), np.asarray(diffusion.ddim_sample(release_eps, schedule, noise)),
                               atol=1e-5)
    full = cronus.sample_actions(model, params, chunk, rng, guidance_scale=1.5)
    assert float(jnp.max(jnp.abs(full[:, span:] - partial[:, span:]))) > 1e-5  # the two rules do differ


def test_auto_attention_is_cudnn_only_on_an_nvidia_gpu_in_half_precision():
    """`resolve_attention("auto", ...)` picks cuDNN's kernel by the device's platform and kind and the model's
    dtype and the model's head dimensions alone (jax cannot make a GPU device here, so the two attributes it reads
    stand in for one)."""
    from types import SimpleNamespace

    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.layers import resolve_attention
    from cronus_jax.model.presets import model_preset

    h100 = SimpleNamespace(platform="gpu", device_kind="NVIDIA H100 80GB HBM3")
    mi300 = SimpleNamespace(platform="gpu", device_kind="AMD Instinct MI300X")
    cpu = jax.devices("cpu")[0]
    assert resolve_attention("auto", h100, jnp.bfloat16) == "cudnn"
    assert resolve_attention("auto", h100, jnp.float16) == "cudnn"
    assert resolve_attention("auto", h100, jnp.float32) == "xla"  # cuDNN's fused kernel is half precision only
    assert resolve_attention("auto", mi300, jnp.bfloat16) == "xla"
    qwen05b_heads = CronusConfig.from_dict(model_preset("qwen05b")).backbone_head_dims
    assert qwen05b_heads == (72, 64, 64)
    assert resolve_attention("auto", h100, jnp.bfloat16, qwen05b_heads) == "cudnn"
    assert resolve_attention("auto", h100, jnp.bfloat16, (72, 64, 12)) == "xla"  # cuDNN takes multiples of 8
    assert resolve_attention("auto", h100, jnp.bfloat16, (72, 64, 256)) == "xla"  # and at most 128 on every card
    assert resolve_attention("auto", cpu, jnp.bfloat16) == "xla"
    assert resolve_attention("xla", h100, jnp.bfloat16) == "xla"  # a named implementation is kept
    assert resolve_attention("cudnn", cpu, jnp.bfloat16) == "cudnn"  # (and refused by its callers off a GPU)
    with pytest.raises(ValueError, match=r"attention 'flash'; expected one of \('auto', 'xla', 'cudnn'\)"):
        resolve_attention("flash", cpu, jnp.bfloat16)


def test_llm_with_cudnn_attention_pads_an_odd_sequence_to_an_even_one(tiny_config, monkeypatch):
    """jax differentiates cuDNN's masked attention only over even sequence lengths, and an LLM sequence is 1 +
    patches + prompt - 1 tokens, odd for an odd `data.prompt_length`: `CausalLM` with cuDNN's attention hands
    cuDNN one more, masked, token and drops its state, so every real token's state is XLA's. (cuDNN needs a GPU:
    here its calls are recorded and run through XLA's kernel.)"""
    lengths = []
    xla_attention = jax.nn.dot_product_attention

    def recording(q, k, v, *, implementation, **kwargs):
        lengths.append((q.shape[1], k.shape[1], implementation))
        return xla_attention(q, k, v, implementation="xla", **kwargs)

    c = tiny_config.llm
    embeds = jax.random.normal(jax.random.key(0), (2, 7, c.width))
    mask = jnp.arange(7)[None, :] < jnp.asarray([7, 4])[:, None]
    xla_lm, cudnn_lm = CausalLM(c), CausalLM(c, Implementation(attention="cudnn"))
    params = xla_lm.init(jax.random.key(1), embeds, mask)
    expected = xla_lm.apply(params, embeds, mask)
    monkeypatch.setattr(jax.nn, "dot_product_attention", recording)
    hidden = cudnn_lm.apply(params, embeds, mask)
    assert lengths == [(8, 8, "cudnn")] * c.depth
    assert hidden.shape == expected.shape == (2, 7, c.width)
    real = np.asarray(mask)
    np.testing.assert_allclose(np.asarray(hidden)[real], np.asarray(expected)[real], rtol=1e-5, atol=1e-5)
    lengths.clear()
    cudnn_lm.apply(params, embeds[:, :6], mask[:, :6])  # an even sequence is left as it is
    assert lengths == [(6, 6, "cudnn")] * c.depth


def test_cudnn_attention_gets_a_mask_spanning_both_sequence_axes(monkeypatch):
    """cuDNN refuses a key-padding mask of shape (B, 1, 1, S) ("Bias must have same seq length as QKV",
    H100): `layers.attention` hands it one broadcast to (B, 1, T, S), which masks exactly the same keys.
    (cuDNN itself needs a GPU; here the call it receives is checked, then run through XLA's kernel.)"""
    from cronus_jax.model import layers

    q, k, v = (jax.random.normal(jax.random.key(i), (2, t, 4, 8)) for i, t in ((0, 5), (1, 7), (2, 7)))
    key_padding = jnp.arange(7)[None, None, None, :] < jnp.asarray([7, 3])[:, None, None, None]  # (2, 1, 1, 7)
    calls = []
    xla_attention = jax.nn.dot_product_attention

    def recording(q, k, v, *, mask, is_causal, key_value_seq_lengths, implementation):
        lengths = None if key_value_seq_lengths is None else key_value_seq_lengths.tolist()
        calls.append((None if mask is None else mask.shape, lengths, implementation))
        return xla_attention(q, k, v, mask=mask, is_causal=is_causal, key_value_seq_lengths=key_value_seq_lengths,
                             implementation="xla")

    monkeypatch.setattr(jax.nn, "dot_product_attention", recording)
    through_cudnn_path = layers.attention(q, k, v, mask=key_padding, implementation="cudnn")
    assert calls == [((2, 1, 5, 7), None, "cudnn")]
    # Padded keys (a ViT's `padded_token_count`) reach cuDNN as sequence lengths, its padding mask, not as a bias.
    padded = layers.attention(q, k, v, implementation="cudnn", key_length=3)
    assert calls[-1] == (None, [3, 3], "cudnn")
    first_three = jnp.arange(7)[None, None, None, :] < 3
    np.testing.assert_allclose(np.asarray(padded), np.asarray(xla_attention(q, k, v, mask=first_three)),
                               rtol=1e-6, atol=1e-6)
    expected = xla_attention(q, k, v, mask=key_padding, implementation="xla")
    np.testing.assert_allclose(np.asarray(through_cudnn_path), np.asarray(expected), rtol=1e-6, atol=1e-6)
    # The second row's last four keys really are masked: changing them leaves its output unchanged.
    v_changed = v.at[1, 3:].add(100.0)
    changed = layers.attention(q, k, v_changed, mask=key_padding, implementation="cudnn")
    np.testing.assert_allclose(np.asarray(changed)[1], np.asarray(through_cudnn_path)[1], rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------------------------------
# The DiT attentions as Pallas kernels (inference)


def _with_random_dit_biases(params):
    """Non-zero biases everywhere in the DiT, so padded keys would not look like zeros to the attention."""
    def perturb(path, leaf):
        name = jax.tree_util.keystr(path)
        return leaf + 0.1 * jax.random.normal(jax.random.key(len(name)), leaf.shape) if "bias" in name else leaf

    return {"params": {**params["params"],
                       "dit": jax.tree_util.tree_map_with_path(perturb, params["params"]["dit"])}}


@pytest.mark.parametrize("kernels", ["reduce", "pallas"])
def test_dit_kernels_sample_the_same_actions_as_xla(tiny_config, model, params, kernels):
    """`dit_kernels="reduce"` (XLA's products and sums) and `"pallas"` (each attention one Pallas kernel, run
    by Pallas's interpreter on CPU) give the XLA blocks' DDIM + guidance result: the 17 tokens are padded to
    24 or 32 (and for Pallas the 9 condition tokens to 16; with random biases the padding rows are not zero),
    so a mask that let padding in, or a head read from the wrong columns, would show."""
    params = _with_random_dit_biases(params)
    fused_model = cronus.CronusVLA(tiny_config, Implementation(dit_kernels=kernels))
    chunk = jax.random.normal(jax.random.key(7), (B, tiny_config.num_frames, tiny_config.llm.width))
    sample = jax.jit(lambda m, p, c: cronus.sample_actions(m, p, c, jax.random.key(8)), static_argnums=0)
    reference, fused = sample(model, params, chunk), sample(fused_model, params, chunk)
    assert float(jnp.std(reference)) > 0.05  # the decoder does respond to its inputs
    np.testing.assert_allclose(np.asarray(fused), np.asarray(reference), rtol=1e-4, atol=1e-5)


def test_auto_dit_kernels_are_pallas_on_a_gpu_and_elsewhere_reduce_up_to_sixteen_sequences_then_xla(tiny_config,
                                                                                                      params):
    """`dit_kernels="auto"` (Policy's default), off a GPU, lowers the sampler to exactly "reduce"'s program at batch
    8, whose guidance makes 16 DiT sequences, and to "xla"'s at batch 9 (18): the choice is made per call from its
    shape. Traced for a GPU (`dit_kernels.lowering_for_gpu`, as bench/gpu_compile.py compiles for an H100) in bf16,
    it is "pallas"'s program at both batches, the condition's keys and values in the kernel's fused layout included:
    the fastest DiT measured on an H200 at batches 1, 8 and 64 (BENCHMARKS.md). In float32 it keeps the rule above."""
    from cronus_jax.model import dit, dit_kernels

    assert dit.REDUCE_MAX_SEQUENCES == 16
    sample = jax.jit(lambda m, p, c: cronus.sample_actions(m, p, c, jax.random.key(8)), static_argnums=0)

    def chunk(batch):
        return jnp.zeros((batch, tiny_config.num_frames, tiny_config.llm.width))

    def program(kernels, batch):
        return sample.lower(cronus.CronusVLA(tiny_config, Implementation(dit_kernels=kernels)), params, chunk(batch)).as_text()

    for batch, expected, other in ((8, "reduce", "xla"), (9, "xla", "reduce")):
        auto = program("auto", batch)
        assert auto == program(expected, batch), batch
        assert auto != program(other, batch), batch

    # A jit of its own: the trace cache is keyed by shapes and static arguments, not by `lowering_for_gpu`.
    sample_for_gpu = jax.jit(lambda m, p, c: cronus.sample_actions(m, p, c, jax.random.key(8)), static_argnums=0)

    def traced_for_gpu(kernels, batch, dtype=jnp.bfloat16):
        with dit_kernels.lowering_for_gpu():
            model = cronus.CronusVLA(tiny_config, Implementation(dtype, dit_kernels=kernels))
            return str(sample_for_gpu.trace(model, params, chunk(batch)).jaxpr)

    for batch, off_gpu in ((8, "reduce"), (9, "xla")):
        auto = traced_for_gpu("auto", batch)
        assert "pallas_call" in auto
        assert auto == traced_for_gpu("pallas", batch), batch
        assert auto != traced_for_gpu(off_gpu, batch), batch
        assert traced_for_gpu("auto", batch, jnp.float32) == traced_for_gpu(off_gpu, batch, jnp.float32), batch


@pytest.mark.parametrize("kernels", ["reduce", "pallas"])
def test_dit_kernels_in_bf16_are_as_close_to_float32_as_the_xla_blocks(tiny_config, kernels):
    """On the GPU the kernels run in bf16: their mean rounding error against the float32 DiT (same
    bf16-rounded weights) is no worse than the XLA blocks' own bf16 error (Pallas: measured 0.93x on tiny,
    0.96x on DiT-B; the largest single error, a noisier statistic, 1.48x and 0.93x)."""
    from cronus_jax.model.dit import DiT

    c = tiny_config.decoder
    args = (jax.random.normal(jax.random.key(0), (2, c.chunk_length, c.action_dim)), jnp.array([3, 90]),
            jax.random.normal(jax.random.key(1), (2, 9, c.width)))

    @jax.jit
    def bf16_params(key):  # every weight non-trivial, the biases and the final layer included
        return jax.tree_util.tree_map_with_path(
            lambda p, v: (v + 0.05 * jax.random.normal(jax.random.key(len(jax.tree_util.keystr(p))), v.shape)
                          ).astype(jnp.bfloat16), DiT(c).init(key, *args))

    params = bf16_params(jax.random.key(2))
    exact = jax.jit(DiT(c).apply)(jax.tree_util.tree_map(lambda v: v.astype(jnp.float32), params), *args)
    xla_error = jnp.mean(jnp.abs(jax.jit(DiT(c, Implementation(jnp.bfloat16)).apply)(params, *args) - exact))
    fused_error = jnp.mean(jnp.abs(jax.jit(DiT(c, Implementation(jnp.bfloat16, dit_kernels=kernels)).apply)(params, *args) - exact))
    assert 0 < float(xla_error) < 0.01 * float(jnp.max(jnp.abs(exact)))
    assert float(fused_error) <= 1.25 * float(xla_error)


def test_reduced_attention_matches_the_matmul_attention_and_its_gradient_with_padding():
    """`layers.reduced_attention` (the DiT's `kernels="reduce"`) against `layers.attention` on the unpadded keys:
    values and gradients. Padding keys past `key_length` are ignored; attended to, they change the result."""
    from cronus_jax.model.layers import attention, reduced_attention

    q = jax.random.normal(jax.random.key(0), (2, 17, 4, 16))
    k, v = (jax.random.normal(jax.random.key(i), (2, 24, 4, 16)) for i in (1, 2))
    weights = jax.random.normal(jax.random.key(3), q.shape)

    def loss_unpadded(q, k, v):  # the reference sees only the 17 real keys
        return jnp.sum(weights * attention(q, k[:, :17], v[:, :17]))

    def loss_masked(q, k, v):
        return jnp.sum(weights * reduced_attention(q, k, v, key_length=17))

    want = jax.value_and_grad(loss_unpadded, (0, 1, 2))(q, k, v)
    got = jax.value_and_grad(loss_masked, (0, 1, 2))(q, k, v)
    np.testing.assert_allclose(float(got[0]), float(want[0]), rtol=1e-5)
    for got_grad, want_grad in zip(got[1], want[1]):
        np.testing.assert_allclose(np.asarray(got_grad), np.asarray(want_grad), rtol=1e-4, atol=1e-5)
    assert float(jnp.max(jnp.abs(got[1][1][:, :17]))) > 0.1  # keys have gradients, the padding's are zero
    unmasked = reduced_attention(q, k, v)
    assert float(jnp.max(jnp.abs(unmasked - attention(q, k[:, :17], v[:, :17])))) > 0.1
    np.testing.assert_allclose(np.asarray(unmasked), np.asarray(attention(q, k, v)), rtol=1e-5, atol=1e-5)


def test_pallas_head_attention_matches_xla_attention_on_fused_projections_with_padding():
    """`dit_kernels.head_attention` reads each head from the fused qkv (or q and fused kv) and ignores the keys
    past `key_length`: against `layers.attention` on the split, unpadded arrays. A head read from the wrong
    columns, or padding let in, would differ; so does the result with every key attended to."""
    from cronus_jax.model import dit_kernels
    from cronus_jax.model.layers import attention

    s, heads, head_dim, tokens, keys = 2, 4, 16, 17, 9
    width = heads * head_dim
    qkv = jax.random.normal(jax.random.key(0), (s, tokens, 3 * width))
    q, k, v = (a.reshape(s, tokens, heads, head_dim) for a in jnp.split(qkv, 3, axis=-1))
    padded = jnp.concatenate([qkv, jnp.ones((s, 32 - tokens, 3 * width))], axis=1)  # padding that would show
    got = dit_kernels.head_attention(padded, padded, heads=heads, head_dim=head_dim,
                                     head_offsets=(0, heads, 2 * heads), key_length=tokens)
    want = attention(q, k, v).reshape(s, tokens, width)
    np.testing.assert_allclose(np.asarray(got[:, :tokens]), np.asarray(want), rtol=1e-5, atol=1e-5)
    unmasked = dit_kernels.head_attention(padded, padded, heads=heads, head_dim=head_dim,
                                          head_offsets=(0, heads, 2 * heads))
    assert float(jnp.max(jnp.abs(unmasked[:, :tokens] - want))) > 0.1

    kv = jax.random.normal(jax.random.key(1), (s, keys, 2 * width))
    cross_q = qkv[..., :width]
    got = dit_kernels.head_attention(dit_kernels.pad_tokens(cross_q), dit_kernels.pad_tokens(kv),
                                     heads=heads, head_dim=head_dim, head_offsets=(0, 0, heads), key_length=keys)
    cross_k, cross_v = (a.reshape(s, keys, heads, head_dim) for a in jnp.split(kv, 2, axis=-1))
    want = attention(q, cross_k, cross_v).reshape(s, tokens, width)
    np.testing.assert_allclose(np.asarray(got[:, :tokens]), np.asarray(want), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"head_attention: 17 queries; expected a power of two >= 16"):
        dit_kernels.head_attention(qkv, padded, heads=heads, head_dim=head_dim, head_offsets=(0, heads, 2 * heads))


def test_pallas_dit_kernels_refuse_what_they_cannot_run(tiny_config):
    dit = dataclasses.replace(tiny_config.decoder, width=96, heads=4)  # head_dim 24: no power of two
    config = dataclasses.replace(tiny_config, decoder=dit)
    expected = r"dit_kernels='pallas' cannot run this DiT: head_dim 24 \(width 96 / heads 4\) must be a power of two"
    with pytest.raises(ValueError, match=expected):
        jax.eval_shape(lambda: cronus.init_params(cronus.CronusVLA(config, Implementation(dit_kernels="pallas")), jax.random.key(0)))
    expected = r"dit_kernels 'triton'; expected one of \('xla', 'reduce', 'pallas', 'auto', 'cudnn'\)"
    with pytest.raises(ValueError, match=expected):
        jax.eval_shape(lambda: cronus.init_params(cronus.CronusVLA(tiny_config, Implementation(dit_kernels="triton")),
                                                  jax.random.key(0)))


def _decoder_params(model, params):
    return {"params": {k: params["params"][k] for k in ("modulator", "dit", "uncondition")}}


def test_the_condition_tokens_carry_the_feature_at_tiny_width(model, params):
    """At init, two feature chunks of unit scale give condition tokens that differ by at least the positional
    embedding's scale: with N(0, 0.02) modulator weights they differed by 25x less at width 64, and a trained
    decoder ignored its condition (the observation never reached the loss)."""
    c = model.config
    past = jax.random.normal(jax.random.key(10), (1, c.num_past_frames, c.llm.width))
    current = jax.random.normal(jax.random.key(11), (2, 1, 1, c.llm.width))  # two current frames' features
    tokens = [model.apply(params, jnp.concatenate([past, x], axis=1), jnp.zeros((1,), bool),
                          method=cronus.CronusVLA.condition_tokens)[:, c.num_past_frames:] for x in current]
    pos = params["params"]["modulator"]["pos_embed"]
    spread = float(jnp.sqrt(jnp.mean(jnp.square(tokens[0] - tokens[1]))))  # what the current frame changes
    assert spread > float(jnp.sqrt(jnp.mean(jnp.square(pos))))


def test_a_briefly_trained_decoder_acts_on_its_condition(model, params):
    """Two conditions, each paired with its own action chunk (+0.6 and -0.6 everywhere): after 400 Adam steps on
    the diffusion loss alone, DDIM-10 samples (averaged over noises: an undertrained eps is amplified at the
    sampler's first steps) lie apart in the direction of their chunks."""
    import optax

    c = model.config
    k, a = c.decoder.chunk_length, c.decoder.action_dim
    chunks = jax.random.normal(jax.random.key(12), (2, c.num_frames, c.llm.width))
    targets = jnp.stack([jnp.full((k, a), 0.6), jnp.full((k, a), -0.6)])
    decoder = _decoder_params(model, cronus.run_once(lambda r: cronus.init_params(model, r), jax.random.key(13)))
    tx = optax.adam(3e-3)

    def loss(p, rng):
        full = {"params": {**params["params"], **p["params"]}}
        return cronus.diffusion_loss(model, full, jnp.repeat(chunks, 8, 0), jnp.repeat(targets, 8, 0), rng)

    @jax.jit
    def step(p, opt, rng):
        g = jax.grad(loss)(p, rng)
        u, opt = tx.update(g, opt)
        return optax.apply_updates(p, u), opt

    opt = tx.init(decoder)
    for i in range(400):
        decoder, opt = step(decoder, opt, jax.random.key(100 + i))
    full = {"params": {**params["params"], **decoder["params"]}}
    sample = jax.jit(lambda x, r: cronus.sample_actions(model, full, x, r, guidance_scale=1.0, clip_denoised=False))
    out = np.stack([np.asarray(sample(chunks, jax.random.key(200 + i))) for i in range(8)]).mean(0)
    assert out[0].mean() - out[1].mean() > 0.15  # the samples' spread over noises is large this early
