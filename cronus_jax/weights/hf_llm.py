"""HF transformers Llama / Qwen2 checkpoints <-> `CausalLM` parameters.

Pure numpy, no torch: `state` is a flat mapping from HF state-dict keys to arrays (what safetensors'
`numpy` loader returns). HF `nn.Linear` stores weights as (out, in); flax `nn.Dense` kernels are
(in, out), so every projection is transposed. Our tree is flat per layer
(`layers_{i}/{q,k,v,o,gate,up,down}_proj`, `layers_{i}/{input,post_attention}_layernorm`) and holds
`lm_head` only when the embeddings are untied.
"""

from __future__ import annotations

import re
from typing import Any, Mapping

import numpy as np

from cronus_jax.model.config import LLMConfig
from cronus_jax.weights.layout import LINEAR, MisShaped, Rule, Unexpected, linear_rules, state_to_tree, tree_to_state

FAMILIES = ("llama", "qwen2")
_ATTN = ("q_proj", "k_proj", "v_proj", "o_proj")
_MLP = ("gate_proj", "up_proj", "down_proj")
_NORMS = ("input_layernorm", "post_attention_layernorm")
_INV_FREQ = re.compile(r"(layers\.\d+\.self_attn\.)?rotary_emb\.inv_freq")


def llm_config_from_hf(hf_config: Mapping[str, Any]) -> dict[str, Any]:
    """An HF `config.json` dict (model_type 'llama' or 'qwen2') -> `LLMConfig` keyword arguments."""
    c = dict(hf_config)
    family = c.get("model_type")
    if family not in FAMILIES:
        raise ValueError(f"hf_config['model_type']={family!r} is not supported; expected one of {FAMILIES}.")
    for key in ("vocab_size", "hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size"):
        if c.get(key) is None:
            raise ValueError(f"hf_config lacks {key!r}; expected a positive integer.")
    if c.get("rope_scaling") is not None:
        raise ValueError(f"hf_config['rope_scaling']={c['rope_scaling']!r} is not supported; expected None "
                         "(CausalLM implements plain RoPE only).")
    rope_params = c.get("rope_parameters") or {}  # transformers >= 5 keeps theta and scaling here
    rope_type = rope_params.get("rope_type", rope_params.get("type", "default"))
    if rope_type != "default":
        raise ValueError(f"hf_config['rope_parameters']['rope_type']={rope_type!r} is not supported; expected "
                         "'default' (CausalLM implements plain RoPE only).")
    theta = c.get("rope_theta")
    if theta is not None and "rope_theta" in rope_params and float(rope_params["rope_theta"]) != float(theta):
        raise ValueError(f"hf_config['rope_theta']={theta} disagrees with "
                         f"hf_config['rope_parameters']['rope_theta']={rope_params['rope_theta']}; expected one value.")
    if theta is None:
        theta = rope_params.get("rope_theta", 10_000.0)

    width, heads = int(c["hidden_size"]), int(c["num_attention_heads"])
    head_dim = c.get("head_dim")
    if head_dim is not None and (width % heads or int(head_dim) != width // heads):
        raise ValueError(f"hf_config['head_dim']={head_dim} is not supported; expected hidden_size / "
                         f"num_attention_heads = {width}/{heads}.")
    act = c.get("hidden_act", "silu")
    if act != "silu":
        raise ValueError(f"hf_config['hidden_act']={act!r} is not supported; expected 'silu' (SwiGLU).")
    if c.get("mlp_bias", False):
        raise ValueError("hf_config['mlp_bias']=True is not supported; expected false (CausalLM's MLP has no bias).")
    if family == "qwen2":
        if c.get("use_sliding_window", False):
            raise ValueError("hf_config['use_sliding_window']=True is not supported; expected false "
                             "(CausalLM attends over the full sequence).")
        qkv_bias = True
    else:
        # HF Llama's attention_bias also adds a bias to o_proj, which CausalLM does not have.
        if c.get("attention_bias", False):
            raise ValueError("hf_config['attention_bias']=True is not supported for llama; expected false "
                             "(it also biases o_proj, which CausalLM lacks).")
        qkv_bias = False
    kv_heads = c.get("num_key_value_heads")
    return dict(
        vocab_size=int(c["vocab_size"]),
        width=width,
        depth=int(c["num_hidden_layers"]),
        heads=heads,
        kv_heads=heads if kv_heads is None else int(kv_heads),
        mlp_dim=int(c["intermediate_size"]),
        rope_theta=float(theta),
        norm_eps=float(c.get("rms_norm_eps", 1e-6)),
        qkv_bias=qkv_bias,
        tie_embeddings=bool(c.get("tie_word_embeddings", False)),
        family=family,
    )


def _rules(config: LLMConfig, prefix: str, lm_head_key: str) -> list[Rule]:
    """Every tensor of an HF checkpoint for `config`."""
    c = config
    d, q, kv = c.width, c.heads * c.head_dim, c.kv_heads * c.head_dim
    out_in = {"q_proj": (q, d), "k_proj": (kv, d), "v_proj": (kv, d), "o_proj": (d, q),
              "gate_proj": (c.mlp_dim, d), "up_proj": (c.mlp_dim, d), "down_proj": (d, c.mlp_dim)}
    rules = [Rule(f"{prefix}embed_tokens.weight", ("embed_tokens", "embedding"), (c.vocab_size, d))]
    for i in range(c.depth):
        hf, ours = f"{prefix}layers.{i}.", f"layers_{i}"
        for norm in _NORMS:
            rules.append(Rule(f"{hf}{norm}.weight", (ours, norm, "weight"), (d,)))
        for name in _ATTN + _MLP:
            module = "self_attn" if name in _ATTN else "mlp"
            bias = c.qkv_bias and name in ("q_proj", "k_proj", "v_proj")
            rules += linear_rules(f"{hf}{module}.{name}", (ours, name), *out_in[name], bias=bias)
    rules.append(Rule(f"{prefix}norm.weight", ("norm", "weight"), (d,)))
    if not c.tie_embeddings:
        rules.append(Rule(lm_head_key, ("lm_head", "kernel"), (c.vocab_size, d), LINEAR))
    return rules


def _check_inv_freq(key: str, value: np.ndarray, config: LLMConfig) -> MisShaped | None:
    """Old checkpoints store RoPE's inverse frequencies; they carry no weights but must match our theta."""
    hd = config.head_dim
    want = 1.0 / (config.rope_theta ** (np.arange(0, hd, 2, dtype=np.float64) / hd))
    got = np.asarray(value, dtype=np.float64)
    if got.shape != want.shape:
        return MisShaped(key, got.shape, want.shape)
    if not np.allclose(got, want, rtol=1e-2, atol=0.0):
        return MisShaped(key, got.shape, want.shape,
                         f"inverse frequencies do not match rope_theta={config.rope_theta}")
    return None


def llm_params_from_hf(state: Mapping[str, Any], config: LLMConfig, prefix: str = "model.",
                       lm_head_key: str = "lm_head.weight") -> dict[str, Any]:
    """A flat HF state dict (only the LLM's keys) -> the exact `CausalLM` parameter tree.

    An untied config fed a tied checkpoint (no `lm_head.weight`) gets the embedding, transposed, as
    its lm_head. A tied config accepts an `lm_head.weight` only if it equals the embedding. Every
    missing key, unexpected key and shape mismatch is collected and raised as one ValueError.
    """
    config.validate("llm")
    embed_key = f"{prefix}embed_tokens.weight"
    has_head, has_embed = lm_head_key in state, embed_key in state
    # A tied checkpoint read into an untied CausalLM: the lm_head rule reads the embedding.
    head_key = embed_key if has_embed and not has_head and not config.tie_embeddings else lm_head_key
    # A tied CausalLM takes the checkpoint's own lm_head only as a copy of the embedding (checked below).
    redundant_head = config.tie_embeddings and has_head and has_embed
    # Old checkpoints' RoPE buffers hold no weights, only what rope_theta gives (checked below).
    buffers = [key for key in state if key.startswith(prefix) and _INV_FREQ.fullmatch(key[len(prefix):])]
    aside = set(buffers) | ({lm_head_key} if redundant_head else set())
    params, report = state_to_tree({k: v for k, v in state.items() if k not in aside},
                                   _rules(config, prefix, head_key))
    report.mis_shaped += [problem for key in buffers if (problem := _check_inv_freq(key, state[key], config))]
    if redundant_head and not np.array_equal(np.asarray(state[lm_head_key]), np.asarray(state[embed_key])):
        report.unexpected.append(Unexpected(lm_head_key, np.shape(state[lm_head_key]),
                                            f"the config ties embeddings but it differs from {embed_key}"))
    report.raise_if_any(f"The HF checkpoint does not match the {config.family} LLMConfig")
    return params


def llm_params_to_hf(params: Mapping[str, Any], config: LLMConfig, prefix: str = "model.",
                     lm_head_key: str = "lm_head.weight") -> dict[str, np.ndarray]:
    """The inverse of `llm_params_from_hf`: a `CausalLM` tree -> a flat HF state dict (numpy). Missing,
    mis-shaped and unexpected parameters are collected and raised as one ValueError."""
    state, report = tree_to_state(params, _rules(config, prefix, lm_head_key))
    report.raise_if_any(f"The CausalLM parameters do not match the {config.family} LLMConfig")
    return state
