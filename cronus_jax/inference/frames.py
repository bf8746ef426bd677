"""Camera frames -> what the model sees: the training pipeline's resize, then an optional evaluation centre crop."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.partial(jax.jit, static_argnums=1)  # one compiled program per frame shape, not op-by-op dispatch
def resize_frames(images: jax.Array, size: int) -> jax.Array:
    """(B, H, W, 3) uint8 -> (B, size, size, 3) uint8 by the training pipeline's resize (lanczos3 with
    antialiasing, rounded; `data.pipeline.resize` in TensorFlow), so a policy sees camera frames resampled
    as its training frames were. Identity when already at size (eval renders at the model's resolution)."""
    if images.shape[1:3] == (size, size):
        return images
    out = jax.image.resize(images.astype(jnp.float32), (images.shape[0], size, size, 3), "lanczos3", antialias=True)
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)



@functools.partial(jax.jit, static_argnums=1)
def center_crop(images: jax.Array, area: float) -> jax.Array:
    """(B, S, S, 3) uint8 -> the centre square holding `area` of the frame, resized back to S x S by bilinear
    sampling, as OpenVLA-style LIBERO evaluation does (`tf.image.crop_and_resize`, corner-aligned) for
    policies trained with random resized crops of that scale. Identity for area 1."""
    if area == 1.0:
        return images
    s = images.shape[1]
    side = area ** 0.5
    start, stop = np.float32((1.0 - side) / 2.0), np.float32((1.0 + side) / 2.0)  # the box, as float32
    scale = (stop - start) * np.float32(s - 1) / np.float32(s - 1)  # (y2 - y1)(H - 1)/(h - 1): TF's float32 order
    coords = start * np.float32(s - 1) + jnp.arange(s, dtype=jnp.float32) * scale  # crop_and_resize's samples
    low = jnp.floor(coords).astype(jnp.int32)
    high = jnp.minimum(low + 1, s - 1)
    frac = coords - low

    def lerp(x: jax.Array, axis: int) -> jax.Array:
        shape = [1] * x.ndim
        shape[axis] = s
        a = jnp.take(x, low, axis=axis)
        return a + (jnp.take(x, high, axis=axis) - a) * frac.reshape(shape)

    out = lerp(lerp(images.astype(jnp.float32), 2), 1)  # across, then down: crop_and_resize's order
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


def model_frames(images: jax.Array, size: int, crop_area: float = 1.0) -> jax.Array:
    """Camera frames -> what the model sees: the training resize, then the evaluation centre crop if any."""
    return center_crop(resize_frames(images, size), crop_area)
