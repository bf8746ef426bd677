"""The two ViT encoders (SigLIP and DINOv2 styles) and the fused featurizer.

Parameter names follow timm's layout (`patch_embed`, `blocks_i/attn/qkv`, `ls1/gamma`, `attn_pool`, ...)
so that importers map published weights one to one.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from cronus_jax.model.config import ViTConfig
from cronus_jax.model.layers import (Dtype, Implementation, LayerScale, Mlp, MultiHeadAttention, dense_init,
                                     layer_norm, rematerialized, run_layers)


def padded_token_count(images: int, tokens: int, attention_impl: str = "xla") -> int:
    """The token count a ViT's blocks run on: `tokens`, or the next multiple of 8 where images x tokens rows are
    not one. cuBLAS takes bf16 matmuls in row multiples of 8; on DINOv2's 261 tokens at batch 1, compiled for
    an NVIDIA GPU, XLA pads each of a block's four matmul inputs in a kernel of its own (bench/gpu_compile.py).
    Training batches are multiples of 8 already. With cuDNN's attention an odd count is always padded: jax
    differentiates it only for even sequence lengths ("Unsupported sequence length Q 261, KV 261", jax 0.10.2,
    compiling DINOv2's training step for a GPU), as it passes the kernel a bias placeholder."""
    if images * tokens % 8 == 0 and not (attention_impl == "cudnn" and tokens % 2):
        return tokens
    return -(-tokens // 8) * 8


class ViTBlock(nn.Module):
    """`folded_layer_scales`: the layer scales are already in the projection and fc2 weights (`fold_layer_scales`),
    so each residual add is the matmul's cuBLAS epilogue rather than a kernel of its own (inference: `Policy`)."""

    config: ViTConfig
    dtype: Dtype = jnp.float32
    attention_impl: str = "xla"
    folded_layer_scales: bool = False
    split_rows: int | None = None  # `layers.MultiHeadAttention`'s

    @nn.compact
    def __call__(self, x: jax.Array, key_length: int | None = None) -> jax.Array:
        """`key_length`: the tokens from it on are padding (`padded_token_count`): no token attends to them."""
        c = self.config

        def residual(y: jax.Array, name: str) -> jax.Array:
            scaled = c.layer_scale is not None and not self.folded_layer_scales
            return LayerScale(c.layer_scale, name=name)(y) if scaled else y

        h = layer_norm(c.norm_eps, self.dtype, "norm1")(x)
        attn = MultiHeadAttention(c.heads, self.dtype, attention_impl=self.attention_impl, split_rows=self.split_rows,
                                  name="attn")
        x = x + residual(attn(h, key_length=key_length), "ls1")
        h = layer_norm(c.norm_eps, self.dtype, "norm2")(x)
        return x + residual(Mlp(c.mlp_dim, c.gelu_approximate, self.dtype, name="mlp")(h), "ls2")


class AttentionPool(nn.Module):
    """SigLIP's multihead attention-pooling (MAP) head: one learned query over all tokens.

    CronusVLA never uses its output (the feature is an earlier block's patch tokens); it exists so the
    parameter tree, its count and published checkpoints match the encoder exactly. Under `jit` XLA drops
    the unused computation.
    """

    config: ViTConfig
    dtype: Dtype = jnp.float32
    attention_impl: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = self.config
        latent = self.param("latent", dense_init, (1, 1, c.width))
        latent = jnp.broadcast_to(latent.astype(x.dtype), (x.shape[0], 1, c.width))
        y = MultiHeadAttention(c.heads, self.dtype, attention_impl=self.attention_impl, name="attn")(latent, context=x)
        h = layer_norm(c.norm_eps, self.dtype, "norm")(y)
        return (y + Mlp(c.mlp_dim, c.gelu_approximate, self.dtype, name="mlp")(h))[:, 0]


class PatchEmbed(nn.Module):
    """Non-overlapping patches times one matrix: the stride-`patch` convolution as a reshape and a matmul.

    Parameters are nn.Conv's (`kernel` (p, p, C, width), `bias`), so checkpoints and importers are unchanged. As a
    convolution, cuDNN without autotuning ran the towers' kernel gradients slowly in the training step (BENCHMARKS.md,
    Training, "Measurements behind the settings"); as a matmul it is an ordinary GEMM.
    """

    width: int
    patch: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (N, H, W, C) with H and W multiples of `patch`. Returns (N, H/p * W/p, width), row-major patches."""
        n, h, w, channels = x.shape
        p = self.patch
        if h % p or w % p:
            raise ValueError(f"image of {h}x{w} pixels: expected a multiple of the patch size {p} on each side")
        kernel = self.param("kernel", dense_init, (p, p, channels, self.width))
        bias = self.param("bias", nn.initializers.zeros, (self.width,))
        patches = x.reshape(n, h // p, p, w // p, p, channels).transpose(0, 1, 3, 2, 4, 5)
        patches = patches.reshape(n, (h // p) * (w // p), p * p * channels)
        y = patches @ kernel.reshape(p * p * channels, self.width).astype(self.dtype)
        return y + bias.astype(self.dtype)


class ViT(nn.Module):
    """Patch-14 ViT. Returns the patch tokens (no class/register tokens) of block `feature_block`.

    `impl` (`layers.Implementation`): its `inference_layout` means the layer scales are folded into the weights
    (`ViTBlock`, `fold_layer_scales`).
    """

    config: ViTConfig
    impl: Implementation = Implementation()

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        """pixels: (N, H, W, 3) float in [0, 1], already at `config.image_size`."""
        c, impl = self.config, self.impl
        mean = jnp.asarray(c.pixel_mean, jnp.float32)
        std = jnp.asarray(c.pixel_std, jnp.float32)
        x = ((pixels.astype(jnp.float32) - mean) / std).astype(impl.dtype)
        x = PatchEmbed(c.width, c.patch_size, impl.dtype, name="patch_embed")(x)
        n = x.shape[0]
        pos = self.param("pos_embed", dense_init, (1, c.num_patches, c.width))
        x = x + pos.astype(x.dtype)
        # Prefix tokens carry no position embedding (timm's `no_embed_class` layout of DINOv2-reg).
        prefix = []
        if c.class_token:
            prefix.append(self.param("cls_token", nn.initializers.zeros, (1, 1, c.width)))
        if c.num_registers:
            prefix.append(self.param("reg_token", nn.initializers.zeros, (1, c.num_registers, c.width)))
        if prefix:
            prefix = jnp.concatenate(prefix, axis=1).astype(x.dtype)
            x = jnp.concatenate([jnp.broadcast_to(prefix, (n,) + prefix.shape[1:]), x], axis=1)

        tokens = x.shape[1]
        padded = padded_token_count(n, tokens, impl.attention)
        x = jnp.pad(x, ((0, 0), (0, padded - tokens), (0, 0)))
        key_length = tokens if padded > tokens else None

        block = rematerialized(ViTBlock, impl.remat, static_argnums=(2,))
        blocks = [block(c, impl.dtype, impl.attention, impl.inference_layout, impl.split_projection_rows,
                        name=f"blocks_{i}") for i in range(c.depth)]
        scan = impl.scan_layers and not self.is_initializing()
        split = c.feature_block % c.depth + 1
        x = run_layers(blocks[:split], x, key_length, scan=scan)
        feature = x[:, c.num_prefix_tokens:tokens]
        x = run_layers(blocks[split:], x, key_length, scan=scan)
        x = layer_norm(c.norm_eps, impl.dtype, "norm")(x[:, :tokens])
        if c.attention_pool:
            # One query: nothing for cuDNN to fuse, and jax differentiates its attention for even lengths only.
            AttentionPool(c, impl.dtype, "xla", name="attn_pool")(x)
        return feature


class FusedFeaturizer(nn.Module):
    """DINOv2 and SigLIP patch features of the same image, concatenated on channels (DINOv2 first)."""

    dino: ViTConfig
    siglip: ViTConfig
    impl: Implementation = Implementation()

    @nn.compact
    def __call__(self, pixels: jax.Array) -> jax.Array:
        def vit(config: ViTConfig, name: str) -> ViT:
            return ViT(config, self.impl, name=name)

        dino, siglip = vit(self.dino, "dino")(pixels), vit(self.siglip, "siglip")(pixels)
        return jnp.concatenate([dino, siglip], axis=-1)


def fold_layer_scales(vit_params: dict) -> dict:
    """A `ViT`'s parameters -> those of `ViT(..., Implementation(inference_layout=True))`, the same function: each block's layer
    scales multiplied into the output columns (and biases) of the matmul before them, `attn/proj` for `ls1` and
    `mlp/fc2` for `ls2`, in float32. A ViT without layer scales (SigLIP) is returned unchanged."""
    folded = dict(vit_params)
    for name, block in vit_params.items():
        if not (name.startswith("blocks_") and "ls1" in block):
            continue
        block = dict(block)
        for scale, parent, dense in (("ls1", "attn", "proj"), ("ls2", "mlp", "fc2")):
            gamma = jnp.asarray(block.pop(scale)["gamma"], jnp.float32)
            layer = block[parent][dense]
            block[parent] = {**block[parent], dense: {
                key: (jnp.asarray(value, jnp.float32) * gamma).astype(jnp.asarray(value).dtype)
                for key, value in layer.items()}}
        folded[name] = block
    return folded
