"""CausalLM equals HF transformers' PyTorch Qwen2 and Llama, through the real checkpoint mapping.

Tiny float32 HF models are built with transformers itself and their weights randomised well away
from the init, so a transposed, swapped or dropped tensor cannot pass; the converted parameters must
then give the same final-norm hidden states and logits, with and without right padding.
"""

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cronus_jax.model.config import LLMConfig  # noqa: E402
from cronus_jax.model.cronus import inference_params  # noqa: E402
from cronus_jax.model.layers import Implementation
from cronus_jax.model.llm import CausalLM, fuse_projections  # noqa: E402
from cronus_jax.weights.hf_llm import llm_config_from_hf, llm_params_from_hf, llm_params_to_hf  # noqa: E402

ATOL = RTOL = 1e-4
BATCH, LENGTH, PADDED_LENGTH = 2, 12, 7  # row 1 is right-padded to LENGTH from PADDED_LENGTH real tokens

HF_CONFIGS = {
    "qwen2": lambda: transformers.Qwen2Config(
        hidden_size=64, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
        intermediate_size=128, vocab_size=300, rope_theta=1e6, rms_norm_eps=1e-6, tie_word_embeddings=True,
        attn_implementation="eager"),
    "llama": lambda: transformers.LlamaConfig(
        hidden_size=64, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=4,
        intermediate_size=128, vocab_size=300, rope_theta=1e4, rms_norm_eps=1e-5, tie_word_embeddings=False,
        attn_implementation="eager"),
}
HF_MODELS = {"qwen2": "Qwen2ForCausalLM", "llama": "LlamaForCausalLM"}


def _forward(model: CausalLM, ids, mask):
    hidden = model(model.embed(ids), mask)
    return hidden, model.logits(hidden)


class Case:
    """One family: the HF model, its checkpoint, our converted params and both sides' outputs."""

    def __init__(self, family: str):
        torch.manual_seed({"qwen2": 0, "llama": 1}[family])
        hf_config = HF_CONFIGS[family]()
        hf = getattr(transformers, HF_MODELS[family])(hf_config).eval()
        with torch.no_grad():
            for name, p in hf.named_parameters():  # shared (tied) tensors are visited once
                p.copy_((1.0 if name.endswith("norm.weight") else 0.0) + 0.2 * torch.randn_like(p))
        if hf_config.tie_word_embeddings:
            assert hf.lm_head.weight.data_ptr() == hf.model.embed_tokens.weight.data_ptr()
        self.hf_config = hf_config
        # What save_pretrained writes: a tied checkpoint carries no separate lm_head.weight.
        state = {k: v.detach().numpy().copy() for k, v in hf.state_dict().items()}
        if hf_config.tie_word_embeddings:
            state.pop("lm_head.weight")
        self.state = state
        self.config = LLMConfig(**llm_config_from_hf(hf_config.to_dict()))
        self.params = llm_params_from_hf(state, self.config)
        self.model = CausalLM(self.config)

        rng = np.random.default_rng(7)
        ids = rng.integers(0, self.config.vocab_size, size=(BATCH, LENGTH))
        mask = np.ones((BATCH, LENGTH), dtype=bool)
        mask[1, PADDED_LENGTH:] = False
        ids[1, PADDED_LENGTH:] = 0
        self.ids, self.mask = ids, mask

        with torch.no_grad():
            out = hf(input_ids=torch.from_numpy(ids), attention_mask=torch.from_numpy(mask.astype(np.int64)),
                     output_hidden_states=True)
            self.hf_hidden = out.hidden_states[-1].numpy()
            self.hf_logits = out.logits.numpy()
            # Row 1 on its own, unpadded: padding must leave its real positions unchanged on both sides.
            alone = hf(input_ids=torch.from_numpy(ids[1:, :PADDED_LENGTH]), output_hidden_states=True)
            self.hf_hidden_alone = alone.hidden_states[-1].numpy()
            self.hf_logits_alone = alone.logits.numpy()
            self.hf_base_hidden = hf.model(input_ids=torch.from_numpy(ids[:1])).last_hidden_state.numpy()

        apply = jax.jit(lambda params, ids, mask: self.model.apply(params, ids, mask, method=_forward))
        hidden, logits = apply({"params": self.params}, jnp.asarray(ids), jnp.asarray(mask))
        self.hidden, self.logits = np.asarray(hidden), np.asarray(logits)


_CASES: dict[str, Case] = {}


@pytest.fixture(scope="module", params=["qwen2", "llama"])
def case(request) -> Case:
    if request.param not in _CASES:
        _CASES[request.param] = Case(request.param)
    return _CASES[request.param]


def _report(name, ours, ref):
    err = float(np.max(np.abs(ours - ref)))
    print(f"{name}: max abs error {err:.3g} (reference scale {float(np.max(np.abs(ref))):.3g})")
    np.testing.assert_allclose(ours, ref, atol=ATOL, rtol=RTOL, err_msg=name)


def test_config_mapping(case):
    c = case.config
    h = case.hf_config
    assert (c.vocab_size, c.width, c.depth, c.heads, c.kv_heads, c.mlp_dim) == (
        h.vocab_size, h.hidden_size, h.num_hidden_layers, h.num_attention_heads, h.num_key_value_heads,
        h.intermediate_size)
    assert c.tie_embeddings == h.tie_word_embeddings
    assert c.qkv_bias == (c.family == "qwen2")
    assert c.rope_theta == {"qwen2": 1e6, "llama": 1e4}[c.family]
    assert c.norm_eps == h.rms_norm_eps


def test_param_tree_is_exactly_ours(case):
    expected = jax.eval_shape(
        lambda: case.model.init(jax.random.key(0), jnp.zeros((1, 3), jnp.int32), jnp.ones((1, 3), bool),
                                method=_forward))["params"]
    shapes = jax.tree_util.tree_map(lambda x: tuple(x.shape), case.params)
    assert shapes == jax.tree_util.tree_map(lambda x: tuple(x.shape), expected)
    assert ("lm_head" in case.params) == (not case.config.tie_embeddings)
    assert all(leaf.dtype == np.float32 for leaf in jax.tree_util.tree_leaves(case.params))


def test_hidden_states_match_hf(case):
    np.testing.assert_allclose(case.hf_hidden[:1], case.hf_base_hidden, atol=1e-6)  # hidden_states[-1] is post-norm
    _report(f"{case.config.family} hidden, full row", case.hidden[0], case.hf_hidden[0])
    n = PADDED_LENGTH
    _report(f"{case.config.family} hidden, padded row", case.hidden[1, :n], case.hf_hidden[1, :n])
    _report(f"{case.config.family} hidden, padded row vs alone", case.hidden[1, :n], case.hf_hidden_alone[0])


def test_logits_match_hf(case):
    _report(f"{case.config.family} logits, full row", case.logits[0], case.hf_logits[0])
    n = PADDED_LENGTH
    _report(f"{case.config.family} logits, padded row", case.logits[1, :n], case.hf_logits[1, :n])
    _report(f"{case.config.family} logits, padded row vs alone", case.logits[1, :n], case.hf_logits_alone[0])


def test_round_trip_is_exact(case):
    back = llm_params_to_hf(case.params, case.config)
    assert sorted(back) == sorted(case.state)
    for key, value in case.state.items():
        assert back[key].shape == value.shape and back[key].dtype == value.dtype, key
        np.testing.assert_array_equal(back[key], value, err_msg=key)


def test_fused_projections_match_hf(case):
    """Policy's inference layout: q/k/v and gate/up joined once at load, one matmul each, still HF's model."""
    fused_model = CausalLM(case.config, Implementation(inference_layout=True))
    fused = fuse_projections(case.params)
    expected = jax.eval_shape(
        lambda: fused_model.init(jax.random.key(0), jnp.zeros((1, 3), jnp.int32), jnp.ones((1, 3), bool),
                                 method=_forward))["params"]
    assert jax.tree_util.tree_map(lambda x: tuple(x.shape), fused) == jax.tree_util.tree_map(
        lambda x: tuple(x.shape), expected)
    assert ("bias" in fused["layers_0"]["qkv_proj"]) == case.config.qkv_bias
    hidden, logits = jax.jit(lambda params, ids, mask: fused_model.apply(params, ids, mask, method=_forward))(
        {"params": fused}, jnp.asarray(case.ids), jnp.asarray(case.mask))
    n = PADDED_LENGTH
    _report(f"{case.config.family} fused hidden, full row", np.asarray(hidden)[0], case.hf_hidden[0])
    _report(f"{case.config.family} fused logits, padded row", np.asarray(logits)[1, :n], case.hf_logits[1, :n])
    with pytest.raises(ValueError, match="layers_0 lack q_proj, k_proj, v_proj, gate_proj, up_proj"):
        fuse_projections(fused)
    with pytest.raises(ValueError, match="lack params/backbone/{vision/dino, llm}"):
        inference_params({"params": {"backbone": {"llm": case.params}}})


def test_tied_checkpoint_into_untied_config():
    case = _CASES.get("qwen2") or Case("qwen2")
    untied = dataclasses.replace(case.config, tie_embeddings=False)
    params = llm_params_from_hf(case.state, untied)
    np.testing.assert_array_equal(params["lm_head"]["kernel"], case.state["model.embed_tokens.weight"].T)
    # A tied config also accepts the redundant lm_head.weight a raw state_dict() carries, if it is equal.
    with_head = dict(case.state, **{"lm_head.weight": case.state["model.embed_tokens.weight"]})
    assert "lm_head" not in llm_params_from_hf(with_head, case.config)
    with_head["lm_head.weight"] = with_head["lm_head.weight"] + 1.0
    with pytest.raises(ValueError, match=r"lm_head\.weight"):
        llm_params_from_hf(with_head, case.config)


def _llama_state_and_config():
    case = _CASES.get("llama") or Case("llama")
    return dict(case.state), case.config


def test_missing_key_is_named():
    state, config = _llama_state_and_config()
    del state["model.layers.1.mlp.up_proj.weight"]
    with pytest.raises(ValueError, match=r"missing keys: model\.layers\.1\.mlp\.up_proj\.weight \(128, 64\)"):
        llm_params_from_hf(state, config)


def test_wrong_shape_is_named():
    state, config = _llama_state_and_config()
    state["model.layers.0.self_attn.q_proj.weight"] = np.zeros((64, 63), np.float32)
    with pytest.raises(ValueError, match=r"model\.layers\.0\.self_attn\.q_proj\.weight: shape \(64, 63\), "
                                         r"expected \(64, 64\)"):
        llm_params_from_hf(state, config)


def test_all_problems_in_one_error():
    state, config = _llama_state_and_config()
    del state["lm_head.weight"], state["model.norm.weight"]
    state["model.layers.0.self_attn.k_proj.weight"] = np.zeros((3, 64), np.float32)
    state["model.layers.0.self_attn.q_proj.bias"] = np.zeros((64,), np.float32)
    with pytest.raises(ValueError) as info:
        llm_params_from_hf(state, config)
    message = str(info.value)
    # lm_head falls back to the embedding, so it is not missing; the rest all appear, once.
    assert "lm_head" not in message
    for key in ("model.norm.weight", "model.layers.0.self_attn.k_proj.weight", "model.layers.0.self_attn.q_proj.bias"):
        assert message.count(key) == 1, (key, message)


def test_old_rotary_buffers_are_checked_not_skipped():
    state, config = _llama_state_and_config()
    hd = config.head_dim
    good = (1.0 / (config.rope_theta ** (np.arange(0, hd, 2) / hd))).astype(np.float32)
    state["model.layers.0.self_attn.rotary_emb.inv_freq"] = good
    llm_params_from_hf(state, config)
    state["model.layers.0.self_attn.rotary_emb.inv_freq"] = (
        1.0 / (1e6 ** (np.arange(0, hd, 2) / hd))).astype(np.float32)
    with pytest.raises(ValueError, match=r"rotary_emb\.inv_freq: inverse frequencies do not match"):
        llm_params_from_hf(state, config)


def _qwen_dict(**changes):
    d = HF_CONFIGS["qwen2"]().to_dict()
    d.update(changes)
    return d


@pytest.mark.parametrize("changes, pattern", [
    (dict(model_type="mistral"), r"model_type.*'mistral'.*expected one of"),
    (dict(rope_scaling={"type": "linear", "factor": 2.0}), r"rope_scaling.*expected None"),
    (dict(rope_parameters={"rope_type": "yarn", "rope_theta": 1e6, "factor": 4.0}), r"rope_type.*'yarn'"),
    (dict(head_dim=32), r"head_dim.*=32.*expected hidden_size / num_attention_heads = 64/4"),
    (dict(use_sliding_window=True), r"use_sliding_window"),
])
def test_config_rejections(changes, pattern):
    with pytest.raises(ValueError, match=pattern):
        llm_config_from_hf(_qwen_dict(**changes))


def test_config_from_v4_style_json():
    """Published config.json files (transformers 4) keep rope_theta at the top level and rope_scaling: null."""
    d = {"model_type": "llama", "vocab_size": 32000, "hidden_size": 4096, "num_hidden_layers": 32,
         "num_attention_heads": 32, "num_key_value_heads": 32, "intermediate_size": 11008, "rope_theta": 10000.0,
         "rope_scaling": None, "rms_norm_eps": 1e-5, "tie_word_embeddings": False, "attention_bias": False}
    c = LLMConfig(**llm_config_from_hf(d))
    c.validate("llm")
    assert (c.head_dim, c.qkv_bias, c.tie_embeddings, c.family) == (128, False, False, "llama")
    d2 = dict(d)
    del d2["num_key_value_heads"], d2["rope_theta"]
    assert llm_config_from_hf(d2)["kv_heads"] == 32 and llm_config_from_hf(d2)["rope_theta"] == 10000.0
    with pytest.raises(ValueError, match=r"attention_bias"):
        llm_config_from_hf(dict(d, attention_bias=True))


def test_bf16_heads_multiply_in_bf16_as_hf_does(case):
    """In bf16 the tied head (Qwen2 here) multiplies by the embedding table cast to bf16, as the untied one (Llama)
    does by its kernel, and as HF's bf16 model does; the logits come back in float32."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from matmul_dtypes import matmul_flops

    model = CausalLM(case.config, Implementation(jnp.bfloat16))
    hidden = jnp.asarray(case.hidden, jnp.bfloat16)
    head = lambda h: model.apply({"params": case.params}, h, method=CausalLM.logits)  # noqa: E731
    _, by_shape, _ = matmul_flops(jax.make_jaxpr(head)(hidden).jaxpr)
    assert [dtypes for dtypes, *_ in by_shape] == [("bfloat16", "bfloat16")]  # the head's one matmul
    logits = np.asarray(head(hidden))
    assert logits.dtype == np.float32
    weight = case.state["model.embed_tokens.weight" if case.config.tie_embeddings else "lm_head.weight"]
    with torch.no_grad():
        ref = torch.nn.functional.linear(torch.from_numpy(np.asarray(hidden, np.float32)).bfloat16(),
                                         torch.from_numpy(weight).bfloat16()).float().numpy()
    np.testing.assert_allclose(logits, ref, rtol=2**-8, atol=2**-8 * float(np.abs(ref).max()))
