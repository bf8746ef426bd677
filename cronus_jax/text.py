"""Tokenizers and prompts.

The embedded default uses a byte-level tokenizer that needs no files. Published checkpoints use their own
tokenizer: an HF `tokenizer.json` (Llama-2 fast, Qwen2.5) or Llama-2's sentencepiece `tokenizer.model`.
All three share one interface (`encode(text, add_bos)`, `decode`, `token_to_id`, `id_to_token`,
`vocab_size`, `bos_id`/`eos_id`/`pad_id`); `load_tokenizer` picks one by file.

A `PromptFormat` turns an instruction into the full id list the backbone sees, the way the CronusVLA
release builds it (Prismatic prompt builders): the message
`What action should the robot take to {instruction.lower()}?`, wrapped by the LLM's format, tokenized, then
the cognition suffix appended, whose last position's hidden state is the learnable feature. The model
inserts the image patch tokens right after the first id, so every format's ids start with BOS (Llama-2,
bytes) or `<|im_start|>` (Qwen2.5).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np
import sentencepiece
import tokenizers

from cronus_jax.model.config import ConfigError


class TokenizerError(ConfigError):
    """A tokenizer file or prompt format does not fit what was asked for; the message says what was expected."""


class Tokenizer(Protocol):
    bos_id: int | None
    eos_id: int
    pad_id: int
    vocab_size: int

    def encode(self, text: str, add_bos: bool = False) -> list[int]: ...

    def decode(self, ids: Sequence[int]) -> str: ...

    def token_to_id(self, token: str) -> int | None: ...

    def id_to_token(self, token_id: int) -> str | None: ...


class ByteTokenizer:
    """UTF-8 bytes as ids 0..255 (named `<0xNN>`), then BOS, EOS and PAD (`<bos>`, `<eos>`, `<pad>`)."""

    bos_id = 256
    eos_id = 257
    pad_id = 258
    vocab_size = 259
    _NAMES = tuple(f"<0x{i:02X}>" for i in range(256)) + ("<bos>", "<eos>", "<pad>")
    _IDS = {name: i for i, name in enumerate(_NAMES)}

    def encode(self, text: str, add_bos: bool = False) -> list[int]:
        ids = list(text.encode("utf-8"))
        return [self.bos_id] + ids if add_bos else ids

    def decode(self, ids: Sequence[int]) -> str:
        return bytes(i for i in ids if i < 256).decode("utf-8", errors="replace")

    def token_to_id(self, token: str) -> int | None:
        return self._IDS.get(token)

    def id_to_token(self, token_id: int) -> str | None:
        return self._NAMES[token_id] if 0 <= token_id < self.vocab_size else None

    @property
    def cognition_suffix(self) -> list[int]:
        """The tokens appended after the prompt whose final hidden state is the learnable feature."""
        return [self.eos_id]


def _tokenizer_file(path: str | os.PathLike, file_name: str, kind: str) -> Path:
    """`path` itself if it is a file, else `path/file_name`; a clear error when neither exists."""
    p = Path(path)
    file = p / file_name if p.is_dir() else p
    if not file.is_file():
        raise TokenizerError(f"{kind} tokenizer file {file} does not exist; "
                             f"expected {file_name} or a directory holding it.")
    return file


# Used only when no tokenizer_config.json / special_tokens_map.json beside tokenizer.json names the roles.
_WELL_KNOWN = {
    "bos_token": ("<s>", "<|begin_of_text|>", "<bos>"),
    "eos_token": ("</s>", "<|endoftext|>", "<|end_of_text|>", "<eos>"),
    "pad_token": ("<pad>", "<|pad|>", "[PAD]"),
}


def _special_token_names(folder: Path) -> dict[str, str | None]:
    """BOS/EOS/PAD names from the HF config files in `folder` (tokenizer_config.json over special_tokens_map.json)."""
    names: dict[str, str | None] = {}
    for file_name in ("special_tokens_map.json", "tokenizer_config.json"):
        file = folder / file_name
        if not file.is_file():
            continue
        try:
            data = json.loads(file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise TokenizerError(f"{file} is not readable JSON ({e}).") from e
        for role in _WELL_KNOWN:
            if role in data:
                value = data[role]
                names[role] = value.get("content") if isinstance(value, dict) else value
    return names


class HFTokenizer:
    """A `tokenizers` tokenizer.json (HF fast tokenizer); `path` is the file or a directory holding it.

    BOS/EOS/PAD come from tokenizer_config.json (or special_tokens_map.json) beside the file when present,
    else from well-known token names; PAD falls back to EOS. `encode` never runs the file's post-processor:
    BOS is prepended only when asked, so Llama-2 (`add_special_tokens=True` adds only BOS) and Qwen2.5 (adds
    nothing) both come out as their releases tokenize them. Special tokens written in the text (e.g.
    `<|im_start|>`) are matched as single tokens, as transformers does.
    """

    def __init__(self, path: str | os.PathLike):
        file = _tokenizer_file(path, "tokenizer.json", "HF")
        try:
            self._tok = tokenizers.Tokenizer.from_file(str(file))
        except Exception as e:  # the Rust side raises plain Exception on a malformed file
            raise TokenizerError(f"{file} is not a valid tokenizers JSON file ({e}).") from e
        self.path = file
        self.vocab_size = self._tok.get_vocab_size(with_added_tokens=True)
        names = _special_token_names(file.parent)
        for role, candidates in _WELL_KNOWN.items():
            if role not in names:
                names[role] = next((c for c in candidates if self._tok.token_to_id(c) is not None), None)
        ids = {}
        for role, name in names.items():
            ids[role] = None if name is None else self._tok.token_to_id(name)
            if name is not None and ids[role] is None:
                raise TokenizerError(f"{file}: the {role} {name!r} named by its config is not in the vocabulary.")
        if ids["eos_token"] is None:
            raise TokenizerError(f"{file}: cannot tell which token is EOS; "
                                 "add a tokenizer_config.json naming eos_token.")
        self.bos_id: int | None = ids["bos_token"]
        self.eos_id: int = ids["eos_token"]
        self.pad_id: int = ids["eos_token"] if ids["pad_token"] is None else ids["pad_token"]

    def encode(self, text: str, add_bos: bool = False) -> list[int]:
        ids = self._tok.encode(text, add_special_tokens=False).ids
        return _with_bos(ids, self.bos_id, add_bos, self.path)

    def decode(self, ids: Sequence[int]) -> str:
        """The text of `ids`, special tokens included (transformers' default)."""
        return self._tok.decode(list(ids), skip_special_tokens=False)

    def token_to_id(self, token: str) -> int | None:
        return self._tok.token_to_id(token)

    def id_to_token(self, token_id: int) -> str | None:
        return self._tok.id_to_token(token_id) if 0 <= token_id < self.vocab_size else None


class SentencePieceTokenizer:
    """A sentencepiece model (Llama-2's tokenizer.model); `path` is the file or a directory holding it.

    BOS/EOS/PAD are the model's own ids; PAD falls back to EOS when the model has none (Llama-2).
    """

    def __init__(self, path: str | os.PathLike):
        file = _tokenizer_file(path, "tokenizer.model", "sentencepiece")
        try:
            self._sp = sentencepiece.SentencePieceProcessor(model_file=str(file))
        except (OSError, RuntimeError) as e:
            raise TokenizerError(f"{file} is not a valid sentencepiece model ({e}).") from e
        self.path = file
        self.vocab_size = self._sp.get_piece_size()
        if self._sp.eos_id() < 0:
            raise TokenizerError(f"{file}: the sentencepiece model has no EOS piece; train it with eos_id >= 0.")
        self.bos_id: int | None = self._sp.bos_id() if self._sp.bos_id() >= 0 else None
        self.eos_id: int = self._sp.eos_id()
        self.pad_id: int = self._sp.pad_id() if self._sp.pad_id() >= 0 else self.eos_id

    def encode(self, text: str, add_bos: bool = False) -> list[int]:
        return _with_bos(self._sp.encode(text, out_type=int), self.bos_id, add_bos, self.path)

    def decode(self, ids: Sequence[int]) -> str:
        return self._sp.decode(list(ids))

    def token_to_id(self, token: str) -> int | None:
        token_id = self._sp.piece_to_id(token)  # unknown pieces map to the unk id
        return token_id if self._sp.id_to_piece(token_id) == token else None

    def id_to_token(self, token_id: int) -> str | None:
        return self._sp.id_to_piece(token_id) if 0 <= token_id < self.vocab_size else None


def _with_bos(ids: list[int], bos_id: int | None, add_bos: bool, path: Path) -> list[int]:
    if not add_bos:
        return list(ids)
    if bos_id is None:
        raise TokenizerError(f"{path} has no BOS token, so a prompt format that prepends BOS cannot use it.")
    return [bos_id] + list(ids)


def load_tokenizer(path: str | os.PathLike) -> Tokenizer:
    """'bytes' -> ByteTokenizer; tokenizer.json (or a directory with one) -> HFTokenizer; a .model file (or a
    directory with tokenizer.model) -> SentencePieceTokenizer. A directory with both uses tokenizer.json."""
    if str(path) == "bytes":
        return ByteTokenizer()
    expected = "a tokenizer.json file, a sentencepiece .model file, a directory holding one of them, or 'bytes'"
    p = Path(path)
    if p.is_dir():
        if (p / "tokenizer.json").is_file():
            return HFTokenizer(p)
        if (p / "tokenizer.model").is_file():
            return SentencePieceTokenizer(p)
        raise TokenizerError(f"tokenizer directory {p} holds neither tokenizer.json nor tokenizer.model; "
                             f"expected {expected}.")
    if p.is_file():
        if p.suffix == ".json":
            return HFTokenizer(p)
        if p.suffix == ".model":
            return SentencePieceTokenizer(p)
        raise TokenizerError(f"unknown tokenizer kind for {p}; expected {expected}.")
    raise TokenizerError(f"tokenizer path {p} does not exist; expected {expected}.")


def instruction_prompt(instruction: str) -> str:
    return f"What action should the robot take to {instruction.lower()}?"


@dataclasses.dataclass(frozen=True)
class PromptFormat:
    """How one LLM's release wraps the message and what it appends after it.

    template: the text around the message; `{message}` marks where it goes.
    rstrip: drop trailing whitespace of the wrapped text before tokenizing (Prismatic's PurePromptBuilder
        returns `prompt.rstrip()`, so Llama-2 tokenizes `...Out:` and the space comes back as suffix 29871).
    first_token: None to prepend the tokenizer's BOS; else the token the text starts with, checked to come
        out as the first id (the model inserts the image patches after it).
    suffix: (token, id) pairs appended verbatim after the prompt ids (the release appends literal ids); each
        id is checked to be that token in the tokenizer, so a mismatched tokenizer fails instead of drifting.
    """

    name: str
    template: str
    rstrip: bool
    first_token: str | None
    suffix: tuple[tuple[str, int], ...]


QWEN_SYSTEM = "You are Qwen, created by Alibaba Cloud. You are a helpful assistant."

PROMPT_FORMATS = {
    "bytes": PromptFormat("bytes", "{message}", rstrip=False, first_token=None,
                          suffix=(("<eos>", ByteTokenizer.eos_id),)),
    "llama2": PromptFormat("llama2", "In: {message}\nOut: ", rstrip=True, first_token=None,
                           suffix=(("\u2581", 29871), ("</s>", 2))),
    "qwen2": PromptFormat("qwen2",
                          f"<|im_start|>system\n{QWEN_SYSTEM}<|im_end|>\n<|im_start|>user\n{{message}}<|im_end|>\n"
                          "<|im_start|>assistant\n",
                          rstrip=False, first_token="<|im_start|>", suffix=(("\u0120", 220), ("<|im_end|>", 151645))),
}


def prompt_format(name: str) -> PromptFormat:
    if name not in PROMPT_FORMATS:
        raise TokenizerError(f"unknown prompt format {name!r}; expected one of {sorted(PROMPT_FORMATS)}.")
    return PROMPT_FORMATS[name]


def prompt_text(instruction: str, format: PromptFormat | str) -> str:
    """The exact text that gets tokenized for `instruction` (before BOS and the suffix)."""
    fmt = prompt_format(format) if isinstance(format, str) else format
    text = fmt.template.format(message=instruction_prompt(instruction))
    return text.rstrip() if fmt.rstrip else text


def prompt_ids(instruction: str, tokenizer: Tokenizer, format: PromptFormat | str) -> list[int]:
    """The full id list for one instruction: [BOS] + tokenized prompt text + cognition suffix."""
    fmt = prompt_format(format) if isinstance(format, str) else format
    for token, token_id in fmt.suffix:
        found = tokenizer.id_to_token(token_id)
        if found != token:
            has = f"{found!r} there" if found is not None else f"no id {token_id} (vocab_size {tokenizer.vocab_size})"
            raise TokenizerError(f"prompt format {fmt.name!r} appends id {token_id} ({token!r}), "
                                 f"but this tokenizer has {has}; use the tokenizer the format belongs to.")
    ids = tokenizer.encode(prompt_text(instruction, fmt), add_bos=fmt.first_token is None)
    if fmt.first_token is not None:
        first_id = tokenizer.token_to_id(fmt.first_token)
        if first_id is None or not ids or ids[0] != first_id:
            raise TokenizerError(f"prompt format {fmt.name!r} must start with the single token {fmt.first_token!r}, "
                                 "which this tokenizer does not have as one token.")
    return ids + [token_id for _, token_id in fmt.suffix]


def encode_prompt(instruction: str, tokenizer: ByteTokenizer) -> list[int]:
    """BOS + the prompt + the cognition suffix, for the byte-level tokenizer (the 'bytes' format)."""
    return prompt_ids(instruction, tokenizer, "bytes")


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
