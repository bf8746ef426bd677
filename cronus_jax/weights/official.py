"""The official CronusVLA PyTorch checkpoint (`.pt`) <-> our parameter tree, both directions.

The release saves `{"model": {part: state_dict}}` with parts `vision_backbone` (`dino_featurizer.*` and
`siglip_featurizer.*`, timm layout), `projector` (`projector.{0,2,4}.*`), `llm_backbone` (`llm.model.*`,
`llm.lm_head.weight`, HF layout), `action_model` (the DiT under `net.*`) and optionally `ema_diffusion`
(the same under EMA). Part names may carry a `vlm.` prefix. The model config is inferred from shapes; the
few numbers shapes cannot tell (attention heads, RoPE theta, norm eps) come from the LLM family's
published defaults and can be overridden.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cronus_jax.model.config import DIT_SIZES, CronusConfig
from cronus_jax.weights import files, timm_vit
from cronus_jax.weights.hf_llm import llm_params_from_hf, llm_params_to_hf
from cronus_jax.weights.layout import Report, Rule, Unexpected, linear_rules, state_to_tree, tree_to_state

PARTS = ("vision_backbone", "projector", "llm_backbone", "action_model")
OPTIONAL_PARTS = ("ema_diffusion",)
FEATURIZERS = {"dino": ("dino_featurizer.", "dinov2"), "siglip": ("siglip_featurizer.", "siglip")}
PROJECTOR_KEYS = {  # our layer -> the release's nn.Sequential index
    "fused-gelu-mlp": {"fc1": "projector.0", "fc2": "projector.2", "fc3": "projector.4"},
    "gelu-mlp": {"fc1": "projector.0", "fc2": "projector.2"},
    "linear": {"fc1": "projector"},
}
# Published defaults for what shapes cannot tell.
FAMILY_DEFAULTS = {
    "llama": dict(head_dim=128, rope_theta=10_000.0, norm_eps=1e-5, qkv_bias=False),
    "qwen2": dict(head_dim=64, rope_theta=1_000_000.0, norm_eps=1e-6, qkv_bias=True),
}
_LLM_PREFIX, _LM_HEAD = "llm.model.", "llm.lm_head.weight"

State = Mapping[str, np.ndarray]


# ----------------------------------------------------------------------------------------------------
# Reading the file


def read_checkpoint(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """`PATH.pt` -> {part: {key: numpy array}}, with any `vlm.` prefix on part names removed.

    bfloat16 tensors stay bfloat16 (as ml_dtypes arrays), so a 7B checkpoint fits in memory.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"official checkpoint {path} does not exist; expected a CronusVLA .pt file.")
    blob = files.load_torch(path, "checkpoint")
    model = blob.get("model") if isinstance(blob, Mapping) else None
    if not isinstance(model, Mapping):
        raise ValueError(f"{path} holds no 'model' dict; expected the release's {{'model': {{part: state_dict}}}}.")
    return {_part_name(part): {k: _to_numpy(v) for k, v in sd.items()} for part, sd in model.items()}


def _part_name(part: str) -> str:
    return part[len("vlm."):] if part.startswith("vlm.") else part


def _to_numpy(tensor: Any) -> np.ndarray:
    import torch

    tensor = tensor.detach().cpu()
    if tensor.dtype == torch.bfloat16:
        import ml_dtypes

        return tensor.view(torch.int16).numpy().view(ml_dtypes.bfloat16)
    return tensor.numpy()


# ----------------------------------------------------------------------------------------------------
# Config from shapes


def _count_layers(state: State, pattern: str) -> int:
    indices = {int(m.group(1)) for k in state if (m := re.match(pattern, k))}
    return max(indices) + 1 if indices else 0


def infer_config(parts: Mapping[str, State], overrides: Mapping[str, Any] | None = None) -> CronusConfig:
    """The CronusConfig a checkpoint's shapes imply. `overrides` (e.g. {"llm": {"heads": 4}}) win."""
    _require_parts(parts)
    overrides = dict(overrides or {})
    vision, llm, dit = parts["vision_backbone"], parts["llm_backbone"], parts["action_model"]

    model: dict[str, Any] = {}
    for name, (prefix, style) in FEATURIZERS.items():
        sub = {k[len(prefix):]: v for k, v in vision.items() if k.startswith(prefix)}
        if not sub:
            raise ValueError(f"vision_backbone has no '{prefix}*' keys; expected the DINOv2 + SigLIP featurizer.")
        heads = overrides.get(name, {}).get("heads", 16)
        model[name] = timm_vit.vit_config_from_timm(sub, style=style, heads=heads)

    embed = _get(llm, _LLM_PREFIX + "embed_tokens.weight", "llm_backbone")
    family = "qwen2" if _LLM_PREFIX + "layers.0.self_attn.q_proj.bias" in llm else "llama"
    defaults = FAMILY_DEFAULTS[family]
    width = int(embed.shape[1])
    head_dim = overrides.get("llm", {}).get("head_dim", defaults["head_dim"])
    heads = overrides.get("llm", {}).get("heads", width // head_dim)
    k_rows = int(_get(llm, _LLM_PREFIX + "layers.0.self_attn.k_proj.weight", "llm_backbone").shape[0])
    model["llm"] = dict(
        vocab_size=int(embed.shape[0]), width=width, depth=_count_layers(llm, r"llm\.model\.layers\.(\d+)\."),
        heads=heads, kv_heads=k_rows // (width // heads),
        mlp_dim=int(_get(llm, _LLM_PREFIX + "layers.0.mlp.gate_proj.weight", "llm_backbone").shape[0]),
        rope_theta=defaults["rope_theta"], norm_eps=defaults["norm_eps"], qkv_bias=defaults["qkv_bias"],
        tie_embeddings=_LM_HEAD not in llm, family=family)

    keys = set(parts["projector"])
    model["projector"] = ("fused-gelu-mlp" if "projector.4.weight" in keys else
                          "gelu-mlp" if "projector.2.weight" in keys else "linear")

    x_embed = _get(dit, "net.x_embedder.linear.weight", "action_model")
    uncondition = _get(dit, "net.z_embedder.uncondition", "action_model")
    dit_width = int(x_embed.shape[0])
    sizes = {w: (name, h) for name, (w, _, h) in DIT_SIZES.items()}
    size, dit_heads = sizes.get(dit_width, ("B", None))
    num_frames = int(uncondition.shape[0])
    condition_rows = int(_get(dit, "net.condition_positional_embedding", "action_model").shape[0])
    model["decoder"] = dict(
        size=size, width=dit_width, depth=_count_layers(dit, r"net\.blocks\.(\d+)\."), heads=dit_heads,
        action_dim=int(x_embed.shape[1]),
        chunk_length=int(_get(dit, "net.positional_embedding", "action_model").shape[0]) - 1,
        num_div_chunks=condition_rows - (num_frames - 1))
    model["num_past_frames"] = num_frames - 1
    if family == "llama" and model["llm"]["vocab_size"] > 32_000:
        model["action_vocab_end"] = 32_000  # Llama-2's tokenizer size; the embedding is padded past it

    for key, value in overrides.items():
        if isinstance(value, Mapping) and isinstance(model.get(key), Mapping):
            model[key] = {**model[key], **value}
        else:
            model[key] = value
    if model["decoder"]["heads"] is None:
        raise ValueError(f"the DiT is {dit_width} wide, not a DiT-S/B/L width; pass its heads "
                         "(--set decoder.heads=N, or overrides={'decoder': {'heads': N}}).")
    return CronusConfig.from_dict(model)


def _require_parts(parts: Mapping[str, State]) -> None:
    missing = [p for p in PARTS if p not in parts]
    unknown = [p for p in parts if p not in PARTS + OPTIONAL_PARTS]
    if missing or unknown:
        raise ValueError(f"the checkpoint's model dict has parts {sorted(parts)}; expected {list(PARTS)} "
                         f"(plus optionally {list(OPTIONAL_PARTS)}), missing {missing}, unknown {unknown}.")


def _get(state: State, key: str, part: str) -> np.ndarray:
    if key not in state:
        raise ValueError(f"{part} lacks {key!r}; this is not an official CronusVLA checkpoint layout.")
    return state[key]


# ----------------------------------------------------------------------------------------------------
# The decoder: `net.*` <-> modulator / dit / uncondition


def _decoder_rules(config: CronusConfig) -> list[Rule]:
    """Every tensor of the action model, at its path under params."""
    c, d = config.decoder, config.llm.width
    w, a, n = c.width, c.action_dim, config.num_div_chunks
    chunk = d // n
    hidden = int(w * c.mlp_ratio)
    rules = linear_rules("net.x_embedder.linear", ("dit", "action_embedder"), w, a)
    rules += linear_rules("net.t_embedder.mlp.0", ("dit", "timestep_embedder", "fc1"), w, 256)
    rules += linear_rules("net.t_embedder.mlp.2", ("dit", "timestep_embedder", "fc2"), w, w)
    rules += linear_rules("net.z_embedder.linear_0", ("modulator", "past_proj"), w, d)
    rules += linear_rules("net.z_embedder.extend_net.0", ("modulator", "div"), n * chunk, d)
    rules += linear_rules("net.z_embedder.linear", ("modulator", "chunk_proj"), w, chunk)
    rules.append(Rule("net.z_embedder.uncondition", ("uncondition",), (config.num_frames, d)))
    rules.append(Rule("net.positional_embedding", ("dit", "pos_embed"), (c.chunk_length + 1, w)))
    rules.append(Rule("net.condition_positional_embedding", ("modulator", "pos_embed"),
                      (config.num_condition_tokens, w)))
    for i in range(c.depth):
        b, ours = f"net.blocks.{i}", ("dit", f"blocks_{i}")
        rules += linear_rules(f"{b}.attn.qkv", ours + ("attn", "qkv"), 3 * w, w)
        rules += linear_rules(f"{b}.attn.proj", ours + ("attn", "proj"), w, w)
        rules += linear_rules(f"{b}.cross_attn.q", ours + ("cross_attn", "q"), w, w)
        rules += linear_rules(f"{b}.cross_attn.kv", ours + ("cross_attn", "kv"), 2 * w, w)
        rules += linear_rules(f"{b}.cross_attn.proj", ours + ("cross_attn", "proj"), w, w)
        rules += linear_rules(f"{b}.mlp.fc1", ours + ("mlp", "fc1"), hidden, w)
        rules += linear_rules(f"{b}.mlp.fc2", ours + ("mlp", "fc2"), w, hidden)
    rules += linear_rules("net.final_layer.linear", ("dit", "final"), a, w)
    return rules


def _projector_rules(config: CronusConfig) -> list[Rule]:
    v, d = config.vision_width, config.llm.width
    shapes = {"fused-gelu-mlp": {"fc1": (4 * v, v), "fc2": (d, 4 * v), "fc3": (d, d)},
              "gelu-mlp": {"fc1": (d, v), "fc2": (d, d)},
              "linear": {"fc1": (d, v)}}[config.projector]
    rules = []
    for ours, key in PROJECTOR_KEYS[config.projector].items():
        rules += linear_rules(key, (ours,), *shapes[ours])
    return rules


def _part_problems(part: str, report: Report) -> list[str]:
    """A part's report as entries of the whole checkpoint's error, each naming the part: "PART: missing KEY
    SHAPE", "PART: KEY has shape FOUND, expected EXPECTED", "PART: unexpected KEY SHAPE"."""
    return ([f"{part}: missing {m}" for m in report.missing]
            + [f"{part}: {p.name} has shape {p.found}, expected {p.expected}" for p in report.mis_shaped]
            + [f"{part}: unexpected {u}" for u in report.unexpected])


def _exported(tree: Mapping[str, Any], rules: list[Rule], what: str, allow_unused: tuple[str, ...] = ()
              ) -> dict[str, np.ndarray]:
    state, report = tree_to_state(tree, rules, allow_unused=allow_unused)
    report.raise_if_any(f"The {what} parameters do not match the CronusConfig")
    return state


# ----------------------------------------------------------------------------------------------------
# Whole model


def params_from_official(parts: Mapping[str, State], config: CronusConfig, *, use_ema: bool = False
                         ) -> dict[str, Any]:
    """{part: state_dict} -> `{"params": ...}` for `CronusVLA(config)`. Every missing, unexpected or
    mis-shaped key of every part is reported in one ValueError."""
    _require_parts(parts)
    problems: list[str] = []
    backbone: dict[str, Any] = {"vision": {}}
    vision = parts["vision_backbone"]
    for name, (prefix, _) in FEATURIZERS.items():
        sub = {k[len(prefix):]: v for k, v in vision.items() if k.startswith(prefix)}
        backbone["vision"][name] = _collect(problems, "vision_backbone",
                                            lambda: timm_vit.vit_params_from_timm(sub, getattr(config, name),
                                                                                  prefix=""), prefix)
    featurizers = tuple(prefix for prefix, _ in FEATURIZERS.values())
    strays = Report(unexpected=[Unexpected(k, np.shape(v)) for k, v in vision.items() if not k.startswith(featurizers)])
    problems += _part_problems("vision_backbone", strays)
    backbone["projector"], report = state_to_tree(parts["projector"], _projector_rules(config))
    problems += _part_problems("projector", report)
    backbone["llm"] = _collect(problems, "llm_backbone", lambda: llm_params_from_hf(
        parts["llm_backbone"], config.llm, prefix=_LLM_PREFIX, lm_head_key=_LM_HEAD), "")
    decoder_part = "action_model"
    if use_ema:
        if "ema_diffusion" not in parts:
            raise ValueError("use_ema=True but the checkpoint has no 'ema_diffusion' part.")
        decoder_part = "ema_diffusion"
    decoder, report = state_to_tree(parts[decoder_part], _decoder_rules(config))
    problems += _part_problems(decoder_part, report)
    if problems:
        raise ValueError(f"the checkpoint does not match the inferred config ({len(problems)} problems): "
                         + "; ".join(problems))
    return {"params": {"backbone": backbone, **decoder}}


def _collect(problems: list[str], part: str, fn, prefix: str):
    try:
        return fn()
    except ValueError as e:
        problems.append(f"{part} ({prefix or 'llm'}): {e}")
        return {}


def params_to_official(params: Mapping[str, Any], config: CronusConfig) -> dict[str, dict[str, np.ndarray]]:
    """The inverse of `params_from_official`: `{"params": ...}` -> {part: state_dict} in the release layout."""
    p = params["params"]
    vision = {}
    for name, (prefix, _) in FEATURIZERS.items():
        sub = timm_vit.vit_params_to_timm(p["backbone"]["vision"][name], getattr(config, name), prefix="")
        vision.update({prefix + k: v for k, v in sub.items()})
    return {
        "vision_backbone": vision,
        "projector": _exported(p["backbone"]["projector"], _projector_rules(config), "projector"),
        "llm_backbone": llm_params_to_hf(p["backbone"]["llm"], config.llm, prefix=_LLM_PREFIX,
                                         lm_head_key=_LM_HEAD),
        "action_model": _exported(p, _decoder_rules(config), "decoder", allow_unused=("backbone/",)),
    }
