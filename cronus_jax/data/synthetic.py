"""A synthetic demonstration source held in memory: procedurally drawn frames of a red block that an
invisible expert pushes towards a green target, with the expert's actions.

It stands in for the RLDS pipeline where no dataset is given (benchmarks, tests, and the training loop
until the generated MJX demonstrations exist). It is not robot data: the "action" is the block's own
planar motion, normalised to [-1, 1], with a gripper channel that closes once the block is near the
target. Batches are a pure function of (seed, step), so a resumed run sees exactly the batches an
uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from cronus_jax.model.cronus import PostTrainBatch, PretrainBatch, action_tokenizer
from cronus_jax.text import ByteTokenizer, encode_prompt, pad_batch

INSTRUCTIONS = ("push the red block to the green square", "move the red block onto the green square")


@dataclasses.dataclass(frozen=True)
class SyntheticSpec:
    episodes: int = 32
    episode_length: int = 16
    image_size: int = 224
    num_frames: int = 4  # M
    chunk_length: int = 16  # K
    action_dim: int = 7
    prompt_length: int = 64
    seed: int = 0


def _draw(size: int, block: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    y, x = np.mgrid[0:size, 0:size]
    img = np.stack([150 + 30 * np.sin(x / 9.0), 110 + 20 * np.sin(x / 9.0), 70 + 0 * x], -1)
    img = img + rng.normal(0, 3, img.shape)
    half = size // 16
    for (cx, cy), colour in ((target, (40, 190, 60)), (block, (200, 30, 30))):
        px, py = int(cx * size), int(cy * size)
        img[max(py - half, 0):py + half, max(px - half, 0):px + half] = colour
    return np.clip(img, 0, 255).astype(np.uint8)


class SyntheticDemos:
    """Episodes are rendered once; `post_train_batch(step, b)` / `pretrain_batch(step, b)` sample windows."""

    def __init__(self, spec: SyntheticSpec):
        self.spec = spec
        rng = np.random.default_rng(spec.seed)
        n, t = spec.episodes, spec.episode_length
        self.frames = np.empty((n, t, spec.image_size, spec.image_size, 3), np.uint8)
        self.actions = np.zeros((n, t, spec.action_dim), np.float32)
        self.instruction = rng.integers(0, len(INSTRUCTIONS), n)
        for e in range(n):
            block, target = rng.uniform(0.15, 0.85, 2), rng.uniform(0.15, 0.85, 2)
            for s in range(t):
                self.frames[e, s] = _draw(spec.image_size, block, target, rng)
                move = np.clip((target - block) / max(t - s, 1) * 4.0, -0.05, 0.05)
                self.actions[e, s, :2] = move / 0.05  # normalised planar motion
                self.actions[e, s, -1] = 1.0 if np.linalg.norm(target - block) > 0.05 else -1.0
                block = block + move
        tok = ByteTokenizer()
        prompts = [encode_prompt(text, tok) for text in INSTRUCTIONS]
        self.prompt_ids, self.prompt_mask = pad_batch(prompts, tok.pad_id, spec.prompt_length)
        self.pad_id = tok.pad_id

    def _sample(self, step: int, batch: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng((self.spec.seed, step))
        return rng.integers(0, self.spec.episodes, batch), rng.integers(0, self.spec.episode_length, batch)

    def _window(self, episodes: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        spec = self.spec
        past = np.maximum(steps[:, None] - np.arange(spec.num_frames - 1, -1, -1), 0)  # floored at 0
        images = self.frames[episodes[:, None], past]
        future = steps[:, None] + np.arange(spec.chunk_length)
        actions = self.actions[episodes[:, None], np.minimum(future, spec.episode_length - 1)]
        beyond = future >= spec.episode_length
        actions[..., :-1] = np.where(beyond[..., None], 0.0, actions[..., :-1])  # relative dims: zero motion
        return images, actions  # the gripper repeats its last value past the end

    def post_train_batch(self, step: int, batch: int) -> PostTrainBatch:
        episodes, steps = self._sample(step, batch)
        images, actions = self._window(episodes, steps)
        which = self.instruction[episodes]
        return PostTrainBatch(images, self.prompt_ids[which], self.prompt_mask[which], actions)

    def pretrain_batch(self, step: int, batch: int, tokenizer) -> PretrainBatch:
        from cronus_jax.model.cronus import append_actions

        episodes, steps = self._sample(step, batch)
        which = self.instruction[episodes]
        # stage 1 prompts end before the cognition suffix: the action tokens follow the prompt
        ids, mask = self.prompt_ids[which].copy(), self.prompt_mask[which].copy()
        last = mask.sum(axis=1) - 1
        ids[np.arange(batch), last] = self.pad_id
        mask[np.arange(batch), last] = False
        ids, mask, target = append_actions(ids, mask, self.actions[episodes, steps], tokenizer, self.pad_id)
        return PretrainBatch(self.frames[episodes, steps], np.asarray(ids), np.asarray(mask), np.asarray(target))


# ----------------------------------------------------------------------------------------------------
# The same scenes as canonical episodes (cronus_jax.data.writer), for writing small RLDS datasets without a
# simulator: benchmarks, tests and examples.

_CAMERAS = {"bridge": ("image_0",), "fractal": ("image",), "libero": ("image", "wrist_image")}


def canonical_episodes(layout: str, episodes: int, length: int, image_size: int = 64, seed: int = 0):
    """Yield `episodes` canonical episode dicts of `length` steps in `layout`'s native action convention: the
    end effector follows the block towards the target and closes the gripper two thirds of the way in."""
    if layout not in _CAMERAS:
        raise ValueError(f"layout={layout!r}; expected one of {sorted(_CAMERAS)}.")
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        block, target = rng.uniform(0.15, 0.85, 2), rng.uniform(0.15, 0.85, 2)
        frames, xyz = [], []
        for _ in range(length):
            frames.append(_draw(image_size, block, target, rng))
            xyz.append([block[0], block[1], 0.1])
            block = block + np.clip((target - block) * 0.3, -0.05, 0.05)
        xyz = np.asarray(xyz, np.float32)
        delta = np.diff(xyz, axis=0, append=xyz[-1:])
        rpy = np.zeros((length, 3), np.float32)
        opened = (np.arange(length) < 2 * length // 3).astype(np.float32)  # 1 = open
        if layout == "bridge":
            state = np.concatenate([xyz, rpy, opened[:, None]], 1)
            action = np.concatenate([delta, rpy, opened[:, None]], 1)
        elif layout == "fractal":
            quaternion = np.tile(np.float32([0, 0, 0, 1]), (length, 1))
            state = np.concatenate([xyz, quaternion, 1 - opened[:, None]], 1)
            command = np.zeros(length, np.float32)
            closes = np.flatnonzero(opened == 0)
            if len(closes):
                command[closes[0]] = 1.0  # RT-1's relative command: +1 closes, once
            action = np.concatenate([delta, rpy, command[:, None]], 1)
        else:
            state = np.concatenate([xyz, rpy, 0.04 * opened[:, None], -0.04 * opened[:, None]], 1)
            action = np.concatenate([delta, rpy, 1 - 2 * opened[:, None]], 1)  # -1 open, +1 close
        frames = np.stack(frames)
        images = {cam: frames if i == 0 else frames[:, ::-1].copy() for i, cam in enumerate(_CAMERAS[layout])}
        yield {"images": images, "state": state.astype(np.float32), "action": action.astype(np.float32),
               "instruction": INSTRUCTIONS[e % len(INSTRUCTIONS)]}


@dataclasses.dataclass(frozen=True)
class SyntheticSource:
    """The training loop's batch source over procedural demonstrations (`data.source=synthetic`)."""

    demos: SyntheticDemos
    stage: str
    tokenizer: Any
    process_index: int = 0
    process_count: int = 1

    def batch(self, step: int, size: int) -> Any:
        # every process draws the same global batch and keeps its own rows: cheap for procedural data, and a
        # run's batches then do not depend on how many processes share it
        whole = (self.demos.pretrain_batch(step, size * self.process_count, self.tokenizer)
                 if self.stage == "pretrain" else self.demos.post_train_batch(step, size * self.process_count))
        lo = self.process_index * size
        return jax.tree_util.tree_map(lambda x: x[lo:lo + size], whole)


def source_from_config(data: Any, stage: str, model_config: Any, process_index: int = 0,
                       process_count: int = 1) -> SyntheticSource:
    c = model_config
    demos = SyntheticDemos(SyntheticSpec(
        episodes=int(data.episodes), episode_length=int(data.episode_length), image_size=c.image_size,
        num_frames=c.num_frames, chunk_length=c.decoder.chunk_length, action_dim=c.decoder.action_dim,
        prompt_length=int(data.prompt_length), seed=int(data.seed)))
    return SyntheticSource(demos, stage, action_tokenizer(c) if stage == "pretrain" else None, process_index,
                           process_count)
