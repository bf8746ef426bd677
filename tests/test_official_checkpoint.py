"""The official CronusVLA `.pt` layout: import, export, the convert command, and decoder parity with a
PyTorch DiT written here from the CronusVLA paper (appendix "Model Details") and the official release
(https://github.com/InternRobotics/CronusVLA)."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
timm = pytest.importorskip("timm")
transformers = pytest.importorskip("transformers")
nn = torch.nn

from cronus_jax.model import cronus  # noqa: E402
from cronus_jax.model.config import CronusConfig  # noqa: E402
from cronus_jax.weights import convert, official, store  # noqa: E402

W, DEPTH, HEADS, A, K, M, N_DIV = 64, 2, 4, 7, 16, 4, 6  # decoder
D = 64  # LLM width
VISION = 32  # each encoder's width


# ---------------------------------------------------------------------------------------------------
# A PyTorch DiT with the release's parameter names, written from the paper's description


class TorchTimestep(nn.Module):
    def __init__(self):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(256, W), nn.SiLU(), nn.Linear(W, W))

    def forward(self, t):
        half = 128
        freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, dtype=torch.float32) / half)
        args = t.float()[:, None] * freqs[None]
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))


class TorchModulator(nn.Module):
    def __init__(self):
        super().__init__()
        self.linear_0 = nn.Linear(D, W)  # past features
        self.extend_net = nn.Sequential(nn.Linear(D, N_DIV * (D // N_DIV)), nn.GELU())  # DIV
        self.linear = nn.Linear(D // N_DIV, W)  # shared by the chunks
        self.uncondition = nn.Parameter(torch.randn(M, D) * 0.5)

    def forward(self, z, drop):
        z = torch.where(drop[:, None, None], self.uncondition.expand_as(z), z)
        past = self.linear_0(z[:, :-1])
        chunks = self.extend_net(z[:, -1]).view(z.shape[0], N_DIV, D // N_DIV)
        return torch.cat([past, self.linear(chunks)], dim=1)


class TorchAttention(nn.Module):
    def __init__(self, cross):
        super().__init__()
        self.cross = cross
        if cross:
            self.q, self.kv = nn.Linear(W, W), nn.Linear(W, 2 * W)
        else:
            self.qkv = nn.Linear(W, 3 * W)
        self.proj = nn.Linear(W, W)

    def forward(self, x, c=None):
        b, t, _ = x.shape
        heads = lambda y: y.view(b, y.shape[1], HEADS, W // HEADS).transpose(1, 2)  # noqa: E731
        if self.cross:
            q = heads(self.q(x))
            k, v = self.kv(c).chunk(2, dim=-1)
            k, v = heads(k), heads(v)
        else:
            q, k, v = (heads(y) for y in self.qkv(x).chunk(3, dim=-1))
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(W // HEADS), dim=-1)
        return self.proj((att @ v).transpose(1, 2).reshape(b, t, W))


class TorchBlock(nn.Module):
    def __init__(self):
        super().__init__()
        self.attn, self.cross_attn = TorchAttention(False), TorchAttention(True)
        self.mlp = nn.Module()
        self.mlp.fc1, self.mlp.fc2 = nn.Linear(W, 4 * W), nn.Linear(4 * W, W)

    def forward(self, x, c):
        norm = lambda y: nn.functional.layer_norm(y, (W,), eps=1e-6)  # noqa: E731 - no affine
        x = x + self.attn(norm(x))
        x = x + self.cross_attn(norm(x), c)
        return x + self.mlp.fc2(nn.functional.gelu(self.mlp.fc1(norm(x)), approximate="tanh"))


class TorchDiT(nn.Module):
    def __init__(self):
        super().__init__()
        self.x_embedder = nn.Module()
        self.x_embedder.linear = nn.Linear(A, W)
        self.t_embedder = TorchTimestep()
        self.z_embedder = TorchModulator()
        self.positional_embedding = nn.Parameter(torch.randn(K + 1, W) * 0.3)
        self.condition_positional_embedding = nn.Parameter(torch.randn(M - 1 + N_DIV, W) * 0.3)
        self.blocks = nn.ModuleList([TorchBlock() for _ in range(DEPTH)])
        self.final_layer = nn.Module()
        self.final_layer.linear = nn.Linear(W, A)

    def forward(self, x, t, z, drop):
        x = torch.cat([self.t_embedder(t)[:, None], self.x_embedder.linear(x)], dim=1) + self.positional_embedding
        c = self.z_embedder(z, drop) + self.condition_positional_embedding
        for block in self.blocks:
            x = block(x, c)
        x = nn.functional.layer_norm(x, (W,), eps=1e-6)
        return self.final_layer.linear(x)[:, 1:]


# ---------------------------------------------------------------------------------------------------
# An official-layout checkpoint built from the reference libraries


def _randomise(module, std=0.2):
    with torch.no_grad():
        for name, p in module.named_parameters():
            p.copy_(torch.randn_like(p) * (0.01 if "patch_embed" in name else std)
                    + (1.0 if ("norm" in name and name.endswith("weight")) or "gamma" in name else 0.0))
    return module


@pytest.fixture(scope="module")
def dit():
    torch.manual_seed(0)
    return _randomise(TorchDiT()).eval()


@pytest.fixture(scope="module")
def parts(dit):
    torch.manual_seed(1)
    from timm.models.vision_transformer import VisionTransformer

    common = dict(img_size=224, patch_size=14, embed_dim=VISION, depth=3, num_heads=2, mlp_ratio=2.0, num_classes=0)
    dino = _randomise(VisionTransformer(**common, class_token=True, reg_tokens=4, no_embed_class=True,
                                        init_values=1e-5))
    siglip = _randomise(VisionTransformer(**common, class_token=False, global_pool="map", act_layer="gelu_tanh"))
    projector = _randomise(nn.Sequential(nn.Linear(2 * VISION, 8 * VISION), nn.GELU(), nn.Linear(8 * VISION, D),
                                         nn.GELU(), nn.Linear(D, D)))
    qwen = transformers.Qwen2ForCausalLM(transformers.Qwen2Config(
        vocab_size=528, hidden_size=D, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, rope_theta=1e6, rms_norm_eps=1e-6, tie_word_embeddings=False))
    _randomise(qwen)

    def sd(module, prefix):
        return {prefix + k: v.detach().clone() for k, v in module.state_dict().items()}

    return {
        "vlm.vision_backbone": {**sd(dino, "dino_featurizer."), **sd(siglip, "siglip_featurizer.")},
        "vlm.projector": sd(projector, "projector."),
        "vlm.llm_backbone": sd(qwen, "llm."),
        "action_model": sd(dit, "net."),
    }


OVERRIDES = {"dino": {"heads": 2}, "siglip": {"heads": 2}, "llm": {"heads": 4}, "decoder": {"heads": HEADS}}


@pytest.fixture(scope="module")
def checkpoint(parts, tmp_path_factory):
    path = tmp_path_factory.mktemp("official") / "checkpoint.pt"
    torch.save({"model": parts, "epoch": 3}, path)
    return path


@pytest.fixture(scope="module")
def imported(checkpoint):
    read = official.read_checkpoint(checkpoint)
    config = official.infer_config(read, OVERRIDES)
    return read, config, official.params_from_official(read, config)


def test_config_is_inferred_from_shapes(imported):
    _, config, _ = imported
    assert config.num_past_frames == M - 1 and config.decoder.chunk_length == K
    assert config.num_div_chunks == N_DIV and config.decoder.width == W and config.decoder.depth == DEPTH
    assert config.llm.family == "qwen2" and not config.llm.tie_embeddings and config.llm.kv_heads == 2
    assert config.projector == "fused-gelu-mlp"
    assert config.dino.num_registers == 4 and config.dino.class_token and not config.siglip.class_token
    assert config.siglip.attention_pool and config.siglip.gelu_approximate and not config.dino.gelu_approximate


def test_import_then_export_gives_back_the_same_tensors(imported, parts):
    read, config, params = imported
    expected = cronus.abstract_params(cronus.CronusVLA(config))
    assert (jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(expected))
    for got, want in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(expected)):
        assert got.shape == want.shape
    exported = official.params_to_official(params, config)
    originals = {official._part_name(k): v for k, v in parts.items()}
    assert set(exported) == set(originals)
    for part, state in originals.items():
        assert set(exported[part]) == set(state), part
        for key, value in state.items():
            np.testing.assert_array_equal(exported[part][key], value.numpy(), err_msg=f"{part}/{key}")


def test_imported_decoder_matches_the_pytorch_dit(imported, dit):
    _, config, params = imported
    model = cronus.CronusVLA(config)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, K, A)).astype(np.float32)
    t = np.array([0, 37, 99])
    z = rng.normal(size=(3, M, D)).astype(np.float32)
    drop = np.array([False, True, False])
    with torch.no_grad():
        want = dit(torch.from_numpy(x), torch.from_numpy(t), torch.from_numpy(z), torch.from_numpy(drop)).numpy()
    got = model.apply(jax.tree_util.tree_map(jnp.asarray, params), jnp.asarray(x), jnp.asarray(t), jnp.asarray(z),
                      jnp.asarray(drop), method=cronus.CronusVLA.predict_noise)
    assert np.abs(want).max() > 0.1  # a live network, not zeros
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-4, rtol=1e-4)


def test_convert_command_writes_a_loadable_directory(checkpoint, imported, tmp_path, capsys):
    out = tmp_path / "converted"
    sets = [f"{part}.heads={v['heads']}" for part, v in OVERRIDES.items()]
    assert convert.main(["--from", f"official:{checkpoint}", "--out", str(out)] + sum([["--set", s] for s in sets], [])) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["kind"] == "cronus" and summary["parameters"] > 0
    meta, params = store.load_converted(out)
    _, config, reference = imported
    assert CronusConfig.from_dict(meta["model"]) == config and meta["source"].startswith("official:")
    for got, want in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(reference)):
        np.testing.assert_array_equal(np.asarray(got), want)
    # an existing directory is never overwritten without --force
    assert convert.main(["--from", f"official:{checkpoint}", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "config.json").is_file()


def test_truncated_checkpoint_is_reported(checkpoint, tmp_path):
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(checkpoint.read_bytes()[:4096])
    with pytest.raises(ValueError, match=r"truncated\.pt is not a readable PyTorch checkpoint"):
        official.read_checkpoint(bad)
    with pytest.raises(FileNotFoundError, match="does not exist; expected a CronusVLA .pt file"):
        official.read_checkpoint(tmp_path / "absent.pt")


def test_shape_mismatch_and_missing_keys_are_listed_together(imported):
    read, config, _ = imported
    broken = {part: dict(state) for part, state in read.items()}
    broken["action_model"]["net.final_layer.linear.weight"] = np.zeros((A, W + 1), np.float32)
    del broken["projector"]["projector.4.bias"]
    broken["llm_backbone"]["llm.model.extra.weight"] = np.zeros((2,), np.float32)
    with pytest.raises(ValueError) as err:
        official.params_from_official(broken, config)
    message = str(err.value)
    assert "net.final_layer.linear.weight has shape (7, 65), expected (7, 64)" in message
    assert "missing projector.4.bias (64,)" in message
    assert "llm.model.extra.weight" in message


def test_missing_part_is_reported(imported):
    read, config, _ = imported
    partial = {k: v for k, v in read.items() if k != "action_model"}
    with pytest.raises(ValueError, match=r"missing \['action_model'\]"):
        official.infer_config(partial, OVERRIDES)
