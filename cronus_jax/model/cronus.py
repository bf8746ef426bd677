"""The multi-frame CronusVLA model: module, losses, sampling and the inference FIFO, all pure functions.

Training (stage 2): the current frame's feature trains the backbone; the M - 1 past frames go through
the backbone with stop-gradient *parameters* as well as outputs, so no backward pass is built for them
(the paper's multi-frame regularisation, and its compute saving).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from cronus_jax.model.action_tokens import ActionTokenizer
from cronus_jax.model import diffusion
from cronus_jax.model.backbone import Backbone
from cronus_jax.model.config import CronusConfig
from cronus_jax.model.dit import DiT
from cronus_jax.model.layers import Dtype, Implementation
from cronus_jax.model.llm import fuse_projections
from cronus_jax.model.modulator import Modulator
from cronus_jax.model.vision import fold_layer_scales

Params = Any
DecoderCondition = tuple[jax.Array, tuple, jax.Array]  # see CronusVLA.decoder_condition
DUMMY_TEXT_LENGTH = 8  # prompt length of the dummy inputs used to build the parameter tree


class CronusVLA(nn.Module):
    """`impl` (`layers.Implementation`) says how every part computes: dtype, remat, the backbone's attention
    ("cudnn": cuDNN's fused kernel; the DiT's short sequences keep XLA's, measured faster there: BENCHMARKS.md,
    Inference), layer scans, the DiT's kernels (`dit.DiT`; the launch-bound DDIM loop in fewer kernels, see
    bench/gpu_compile.py), and the inference layout: the parameters `inference_params` makes from the stored layout,
    the same model in fewer GPU kernels (`Policy`; training and checkpoints keep the stored, importers' layout)."""

    config: CronusConfig
    impl: Implementation = Implementation()

    @property
    def dtype(self) -> Dtype:
        return self.impl.dtype

    def setup(self):
        c = self.config
        self.impl.check()
        self.backbone = Backbone(c, self.impl, name="backbone")
        self.modulator = Modulator(c.num_div_chunks, c.decoder.width, self.dtype, name="modulator")
        self.dit = DiT(c.decoder, self.impl, name="dit")
        self.uncondition = self.param("uncondition", nn.initializers.normal(0.02), (c.num_frames, c.llm.width))

    def features(self, pixels: jax.Array, token_ids: jax.Array, text_mask: jax.Array) -> jax.Array:
        """One frame per row: (N, H, W, 3), (N, T) -> learnable features (N, D)."""
        return self.backbone(pixels, token_ids, text_mask)

    def text_logits(self, pixels: jax.Array, token_ids: jax.Array, text_mask: jax.Array, columns: jax.Array
                    ) -> jax.Array:
        return self.backbone.text_logits(pixels, token_ids, text_mask, columns)

    def predict_noise(self, noisy_actions: jax.Array, t: jax.Array, feature_chunk: jax.Array,
                      unconditional: jax.Array) -> jax.Array:
        """noisy (B, K, A), t (B,), feature chunk (B, M, D), unconditional (B,) bool -> eps (B, K, A)."""
        return self.dit(noisy_actions, t, self.condition_tokens(feature_chunk, unconditional))

    def condition_tokens(self, feature_chunk: jax.Array, unconditional: jax.Array) -> jax.Array:
        """The DiT's condition: the modulated chunk, or the learnt unconditional chunk's where `unconditional`."""
        uncond = jnp.broadcast_to(self.uncondition.astype(feature_chunk.dtype), feature_chunk.shape)
        return self.modulator(jnp.where(unconditional[:, None, None], uncond, feature_chunk))

    def decoder_condition(self, feature_chunk: jax.Array, unconditional: jax.Array) -> DecoderCondition:
        """(condition tokens, each DiT block's cross-attention keys and values of them, the embedding of every
        timestep): what every DDIM step of one sampling shares, computed once (`sample_actions`)."""
        tokens = self.condition_tokens(feature_chunk, unconditional)
        timesteps = self.dit.timestep_table(self.config.diffusion.train_steps)
        return tokens, self.dit.cross_keys_values(tokens), timesteps

    def predict_noise_given(self, noisy_actions: jax.Array, t: jax.Array, condition: DecoderCondition
                            ) -> jax.Array:
        """`predict_noise` with the `decoder_condition` already computed."""
        tokens, keys_values, timesteps = condition
        return self.dit(noisy_actions, t, tokens, keys_values, timesteps[t])

    def __call__(self, pixels: jax.Array, token_ids: jax.Array, text_mask: jax.Array) -> jax.Array:
        """Touches every parameter once; used only to build the parameter tree."""
        every_column = jnp.broadcast_to(jnp.arange(token_ids.shape[1]), token_ids.shape)
        logits = self.text_logits(pixels, token_ids, text_mask, every_column)
        feature = self.features(pixels, token_ids, text_mask)
        chunk = jnp.repeat(feature[:, None], self.config.num_frames, axis=1)
        n = pixels.shape[0]
        k, a = self.config.decoder.chunk_length, self.config.decoder.action_dim
        eps = self.predict_noise(jnp.zeros((n, k, a)), jnp.zeros((n,), jnp.int32), chunk, jnp.zeros((n,), bool))
        return logits, eps


# ----------------------------------------------------------------------------------------------------
# Parameters


def _dummy_inputs(config: CronusConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    s = config.image_size
    return (jnp.zeros((1, s, s, 3), jnp.float32), jnp.zeros((1, DUMMY_TEXT_LENGTH), jnp.int32),
            jnp.ones((1, DUMMY_TEXT_LENGTH), bool))


def init_params(model: CronusVLA, rng: jax.Array) -> Params:
    return model.init(rng, *_dummy_inputs(model.config))


def run_once(fn: Any, *args: Any, **jit_kwargs: Any) -> Any:
    """`jax.jit(fn, **jit_kwargs)(*args)` for a program called once, such as an initialiser.

    On CPU it compiles with LLVM's optimisations off: that cut the tiny model's initialiser from 17 s to
    10 s of compile, for 0.1 s instead of 0.03 s of run. Other backends (not measured) keep their defaults.
    """
    options = {"xla_backend_optimization_level": 0} if jax.default_backend() == "cpu" else None
    return jax.jit(fn, **jit_kwargs).lower(*args).compile(compiler_options=options)(*args)


def abstract_params(model: CronusVLA) -> Params:
    """The parameter tree as ShapeDtypeStructs, with nothing allocated."""
    return jax.eval_shape(lambda r: init_params(model, r), jax.random.key(0))


def inference_params(params: Params) -> Params:
    """Variables of a `CronusVLA` in the stored layout -> those of `CronusVLA(config, Implementation(inference_layout=True))`, the same
    model: `llm.fuse_projections`, and `vision.fold_layer_scales` for both ViTs. Done once, outside the step:
    joined inside it, XLA would copy the weights on every call."""
    backbone = params.get("params", {}).get("backbone", {}) if hasattr(params, "get") else {}
    if "llm" not in backbone or "dino" not in backbone.get("vision", {}):
        raise ValueError("CronusVLA parameters lack params/backbone/{vision/dino, llm}; expected the variables "
                         "`CronusVLA.init` makes.")
    inner = dict(params["params"])
    backbone = dict(inner["backbone"])
    vision = dict(backbone["vision"])
    vision["dino"], vision["siglip"] = fold_layer_scales(vision["dino"]), fold_layer_scales(vision["siglip"])
    backbone["llm"], backbone["vision"] = fuse_projections(backbone["llm"]), vision
    inner["backbone"] = backbone
    return {**params, "params": inner}


# ----------------------------------------------------------------------------------------------------
# Input validation (the boundary a user's arrays cross)


def check_frames(images: jax.Array, config: CronusConfig, frames: int | None) -> None:
    """Raise a one-sentence ValueError unless images are (B, frames, S, S, 3) (or (B, S, S, 3) if None)."""
    s = config.image_size
    expected = ("B", frames, s, s, 3) if frames is not None else ("B", s, s, 3)
    shape = tuple(images.shape)
    if len(shape) != len(expected):
        raise ValueError(f"images have shape {shape}; expected {expected} (RGB at {s}x{s}).")
    if frames is not None and shape[1] != frames:
        raise ValueError(f"images carry {shape[1]} frames but the model takes {frames} "
                         f"(num_past_frames={config.num_past_frames} plus the current one).")
    if shape[-3:] != (s, s, 3):
        raise ValueError(f"images have shape {shape}; expected {expected}: resize to {s}x{s} RGB first.")


def to_unit_pixels(images: jax.Array) -> jax.Array:
    """uint8 [0, 255] or float [0, 1] -> float32 [0, 1]."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


# ----------------------------------------------------------------------------------------------------
# Stage 2: multi-frame diffusion loss


class PostTrainBatch(NamedTuple):
    images: jax.Array  # (B, M, S, S, 3), uint8 or float in [0, 1]; oldest first, current last
    token_ids: jax.Array  # (B, T) right-padded prompt + cognition suffix
    text_mask: jax.Array  # (B, T) bool
    actions: jax.Array  # (B, K, A) normalised future actions


def frame_features(model: CronusVLA, params: Params, images: jax.Array, token_ids: jax.Array,
                   text_mask: jax.Array) -> jax.Array:
    """(B, M, S, S, 3) -> feature chunk (B, M, D); the past M - 1 features carry no gradient at all."""
    b, m = images.shape[:2]
    pixels = to_unit_pixels(images)
    current = model.apply(params, pixels[:, -1], token_ids, text_mask, method=CronusVLA.features)
    if m == 1:
        return current[:, None]
    frozen = jax.lax.stop_gradient(params)
    rep = lambda x: jnp.repeat(x, m - 1, axis=0)  # noqa: E731 - rows b*(m-1) .. follow sample order
    past = model.apply(frozen, pixels[:, :-1].reshape((b * (m - 1),) + pixels.shape[2:]), rep(token_ids),
                       rep(text_mask), method=CronusVLA.features)
    past = jax.lax.stop_gradient(past.reshape(b, m - 1, -1))
    return jnp.concatenate([past, current[:, None].astype(past.dtype)], axis=1)


def diffusion_loss(model: CronusVLA, params: Params, feature_chunk: jax.Array, actions: jax.Array,
                   rng: jax.Array) -> jax.Array:
    """Epsilon-MSE over `repeated_steps` independent (noise, timestep, guidance-drop) draws per sample."""
    c = model.config.diffusion
    schedule = diffusion.make_schedule(c.beta_schedule, c.train_steps)
    r = c.repeated_steps
    chunk = jnp.repeat(feature_chunk, r, axis=0)
    x0 = jnp.repeat(actions.astype(jnp.float32), r, axis=0)
    k_noise, k_t, k_drop = jax.random.split(rng, 3)
    noise = jax.random.normal(k_noise, x0.shape, jnp.float32)
    t = jax.random.randint(k_t, (x0.shape[0],), 0, c.train_steps)
    drop = jax.random.bernoulli(k_drop, c.cfg_dropout, (x0.shape[0],))
    x_t = diffusion.q_sample(schedule, x0, t, noise)
    eps = model.apply(params, x_t, t, chunk, drop, method=CronusVLA.predict_noise)
    return jnp.mean(jnp.square(eps - noise))


def post_train_loss(model: CronusVLA, params: Params, batch: PostTrainBatch, rng: jax.Array
                    ) -> tuple[jax.Array, dict[str, jax.Array]]:
    check_frames(batch.images, model.config, model.config.num_frames)
    chunk = frame_features(model, params, batch.images, batch.token_ids, batch.text_mask)
    loss = diffusion_loss(model, params, chunk, batch.actions, rng)
    return loss, {"loss": loss}


# ----------------------------------------------------------------------------------------------------
# Stage 1: discrete action tokens


class PretrainBatch(NamedTuple):
    images: jax.Array  # (B, S, S, 3)
    token_ids: jax.Array  # (B, T) prompt followed by the action tokens (then padding)
    text_mask: jax.Array  # (B, T) bool
    target_mask: jax.Array  # (B, T) bool: True where token_ids holds a token to predict, at most action_dim a row


def action_tokenizer(config: CronusConfig) -> ActionTokenizer:
    return ActionTokenizer(config.action_token_end, config.action_bins)


def append_actions(prompt_ids: jax.Array, prompt_mask: jax.Array, actions: jax.Array,
                   tokenizer: ActionTokenizer, pad_id: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Write each row's action tokens right after its last prompt token -> (ids, mask, target_mask)."""
    n, t = prompt_ids.shape
    a = actions.shape[-1]
    tokens = tokenizer.encode(actions)
    ids = jnp.concatenate([prompt_ids, jnp.full((n, a), pad_id, prompt_ids.dtype)], axis=1)
    mask = jnp.concatenate([prompt_mask.astype(bool), jnp.zeros((n, a), bool)], axis=1)
    cols = jnp.sum(prompt_mask, axis=1).astype(jnp.int32)[:, None] + jnp.arange(a)
    rows = jnp.arange(n)[:, None]
    ids = ids.at[rows, cols].set(tokens.astype(ids.dtype))
    mask = mask.at[rows, cols].set(True)
    target = jnp.zeros_like(mask).at[rows, cols].set(True)
    return ids, mask, target


def target_columns(target_mask: jax.Array, count: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(B, T) target mask -> the columns (B, count) of each row's first `count` targets in order, which of them
    are targets (a row with fewer is padded with non-targets), and whether some row had more than `count`.

    Column 0 is never a target: no logit comes before it."""
    is_target = target_mask.astype(bool).at[:, 0].set(False)
    columns = jnp.argsort(~is_target, axis=1, stable=True)[:, :count]  # targets first, each row in column order
    present = jnp.take_along_axis(is_target, columns, axis=1)
    return columns, present, jnp.sum(is_target) > jnp.sum(present)


def pretrain_loss(model: CronusVLA, params: Params, batch: PretrainBatch
                  ) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Next-token cross-entropy on the action tokens only, with token accuracy and decoded-action L1.

    Only the columns before the targets (at most `action_dim` a row, as `append_actions` writes them) reach the LM
    head. A row with more targets makes the loss NaN rather than have some of them silently left out."""
    check_frames(batch.images, model.config, None)
    columns, present, overflow = target_columns(batch.target_mask, model.config.decoder.action_dim)
    logits = model.apply(params, to_unit_pixels(batch.images), batch.token_ids, batch.text_mask,
                         jnp.maximum(columns - 1, 0), method=CronusVLA.text_logits)
    targets = jnp.take_along_axis(batch.token_ids, columns, axis=1)
    weight = present.astype(jnp.float32)
    count = jnp.maximum(weight.sum(), 1.0)
    log_probs = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(log_probs, targets[..., None], axis=-1)[..., 0]
    loss = jnp.where(overflow, jnp.nan, jnp.sum(nll * weight) / count)
    predicted = jnp.argmax(logits, axis=-1)
    tok = action_tokenizer(model.config)
    accuracy = jnp.sum((predicted == targets) * weight) / count
    l1 = jnp.sum(jnp.abs(tok.decode(predicted) - tok.decode(targets)) * weight) / count
    return loss, {"loss": loss, "token_accuracy": accuracy, "action_l1": l1}


# ----------------------------------------------------------------------------------------------------
# Sampling and the inference step


def sample_actions(model: CronusVLA, params: Params, feature_chunk: jax.Array, rng: jax.Array, *,
                   sample_steps: int | None = None, guidance_scale: float | None = None,
                   guided_steps: int | None = None, unroll: bool = False, clip_denoised: bool = False) -> jax.Array:
    """DDIM with classifier-free guidance: feature chunk (B, M, D) -> normalised actions (B, K, A).

    `rng`: one key per row of the chunk (then a row's sample depends on its own key, never on its batch or its
    place in it: an evaluation trial's outcome is its own), or one key, from which row i takes `fold_in(rng, i)`.
    The conditional and unconditional predictions share one batched DiT call, and the condition's keys and
    values for the DiT's cross-attention are projected once for every step. Guidance covers the whole
    chunk unless `guided_steps` is set: then only the first `guided_steps` actions of the chunk are guided
    and the rest use the conditional prediction alone. The release does that with
    `guided_steps = action_dim`, because its DiT splits its output on the chunk axis where it meant the
    channel axis (`release_guided_steps`). `unroll`: see `diffusion.ddim_sample`. `clip_denoised`: each step's
    predicted clean chunk is clipped to the normalised action range [-1, 1] (the release does not clip).
    """
    c = model.config
    steps = c.diffusion.sample_steps if sample_steps is None else sample_steps
    scale = c.diffusion.guidance_scale if guidance_scale is None else guidance_scale
    schedule = diffusion.make_schedule(c.diffusion.beta_schedule, c.diffusion.train_steps, steps)
    b = feature_chunk.shape[0]
    chunk2 = jnp.concatenate([feature_chunk, feature_chunk], axis=0)
    uncond = jnp.concatenate([jnp.zeros((b,), bool), jnp.ones((b,), bool)])

    condition = model.apply(params, chunk2, uncond, method=CronusVLA.decoder_condition)

    def eps_fn(x: jax.Array, t: jax.Array) -> jax.Array:
        eps = model.apply(params, jnp.concatenate([x, x]), jnp.concatenate([t, t]), condition,
                          method=CronusVLA.predict_noise_given)
        guided = diffusion.guided(eps[:b], eps[b:], scale)
        if guided_steps is None:
            return guided
        return jnp.where((jnp.arange(x.shape[1]) < guided_steps)[None, :, None], guided, eps[:b])

    noise, eta_keys = sampler_draws(c, rng, b)
    return diffusion.ddim_sample(eps_fn, schedule, noise, c.diffusion.ddim_eta, eta_keys, unroll,
                                 1.0 if clip_denoised else None)


def sampler_draws(config: CronusConfig, rng: jax.Array, rows: int) -> tuple[jax.Array, jax.Array]:
    """What `sample_actions` draws from `rng` for `rows` chunks: the initial noise (rows, K, A), and one key per
    row for DDIM's eta noise; row i's from its own key alone (`diffusion.row_keys`)."""
    keys = jax.vmap(jax.random.split)(diffusion.row_keys(rng, rows))
    noise = diffusion.normal_rows(keys[:, 0], (config.decoder.chunk_length, config.decoder.action_dim))
    return noise, keys[:, 1]


def release_guided_steps(config: CronusConfig) -> int:
    """How many leading chunk actions the official release guides (see `sample_actions`)."""
    return config.decoder.action_dim
