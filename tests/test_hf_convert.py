"""HF checkpoints on disk (single and sharded safetensors) through the convert command, then run."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from cronus_jax.model.config import LLMConfig  # noqa: E402
from cronus_jax.model.llm import CausalLM  # noqa: E402
from cronus_jax.weights import convert, files, store  # noqa: E402


@pytest.fixture(scope="module")
def saved_qwen(tmp_path_factory):
    torch.manual_seed(0)
    config = transformers.Qwen2Config(vocab_size=300, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                      num_attention_heads=4, num_key_value_heads=2, rope_theta=1e6,
                                      rms_norm_eps=1e-6, tie_word_embeddings=True, attn_implementation="eager")
    model = transformers.Qwen2ForCausalLM(config).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    single, sharded = tmp_path_factory.mktemp("single"), tmp_path_factory.mktemp("sharded")
    model.save_pretrained(single)
    model.save_pretrained(sharded, max_shard_size="40KB")  # forces model.safetensors.index.json
    assert (sharded / files.HF_INDEX).is_file() and not (single / files.HF_INDEX).is_file()
    return model, single, sharded


def _run_ours(meta, params, ids):
    config = LLMConfig(**meta["model"])
    module = CausalLM(config)
    variables = {"params": jax.tree_util.tree_map(jnp.asarray, params)}
    embeds = module.apply(variables, ids, method=CausalLM.embed)
    hidden = module.apply(variables, embeds, jnp.ones(ids.shape, bool))
    return hidden, module.apply(variables, hidden, method=CausalLM.logits)


@pytest.mark.parametrize("layout", ["single", "sharded"])
def test_converted_hf_model_reproduces_transformers(saved_qwen, layout, tmp_path, capsys):
    model, single, sharded = saved_qwen
    source = single if layout == "single" else sharded
    out = tmp_path / "llm"
    assert convert.main(["--from", f"hf:{source}", "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out.strip())["kind"] == "llm"
    meta, params = store.load_converted(out)
    assert meta["model"]["family"] == "qwen2" and meta["model"]["tie_embeddings"]
    ids = np.random.default_rng(0).integers(0, 300, size=(2, 9))
    with torch.no_grad():
        ref = model(torch.from_numpy(ids), output_hidden_states=True)
    hidden, logits = _run_ours(meta, params, jnp.asarray(ids))
    np.testing.assert_allclose(np.asarray(hidden), ref.hidden_states[-1].numpy(), atol=1e-4, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(logits), ref.logits.numpy(), atol=1e-4, rtol=1e-4)


def test_wrong_family_config_is_reported(saved_qwen, tmp_path, capsys):
    _, single, _ = saved_qwen
    bad = tmp_path / "gpt2"
    bad.mkdir()
    cfg = json.loads((single / "config.json").read_text())
    cfg["model_type"] = "gpt2"
    (bad / "config.json").write_text(json.dumps(cfg))
    (bad / "model.safetensors").write_bytes((single / "model.safetensors").read_bytes())
    assert convert.main(["--from", f"hf:{bad}", "--out", str(tmp_path / "o")]) == 2
    assert "model_type']='gpt2' is not supported; expected one of ('llama', 'qwen2')" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_truncated_safetensors_is_reported(saved_qwen, tmp_path, capsys):
    _, single, _ = saved_qwen
    bad = tmp_path / "cut"
    bad.mkdir()
    (bad / "config.json").write_text((single / "config.json").read_text())
    (bad / "model.safetensors").write_bytes((single / "model.safetensors").read_bytes()[:5000])
    assert convert.main(["--from", f"hf:{bad}", "--out", str(tmp_path / "o")]) == 2
    assert "model.safetensors is not a readable safetensors file (truncated or corrupt?)" in capsys.readouterr().err


def test_bad_source_and_missing_directory_are_reported(tmp_path, capsys):
    assert convert.main(["--from", "onnx:model.onnx", "--out", str(tmp_path / "o")]) == 2
    assert "expected official:PATH.pt, hf:DIR or timm:FILE" in capsys.readouterr().err
    assert convert.main(["--from", f"hf:{tmp_path / 'nowhere'}", "--out", str(tmp_path / "o")]) == 2
    assert "has no config.json; expected an HF model directory" in capsys.readouterr().err
