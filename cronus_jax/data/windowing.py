"""The TensorFlow-free half of the training-data contract (cronus_jax/data/pipeline.py's module docstring):
normalisation, windowing, and the model batches built from raw samples with their prompts. The RLDS pipeline
and the accelerator-resident source (cronus_jax/data/resident.py) share these functions, so the two paths cannot
drift apart; importing this module does not import TensorFlow."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cronus_jax.data import oxe


# ----------------------------------------------------------------------------------------------------
# Trajectory stage: pure numpy on one trajectory


def normalize(x: np.ndarray, q01: np.ndarray, q99: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """numpy float32 twin of cronus_jax.inference.actions.normalize (BOUNDS_Q99; unmasked dims pass through)."""
    x = np.asarray(x, np.float32)
    q01, q99 = np.asarray(q01, np.float32), np.asarray(q99, np.float32)
    scaled = np.clip(np.float32(2.0) * (x - q01) / (q99 - q01 + np.float32(1e-8)) - np.float32(1.0), -1.0, 1.0)
    return np.where(np.asarray(mask, bool), scaled, x).astype(np.float32)


def window_indices(length: int, num_frames: int, chunk_length: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For every step t of a trajectory: observation indices (T, M) floored at 0 with their pad mask, and action
    indices (T, K) clamped at T - 1 with theirs (True = a real frame / action)."""
    t = np.arange(length)[:, None]
    past = t - np.arange(num_frames - 1, -1, -1)[None]
    future = t + np.arange(chunk_length)[None]
    return (np.maximum(past, 0).astype(np.int32), past >= 0,
            np.minimum(future, length - 1).astype(np.int32), future < length)


def action_chunks(actions: np.ndarray, chunk_length: int, beyond_end: np.ndarray, relative: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(T, A) normalised actions -> (T, K, A) chunks and their pad mask: past the end, relative dims take
    `beyond_end` (the normalised raw zero) and absolute dims repeat the last action."""
    _, _, index, real = window_indices(len(actions), 1, chunk_length)
    chunks = actions[index]
    pad = ~real[..., None] & np.asarray(relative, bool)[None, None]
    return np.where(pad, np.asarray(beyond_end, np.float32), chunks).astype(np.float32), real


@dataclasses.dataclass(frozen=True)
class Normalizer:
    """One dataset's action statistics as arrays."""

    q01: np.ndarray
    q99: np.ndarray
    mask: np.ndarray

    @classmethod
    def from_statistics(cls, statistics: Mapping[str, Any]) -> "Normalizer":
        a = statistics["action"]
        return cls(np.asarray(a["q01"], np.float32), np.asarray(a["q99"], np.float32), np.asarray(a["mask"], bool))

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        return normalize(actions, self.q01, self.q99, self.mask)


def numeric_windows(fields: Mapping[str, np.ndarray], standardization: oxe.Standardization, normalizer: Normalizer,
                    num_frames: int, chunk_length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One trajectory's numeric side: standardise, normalise, window -> (observation indices (T', M), their pad
    mask, action chunks (T', K, A), their pad mask)."""
    action, _ = standardization.transform(fields)
    if len(action) == 0:
        return (np.zeros((0, num_frames), np.int32), np.zeros((0, num_frames), bool),
                np.zeros((0, chunk_length, action.shape[-1]), np.float32), np.zeros((0, chunk_length), bool))
    normalised = normalizer(action)
    no_motion = normalizer(np.zeros(action.shape[-1], np.float32))
    relative = ~np.asarray(standardization.absolute_action_mask, bool)
    chunks, action_real = action_chunks(normalised, chunk_length, no_motion, relative)
    obs_index, obs_real, _, _ = window_indices(len(action), num_frames, chunk_length)
    return obs_index, obs_real, chunks, action_real


# ----------------------------------------------------------------------------------------------------
# Model batches


class PromptEncoder:
    """Instruction bytes -> prompt ids (with the cognition suffix), cached: an instruction repeats in every
    step of its episode."""

    def __init__(self, tokenizer: Any, prompt_format: str, length: int):
        from cronus_jax import text

        self.tokenizer, self.format, self.length = tokenizer, prompt_format, int(length)
        self.pad_id = tokenizer.pad_id
        self._ids: dict[bytes, list[int]] = {}
        self._text = text

    def ids(self, instruction: bytes) -> list[int]:
        if instruction not in self._ids:
            self._ids[instruction] = self._text.prompt_ids(instruction.decode("utf-8"), self.tokenizer, self.format)
        return self._ids[instruction]

    def __call__(self, instructions: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
        return self._text.pad_batch([self.ids(i) for i in instructions], self.pad_id, self.length)


def post_train_batch(raw: Mapping[str, Any], prompts: PromptEncoder) -> Any:
    from cronus_jax.model.cronus import PostTrainBatch

    ids, mask = prompts(raw["instruction"])
    return PostTrainBatch(raw["images"]["primary"], ids, mask, raw["actions"])


def pretrain_batch(raw: Mapping[str, Any], prompts: PromptEncoder, action_tokenizer: Any) -> Any:
    """Stage 1: the current frame, and the prompt without its final (EOS) token followed by the current step's
    action tokens, which are the targets (as cronus_jax.data.synthetic builds it)."""
    from cronus_jax.model.cronus import PretrainBatch, append_actions

    ids, mask = prompts(raw["instruction"])
    rows = np.arange(len(ids))
    last = mask.sum(axis=1) - 1
    ids[rows, last] = prompts.pad_id
    mask[rows, last] = False
    ids, mask, target = append_actions(ids, mask, raw["actions"][:, 0], action_tokenizer, prompts.pad_id)
    return PretrainBatch(raw["images"]["primary"][:, -1], np.asarray(ids), np.asarray(mask), np.asarray(target))


def model_batch(raw: Mapping[str, Any], stage: str, prompts: PromptEncoder, action_tokenizer: Any = None) -> Any:
    """A raw batch (the pipeline's layout) -> the stage's model batch: PretrainBatch at stage 1, else PostTrainBatch."""
    if stage == "pretrain":
        return pretrain_batch(raw, prompts, action_tokenizer)
    return post_train_batch(raw, prompts)


PROMPT_FORMAT_OF_FAMILY = {"llama": "llama2", "qwen2": "qwen2"}


def prompt_encoder(tokenizer: str, prompt_format: str, model_config: Any, length: int
                   ) -> tuple[PromptEncoder, dict[str, Any], str]:
    """`data.tokenizer` ("bytes" or a tokenizer file) and `data.prompt_format` ("" = the natural one) -> the
    encoder, the tokenizer spec for the checkpoint's assets, and the format's name."""
    from cronus_jax import text

    if tokenizer == "bytes":
        tok, tok_spec, fmt = text.ByteTokenizer(), {"kind": "bytes"}, prompt_format or "bytes"
    else:
        tok, tok_spec = text.load_tokenizer(tokenizer), {"kind": "file", "path": str(Path(tokenizer).absolute())}
        fmt = prompt_format or PROMPT_FORMAT_OF_FAMILY.get(model_config.llm.family, "")
    text.prompt_format(fmt)  # an unknown name is reported here, before anything is read
    return PromptEncoder(tok, fmt, length), tok_spec, fmt
