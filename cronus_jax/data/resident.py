"""Accelerator-resident training data: demonstrations kept as arrays on the default device, and training batches
made there by one jitted function, with no TensorFlow anywhere.

It is the RLDS pipeline's contract (cronus_jax/data/pipeline.py's module docstring) on arrays:
- the same standardisation (the dataset's `oxe.Standardization.transform` on the fields exactly as the RLDS
  reader gives them for a written episode), the same statistics (`stats.dataset_statistics` of the standardised
  actions and proprio with the standardisation's normalisation mask), and the same BOUNDS_Q99 normalisation;
- the same windows: frames t-M+1 .. t floored at the episode's start, actions t .. t+K-1 clamped at its end,
  past the end relative dims at the normalised raw zero and absolute dims repeating the last action, and both pad
  masks; unlabelled episodes and episodes with no transition are left out, as the RLDS path leaves them out;
- the same augmentation ops, in the same order and ranges (random resized crop of 0.9 of the area with ratio 1,
  brightness 0.2, contrast [0.8, 1.2], saturation [0.8, 1.2], hue 0.05), one draw per sample shared by its M
  frames. The draws come from JAX's generator, not TensorFlow's, so they are other (equally distributed) draws.

Two things differ from reading a written dataset, both on the image side: a written dataset stores JPEG frames
(lossy), while these arrays keep the rendered pixels; and the frames are resized to the model's size once, up
front, so an augmented crop resamples the resized frame instead of the source frame (the same when the sizes
agree, which is the default: the simulator renders at the model's size).

Sampling: the batch of step s draws its global rows uniformly over all steps of all episodes (what the RLDS
path's transitions weighting gives one dataset, though with replacement: no epochs, no shuffle buffer) and its
augmentation keys from (seed, s) alone, so batches do not
depend on what was drawn before: a resumed run gets exactly the uninterrupted run's batches. Each process keeps
its own rows of the global batch, so the batches do not depend on the process count either.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cronus_jax.data import DatasetError, oxe, stats
from cronus_jax.data.windowing import model_batch, prompt_encoder
from cronus_jax.model.config import ConfigError

# ----------------------------------------------------------------------------------------------------
# Episodes as arrays


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class EpisodeArrays:
    """Every kept episode's steps, concatenated in episode order (a pytree: the arrays are its leaves, the
    instruction strings its static part, so it passes through `jax.jit` as is).

    frames: (N, S, S, 3) uint8, the primary camera at the model's size; actions: (N, A) float32 standardised (not
    normalised); proprio: (N, P) float32 standardised; step_episode: (N,) int32, the episode of every step;
    episode_starts / episode_lengths: (E,) int32; episode_instruction: (E,) int32 index into `instructions`."""

    frames: Any
    actions: Any
    proprio: Any
    step_episode: Any
    episode_starts: Any
    episode_lengths: Any
    episode_instruction: Any
    instructions: tuple[str, ...]

    def tree_flatten(self):
        return (self.frames, self.actions, self.proprio, self.step_episode, self.episode_starts,
                self.episode_lengths, self.episode_instruction), self.instructions

    @classmethod
    def tree_unflatten(cls, instructions, leaves):
        return cls(*leaves, instructions)

    @property
    def num_steps(self) -> int:
        return int(self.frames.shape[0])

    @property
    def image_size(self) -> int:
        return int(self.frames.shape[1])


# What the RLDS reader gives the standardisation for a written episode, per layout: writer.py stores the
# canonical "state" and "action" rows as float32 step fields (fractal splits them into RT-1's parts), and
# rlds.select reads `standardization.fields` back as whole-trajectory arrays. Kept here, TF-free, as the inverse of
# writer.bridge_example / fractal_example / libero_example.
STATE_DIMS = {"bridge": 7, "fractal": 8, "libero": 8}


def reader_fields(state: np.ndarray, action: np.ndarray, layout: str) -> dict[str, np.ndarray]:
    """A canonical episode's (T, P) state and (T, 7) action -> the step fields its written dataset yields."""
    state, action = np.asarray(state, np.float32), np.asarray(action, np.float32)
    if layout == "fractal":
        return {"action/world_vector": action[:, :3], "action/rotation_delta": action[:, 3:6],
                "action/gripper_closedness_action": action[:, 6:7],
                "observation/base_pose_tool_reached": state[:, :7], "observation/gripper_closed": state[:, 7:8]}
    return {"observation/state": state, "action": action}


def primary_frames(episode: Mapping[str, Any], standardization: oxe.Standardization, index: int) -> np.ndarray:
    """The episode's primary view: the layout's camera key, or its only camera under another name (a simulator's
    own name, which generate.layout_cameras maps to the primary view before writing)."""
    images = episode.get("images")
    key = standardization.cameras["primary"]
    if not isinstance(images, Mapping) or not images:
        raise DatasetError(f"episode {index} has no images dict; expected {{{key!r}: (T, H, W, 3) uint8}}.")
    if key in images:
        return np.asarray(images[key])
    if len(images) == 1:
        return np.asarray(next(iter(images.values())))
    raise DatasetError(f"episode {index} has cameras {sorted(images)} and none is {key!r}; expected the "
                       f"{standardization.layout} layout's primary camera {key!r} or a single camera.")


def _checked_episode(episode: Any, standardization: oxe.Standardization, index: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """-> (frames (T, H, W, 3) uint8, state (T, P) float32, action (T, 7) float32, instruction), or a one-sentence
    DatasetError naming the episode and the field (the checks writer.check_episode makes)."""
    where = f"episode {index} ({standardization.layout} layout)"
    if not isinstance(episode, Mapping) or not {"images", "state", "action", "instruction"} <= set(episode):
        got = sorted(episode) if isinstance(episode, Mapping) else type(episode).__name__
        raise DatasetError(f"{where} is {got}; expected a dict with images, state, action and instruction.")
    action, state = np.asarray(episode["action"]), np.asarray(episode["state"])
    t_len = len(action) if action.ndim else 0
    if action.ndim != 2 or action.shape[1] != 7 or t_len < 1 or not np.issubdtype(action.dtype, np.floating):
        raise DatasetError(f"{where}: action has shape {action.shape} {action.dtype}; expected (T, 7) float with "
                           "T >= 1 steps.")
    want_state = (t_len, STATE_DIMS[standardization.layout])
    if state.shape != want_state or not np.issubdtype(state.dtype, np.floating):
        raise DatasetError(f"{where}: state has shape {state.shape} {state.dtype}; expected {want_state} float.")
    frames = primary_frames(episode, standardization, index)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[0] != t_len or frames.shape[3] != 3:
        raise DatasetError(f"{where}: its primary frames have shape {frames.shape} {frames.dtype}; expected "
                           f"({t_len}, H, W, 3) uint8, one frame per action.")
    if not isinstance(episode["instruction"], str):
        raise DatasetError(f"{where}: instruction is a {type(episode['instruction']).__name__}; expected a str.")
    return frames, state.astype(np.float32), action.astype(np.float32), episode["instruction"]


RESIZE_BLOCK = 16  # frames resized per call: one compiled shape whatever the episode lengths


@functools.partial(jax.jit, static_argnames="size")
def _resize_block(frames: jax.Array, size: int) -> jax.Array:
    n = frames.shape[0]
    resized = jax.image.resize(frames.astype(jnp.float32), (n, size, size, 3), "lanczos3", antialias=True)
    return jnp.clip(jnp.round(resized), 0.0, 255.0).astype(jnp.uint8)


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, size, size, 3) uint8: lanczos3 with antialiasing, rounded to whole grey levels (as
    pipeline.resize does); frames already at `size` are returned as they are."""
    if frames.shape[1:3] == (size, size):
        return frames
    out = []
    for start in range(0, len(frames), RESIZE_BLOCK):
        block = frames[start:start + RESIZE_BLOCK]
        padded = np.concatenate([block, np.zeros((RESIZE_BLOCK - len(block),) + block.shape[1:], np.uint8)])
        out.append(np.asarray(_resize_block(padded, size))[:len(block)])
    return np.concatenate(out)


def from_episodes(episodes: Iterable[Mapping[str, Any]], standardization: oxe.Standardization, image_size: int,
                  skip_unlabeled: bool = True) -> EpisodeArrays:
    """Canonical episode dicts ({"images": {camera: (T, H, W, 3) uint8}, "state", "action", "instruction", ...},
    what cronus_jax.sim.rollout.expert_episodes yields) -> EpisodeArrays, standardised exactly as the RLDS path
    standardises the written dataset. Episodes with an empty instruction (when `skip_unlabeled`) or with no step
    left after standardisation are left out, as the RLDS path leaves them out; frames beyond the kept steps go."""
    frames, actions, proprios, lengths, instruction_ids = [], [], [], [], []
    instructions: dict[str, int] = {}
    for index, episode in enumerate(episodes):
        pixels, state, action, instruction = _checked_episode(episode, standardization, index)
        if skip_unlabeled and not instruction:
            continue
        kept_action, kept_proprio = standardization.transform(reader_fields(state, action, standardization.layout))
        length = len(kept_action)
        if length == 0:
            continue
        frames.append(resize_frames(pixels[:length], image_size))
        actions.append(np.asarray(kept_action, np.float32))
        proprios.append(np.asarray(kept_proprio, np.float32))
        lengths.append(length)
        instruction_ids.append(instructions.setdefault(instruction, len(instructions)))
    if not lengths:
        raise DatasetError("no episode has a labelled instruction and at least one transition; expected some "
                           "(unlabelled ones are skipped unless skip_unlabeled is off).")
    lengths_array = np.asarray(lengths, np.int32)
    starts = np.concatenate([[0], np.cumsum(lengths_array)[:-1]]).astype(np.int32)
    return EpisodeArrays(np.concatenate(frames), np.concatenate(actions), np.concatenate(proprios),
                         np.repeat(np.arange(len(lengths), dtype=np.int32), lengths_array), starts, lengths_array,
                         np.asarray(instruction_ids, np.int32), tuple(instructions))


def episode_slices(arrays: EpisodeArrays, values: Any) -> list[np.ndarray]:
    """(N, ...) per-step values -> one array per episode."""
    values = np.asarray(values)
    return [values[s:s + n] for s, n in zip(np.asarray(arrays.episode_starts), np.asarray(arrays.episode_lengths))]


def statistics(arrays: EpisodeArrays, standardization: oxe.Standardization) -> dict[str, Any]:
    """The RLDS path's statistics dict (rlds.compute_statistics, without its cache key) for these episodes."""
    return stats.dataset_statistics(episode_slices(arrays, arrays.actions), episode_slices(arrays, arrays.proprio),
                                    standardization.normalization_mask)


# ----------------------------------------------------------------------------------------------------
# Windows (pure, jittable)


class WindowNormalizer(NamedTuple):
    """BOUNDS_Q99 statistics as arrays, with which dims are relative (padded with the normalised raw zero)."""

    q01: Any  # (A,) float32
    q99: Any  # (A,) float32
    mask: Any  # (A,) bool, True = normalised
    relative: Any  # (A,) bool, True = a delta; absolute dims repeat the last action past the end


def window_normalizer(statistics_: Mapping[str, Any], standardization: oxe.Standardization) -> WindowNormalizer:
    a = statistics_["action"]
    return WindowNormalizer(np.asarray(a["q01"], np.float32), np.asarray(a["q99"], np.float32),
                            np.asarray(a["mask"], bool), ~np.asarray(standardization.absolute_action_mask, bool))


def normalize(x: jax.Array, n: WindowNormalizer) -> jax.Array:
    """windowing.normalize in JAX, op for op in float32: bit for bit the same on CPU (tested); a GPU's float32
    division may round the last bit otherwise (an H100 differed by at most 1.2e-7)."""
    x = x.astype(jnp.float32)
    numerator = jnp.float32(2.0) * (x - n.q01)
    # XLA turns a division by a broadcast vector into a product with its reciprocal, one rounding more than
    # numpy's division (1 ulp off); the barrier keeps the divisor a full array, so the division stays one
    denominator = jax.lax.optimization_barrier(jnp.broadcast_to(n.q99 - n.q01 + jnp.float32(1e-8), x.shape))
    scaled = jnp.clip(numerator / denominator - jnp.float32(1.0), -1.0, 1.0)
    return jnp.where(n.mask, scaled, x)


class Windows(NamedTuple):
    images: Any  # (B, M, S, S, 3) uint8, oldest first
    actions: Any  # (B, K, A) float32 normalised
    observation_pad_mask: Any  # (B, M) bool, True = a real frame
    action_pad_mask: Any  # (B, K) bool, True = a real action
    instruction: Any  # (B,) int32 index into EpisodeArrays.instructions


def sample_windows(arrays: EpisodeArrays, step_indices: jax.Array, num_frames: int, chunk_length: int,
                   normalizer: WindowNormalizer) -> Windows:
    """The windows of the given global steps (B,) as window_indices / action_chunks make them per trajectory:
    frames floored at the episode's start, actions clamped at its end, relative dims past the end at the
    normalised raw zero and absolute dims repeating the last action. Pure; `num_frames`/`chunk_length` static."""
    g = jnp.asarray(step_indices, jnp.int32)
    episode = arrays.step_episode[g]
    start, length = arrays.episode_starts[episode], arrays.episode_lengths[episode]
    t = (g - start)[:, None]
    past = t - jnp.arange(num_frames - 1, -1, -1, dtype=jnp.int32)[None]
    future = t + jnp.arange(chunk_length, dtype=jnp.int32)[None]
    images = arrays.frames[start[:, None] + jnp.maximum(past, 0)]
    action_real = future < length[:, None]
    chunks = normalize(arrays.actions[start[:, None] + jnp.minimum(future, length[:, None] - 1)], normalizer)
    no_motion = normalize(jnp.zeros(arrays.actions.shape[-1], jnp.float32), normalizer)
    pad = ~action_real[..., None] & normalizer.relative[None, None]
    actions = jnp.where(pad, no_motion, chunks)
    return Windows(images, actions, past >= 0, action_real, arrays.episode_instruction[episode])


# ----------------------------------------------------------------------------------------------------
# Augmentation (pure, jittable): tf.image semantics on float32 in [0, 1]

CROP_SCALE, CROP_RATIO = 0.9, 1.0
BRIGHTNESS = 0.2
CONTRAST = (0.8, 1.2)
SATURATION = (0.8, 1.2)
HUE = 0.05


def crop_and_resize(images: jax.Array, box: jax.Array, size: int) -> jax.Array:
    """tf.image.crop_and_resize of one box [y0, x0, y1, x1] (normalised) for every image of (N, H, W, C) float32
    -> (N, size, size, C), bilinear, with TF's sampling grid (box corners on pixel centres) and its lerp order."""
    h, w = images.shape[1], images.shape[2]

    def grid(lo, hi, extent):
        if size > 1:
            return lo * (extent - 1) + jnp.arange(size, dtype=jnp.float32) * ((hi - lo) * (extent - 1) / (size - 1))
        return jnp.full((1,), 0.5 * (lo + hi) * (extent - 1), jnp.float32)

    ys, xs = grid(box[0], box[2], h), grid(box[1], box[3], w)
    y0, x0 = jnp.floor(ys), jnp.floor(xs)
    y_lerp, x_lerp = (ys - y0)[None, :, None, None], (xs - x0)[None, None, :, None]
    top_i, bottom_i = y0.astype(jnp.int32), jnp.ceil(ys).astype(jnp.int32)
    left_i, right_i = x0.astype(jnp.int32), jnp.ceil(xs).astype(jnp.int32)
    top, bottom = images[:, top_i], images[:, bottom_i]
    top = top[:, :, left_i] + (top[:, :, right_i] - top[:, :, left_i]) * x_lerp
    bottom = bottom[:, :, left_i] + (bottom[:, :, right_i] - bottom[:, :, left_i]) * x_lerp
    out = top + (bottom - top) * y_lerp
    inside = ((ys >= 0) & (ys <= h - 1))[None, :, None, None] & ((xs >= 0) & (xs <= w - 1))[None, None, :, None]
    return jnp.where(inside, out, 0.0)  # TF's extrapolation value; a crop box inside the image never needs it


def crop_box(key: jax.Array, scale: float = CROP_SCALE, ratio: float = CROP_RATIO) -> jax.Array:
    """pipeline.crop_box with a JAX draw: `scale` of the area with aspect `ratio`, at a uniform place."""
    crop = jnp.asarray([np.sqrt(scale / ratio), np.sqrt(scale * ratio)], jnp.float32)
    offset = jax.random.uniform(key, (2,), jnp.float32) * (1.0 - crop)
    return jnp.concatenate([offset, offset + crop])


def adjust_brightness(images: jax.Array, delta: jax.Array) -> jax.Array:
    """tf.image.adjust_brightness on floats: adds `delta`."""
    return images + delta


def adjust_contrast(images: jax.Array, factor: jax.Array) -> jax.Array:
    """tf.image.adjust_contrast: each channel of each image (N, H, W, C) scaled about its own mean."""
    mean = jnp.mean(images, axis=(-3, -2), keepdims=True)
    return (images - mean) * factor + mean


def rgb_to_hsv(rgb: jax.Array) -> jax.Array:
    """(..., 3) RGB in [0, 1] -> HSV with all three in [0, 1], TF's adjust_saturation/adjust_hue kernel formulas."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    v = jnp.maximum(r, jnp.maximum(g, b))
    spread = v - jnp.minimum(r, jnp.minimum(g, b))
    s = jnp.where(v > 0, spread / jnp.where(v > 0, v, 1.0), 0.0)
    norm = 1.0 / (6.0 * jnp.where(spread > 0, spread, 1.0))
    h = jnp.where(r == v, norm * (g - b), jnp.where(g == v, norm * (b - r) + 2.0 / 6.0, norm * (r - g) + 4.0 / 6.0))
    h = jnp.where(spread > 0, h, 0.0)
    return jnp.stack([jnp.where(h < 0, h + 1.0, h), s, v], -1)


def hsv_to_rgb(hsv: jax.Array) -> jax.Array:
    """The inverse of rgb_to_hsv, TF's kernel formula (chroma, the hue's sector and its offset in it)."""
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    c = s * v
    m = v - c
    dh = h * 6.0
    sector = jnp.clip(dh.astype(jnp.int32), 0, 5)  # h < 1, so dh < 6; the clip only guards rounding
    x = c * (1.0 - jnp.abs(jnp.mod(dh, 2.0) - 1.0))
    zero = jnp.zeros_like(c)
    first = [sector == k for k in range(5)]  # sector 5 is the default of each select
    rgb = jnp.stack([jnp.select(first, [c, x, zero, zero, x], c), jnp.select(first, [x, c, c, x, zero], zero),
                     jnp.select(first, [zero, zero, x, c, c], x)], -1)
    return rgb + m[..., None]


def adjust_saturation_and_hue(images: jax.Array, factor: jax.Array, delta: jax.Array) -> jax.Array:
    """tf.image.adjust_saturation(factor) then adjust_hue(delta) in one HSV round trip (as the RLDS path does it):
    saturation scaled and clipped to [0, 1], hue shifted by `delta` turns, modulo one."""
    hsv = rgb_to_hsv(images)
    hue = jnp.mod(hsv[..., 0] + delta, 1.0)
    saturation = jnp.clip(hsv[..., 1] * factor, 0.0, 1.0)
    return hsv_to_rgb(jnp.stack([hue, saturation, hsv[..., 2]], -1))


def augment_sample(frames: jax.Array, key: jax.Array) -> jax.Array:
    """One sample's (M, S, S, 3) uint8 frames -> augmented uint8, one draw for all M (pipeline.augment's order:
    random resized crop, brightness, contrast, saturation, hue; clipped to [0, 1] after each)."""
    keys = jax.random.split(key, 5)
    size = frames.shape[1]
    x = frames.astype(jnp.float32) / 255.0
    x = jnp.clip(crop_and_resize(x, crop_box(keys[0]), size), 0.0, 1.0)
    x = jnp.clip(adjust_brightness(x, jax.random.uniform(keys[1], (), jnp.float32, -BRIGHTNESS, BRIGHTNESS)),
                 0.0, 1.0)
    x = jnp.clip(adjust_contrast(x, jax.random.uniform(keys[2], (), jnp.float32, *CONTRAST)), 0.0, 1.0)
    factor = jax.random.uniform(keys[3], (), jnp.float32, *SATURATION)
    delta = jax.random.uniform(keys[4], (), jnp.float32, -HUE, HUE)
    x = jnp.clip(adjust_saturation_and_hue(x, factor, delta), 0.0, 1.0)
    return jnp.round(x * 255.0).astype(jnp.uint8)


def augment_samples(images: jax.Array, keys: jax.Array) -> jax.Array:
    """(B, M, S, S, 3) uint8 with one key per sample (B keys) -> augmented (B, M, S, S, 3) uint8."""
    return jax.vmap(augment_sample)(images, keys)


def augment(images: jax.Array, key: jax.Array) -> jax.Array:
    """(B, M, S, S, 3) uint8 -> augmented uint8; `key` is split into one key per sample."""
    return augment_samples(images, jax.random.split(key, images.shape[0]))


# ----------------------------------------------------------------------------------------------------
# The batch source


def step_draws(seed: int, step: jax.Array, global_size: int, num_steps: int) -> tuple[jax.Array, jax.Array]:
    """The global batch of `step`: (global_size,) step indices, uniform over all N steps, and one augmentation key
    per row, from (seed, step) alone."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), step)
    index_key, augment_key = jax.random.split(key)
    return (jax.random.randint(index_key, (global_size,), 0, num_steps, jnp.int32),
            jax.random.split(augment_key, global_size))


def device_batch(arrays: EpisodeArrays, normalizer: WindowNormalizer, step: jax.Array, *, size: int, seed: int,
                 num_frames: int, chunk_length: int, augment_images: bool, process_index: int = 0,
                 process_count: int = 1) -> Windows:
    """This process's `size` rows of step `step`'s global batch of size * process_count, windowed, normalised and
    (when `augment_images`) augmented. Pure; everything but the arrays and the step is static."""
    rows, keys = step_draws(seed, step, size * process_count, arrays.frames.shape[0])
    rows = jax.lax.dynamic_slice_in_dim(rows, process_index * size, size)
    keys = jax.lax.dynamic_slice_in_dim(keys, process_index * size, size)
    windows = sample_windows(arrays, rows, num_frames, chunk_length, normalizer)
    if augment_images:
        windows = windows._replace(images=augment_samples(windows.images, keys))
    return windows


class ResidentSource:
    """The training loop's batch source over EpisodeArrays held on the default device: `batch(step, size)` is a
    cronus.PostTrainBatch (or, for stage "pretrain", a cronus.PretrainBatch, with one frame and one action), a pure
    function of (seed, step); `assets` has RLDSSource.assets's layout."""

    def __init__(self, arrays: EpisodeArrays, standardization: oxe.Standardization, name: str, prompts: Any,
                 stage: str = "post_train", action_tokenizer: Any = None,
                 tokenizer_spec: Mapping[str, Any] | None = None, prompt_format: str = "bytes", *,
                 num_frames: int, chunk_length: int, augment: bool = True, seed: int = 0, process_index: int = 0,
                 process_count: int = 1):
        self.name, self.prompts, self.stage, self.action_tokenizer = name, prompts, stage, action_tokenizer
        self.statistics = statistics(arrays, standardization)
        self.instructions = tuple(i.encode("utf-8") for i in arrays.instructions)
        self._tokenizer_spec = dict(tokenizer_spec or {"kind": "bytes"})
        self._prompt_format = prompt_format
        normalizer = window_normalizer(self.statistics, standardization)
        self._device = jax.device_put((arrays, normalizer))  # once: every batch is made where the arrays are
        self._make = jax.jit(functools.partial(
            device_batch, seed=int(seed), num_frames=int(num_frames), chunk_length=int(chunk_length),
            augment_images=bool(augment), process_index=int(process_index), process_count=int(process_count)),
            static_argnames="size")

    def windows(self, step: int, size: int) -> Windows:
        arrays, normalizer = self._device
        return self._make(arrays, normalizer, jnp.int32(step), size=int(size))

    def raw_batch(self, step: int, size: int) -> dict:
        """The layout of pipeline.Pipeline's batches (arrays on the device, instructions as bytes)."""
        w = self.windows(step, size)
        instructions = [self.instructions[i] for i in np.asarray(w.instruction)]
        return {"images": {"primary": w.images}, "observation_pad_mask": w.observation_pad_mask,
                "actions": w.actions, "action_pad_mask": w.action_pad_mask, "instruction": instructions}

    def batch(self, step: int, size: int) -> Any:
        return model_batch(self.raw_batch(step, size), self.stage, self.prompts, self.action_tokenizer)

    @property
    def assets(self) -> dict[str, Any]:
        """RLDSSource.assets's layout for the one dataset: its statistics at the top (with "dataset"), again under
        "datasets", and the tokenizer and prompt format."""
        return {"statistics": {**self.statistics, "dataset": self.name, "datasets": {self.name: self.statistics}},
                "tokenizer": self._tokenizer_spec, "prompt_format": self._prompt_format}


# ----------------------------------------------------------------------------------------------------
# Saving and loading (the cache of generated demonstrations)

ARRAY_KEYS = ("frames", "actions", "proprio", "step_episode", "episode_starts", "episode_lengths",
              "episode_instruction", "instructions")


def save_arrays(path: str | Path, arrays: EpisodeArrays) -> Path:
    """Write one uncompressed .npz, atomically (a temporary file renamed into place): a reader never sees half a
    file, and processes writing the same file never share a temporary one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    leaves = {k: np.asarray(getattr(arrays, k)) for k in ARRAY_KEYS[:-1]}
    with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a name
        np.savez(f, **leaves, instructions=np.asarray(arrays.instructions, dtype=np.str_).reshape(-1))
    tmp.replace(path)
    return path


def check_arrays(arrays: EpisodeArrays, where: str) -> EpisodeArrays:
    """Raise one DatasetError naming `where` and the first field that is inconsistent; else return `arrays`."""
    expected = "; expected the file save_arrays writes"
    f, a, p = (np.asarray(x) for x in (arrays.frames, arrays.actions, arrays.proprio))
    n = f.shape[0] if f.ndim else 0
    checks = [
        ("frames", f.dtype == np.uint8 and f.ndim == 4 and f.shape[3] == 3 and f.shape[1] == f.shape[2] and n > 0,
         "(N, S, S, 3) uint8 with N > 0"),
        ("actions", a.dtype == np.float32 and a.ndim == 2 and a.shape[0] == n, f"({n}, A) float32"),
        ("proprio", p.dtype == np.float32 and p.ndim == 2 and p.shape[0] == n, f"({n}, P) float32"),
    ]
    starts, lengths, ids, step_episode = (np.asarray(x) for x in (
        arrays.episode_starts, arrays.episode_lengths, arrays.episode_instruction, arrays.step_episode))
    e = lengths.shape[0] if lengths.ndim == 1 else -1
    ints = all(x.dtype == np.int32 for x in (starts, lengths, ids, step_episode))
    checks += [
        ("episode_lengths", ints and e > 0 and np.all(lengths >= 1) and lengths.sum() == n,
         f"(E,) int32 lengths >= 1 summing to {n}"),
        ("episode_starts", ints and starts.shape == (e,) and np.array_equal(
            starts, np.concatenate([[0], np.cumsum(lengths)[:-1]]) if e > 0 else starts), "the lengths' offsets"),
        ("step_episode", ints and e > 0 and step_episode.shape == (n,) and np.array_equal(
            step_episode, np.repeat(np.arange(e), np.maximum(lengths, 0))), "each step's episode"),
        ("episode_instruction", ints and ids.shape == (e,) and np.all((ids >= 0) & (ids < len(arrays.instructions))),
         f"(E,) int32 indices into the {len(arrays.instructions)} instructions"),
    ]
    for key, ok, want in checks:
        if not ok:
            value = np.asarray(getattr(arrays, key))
            raise DatasetError(f"{where}: {key} has shape {value.shape} {value.dtype} or values inconsistent with "
                               f"the other arrays; expected {want}{expected}.")
    return arrays


def load_arrays(path: str | Path) -> EpisodeArrays:
    """Read an .npz written by save_arrays; a missing, unreadable or malformed file is one DatasetError naming it."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"demonstration arrays file {path} does not exist; expected an .npz written by "
                           "cronus_jax.data.resident.save_arrays.")
    try:
        with np.load(path, allow_pickle=False) as npz:
            found = {k: npz[k] for k in npz.files}
    except Exception as e:  # zipfile, pickle and format errors have many types; the file is what matters
        raise DatasetError(f"demonstration arrays file {path} cannot be read ({type(e).__name__}); expected an .npz "
                           "written by cronus_jax.data.resident.save_arrays.") from None
    missing = [k for k in ARRAY_KEYS if k not in found]
    if missing:
        raise DatasetError(f"demonstration arrays file {path} lacks {missing}; expected the keys "
                           f"{list(ARRAY_KEYS)} that cronus_jax.data.resident.save_arrays writes.")
    instructions = found["instructions"]
    if instructions.ndim != 1 or instructions.dtype.kind != "U":
        raise DatasetError(f"demonstration arrays file {path}: instructions has shape {instructions.shape} "
                           f"{instructions.dtype}; expected a (P,) array of strings.")
    arrays = EpisodeArrays(*(found[k] for k in ARRAY_KEYS[:-1]), tuple(str(i) for i in instructions))
    return check_arrays(arrays, f"demonstration arrays file {path}")


# ----------------------------------------------------------------------------------------------------
# Generated demonstrations, in-process

SIM_READERS = ("auto", "rlds", "arrays")


def tensorflow_imports() -> bool:
    """Whether TensorFlow (and tensorflow_datasets) import here, as the RLDS path needs them."""
    try:
        import cronus_jax.data.tf_runtime  # noqa: F401
    except Exception:  # not installed, or installed but broken (a protobuf or CUDA mismatch): either way, no tf.data
        return False
    return True


def check_sim_reader(choice: str) -> str:
    """`data.sim_reader` checked: one of SIM_READERS, or a one-sentence ConfigError naming the field."""
    if choice not in SIM_READERS:
        raise ConfigError(f"data.sim_reader={choice!r}; expected one of {SIM_READERS} (auto: rlds when TensorFlow "
                          "imports, else arrays).")
    return choice


def resolve_sim_reader(choice: str) -> str:
    """A checked `data.sim_reader` -> "rlds" or "arrays" ("auto": RLDS through tf.data when TensorFlow imports)."""
    if check_sim_reader(choice) == "auto":
        return "rlds" if tensorflow_imports() else "arrays"
    return choice


def arrays_path(base: Path, key: str, standardization: oxe.Standardization, image_size: int) -> Path:
    """The cache file beside the RLDS cache directory of the same demonstrations (demos.cache_key), named also by
    what shapes the stored arrays: the standardisation (and its revision) and the model's image size."""
    return base / f"{key}.{standardization.name}-r{standardization.revision}-{image_size}px.npz"


def ensure_demo_arrays(root: str, suite: str, tasks: tuple[str, ...], episodes: int, sim_image_size: int,
                       image_size: int, seed: int = 0, max_steps: int = 0, trials: str = "evaluation",
                       diverse: bool = False) -> tuple[EpisodeArrays, str, Path]:
    """-> (arrays, dataset name, cache file) of the suite's expert demonstrations, generated in this process with
    cronus_jax.sim.rollout.expert_episodes (the arguments demos.ensure_demos has generate pass) the first time,
    then read from the cache."""
    from cronus_jax.data import demos, generate

    demos.check_request(episodes, sim_image_size, trials, diverse)
    name = oxe.generated_dataset_name(suite)  # checks the suite before anything is simulated
    std = oxe.standardization(name)
    base = Path(os.path.expanduser(root or demos.DEFAULT_ROOT))
    key = demos.cache_key(suite, tasks, episodes, sim_image_size, seed, max_steps, trials, diverse)
    path = arrays_path(base, key, std, image_size)  # beside the RLDS copy of the same set, base/<key>/
    if path.is_file():
        return load_arrays(path), name, path
    rollouts = generate.expert_episodes_function(suite)
    options: dict[str, Any] = {"tasks": tuple(tasks)} if tasks else {}
    if max_steps:
        options["max_steps"] = int(max_steps)
    if trials != "evaluation":  # passed only when asked for, as generate passes them
        options["trials"] = trials
    if diverse:
        options["diverse"] = True
    print(f"generating {episodes} expert demonstrations of {suite} at {sim_image_size} px (once; cached in "
          f"{path})", file=sys.stderr, flush=True)
    try:
        arrays = from_episodes(rollouts(suite, episodes, seed, sim_image_size, batch_size=demos._batch_size(episodes),
                                        **options), std, image_size)
    except ValueError as e:  # an unknown suite or task
        raise ConfigError(f"data.sim_suite={suite!r} / data.sim_tasks={','.join(tasks)!r}: {e}") from None
    save_arrays(path, arrays)
    return arrays, name, path


def source_from_config(data: Any, stage: str, model_config: Any, process_index: int = 0, process_count: int = 1
                       ) -> ResidentSource:
    """The training config's `data` block with data.source='sim' -> a ResidentSource (as
    pipeline.source_from_config builds an RLDSSource: the same frame and chunk sizes, prompts and assets)."""
    tasks = tuple(t for t in str(data.sim_tasks).split(",") if t)
    arrays, name, _ = ensure_demo_arrays(str(data.dir), str(data.sim_suite), tasks, int(data.episodes),
                                         int(data.sim_image_size), int(model_config.image_size), int(data.seed),
                                         int(data.sim_max_steps), str(data.sim_trials), data.sim_diverse)
    single_frame = stage == "pretrain"
    prompts, tok_spec, fmt = prompt_encoder(str(data.tokenizer), str(data.prompt_format), model_config,
                                            int(data.prompt_length))
    action_tokenizer = None
    if single_frame:
        from cronus_jax.model import cronus

        action_tokenizer = cronus.action_tokenizer(model_config)
    return ResidentSource(
        arrays, oxe.standardization(name), name, prompts, stage, action_tokenizer, tok_spec, fmt,
        num_frames=1 if single_frame else model_config.num_frames,
        chunk_length=1 if single_frame else model_config.decoder.chunk_length, augment=bool(data.augment),
        seed=int(data.seed), process_index=process_index, process_count=process_count)
