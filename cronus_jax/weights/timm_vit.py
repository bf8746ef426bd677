"""timm `VisionTransformer` checkpoints (SigLIP and DINOv2-reg layouts) <-> `ViT` parameters.

Pure numpy: `state` is a flat mapping from timm state-dict keys to arrays; torch is imported only to
read a PyTorch pickle (`files.read_state_dict`). Our tree mirrors timm's module names one to one:

    timm key                                   ours                                  transform
    patch_embed.proj.{weight,bias}             patch_embed/{kernel,bias}             OIHW -> HWIO
    pos_embed  (1, grid*grid, D)               pos_embed  (1, num_patches, D)        see below
    cls_token (1, 1, D), reg_token (1, R, D)   cls_token, reg_token                  -
    blocks.{i}.norm{1,2}.{weight,bias}         blocks_{i}/norm{1,2}/{scale,bias}     -
    blocks.{i}.attn.{qkv,proj}.{weight,bias}   blocks_{i}/attn/{qkv,proj}/...        (out, in) -> (in, out)
    blocks.{i}.ls{1,2}.gamma                   blocks_{i}/ls{1,2}/gamma              -
    blocks.{i}.mlp.{fc1,fc2}.{weight,bias}     blocks_{i}/mlp/{fc1,fc2}/...          (out, in) -> (in, out)
    norm.{weight,bias}                         norm/{scale,bias}                     -
    attn_pool.latent, attn_pool.{q,kv,proj}    attn_pool/latent, attn_pool/attn/...  (out, in) -> (in, out)
    attn_pool.norm, attn_pool.mlp.{fc1,fc2}    attn_pool/norm, attn_pool/mlp/...

timm's fused `qkv` (rows q|k|v, each heads x head_dim) and the MAP head's `kv` (rows k|v) use the same
row order as our `MultiHeadAttention`, so a transpose is all they need.

Position embeddings. Our ViT adds `pos_embed` to the patch tokens only and prepends the class and
register tokens without one: timm's `no_embed_class=True` layout (DINOv2-reg; SigLIP has no prefix
tokens, so there it is the same thing). A checkpoint with `no_embed_class=False` (pos_embed rows =
prefix tokens + grid^2, e.g. plain DINOv2 or a classic ViT) is imported by folding the prefix rows into
`cls_token` / `reg_token`, which is exact because those tokens are constants; it is then exported in the
`no_embed_class` layout. A grid of another size (DINOv2's published 37 x 37 at 518 px, for our 16 x 16 at
224 px) is resampled only when asked (`resize_pos_embed=True`), with `resample_pos_embed`: bicubic with
antialiasing, the default of timm's `resample_abs_pos_embed` (and so of timm's pretrained loading).

A classifier (`head.weight`), `fc_norm`, `norm_pre`, qk-norm or any other tensor the `ViT` lacks is
reported as unexpected, never dropped, unless the caller names its key prefix in `allow_unused`.
"""

from __future__ import annotations

import math
import re
from typing import Any, Mapping, Sequence

import numpy as np

from cronus_jax.model.config import HALF_MEAN, HALF_STD, IMAGENET_MEAN, IMAGENET_STD, ViTConfig
from cronus_jax.weights.layout import CONV, Missing, MisShaped, Rule, linear_rules, state_to_tree, tree_to_state

STYLES = ("siglip", "dinov2")
DINOV2_INIT_VALUES = 1e-5  # timm's LayerScale init for DINOv2; only an init value, never read on import


# ----------------------------------------------------------------------------------------------------
# Position-embedding resampling (timm's `resample_abs_pos_embed`, in numpy)


def _cubic(x: np.ndarray, a: float) -> np.ndarray:
    """Keys' cubic convolution kernel with parameter `a`, zero outside [-2, 2]."""
    x = np.abs(x)
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = (((x - 5.0) * x + 8.0) * x - 4.0) * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


def _resample_matrix(in_size: int, out_size: int, antialias: bool) -> np.ndarray:
    """(out_size, in_size) float64 weights of PyTorch's 1-D bicubic resampling, align_corners=False.

    antialias=True follows `F.interpolate(..., antialias=True)` (PIL's filter): the kernel (a = -0.5) is
    stretched by the downscale factor and each row's taps inside the input are renormalised to sum to 1.
    antialias=False is classic bicubic (a = -0.75) with edge pixels replicated.
    """
    scale = in_size / out_size
    m = np.zeros((out_size, in_size))
    if antialias:
        support = 2.0 * scale if scale >= 1.0 else 2.0
        inv = 1.0 / scale if scale >= 1.0 else 1.0
        for i in range(out_size):
            center = scale * (i + 0.5)
            lo = max(int(center - support + 0.5), 0)
            hi = min(int(center + support + 0.5), in_size)
            taps = np.arange(lo, hi)
            w = _cubic((taps - center + 0.5) * inv, a=-0.5)
            total = w.sum()
            m[i, lo:hi] = w / total if total != 0.0 else w
        return m
    for i in range(out_size):
        src = scale * (i + 0.5) - 0.5
        base = math.floor(src)
        t = src - base
        for offset in (-1, 0, 1, 2):
            m[i, min(max(base + offset, 0), in_size - 1)] += _cubic(np.asarray(t - offset), a=-0.75)
    return m


def resample_pos_embed(pos_embed: np.ndarray, new_size: Sequence[int], old_size: Sequence[int] | None = None,
                       *, num_prefix_tokens: int = 0, antialias: bool = True) -> np.ndarray:
    """Resizes a (1, prefix + h*w, D) position table's grid to new_size = (H, W) with bicubic resampling.

    The same computation as timm's `resample_abs_pos_embed(pos, new_size, old_size, num_prefix_tokens,
    interpolation='bicubic', antialias=antialias)`: the first `num_prefix_tokens` rows are kept as they
    are, the rest is read as a row-major (h, w) grid (square when `old_size` is None), resampled
    separably (rows, then columns) in float64 and cast back to the input dtype. An unchanged size is
    returned as is.
    """
    pos = np.asarray(pos_embed)
    if pos.ndim != 3 or pos.shape[0] != 1:
        raise ValueError(f"pos_embed has shape {pos.shape}; expected (1, tokens, width).")
    new_h, new_w = (int(s) for s in new_size)
    grid_rows = pos.shape[1] - num_prefix_tokens
    if old_size is None:
        side = math.isqrt(max(grid_rows, 0))
        if side * side != grid_rows:
            raise ValueError(f"pos_embed has {grid_rows} grid rows after {num_prefix_tokens} prefix rows, "
                             "not a square grid; expected old_size=(h, w).")
        old_size = (side, side)
    old_h, old_w = (int(s) for s in old_size)
    if old_h * old_w != grid_rows:
        raise ValueError(f"old_size={tuple(old_size)} does not match the {grid_rows} grid rows of pos_embed.")
    if (old_h, old_w) == (new_h, new_w):
        return pos
    prefix, grid = pos[:, :num_prefix_tokens], pos[0, num_prefix_tokens:]
    grid = grid.astype(np.float64).reshape(old_h, old_w, -1)
    rows, cols = _resample_matrix(old_h, new_h, antialias), _resample_matrix(old_w, new_w, antialias)
    out = np.einsum("Yy,Xx,yxd->YXd", rows, cols, grid).reshape(1, new_h * new_w, -1).astype(pos.dtype)
    return np.concatenate([prefix, out], axis=1) if num_prefix_tokens else out


# ----------------------------------------------------------------------------------------------------
# Config from shapes


def _block_indices(state: Mapping[str, Any], prefix: str) -> list[int]:
    pattern = re.compile(re.escape(prefix) + r"blocks\.(\d+)\.")
    return sorted({int(m.group(1)) for k in state if (m := pattern.match(k))})


def _square_side(n: int) -> int | None:
    side = math.isqrt(max(n, 0))
    return side if side > 0 and side * side == n else None


def _pos_grid(rows: int, num_prefix: int) -> tuple[int, int] | None:
    """(grid side, prefix rows) of a pos_embed with `rows` rows: patches only (timm no_embed_class=True,
    preferred when both readings fit) or one row per prefix token first (no_embed_class=False)."""
    side = _square_side(rows)
    if side is not None:
        return side, 0
    if num_prefix:
        side = _square_side(rows - num_prefix)
        if side is not None:
            return side, num_prefix
    return None


def vit_config_from_timm(state: Mapping[str, Any], *, style: str, heads: int = 16, image_size: int | None = None,
                         prefix: str = "") -> dict[str, Any]:
    """A timm ViT state dict -> `ViTConfig` keyword arguments, from the tensors' shapes.

    `style` picks what shapes cannot tell: 'siglip' (tanh-GELU, pixels normalised with mean = std = 0.5)
    or 'dinov2' (exact GELU, ImageNet mean/std). `heads` cannot be recovered from shapes either; 16 is
    right for both SigLIP so400m/14 and DINOv2-L/14. `image_size` defaults to the checkpoint's own
    (position grid x patch size); a different one needs `vit_params_from_timm(..., resize_pos_embed=True)`.
    A LayerScale in the checkpoint gets DINOv2's init value 1e-5 (an init value only: the imported gammas
    are what is used).
    """
    if style not in STYLES:
        raise ValueError(f"style={style!r}; expected one of {STYLES}.")
    required = ("patch_embed.proj.weight", "pos_embed", "blocks.0.mlp.fc1.weight")
    missing = [prefix + k for k in required if prefix + k not in state]
    if missing:
        raise ValueError(f"the state dict lacks {missing}; expected a timm VisionTransformer state dict"
                         f"{f' under prefix {prefix!r}' if prefix else ''}{_layout_hint(state, prefix)}.")
    patch = np.shape(state[prefix + "patch_embed.proj.weight"])
    if len(patch) != 4 or patch[2] != patch[3] or patch[1] != 3:
        raise ValueError(f"{prefix}patch_embed.proj.weight has shape {patch}; expected (width, 3, p, p).")
    width, patch_size = int(patch[0]), int(patch[2])
    indices = _block_indices(state, prefix)
    if indices != list(range(len(indices))):
        raise ValueError(f"the checkpoint's blocks are numbered {indices}; expected 0 .. depth-1 without gaps.")
    class_token = prefix + "cls_token" in state
    reg = state.get(prefix + "reg_token")
    num_registers = int(np.shape(reg)[1]) if reg is not None and len(np.shape(reg)) == 3 else 0
    num_prefix = int(class_token) + num_registers
    pos = np.shape(state[prefix + "pos_embed"])
    grid = _pos_grid(int(pos[1]), num_prefix) if len(pos) == 3 else None
    if grid is None:
        raise ValueError(f"{prefix}pos_embed has shape {pos}; expected (1, grid^2, width) or "
                         f"(1, {num_prefix} + grid^2, width).")
    mlp_dim = int(np.shape(state[prefix + "blocks.0.mlp.fc1.weight"])[0])
    attention_pool = prefix + "attn_pool.latent" in state
    if attention_pool:
        if num_prefix:
            raise ValueError(f"the checkpoint has an attention-pool head and {num_prefix} prefix tokens; "
                             "unsupported (timm's MAP head skips prefix tokens, our AttentionPool attends to all).")
        latent = np.shape(state[prefix + "attn_pool.latent"])
        if latent != (1, 1, width):
            raise ValueError(f"{prefix}attn_pool.latent has shape {latent}; expected (1, 1, {width}) "
                             "(one latent query).")
        pool_mlp = state.get(prefix + "attn_pool.mlp.fc1.weight")
        if pool_mlp is not None and np.shape(pool_mlp)[0] != mlp_dim:
            raise ValueError(f"{prefix}attn_pool.mlp.fc1.weight has {np.shape(pool_mlp)[0]} rows but the blocks' "
                             f"MLP has {mlp_dim}; expected equal (AttentionPool reuses mlp_dim).")
    siglip = style == "siglip"
    fields = dict(
        width=width,
        depth=len(indices),
        heads=int(heads),
        mlp_dim=mlp_dim,
        patch_size=patch_size,
        image_size=int(image_size) if image_size is not None else grid[0] * patch_size,
        class_token=class_token,
        num_registers=num_registers,
        layer_scale=DINOV2_INIT_VALUES if prefix + "blocks.0.ls1.gamma" in state else None,
        gelu_approximate=siglip,
        attention_pool=attention_pool,
        norm_eps=1e-6,
        pixel_mean=HALF_MEAN if siglip else IMAGENET_MEAN,
        pixel_std=HALF_STD if siglip else IMAGENET_STD,
    )
    ViTConfig(**fields).validate("vit")  # ConfigError is a ValueError
    return fields


def _layout_hint(state: Mapping[str, Any], prefix: str) -> str:
    if prefix + "register_tokens" in state or prefix + "mask_token" in state:
        return (" (this looks like an original facebookresearch DINOv2 file: convert it to timm's layout first, "
                "e.g. with timm's checkpoint_filter_fn)")
    return ""


# ----------------------------------------------------------------------------------------------------
# Tensors


def _rules(c: ViTConfig, prefix: str) -> list[Rule]:
    """Every tensor of a timm checkpoint for `c`, except pos_embed (handled on its own)."""
    d, m, p = c.width, c.mlp_dim, c.patch_size

    def linear(key: str, path: tuple[str, ...], out_f: int, in_f: int) -> list[Rule]:
        return linear_rules(prefix + key, path, out_f, in_f)

    def norm(key: str, path: tuple[str, ...]) -> list[Rule]:
        return [Rule(f"{prefix}{key}.weight", path + ("scale",), (d,)),
                Rule(f"{prefix}{key}.bias", path + ("bias",), (d,))]

    rules = [Rule(prefix + "patch_embed.proj.weight", ("patch_embed", "kernel"), (d, 3, p, p), CONV),
             Rule(prefix + "patch_embed.proj.bias", ("patch_embed", "bias"), (d,))]
    if c.class_token:
        rules.append(Rule(prefix + "cls_token", ("cls_token",), (1, 1, d)))
    if c.num_registers:
        rules.append(Rule(prefix + "reg_token", ("reg_token",), (1, c.num_registers, d)))
    for i in range(c.depth):
        b, ours = f"blocks.{i}", f"blocks_{i}"
        rules += norm(f"{b}.norm1", (ours, "norm1"))
        rules += linear(f"{b}.attn.qkv", (ours, "attn", "qkv"), 3 * d, d)
        rules += linear(f"{b}.attn.proj", (ours, "attn", "proj"), d, d)
        if c.layer_scale is not None:
            rules.append(Rule(f"{prefix}{b}.ls1.gamma", (ours, "ls1", "gamma"), (d,)))
        rules += norm(f"{b}.norm2", (ours, "norm2"))
        rules += linear(f"{b}.mlp.fc1", (ours, "mlp", "fc1"), m, d)
        rules += linear(f"{b}.mlp.fc2", (ours, "mlp", "fc2"), d, m)
        if c.layer_scale is not None:
            rules.append(Rule(f"{prefix}{b}.ls2.gamma", (ours, "ls2", "gamma"), (d,)))
    rules += norm("norm", ("norm",))
    if c.attention_pool:
        rules.append(Rule(prefix + "attn_pool.latent", ("attn_pool", "latent"), (1, 1, d)))
        rules += linear("attn_pool.q", ("attn_pool", "attn", "q"), d, d)
        rules += linear("attn_pool.kv", ("attn_pool", "attn", "kv"), 2 * d, d)
        rules += linear("attn_pool.proj", ("attn_pool", "attn", "proj"), d, d)
        rules += norm("attn_pool.norm", ("attn_pool", "norm"))
        rules += linear("attn_pool.mlp.fc1", ("attn_pool", "mlp", "fc1"), m, d)
        rules += linear("attn_pool.mlp.fc2", ("attn_pool", "mlp", "fc2"), d, m)
    return rules


def _as_config(config: ViTConfig | Mapping[str, Any]) -> ViTConfig:
    if isinstance(config, Mapping):
        config = ViTConfig(**config)
    config.validate("vit")
    return config


def vit_params_from_timm(state: Mapping[str, Any], config: ViTConfig | Mapping[str, Any], prefix: str = "", *,
                         allow_unused: Sequence[str] = (), resize_pos_embed: bool = False) -> dict[str, Any]:
    """A flat timm state dict -> the exact `ViT(config)` parameter tree (numpy, dtypes kept).

    Every key of `state` must be used: keys outside `prefix` or without a place in the ViT (a classifier
    `head.*`, `fc_norm.*`, ...) are unexpected unless they start with one of `allow_unused` (full keys,
    prefix included). `resize_pos_embed=True` resamples a square position grid of another size to the
    config's (see `resample_pos_embed`); without it a size mismatch is an error. Every missing key,
    unexpected key and shape mismatch is collected and raised as one ValueError.
    """
    c = _as_config(config)
    pos_key = prefix + "pos_embed"
    params, report = state_to_tree({k: v for k, v in state.items() if k != pos_key}, _rules(c, prefix),
                                   allow_unused=allow_unused)
    if pos_key not in state:
        report.missing.append(Missing(pos_key, (1, c.num_patches, c.width)))
    else:
        pos, problem = _import_pos_embed(pos_key, np.asarray(state[pos_key]), c, params, resize_pos_embed)
        if problem:
            report.mis_shaped.append(problem)
        else:
            params["pos_embed"] = pos
    what = "The timm checkpoint does not match the ViTConfig"
    if report.missing or report.unexpected:
        what += _layout_hint(state, prefix)
    report.raise_if_any(what)
    return params


def _import_pos_embed(key: str, pos: np.ndarray, c: ViTConfig, params: dict[str, Any], resize: bool
                      ) -> tuple[np.ndarray | None, MisShaped | None]:
    """(our pos_embed, None) or (None, what is wrong). Folds prefix rows into the already imported
    cls/reg tokens (timm no_embed_class=False) and resamples the grid when `resize`."""
    expected = (1, c.num_patches, c.width)
    grid_side = c.image_size // c.patch_size
    if pos.ndim != 3 or pos.shape[0] != 1 or pos.shape[2] != c.width:
        return None, MisShaped(key, pos.shape, expected)
    grid = _pos_grid(pos.shape[1], c.num_prefix_tokens)
    if grid is None:
        return None, MisShaped(key, pos.shape, expected, f"shape {pos.shape} is neither a square grid nor "
                               f"{c.num_prefix_tokens} prefix rows plus a square grid; expected {expected}")
    side, prefix_rows = grid
    if prefix_rows:
        # Constant tokens: adding their position row once, here, is what timm does at every forward.
        start = 0
        for name, count in (("cls_token", int(c.class_token)), ("reg_token", c.num_registers)):
            if count and name in params:
                params[name] = params[name] + pos[:, start:start + count]
            start += count
        pos = pos[:, prefix_rows:]
    if side != grid_side:
        if not resize:
            return None, MisShaped(key, pos.shape, expected, (
                f"a {side}x{side} position grid ({pos.shape[1]} rows), expected {grid_side}x{grid_side} for "
                f"image_size={c.image_size}; pass resize_pos_embed=True to resample it bicubically"))
        pos = resample_pos_embed(pos, (grid_side, grid_side))
    return pos, None


def vit_params_to_timm(params: Mapping[str, Any], config: ViTConfig | Mapping[str, Any], prefix: str = ""
                       ) -> dict[str, np.ndarray]:
    """The inverse of `vit_params_from_timm`: a `ViT` tree -> a flat timm state dict (numpy), in the
    `no_embed_class` layout, without any classifier head. Missing, mis-shaped and unexpected parameters
    are collected and raised as one ValueError."""
    c = _as_config(config)
    rules = _rules(c, prefix) + [Rule(prefix + "pos_embed", ("pos_embed",), (1, c.num_patches, c.width))]
    state, report = tree_to_state(params, rules)
    report.raise_if_any("The ViT parameters do not match the ViTConfig")
    return state
