"""Tokenizers and prompts.

The embedded default uses a byte-level tokenizer that needs no files; published checkpoints use their
own tokenizer (HF `tokenizer.json` / sentencepiece), which plugs in through the same `encode` interface.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np


class Tokenizer(Protocol):
    bos_id: int
    pad_id: int

    def encode(self, text: str) -> list[int]: ...


class ByteTokenizer:
    """UTF-8 bytes as ids 0..255, then BOS, EOS and PAD."""

    bos_id = 256
    eos_id = 257
    pad_id = 258
    vocab_size = 259

    def encode(self, text: str) -> list[int]:
        return list(text.encode("utf-8"))

    def decode(self, ids: Sequence[int]) -> str:
        return bytes(i for i in ids if i < 256).decode("utf-8", errors="replace")

    @property
    def cognition_suffix(self) -> list[int]:
        """The tokens appended after the prompt whose final hidden state is the learnable feature."""
        return [self.eos_id]


def instruction_prompt(instruction: str) -> str:
    return f"What action should the robot take to {instruction.lower()}?"


def encode_prompt(instruction: str, tokenizer: ByteTokenizer) -> list[int]:
    """BOS + the prompt + the cognition suffix, for the byte-level tokenizer."""
    return [tokenizer.bos_id] + tokenizer.encode(instruction_prompt(instruction)) + tokenizer.cognition_suffix


def pad_batch(sequences: Sequence[Sequence[int]], pad_id: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Right-pad id lists to `length` -> (ids int32 (N, length), mask bool (N, length))."""
    ids = np.full((len(sequences), length), pad_id, np.int32)
    mask = np.zeros((len(sequences), length), bool)
    for row, seq in enumerate(sequences):
        if len(seq) > length:
            raise ValueError(f"prompt {row} has {len(seq)} tokens, more than the maximum length {length}; "
                             "raise the max prompt length or shorten the instruction.")
        ids[row, :len(seq)] = seq
        mask[row, :len(seq)] = True
    return ids, mask
