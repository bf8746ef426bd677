"""timm checkpoints <-> `ViT`: files, config inference, parity with timm's own forward, exact round trip.

Tiny float32 `timm.models.vision_transformer.VisionTransformer`s are built with timm itself in the two
layouts CronusVLA uses (SigLIP so400m/14 style: no class token, tanh-GELU, MAP head; DINOv2-L/14-reg4
style: class token, 4 registers, `no_embed_class`, LayerScale). Every parameter is redrawn well away from
timm's init (std 0.2; LayerNorm scales and LayerScale around 1; the patch projection at 0.01 so that the
position/class/register embeddings weigh as much as the pixels), so a transposed, swapped or dropped
tensor cannot pass. The weights go through real files (safetensors and torch.save) and
`read_state_dict`, as published checkpoints would. Nothing is downloaded.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

timm = pytest.importorskip("timm")
torch = pytest.importorskip("torch")
safetensors_torch = pytest.importorskip("safetensors.torch")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from timm.layers import GELUTanh, resample_abs_pos_embed  # noqa: E402
from timm.models.vision_transformer import VisionTransformer, checkpoint_filter_fn  # noqa: E402

from cronus_jax.model.layers import Implementation  # noqa: E402
from cronus_jax.model.config import HALF_MEAN, HALF_STD, IMAGENET_MEAN, IMAGENET_STD, ViTConfig  # noqa: E402
from cronus_jax.model.vision import ViT  # noqa: E402
from cronus_jax.weights.files import read_state_dict  # noqa: E402
from cronus_jax.weights.timm_vit import (  # noqa: E402
    resample_pos_embed, vit_config_from_timm, vit_params_from_timm, vit_params_to_timm)

WIDTH, DEPTH, HEADS, MLP_RATIO = 32, 3, 2, 2
IMAGE, PATCH, REGISTERS, BATCH = 224, 14, 4, 2
GRID = IMAGE // PATCH  # 16
ATOL = 1e-4

SIGLIP_CFG = ViTConfig(WIDTH, DEPTH, HEADS, WIDTH * MLP_RATIO, patch_size=PATCH, image_size=IMAGE,
                       class_token=False, num_registers=0, layer_scale=None, gelu_approximate=True,
                       attention_pool=True, norm_eps=1e-6, pixel_mean=HALF_MEAN, pixel_std=HALF_STD)
DINO_CFG = ViTConfig(WIDTH, DEPTH, HEADS, WIDTH * MLP_RATIO, patch_size=PATCH, image_size=IMAGE,
                     class_token=True, num_registers=REGISTERS, layer_scale=1e-5, gelu_approximate=False,
                     attention_pool=False, norm_eps=1e-6, pixel_mean=IMAGENET_MEAN, pixel_std=IMAGENET_STD)
COMMON = dict(patch_size=PATCH, embed_dim=WIDTH, depth=DEPTH, num_heads=HEADS, mlp_ratio=MLP_RATIO, num_classes=0)


# ----------------------------------------------------------------------------------------------------
# timm references


def _randomise(model: "torch.nn.Module", seed: int) -> "torch.nn.Module":
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen, dtype=torch.float32)
            if name.endswith(("norm.weight", "norm1.weight", "norm2.weight", "gamma")):
                p.copy_(1.0 + 0.2 * noise)
            elif name == "patch_embed.proj.weight":
                p.copy_(0.01 * noise)
            else:
                p.copy_(0.2 * noise)
    return model.eval()


def timm_siglip(seed: int = 2) -> VisionTransformer:
    model = VisionTransformer(img_size=IMAGE, class_token=False, global_pool="map", act_layer="gelu_tanh", **COMMON)
    assert isinstance(model.blocks[0].mlp.act, GELUTanh)  # timm accepts 'gelu_tanh': F.gelu(approximate='tanh')
    return _randomise(model, seed)


def timm_dino(seed: int = 1, img_size: int = IMAGE, no_embed_class: bool = True) -> VisionTransformer:
    model = VisionTransformer(img_size=img_size, class_token=True, reg_tokens=REGISTERS,
                              no_embed_class=no_embed_class, init_values=1e-5, **COMMON)
    return _randomise(model, seed)


def _numpy_state(model) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def _save_all(model, directory, stem: str) -> dict[str, object]:
    sd = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    paths = {"safetensors": directory / f"{stem}.safetensors", "pt": directory / f"{stem}.pt",
             "wrapped": directory / f"{stem}.pth"}
    safetensors_torch.save_file(sd, str(paths["safetensors"]))
    torch.save(sd, paths["pt"])
    torch.save({"state_dict": sd, "epoch": 7}, paths["wrapped"])  # a training checkpoint
    return paths


def _timm_outputs(model, pixels: np.ndarray, mean, std):
    """(block -2 patch tokens, final-normed tokens incl. prefix, pre-logits pooled output)."""
    x = (pixels - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    x = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))
    with torch.no_grad():
        final, inter = model.forward_intermediates(x, indices=[DEPTH - 2], output_fmt="NLC")
        pooled = model.forward_head(final, pre_logits=True)
        assert torch.equal(final, model.forward_features(x))
    return inter[0].numpy(), final.numpy(), pooled.numpy()


# ----------------------------------------------------------------------------------------------------
# Ours


def _top_level(names):
    return lambda mdl, method: method == "__call__" and mdl.name in names and isinstance(mdl.parent, ViT)


@functools.partial(jax.jit, static_argnames=("cfg", "impl"))
def run_ours(cfg: ViTConfig, params, pixels, impl: Implementation = Implementation()):
    feat, state = ViT(cfg, impl).apply({"params": params}, pixels, mutable=["intermediates"],
                                       capture_intermediates=_top_level(("norm", "attn_pool")))
    inter = state["intermediates"]
    pooled = inter["attn_pool"]["__call__"][0] if cfg.attention_pool else None
    return feat, inter["norm"]["__call__"][0], pooled


def _close(name: str, got, want, atol: float = ATOL) -> None:
    got = np.asarray(got)
    assert got.shape == want.shape, (name, got.shape, want.shape)
    err = float(np.max(np.abs(got - want)))
    print(f"{name}: max |ours - timm| = {err:.3e} (max |timm| = {float(np.max(np.abs(want))):.3g})")
    assert err <= atol, f"{name}: {err} > {atol}"


def _assert_tree_matches_module(params, cfg: ViTConfig) -> None:
    expected = jax.eval_shape(ViT(cfg).init, jax.random.PRNGKey(0), jnp.zeros((1, IMAGE, IMAGE, 3)))["params"]
    got = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype), params)
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(expected)
    for (path, g), e in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(expected)):
        assert (g.shape, g.dtype) == (e.shape, e.dtype), jax.tree_util.keystr(path)


# ----------------------------------------------------------------------------------------------------
# Fixtures


@pytest.fixture(scope="module")
def pixels() -> np.ndarray:
    return np.random.default_rng(0).uniform(0.0, 1.0, (BATCH, IMAGE, IMAGE, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def siglip(pixels, tmp_path_factory):
    model = timm_siglip()
    return model, _save_all(model, tmp_path_factory.mktemp("siglip"), "siglip"), _timm_outputs(
        model, pixels, HALF_MEAN, HALF_STD)


@pytest.fixture(scope="module")
def dino(pixels, tmp_path_factory):
    model = timm_dino()
    return model, _save_all(model, tmp_path_factory.mktemp("dino"), "dino"), _timm_outputs(
        model, pixels, IMAGENET_MEAN, IMAGENET_STD)


# ----------------------------------------------------------------------------------------------------
# Files and config


@pytest.mark.parametrize("which", ["siglip", "dino"])
def test_every_file_format_loads_the_same_state(which, siglip, dino):
    model, paths, _ = siglip if which == "siglip" else dino
    want = _numpy_state(model)
    for kind, path in paths.items():
        state = read_state_dict(path)
        assert set(state) == set(want), kind
        for key, value in want.items():
            assert state[key].dtype == np.float32, (kind, key)
            np.testing.assert_array_equal(state[key], value, err_msg=f"{kind}: {key}")


def test_bfloat16_files_load_as_float32(tmp_path):
    model = timm_siglip().to(torch.bfloat16)
    sd = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    safetensors_torch.save_file(sd, str(tmp_path / "bf16.safetensors"))
    torch.save(sd, tmp_path / "bf16.bin")
    for name in ("bf16.safetensors", "bf16.bin"):
        state = read_state_dict(tmp_path / name)
        assert set(state) == set(sd)
        for key, value in sd.items():
            assert state[key].dtype == np.float32
            np.testing.assert_array_equal(state[key], value.float().numpy(), err_msg=f"{name}: {key}")


def test_config_is_inferred_from_shapes(siglip, dino):
    siglip_state, dino_state = (read_state_dict(x[1]["safetensors"]) for x in (siglip, dino))
    assert ViTConfig(**vit_config_from_timm(siglip_state, style="siglip", heads=HEADS)) == SIGLIP_CFG
    assert ViTConfig(**vit_config_from_timm(dino_state, style="dinov2", heads=HEADS)) == DINO_CFG
    # Published sizes: 16 heads is the default for both.
    assert vit_config_from_timm(dino_state, style="dinov2")["heads"] == 16
    # DINOv2's published 518 px grid (37 x 37) gives image_size 518 unless one is asked for.
    big = _numpy_state(timm_dino(img_size=518))
    assert big["pos_embed"].shape == (1, 37 * 37, WIDTH)
    assert vit_config_from_timm(big, style="dinov2", heads=HEADS)["image_size"] == 518
    assert vit_config_from_timm(big, style="dinov2", heads=HEADS, image_size=IMAGE)["image_size"] == IMAGE
    prefixed = {"trunk." + k: v for k, v in dino_state.items()}
    assert ViTConfig(**vit_config_from_timm(prefixed, style="dinov2", heads=HEADS, prefix="trunk.")) == DINO_CFG
    with pytest.raises(ValueError, match="style"):
        vit_config_from_timm(dino_state, style="clip")
    with pytest.raises(ValueError, match="heads"):
        vit_config_from_timm(dino_state, style="dinov2", heads=3)


# ----------------------------------------------------------------------------------------------------
# Parity with timm


def test_siglip_matches_timm(siglip, pixels):
    _, paths, (block, final, pooled) = siglip
    params = vit_params_from_timm(read_state_dict(paths["safetensors"]), SIGLIP_CFG)
    from_pt = vit_params_from_timm(read_state_dict(paths["pt"]), SIGLIP_CFG)
    jax.tree_util.tree_map(np.testing.assert_array_equal, params, from_pt)
    _assert_tree_matches_module(params, SIGLIP_CFG)
    feat, normed, ours_pooled = run_ours(SIGLIP_CFG, params, jnp.asarray(pixels))
    assert feat.shape == (BATCH, GRID * GRID, WIDTH)
    _close("siglip block -2 patches", feat, block)
    _close("siglip final norm", normed, final)
    _close("siglip MAP pooled", ours_pooled, pooled)
    assert np.max(np.abs(block - final)) > 0.1  # the outputs differ from each other: not trivially equal


def test_dino_matches_timm(dino, pixels):
    _, paths, (block, final, _) = dino
    params = vit_params_from_timm(read_state_dict(paths["pt"]), DINO_CFG)
    _assert_tree_matches_module(params, DINO_CFG)
    feat, normed, _ = run_ours(DINO_CFG, params, jnp.asarray(pixels))
    assert feat.shape == (BATCH, GRID * GRID, WIDTH)
    _close("dino block -2 patches", feat, block)
    _close("dino final norm (cls, registers, patches)", normed, final)
    # The prefix tokens matter: zeroing the registers changes the patch features.
    p = dict(params, reg_token=np.zeros_like(params["reg_token"]))
    assert np.max(np.abs(np.asarray(run_ours(DINO_CFG, p, jnp.asarray(pixels))[0]) - block)) > 1e-2


def test_vits_match_timm_with_each_qkv_block_its_own_matmul(siglip, dino, pixels):
    """From `Implementation.split_projection_rows` rows on (off by default; here every input), q, k and v come from
    three matmuls over the fused weight's column blocks instead of one matmul sliced in three: the same model, as
    timm computes it."""
    split = Implementation(split_projection_rows=1)

    def matmuls(cfg, params, impl):
        jaxpr = jax.make_jaxpr(lambda p, x: run_ours(cfg, p, x, impl)[0])(params, jnp.asarray(pixels))
        return str(jaxpr).count("dot_general")

    for (_, paths, (block, final, _)), cfg, name in ((siglip, SIGLIP_CFG, "siglip"), (dino, DINO_CFG, "dino")):
        params = vit_params_from_timm(read_state_dict(paths["pt"]), cfg)
        joined = matmuls(cfg, params, Implementation())
        assert matmuls(cfg, params, split) == joined + 2 * DEPTH  # three q/k/v matmuls a block; now split from 1 row
        feat, normed, _ = run_ours(cfg, params, jnp.asarray(pixels), split)
        _close(f"{name} block -2 patches, split projections", feat, block)
        _close(f"{name} final norm, split projections", normed, final)


def test_dino_with_prefix_position_rows_is_folded(pixels):
    """timm's `no_embed_class=False` layout (pos_embed rows for cls + registers + patches) imports exactly."""
    model = timm_dino(seed=3, no_embed_class=False)
    state = _numpy_state(model)
    assert state["pos_embed"].shape == (1, 1 + REGISTERS + GRID * GRID, WIDTH)
    config = ViTConfig(**vit_config_from_timm(state, style="dinov2", heads=HEADS))
    assert config == DINO_CFG
    params = vit_params_from_timm(state, config)
    block, final, _ = _timm_outputs(model, pixels, IMAGENET_MEAN, IMAGENET_STD)
    feat, normed, _ = run_ours(config, params, jnp.asarray(pixels))
    _close("dino (prefix pos rows) block -2 patches", feat, block)
    _close("dino (prefix pos rows) final norm", normed, final)
    # Exported in the no_embed_class layout, which timm then reproduces exactly.
    exported = vit_params_to_timm(params, config)
    assert exported["pos_embed"].shape == (1, GRID * GRID, WIDTH)
    twin = timm_dino(no_embed_class=True)
    twin.load_state_dict({k: torch.from_numpy(v) for k, v in exported.items()}, strict=True)
    _close("dino (prefix pos rows) re-exported to timm, final norm",
           _timm_outputs(twin, pixels, IMAGENET_MEAN, IMAGENET_STD)[1], final, atol=1e-5)


def test_dino_518_checkpoint_resized_to_224_matches_timm_loader(pixels, tmp_path):
    """A 37x37-grid checkpoint imported at 224 px equals timm's own pretrained loading (its
    checkpoint_filter_fn resamples pos_embed bicubically) followed by timm's forward."""
    big = timm_dino(seed=4, img_size=518)
    path = tmp_path / "dino518.safetensors"
    safetensors_torch.save_file({k: v.contiguous() for k, v in big.state_dict().items()}, str(path))
    state = read_state_dict(path)
    config = ViTConfig(**vit_config_from_timm(state, style="dinov2", heads=HEADS, image_size=IMAGE))
    assert config == DINO_CFG
    with pytest.raises(ValueError, match=r"37x37 position grid.*resize_pos_embed=True"):
        vit_params_from_timm(state, config)
    params = vit_params_from_timm(state, config, resize_pos_embed=True)
    _assert_tree_matches_module(params, config)

    small = timm_dino(seed=5, img_size=IMAGE)  # other weights, all overwritten below
    filtered = checkpoint_filter_fn({k: v.clone() for k, v in big.state_dict().items()}, small)
    small.load_state_dict(filtered, strict=True)
    _close("dino 518->224 pos_embed vs timm checkpoint_filter_fn", params["pos_embed"],
           filtered["pos_embed"].numpy(), atol=1e-5)
    block, final, _ = _timm_outputs(small, pixels, IMAGENET_MEAN, IMAGENET_STD)
    feat, normed, _ = run_ours(config, params, jnp.asarray(pixels))
    _close("dino 518->224 block -2 patches", feat, block)
    _close("dino 518->224 final norm", normed, final)


@pytest.mark.parametrize("old, new, prefix, antialias", [
    ((37, 37), (16, 16), 5, True),    # DINOv2 published grid -> 224 px, with prefix rows kept
    ((37, 37), (16, 16), 0, False),
    ((16, 16), (24, 24), 1, True),    # upsampling
    ((16, 16), (23, 23), 0, False),
    ((12, 10), (7, 9), 0, True),      # non-square
])
def test_resample_matches_timm(old, new, prefix, antialias):
    pos = np.random.default_rng(7).normal(0.0, 0.5, (1, prefix + old[0] * old[1], 24)).astype(np.float32)
    want = resample_abs_pos_embed(torch.from_numpy(pos), new_size=list(new), old_size=list(old),
                                  num_prefix_tokens=prefix, interpolation="bicubic", antialias=antialias).numpy()
    got = resample_pos_embed(pos, new, old, num_prefix_tokens=prefix, antialias=antialias)
    assert got.dtype == np.float32
    _close(f"resample {old}->{new} prefix={prefix} antialias={antialias}", got, want, atol=1e-5)
    if old[0] == old[1]:  # square grids need no old_size
        np.testing.assert_array_equal(resample_pos_embed(pos, new, num_prefix_tokens=prefix, antialias=antialias), got)
    assert resample_pos_embed(pos, old, old, num_prefix_tokens=prefix) is pos  # unchanged size: as is


# ----------------------------------------------------------------------------------------------------
# Round trip


@pytest.mark.parametrize("which", ["siglip", "dino"])
def test_round_trip_is_exact(which, siglip, dino):
    model, paths, _ = siglip if which == "siglip" else dino
    config = SIGLIP_CFG if which == "siglip" else DINO_CFG
    state = read_state_dict(paths["safetensors"])
    params = vit_params_from_timm(state, config)
    back = vit_params_to_timm(params, config)
    assert set(back) == set(state)
    for key, value in state.items():
        assert back[key].dtype == value.dtype and back[key].shape == value.shape, key
        np.testing.assert_array_equal(back[key], value, err_msg=key)
    again = vit_params_from_timm(back, config)
    jax.tree_util.tree_map(np.testing.assert_array_equal, again, params)
    # With a prefix, both ways.
    prefixed = vit_params_to_timm(params, config, prefix="visual.trunk.")
    assert set(prefixed) == {"visual.trunk." + k for k in state}
    jax.tree_util.tree_map(np.testing.assert_array_equal,
                           vit_params_from_timm(prefixed, config, prefix="visual.trunk."), params)


# ----------------------------------------------------------------------------------------------------
# Errors


def test_file_errors_are_clear(siglip, tmp_path):
    _, paths, _ = siglip
    with pytest.raises(FileNotFoundError, match=r"nope\.safetensors does not exist; expected"):
        read_state_dict(tmp_path / "nope.safetensors")
    with pytest.raises(FileNotFoundError, match=r"nope\.pt does not exist"):
        read_state_dict(tmp_path / "nope.pt")
    weird = tmp_path / "weights.npz"
    weird.write_bytes(b"x")
    with pytest.raises(ValueError, match=r"weights\.npz has an unknown suffix '\.npz'; expected .*\.safetensors"):
        read_state_dict(weird)
    for kind in ("safetensors", "pt"):
        data = paths[kind].read_bytes()
        cut = tmp_path / f"cut{paths[kind].suffix}"
        cut.write_bytes(data[: len(data) // 2])
        with pytest.raises(ValueError, match=rf"cut\{paths[kind].suffix} is not a readable .*truncated or corrupt"):
            read_state_dict(cut)
        garbage = tmp_path / f"garbage{paths[kind].suffix}"
        garbage.write_bytes(b"\x00\x01 definitely not weights" * 10)
        with pytest.raises(ValueError, match="truncated or corrupt"):
            read_state_dict(garbage)
    not_sd = tmp_path / "list.pt"
    torch.save([torch.zeros(2)], not_sd)
    with pytest.raises(ValueError, match=r"holds a list; expected a state dict"):
        read_state_dict(not_sd)
    mixed = tmp_path / "mixed.pt"
    torch.save({"a": torch.zeros(2), "step": 3}, mixed)
    with pytest.raises(ValueError, match=r"step \(int\).*not tensors"):
        read_state_dict(mixed)


def test_mismatches_are_all_reported_at_once(siglip):
    _, paths, _ = siglip
    state = read_state_dict(paths["safetensors"])
    broken = dict(state)
    del broken["blocks.1.mlp.fc2.bias"]
    broken["blocks.2.attn.proj.weight"] = broken["blocks.2.attn.proj.weight"][:, :-1]
    broken["head.weight"] = np.zeros((10, WIDTH), np.float32)  # a classifier the ViT does not have
    broken["head.bias"] = np.zeros((10,), np.float32)
    with pytest.raises(ValueError) as info:
        vit_params_from_timm(broken, SIGLIP_CFG)
    msg = str(info.value)
    assert "missing keys: blocks.1.mlp.fc2.bias (32,)" in msg
    assert "wrong shapes: blocks.2.attn.proj.weight: shape (32, 31), expected (32, 32)" in msg
    assert "unexpected keys: head.weight (10, 32), head.bias (10,)" in msg
    # Allowing the classifier leaves exactly the two real problems.
    with pytest.raises(ValueError) as info:
        vit_params_from_timm(broken, SIGLIP_CFG, allow_unused=("head.",))
    assert "head." not in str(info.value) and "missing keys" in str(info.value)
    fixed = dict(state, **{k: broken[k] for k in ("head.weight", "head.bias")})
    params = vit_params_from_timm(fixed, SIGLIP_CFG, allow_unused=("head.",))
    assert "head" not in params
    # A config that disagrees with the checkpoint (registers, LayerScale) names every difference.
    with pytest.raises(ValueError) as info:
        vit_params_from_timm(state, DINO_CFG)
    msg = str(info.value)
    assert "cls_token (1, 1, 32)" in msg and "reg_token (1, 4, 32)" in msg and "blocks.0.ls1.gamma" in msg
    assert "attn_pool.latent" in msg
    # Keys outside the prefix are unexpected too.
    with pytest.raises(ValueError, match=r"missing keys: visual\.patch_embed\.proj\.weight"):
        vit_params_from_timm(state, SIGLIP_CFG, prefix="visual.")
    # Export checks the tree as well.
    params = vit_params_from_timm(state, SIGLIP_CFG)
    del params["blocks_0"]["attn"]["qkv"]["bias"]
    params["extra"] = {"kernel": np.zeros((2, 2))}
    with pytest.raises(ValueError, match=r"missing keys: blocks_0/attn/qkv/bias.*unexpected keys: extra/kernel"):
        vit_params_to_timm(params, SIGLIP_CFG)
    with pytest.raises(ValueError, match="attention-pool head and 5 prefix tokens"):
        vit_config_from_timm({**read_state_dict(paths["safetensors"]),
                              "cls_token": np.zeros((1, 1, WIDTH)), "reg_token": np.zeros((1, 4, WIDTH))},
                             style="siglip", heads=HEADS)


def test_exact_gelu_in_bf16_rounds_as_torch_does():
    """The DINOv2 blocks' and the projector's exact GELU on bf16 activations: PyTorch computes it in float32
    and rounds once, and so must `layers.gelu` (jax's own `nn.gelu` runs in bf16 and is further off)."""
    from cronus_jax.model.layers import gelu

    x = np.linspace(-6.0, 6.0, 4097, dtype=np.float32)
    x_bf16 = torch.from_numpy(x).to(torch.bfloat16)
    want = torch.nn.functional.gelu(x_bf16).float().numpy()
    got = np.asarray(gelu(jnp.asarray(x_bf16.float().numpy(), jnp.bfloat16), approximate=False).astype(jnp.float32))
    one_step = np.abs(want) * 2.0**-7 + 1e-6  # a bf16 step at each value (absolute in the far tail, ~1e-7)
    assert np.all(np.abs(got - want) <= one_step)
    assert np.mean(got == want) > 0.85  # nn.gelu's bf16 form: 57% the same
