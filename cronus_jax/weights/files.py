"""Reading checkpoint files into flat {key: numpy array} dicts: safetensors (single or sharded HF
directories) without torch; PyTorch pickles only when one is given, importing torch then."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

SAFETENSORS_SUFFIXES = (".safetensors",)
TORCH_SUFFIXES = (".pt", ".pth", ".bin")

HF_INDEX = "model.safetensors.index.json"
HF_SINGLE = "model.safetensors"


def read_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """A `.safetensors` or PyTorch (`.pt`/`.pth`/`.bin`) state-dict file -> {key: numpy array}.

    A PyTorch file may wrap its state dict under 'state_dict' or 'model' (training checkpoints).
    bfloat16 tensors come back as float32 (exact); other dtypes are kept.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    expected = f"a state-dict file ending in one of {SAFETENSORS_SUFFIXES + TORCH_SUFFIXES}"
    if suffix not in SAFETENSORS_SUFFIXES + TORCH_SUFFIXES:
        raise ValueError(f"{path} has an unknown suffix {path.suffix!r}; expected {expected}.")
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; expected {expected}.")
    state = read_safetensors(path) if suffix in SAFETENSORS_SUFFIXES else _read_torch(path)
    return {k: v.astype(np.float32) if _is_bfloat16(v) else v for k, v in state.items()}


def _is_bfloat16(value: np.ndarray) -> bool:
    return value.dtype.name == "bfloat16"


def read_safetensors(path: str | Path) -> dict[str, np.ndarray]:
    import ml_dtypes  # noqa: F401  (registers numpy's 'bfloat16' dtype, which safetensors needs for BF16)
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; expected a .safetensors file.")
    try:
        return dict(load_file(str(path)))
    except (SafetensorError, OSError, ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{path} is not a readable safetensors file (truncated or corrupt?): {e}") from None


def load_torch(path: str | Path, what: str) -> Any:
    """torch.load of tensors only (memory-mapped), importing torch only now; one-line errors."""
    try:
        import torch
    except ImportError:
        raise ImportError(f"reading the PyTorch file {path} needs torch: pip install torch (the CPU build "
                          "is enough), or convert the file to .safetensors.") from None
    try:
        return torch.load(str(path), map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # torch raises RuntimeError / UnpicklingError / EOFError on damaged files
        raise ValueError(f"{path} is not a readable PyTorch {what} (truncated or corrupt?): {e}") from None


def _read_torch(path: Path) -> dict[str, np.ndarray]:
    import torch

    blob = load_torch(path, "state-dict file")
    for wrapper in ("model", "state_dict"):  # timm's own unwrapping order
        if isinstance(blob, Mapping) and isinstance(blob.get(wrapper), Mapping):
            blob = blob[wrapper]
    if not isinstance(blob, Mapping):
        raise ValueError(f"{path} holds a {type(blob).__name__}; expected a state dict {{key: tensor}} "
                         "(possibly under 'state_dict' or 'model').")
    not_tensors = [f"{k} ({type(v).__name__})" for k, v in blob.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        raise ValueError(f"{path} is not a flat state dict: {', '.join(not_tensors[:8])} "
                         f"{'...' if len(not_tensors) > 8 else ''}are not tensors; expected {{key: tensor}}.")
    out = {}
    for key, tensor in blob.items():
        tensor = tensor.detach().cpu()
        out[str(key)] = (tensor.float() if tensor.dtype == torch.bfloat16 else tensor).contiguous().numpy()
    return out


def read_json(path: Path, expected: str) -> Any:
    """A JSON file, or a one-line error naming it and what it should have been."""
    if not path.is_file():
        raise FileNotFoundError(f"{path.parent} has no {path.name}; expected {expected}.")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); expected {expected}.") from None


def read_hf_dir(directory: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """An HF model directory -> (config.json dict, merged state dict), single-file or sharded."""
    directory = Path(directory)
    config = read_json(directory / "config.json", "an HF model directory (config.json plus safetensors)")
    index_path = directory / HF_INDEX
    if index_path.is_file():
        try:
            weight_map = json.loads(index_path.read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError) as e:
            raise ValueError(f"{index_path} is not a valid safetensors index (needs 'weight_map'): {e}") from None
        state: dict[str, np.ndarray] = {}
        for shard in sorted(set(weight_map.values())):
            state.update(read_safetensors(directory / shard))
        missing = sorted(set(weight_map) - set(state))
        if missing:
            raise ValueError(f"{index_path} lists {len(missing)} tensors absent from its shards, e.g. {missing[:3]}.")
        return config, state
    if (directory / HF_SINGLE).is_file():
        return config, read_safetensors(directory / HF_SINGLE)
    raise FileNotFoundError(f"{directory} has neither {HF_SINGLE} nor {HF_INDEX}; expected HF safetensors weights.")
