"""The policy a robot (or a simulator, or the server) calls: load a bundle, `reset()`, `step(image,
instruction) -> action`.

One compiled step per batch size: resize to the model's resolution, one backbone pass on the current
frame, the FIFO of past features, DDIM with guidance, the adaptive ensemble over recent chunks, and
unnormalisation with the bundle's dataset statistics (identity where the bundle has none). The history
resets on `reset()` and whenever the instruction changes.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cronus_jax import actions as act
from cronus_jax import text
from cronus_jax.model import cronus
from cronus_jax.model.config import CronusConfig
from cronus_jax.weights import store

PROMPT_BUCKET = 32  # prompts are padded to a multiple of this, so few programs are compiled


@functools.partial(jax.jit, static_argnums=1)  # one compiled program per frame shape, not op-by-op dispatch
def resize_frames(images: jax.Array, size: int) -> jax.Array:
    """(B, H, W, 3) uint8 -> (B, size, size, 3) uint8 by the training pipeline's resize (lanczos3 with
    antialiasing, rounded; `data.pipeline.resize` in TensorFlow), so a policy sees camera frames resampled
    as its training frames were. Identity when already at size (eval renders at the model's resolution)."""
    if images.shape[1:3] == (size, size):
        return images
    out = jax.image.resize(images.astype(jnp.float32), (images.shape[0], size, size, 3), "lanczos3", antialias=True)
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


def action_bounds(statistics: dict | None, action_dim: int) -> tuple[jax.Array, jax.Array, jax.Array] | None:
    """(q01, q99, mask) of a bundle's action statistics, or None where it has none (identity)."""
    stats = (statistics or {}).get("action")
    if not stats:
        return None
    mask = stats.get("mask", [True] * (action_dim - 1) + [False])
    return (jnp.asarray(stats["q01"], jnp.float32), jnp.asarray(stats["q99"], jnp.float32), jnp.asarray(mask, bool))


def control_step(model: cronus.CronusVLA, params: Any, fifo: cronus.FeatureFifo, ensemble: act.EnsembleState,
                 images: jax.Array, ids: jax.Array, mask: jax.Array, rng: jax.Array, *, alpha: float = 0.1,
                 bounds: tuple | None = None, **sample_kwargs):
    """One pure control step: backbone on the current frame + FIFO, DDIM with guidance, the adaptive
    ensemble, unnormalisation -> (action (B, A), normalised chunk (B, K, A), fifo, ensemble)."""
    chunk, fifo = cronus.policy_step(model, params, fifo, images, ids, mask, rng, **sample_kwargs)
    action, ensemble = act.ensemble_step(ensemble, chunk, alpha)
    if bounds is not None:
        action = act.unnormalize(action, *bounds)
    return action, chunk, fifo, ensemble


def _tokenizer(spec: dict) -> Any:
    return text.ByteTokenizer() if spec.get("kind") == "bytes" else text.load_tokenizer(spec["path"])


class Policy:
    def __init__(self, config: CronusConfig, params: Any, tokenizer: Any, prompt_format: str,
                 statistics: dict | None = None, *, horizon: int = 7, alpha: float = 0.1, seed: int = 0,
                 dtype=jnp.bfloat16):
        self.config, self.tokenizer, self.prompt_format = config, tokenizer, prompt_format
        self.model = cronus.CronusVLA(config, dtype)
        self.params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), params)
        self.horizon, self.alpha = horizon, alpha
        self.rng = jax.random.key(seed)
        self.bounds = action_bounds(statistics, config.decoder.action_dim)
        self._step = jax.jit(self._pure_step)
        self.reset()

    @classmethod
    def load(cls, bundle: str | Path, **kwargs) -> "Policy":
        meta, params = store.load_converted(bundle)
        if meta["kind"] not in ("bundle", "cronus"):
            raise ValueError(f"{bundle} holds a converted {meta['kind']!r}; expected an exported bundle or a "
                             "converted CronusVLA.")
        tokenizer = _tokenizer(meta.get("tokenizer", {"kind": "bytes"}))
        fmt = meta.get("prompt_format") or {"llama": "llama2", "qwen2": "qwen2"}.get(meta["model"]["llm"]["family"])
        return cls(CronusConfig.from_dict(meta["model"]), params, tokenizer, fmt, meta.get("statistics"), **kwargs)

    @classmethod
    def from_workdir(cls, workdir: str | Path, **kwargs) -> "Policy":
        """The latest checkpoint of a training workdir, as `export` would bundle it (params kept as stored)."""
        from cronus_jax.train import checkpoint

        params, assets = checkpoint.restore_params(workdir)
        tok_spec = assets.get("tokenizer", {"kind": "bytes"})
        return cls(CronusConfig.from_dict(assets["model"]), params, _tokenizer(tok_spec),
                   assets.get("prompt_format", "bytes"), assets.get("statistics"), **kwargs)

    def reset(self, batch: int = 1) -> None:
        c = self.config
        self.batch = batch
        self.fifo = cronus.fifo_init(batch, c, jnp.float32)
        self.ensemble = act.ensemble_init(batch, self.horizon, c.decoder.chunk_length, c.decoder.action_dim)
        self.instructions: list[str] | None = None
        self.steps = 0

    def prompt(self, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        ids = [text.prompt_ids(i, self.tokenizer, self.prompt_format) for i in instructions]
        length = -(-max(len(x) for x in ids) // PROMPT_BUCKET) * PROMPT_BUCKET
        return text.pad_batch(ids, self.tokenizer.pad_id, length)

    def _pure_step(self, params, fifo, ensemble, images, ids, mask, rng):
        return control_step(self.model, params, fifo, ensemble, images, ids, mask, rng, alpha=self.alpha,
                            bounds=self.bounds)

    def prepare(self, images: np.ndarray) -> np.ndarray:
        """(H, W, 3) or (B, H, W, 3) uint8 RGB at any size -> (B, S, S, 3) uint8 at the model's size."""
        images = np.asarray(images)
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(f"image has shape {images.shape} and dtype {images.dtype}; expected uint8 RGB "
                             "(H, W, 3) or (B, H, W, 3).")
        return np.asarray(resize_frames(images, self.config.image_size))

    def step(self, image: np.ndarray, instruction: str | Sequence[str]) -> np.ndarray:
        """-> the action to execute now, (A,) for one image or (B, A) for a batch."""
        images = self.prepare(image)
        single = np.asarray(image).ndim == 3
        instructions = [instruction] * len(images) if isinstance(instruction, str) else list(instruction)
        if len(instructions) != len(images):
            raise ValueError(f"{len(images)} images but {len(instructions)} instructions; expected one each.")
        if len(images) != self.batch:
            self.reset(len(images))
        if self.instructions is not None and instructions != self.instructions:
            changed = jnp.asarray([a != b for a, b in zip(instructions, self.instructions)])
            self.fifo = cronus.fifo_reset(self.fifo, changed)
            self.ensemble = act.ensemble_reset(self.ensemble, changed)
        self.instructions = instructions
        ids, mask = self.prompt(instructions)
        rng = jax.random.fold_in(self.rng, self.steps)
        action, self.last_chunk, self.fifo, self.ensemble = self._step(
            self.params, self.fifo, self.ensemble, jnp.asarray(images), jnp.asarray(ids), jnp.asarray(mask), rng)
        self.steps += 1
        action = np.asarray(action)
        return action[0] if single else action
