"""Parity of our two vision encoders with independent PyTorch references from `transformers`.

* `ViT` (DINOv2 layout: class token, 4 registers, LayerScale, exact GELU) against
  `Dinov2WithRegistersModel`;
* `ViT` (SigLIP layout: no class token, tanh-GELU, attention-pooling head) against `SiglipVisionModel`;
* `FusedFeaturizer` against the two references' patch features, concatenated DINOv2 first.

Both references are tiny random models built in the test (nothing is downloaded). Every parameter is
redrawn from a seeded normal distribution (norm scales, biases, LayerScale, embeddings included) so that
a transposed, swapped or missing tensor in the mapping below changes the output far beyond tolerance.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cronus_jax.model.config import HALF_MEAN, HALF_STD, IMAGENET_MEAN, IMAGENET_STD, ViTConfig  # noqa: E402
from cronus_jax.model.layers import Implementation
from cronus_jax.model.vision import (AttentionPool, FusedFeaturizer, PatchEmbed, ViT,  # noqa: E402
                                     fold_layer_scales, padded_token_count)

WIDTH, DEPTH, HEADS, MLP = 32, 3, 2, 64
IMAGE, PATCH = 224, 14
NUM_PATCHES = (IMAGE // PATCH) ** 2  # 256: equals the configured positions, so HF does not interpolate
REGISTERS = 4
BATCH = 2
ATOL = RTOL = 1e-4

DINO_CFG = ViTConfig(WIDTH, DEPTH, HEADS, MLP, patch_size=PATCH, image_size=IMAGE, class_token=True,
                     num_registers=REGISTERS, layer_scale=1.0, gelu_approximate=False, attention_pool=False,
                     norm_eps=1e-6, pixel_mean=IMAGENET_MEAN, pixel_std=IMAGENET_STD, feature_block=-2)
SIGLIP_CFG = ViTConfig(WIDTH, DEPTH, HEADS, MLP, patch_size=PATCH, image_size=IMAGE, class_token=False,
                       num_registers=0, layer_scale=None, gelu_approximate=True, attention_pool=True,
                       norm_eps=1e-6, pixel_mean=HALF_MEAN, pixel_std=HALF_STD, feature_block=-2)


# ----------------------------------------------------------------------------------------------------
# References
# ----------------------------------------------------------------------------------------------------

def _randomise(model: "torch.nn.Module", seed: int) -> None:
    """Redraws every parameter: N(1, 0.2^2) for LayerNorm scales and LayerScale, N(0, 0.2^2) otherwise.

    The patch projection (fan-in 14*14*3 = 588) gets std 0.01 instead, so that its output (~0.3) stays
    comparable with the position/class/register embeddings and a wrong embedding mapping cannot hide.
    """
    gen = torch.Generator().manual_seed(seed)
    multiplicative = ("norm1.weight", "norm2.weight", "layer_norm1.weight", "layer_norm2.weight",
                      "layernorm.weight", "post_layernorm.weight", "lambda1")
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen, dtype=torch.float32)
            if name.endswith(multiplicative):
                p.copy_(1.0 + 0.2 * noise)
            elif "patch_embedding" in name and name.endswith("weight"):
                p.copy_(0.01 * noise)
            else:
                p.copy_(0.2 * noise)


def _hf_dino():
    cfg = transformers.Dinov2WithRegistersConfig(
        hidden_size=WIDTH, num_hidden_layers=DEPTH, num_attention_heads=HEADS, mlp_ratio=MLP // WIDTH,
        hidden_act="gelu", layer_norm_eps=1e-6, image_size=IMAGE, patch_size=PATCH, qkv_bias=True,
        layerscale_value=0.5, num_register_tokens=REGISTERS, use_swiglu_ffn=False,
        attn_implementation="eager")
    model = transformers.Dinov2WithRegistersModel(cfg).eval().float()
    _randomise(model, seed=1)
    assert model.encoder.layer[0].mlp.fc1.out_features == MLP
    return model


def _hf_siglip():
    cfg = transformers.SiglipVisionConfig(
        hidden_size=WIDTH, intermediate_size=MLP, num_hidden_layers=DEPTH, num_attention_heads=HEADS,
        image_size=IMAGE, patch_size=PATCH, hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6,
        vision_use_head=True, attn_implementation="eager")
    model = transformers.SiglipVisionModel(cfg).eval().float()
    _randomise(model, seed=2)
    return model


# ----------------------------------------------------------------------------------------------------
# HF state dict -> our parameter tree
# ----------------------------------------------------------------------------------------------------

class _Taker:
    """Hands out state-dict tensors as float32 numpy arrays and remembers which were used."""

    def __init__(self, state_dict):
        self.sd = {k: v.detach().cpu().float().numpy() for k, v in state_dict.items()}
        self.used: set[str] = set()

    def __call__(self, key: str) -> np.ndarray:
        self.used.add(key)
        return self.sd[key]

    def unused(self) -> set[str]:
        return set(self.sd) - self.used


def _dense(take, prefix: str) -> dict:
    return {"kernel": take(prefix + ".weight").T, "bias": take(prefix + ".bias")}


def _norm(take, prefix: str) -> dict:
    return {"scale": take(prefix + ".weight"), "bias": take(prefix + ".bias")}


def _fused_qkv(take, prefix: str, names=("q_proj", "k_proj", "v_proj")) -> dict:
    kernel = np.concatenate([take(f"{prefix}.{n}.weight").T for n in names], axis=1)
    bias = np.concatenate([take(f"{prefix}.{n}.bias") for n in names])
    return {"kernel": kernel, "bias": bias}


def _patch_embed(take, prefix: str) -> dict:
    return {"kernel": take(prefix + ".weight").transpose(2, 3, 1, 0),  # OIHW -> HWIO
            "bias": take(prefix + ".bias")}


def hf_to_params(model, kind: str) -> dict:
    """Maps a `Dinov2WithRegistersModel` ("dino") or `SiglipVisionModel` ("siglip") onto `ViT`'s tree."""
    take = _Taker(model.state_dict())
    p: dict = {}
    if kind == "dino":
        pos = take("embeddings.position_embeddings")  # (1, 1 + patches, D) over [cls, patches]
        # HF adds pos[:, 0] to the class token and inserts the registers after it without position.
        p["cls_token"] = take("embeddings.cls_token") + pos[:, :1]
        p["pos_embed"] = pos[:, 1:]
        p["reg_token"] = take("embeddings.register_tokens")
        p["patch_embed"] = _patch_embed(take, "embeddings.patch_embeddings.projection")
        for i in range(DEPTH):
            b = f"encoder.layer.{i}"
            p[f"blocks_{i}"] = {
                "norm1": _norm(take, b + ".norm1"),
                "attn": {"qkv": _fused_qkv(take, b + ".attention"), "proj": _dense(take, b + ".attention.o_proj")},
                "ls1": {"gamma": take(b + ".layer_scale1.lambda1")},
                "norm2": _norm(take, b + ".norm2"),
                "mlp": {"fc1": _dense(take, b + ".mlp.fc1"), "fc2": _dense(take, b + ".mlp.fc2")},
                "ls2": {"gamma": take(b + ".layer_scale2.lambda1")},
            }
        p["norm"] = _norm(take, "layernorm")
        allowed_unused = {"embeddings.mask_token"}  # only used for masked pre-training
    elif kind == "siglip":
        p["pos_embed"] = take("embeddings.position_embedding.weight")[None]  # (1, patches, D)
        p["patch_embed"] = _patch_embed(take, "embeddings.patch_embedding")
        for i in range(DEPTH):
            b = f"encoder.layers.{i}"
            p[f"blocks_{i}"] = {
                "norm1": _norm(take, b + ".layer_norm1"),
                "attn": {"qkv": _fused_qkv(take, b + ".self_attn"), "proj": _dense(take, b + ".self_attn.out_proj")},
                "norm2": _norm(take, b + ".layer_norm2"),
                "mlp": {"fc1": _dense(take, b + ".mlp.fc1"), "fc2": _dense(take, b + ".mlp.fc2")},
            }
        p["norm"] = _norm(take, "post_layernorm")
        w_in, b_in = take("head.attention.in_proj_weight"), take("head.attention.in_proj_bias")  # q|k|v rows
        p["attn_pool"] = {
            "latent": take("head.probe"),
            "attn": {"q": {"kernel": w_in[:WIDTH].T, "bias": b_in[:WIDTH]},
                     "kv": {"kernel": w_in[WIDTH:].T, "bias": b_in[WIDTH:]},  # k|v
                     "proj": _dense(take, "head.attention.out_proj")},
            "norm": _norm(take, "head.layernorm"),
            "mlp": {"fc1": _dense(take, "head.mlp.fc1"), "fc2": _dense(take, "head.mlp.fc2")},
        }
        allowed_unused = set()
    else:
        raise ValueError(kind)
    assert take.unused() <= allowed_unused, f"unmapped HF tensors: {sorted(take.unused() - allowed_unused)}"
    return jax.tree_util.tree_map(jnp.asarray, p)


def _assert_same_tree(params, module, *args) -> None:
    """The mapped tree has exactly the structure, shapes and dtypes `module.init` would create."""
    expected = jax.eval_shape(module.init, jax.random.PRNGKey(0), *args)["params"]
    got = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), params)
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(expected)
    for (path, g), e in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(expected)):
        assert (g.shape, g.dtype) == (e.shape, e.dtype), jax.tree_util.keystr(path)


# ----------------------------------------------------------------------------------------------------
# Running both sides
# ----------------------------------------------------------------------------------------------------

def _top_level(names):
    """capture_intermediates filter: `__call__` outputs of the ViT's own children named in `names`."""
    return lambda mdl, method: (method == "__call__" and mdl.name in names and isinstance(mdl.parent, ViT))


def _run_ours(cfg: ViTConfig, params, pixels):
    """Returns (feature of block -2, feature of block -1, final-normed tokens, pooled head or None)."""

    @jax.jit
    def run(params, pixels):
        feat, state = ViT(cfg).apply({"params": params}, pixels, mutable=["intermediates"],
                                     capture_intermediates=_top_level(("norm", "attn_pool")))
        inter = state["intermediates"]
        pooled = inter["attn_pool"]["__call__"][0] if cfg.attention_pool else None
        return feat, inter["norm"]["__call__"][0], pooled

    @jax.jit
    def run_last(params, pixels):
        return ViT(dataclasses.replace(cfg, feature_block=-1)).apply({"params": params}, pixels)

    feat, normed, pooled = run(params, pixels)
    return feat, run_last(params, pixels), normed, pooled


def _run_hf(model, pixels_nhwc: np.ndarray, mean, std):
    x = (pixels_nhwc - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    x = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
    with torch.no_grad():
        out = model(pixel_values=x, output_hidden_states=True)
    assert len(out.hidden_states) == DEPTH + 1  # embeddings, then every block (pre final norm)
    hs = [h.numpy() for h in out.hidden_states]
    pooled = None if out.pooler_output is None else out.pooler_output.numpy()
    return hs, out.last_hidden_state.numpy(), pooled


@pytest.fixture(scope="module")
def pixels() -> np.ndarray:
    torch.manual_seed(0)
    return np.random.default_rng(0).uniform(0.0, 1.0, (BATCH, IMAGE, IMAGE, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def dino(pixels):
    model = _hf_dino()
    params = hf_to_params(model, "dino")
    _assert_same_tree(params, ViT(DINO_CFG), jnp.zeros((1, IMAGE, IMAGE, 3)))
    return model, params, _run_hf(model, pixels, IMAGENET_MEAN, IMAGENET_STD)


@pytest.fixture(scope="module")
def siglip(pixels):
    model = _hf_siglip()
    params = hf_to_params(model, "siglip")
    _assert_same_tree(params, ViT(SIGLIP_CFG), jnp.zeros((1, IMAGE, IMAGE, 3)))
    return model, params, _run_hf(model, pixels, HALF_MEAN, HALF_STD)


def _close(name, got, want, errors=None):
    got = np.asarray(got)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    err = float(np.max(np.abs(got - want)))
    print(f"{name}: max |ours - hf| = {err:.3e} (max |hf| = {float(np.max(np.abs(want))):.3g})")
    np.testing.assert_allclose(got, want, atol=ATOL, rtol=RTOL, err_msg=name)
    return err


# ----------------------------------------------------------------------------------------------------
# Tests
# ----------------------------------------------------------------------------------------------------

def test_hf_does_not_interpolate_positions(dino, siglip):
    """At 224 / 14 both references use their stored position tables as is (no bicubic resize)."""
    dmodel, smodel = dino[0], siglip[0]
    emb = torch.zeros(1, 1 + NUM_PATCHES, WIDTH)
    assert dmodel.embeddings.interpolate_pos_encoding(emb, IMAGE, IMAGE) is dmodel.embeddings.position_embeddings
    assert smodel.embeddings.num_positions == NUM_PATCHES


def test_dino_matches_hf(dino, pixels):
    """Also the padded blocks: 2 images x 261 tokens are not a multiple of 8 rows, so ours run on 264 tokens
    with the last three masked out of every attention."""
    _, params, (hs, last, _) = dino
    prefix = 1 + REGISTERS
    assert padded_token_count(BATCH, prefix + NUM_PATCHES) == prefix + NUM_PATCHES + 3
    feat, feat_last, normed, _ = _run_ours(DINO_CFG, params, jnp.asarray(pixels))
    assert feat.shape == (BATCH, NUM_PATCHES, WIDTH)
    _close("dino block -2 patches", feat, hs[-2][:, prefix:])
    _close("dino block -1 patches", feat_last, hs[-1][:, prefix:])
    # Final norm over every token: checks the cls/register layout too, not only the patches.
    _close("dino final norm (all tokens)", normed, last)
    # The features must differ from block to block (the comparison is not trivially satisfied).
    assert np.max(np.abs(hs[-2] - hs[-1])) > 1e-1


def test_dino_with_folded_layer_scales_matches_hf(dino, pixels):
    """Policy's inference layout: each block's layer scales multiplied into the weights before them
    (`fold_layer_scales`), the same features as HF's, which scales after."""
    _, params, (hs, _, _) = dino
    folded = fold_layer_scales(params)
    model = ViT(DINO_CFG, Implementation(inference_layout=True))
    _assert_same_tree(folded, model, jnp.zeros((1, IMAGE, IMAGE, 3)))
    assert "ls1" in params["blocks_0"] and "ls1" not in folded["blocks_0"]
    feat = jax.jit(lambda p, x: model.apply({"params": p}, x))(folded, jnp.asarray(pixels))
    _close("dino folded block -2 patches", feat, hs[-2][:, 1 + REGISTERS:])


def test_siglip_matches_hf(siglip, pixels):
    _, params, (hs, last, pooled) = siglip
    feat, feat_last, normed, ours_pooled = _run_ours(SIGLIP_CFG, params, jnp.asarray(pixels))
    assert feat.shape == (BATCH, NUM_PATCHES, WIDTH)
    _close("siglip block -2 patches", feat, hs[-2])
    _close("siglip block -1 patches", feat_last, hs[-1])
    _close("siglip final norm", normed, last)
    _close("siglip attn_pool (inside ViT)", ours_pooled, pooled)


def test_siglip_attention_pool_head_matches_hf_pooler(siglip):
    """`AttentionPool` applied on HF's own final-normed tokens reproduces HF's `pooler_output`."""
    _, params, (_, last, pooled) = siglip
    head = AttentionPool(SIGLIP_CFG)
    ours = jax.jit(lambda p, x: head.apply({"params": p}, x))(params["attn_pool"], jnp.asarray(last))
    assert ours.shape == (BATCH, WIDTH)
    _close("siglip AttentionPool on hf last_hidden_state", ours, pooled)


def test_fused_featurizer_matches_hf(dino, siglip, pixels):
    params = {"dino": dino[1], "siglip": siglip[1]}
    module = FusedFeaturizer(DINO_CFG, SIGLIP_CFG)
    _assert_same_tree(params, module, jnp.zeros((1, IMAGE, IMAGE, 3)))
    ours = jax.jit(lambda p, x: module.apply({"params": p}, x))(params, jnp.asarray(pixels))
    want = np.concatenate([dino[2][0][-2][:, 1 + REGISTERS:], siglip[2][0][-2]], axis=-1)
    assert want.shape == (BATCH, NUM_PATCHES, 2 * WIDTH)
    _close("fused featurizer", ours, want)


def test_patch_embed_matches_torch_conv_on_a_non_square_image():
    """The reshape-and-matmul patch embedding is torch's stride-p convolution, patches in row-major order."""
    rng = np.random.default_rng(3)
    image = rng.normal(size=(2, 2 * PATCH, 3 * PATCH, 3)).astype(np.float32)
    kernel = rng.normal(size=(PATCH, PATCH, 3, WIDTH)).astype(np.float32)  # HWIO, as nn.Conv stores it
    bias = rng.normal(size=(WIDTH,)).astype(np.float32)
    ours = PatchEmbed(WIDTH, PATCH).apply({"params": {"kernel": kernel, "bias": bias}}, jnp.asarray(image))
    conv = torch.nn.functional.conv2d(torch.from_numpy(image).permute(0, 3, 1, 2),
                                      torch.from_numpy(kernel).permute(3, 2, 0, 1), torch.from_numpy(bias),
                                      stride=PATCH)
    expected = conv.flatten(2).transpose(1, 2).numpy()  # (N, 2 * 3 patches, width)
    np.testing.assert_allclose(np.asarray(ours), expected, atol=1e-4, rtol=1e-4)


def test_patch_embed_rejects_an_image_that_is_not_whole_patches():
    with pytest.raises(ValueError, match=r"image of 28x30 pixels: expected a multiple of the patch size 14"):
        PatchEmbed(WIDTH, PATCH).init(jax.random.key(0), jnp.zeros((1, 28, 30, 3)))


def test_cudnn_attention_pads_odd_token_counts_at_any_batch():
    """Differentiated, cuDNN's attention takes even sequence lengths only, so DINOv2's 261 tokens run padded to
    264 with cuDNN even at batch 8, where 8 x 261 rows need no padding for cuBLAS; SigLIP's 256 stay."""
    assert padded_token_count(8, 261) == 261 and padded_token_count(1, 261) == 264
    assert padded_token_count(8, 261, "cudnn") == 264 and padded_token_count(8, 256, "cudnn") == 256
