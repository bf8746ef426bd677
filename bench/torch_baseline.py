"""PyTorch baseline: the same CronusVLA control step and post-training step as bench/inference.py and
bench/train_step.py, written the way a PyTorch user would (timm ViTs, transformers Qwen2/Llama with SDPA
attention, a DiT written here), to be timed in the same call on the same card.

    python bench/torch_baseline.py --variants qwen05b llama7b --batches 1 8 64 --out torch_inference.json
    python bench/torch_baseline.py --train --train_batches 8 16 32 --jax_flops_json train.json --out torch_train.json
    python bench/torch_baseline.py --train --train_checkpointing --train_batches 64 96 --out torch_train_ckpt.json

Inference step (inference.step.act_step): both ViTs on the current frame (patch tokens of the second-to-last
block), the fused-GELU projector, the LLM on [first prompt token, 256 patches, rest of the 32-token
prompt], the last position's hidden state (no LM head), the FIFO of M - 1 past features, modulator + DiT
under 10 DDIM steps with guidance 1.5 (conditional and unconditional passes batched as 2B), the adaptive
ensemble over 7 chunks. Random bf16 weights (the modules' own init), inference_mode.
Training step (cronus.post_train_loss + AdamW): the current frame through the backbone with gradients, the
M - 1 past frames under no_grad, epsilon-MSE over repeated_steps draws per sample, grad clip 1.0, fused
AdamW on fp32 master weights under bf16 autocast.
Modes: `eager`, and `compile` (torch.compile per stage; the mode string is in every row).
Running out of memory ends a batch sweep, marking the largest batch that fits; any other error, or no batch
measured at all, makes the bench exit non-zero after printing its rows.
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import timm
import torch
import torch.nn.functional as F
import torch.utils.checkpoint
import transformers
from timm.models.vision_transformer import VisionTransformer
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# Only config dataclasses and numpy schedule helpers: nothing here starts a JAX backend on the GPU.
from cronus_jax.model.config import CronusConfig, LLMConfig, ViTConfig  # noqa: E402
from cronus_jax.model.diffusion import beta_schedule, respaced_timesteps  # noqa: E402
from cronus_jax.model.presets import model_preset  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import gib, print_table, write_result  # noqa: E402
from spread import spread  # noqa: E402
from sweep import is_out_of_memory  # noqa: E402

PROMPT_TOKENS = 32  # bench/inference.py's prompt length
TRAIN_PROMPT_TOKENS = 64  # bench/train_step.py's synthetic batch
ENSEMBLE_HORIZON = 7  # bench/inference.py's ensemble_init(batch, 7, ...)


# ---------------------------------------------------------------------------------------------------- model

def build_vit(c: ViTConfig) -> VisionTransformer:
    """timm ViT cut after the feature block: the last block, final norm and SigLIP's MAP head are never
    read (XLA drops them from the JAX step), so they are not built. Prefix tokens get no position
    embedding (no_embed_class), as in vision.py."""
    vit = VisionTransformer(
        img_size=c.image_size, patch_size=c.patch_size, embed_dim=c.width, depth=c.feature_block % c.depth + 1,
        num_heads=c.heads, mlp_ratio=(c.mlp_dim + 0.5) / c.width,  # timm takes int(width * ratio)
        class_token=c.class_token, reg_tokens=c.num_registers, no_embed_class=True, init_values=c.layer_scale,
        global_pool="", num_classes=0, act_layer="gelu_tanh" if c.gelu_approximate else "gelu",
        norm_layer=functools.partial(nn.LayerNorm, eps=c.norm_eps))
    vit.norm = nn.Identity()
    return vit


def build_llm(c: LLMConfig) -> nn.Module:
    """transformers' base model (no LM head: the step never computes logits), random init, SDPA."""
    kw = dict(vocab_size=c.vocab_size, hidden_size=c.width, num_hidden_layers=c.depth, num_attention_heads=c.heads,
              num_key_value_heads=c.kv_heads, intermediate_size=c.mlp_dim, rms_norm_eps=c.norm_eps,
              rope_parameters={"rope_type": "default", "rope_theta": c.rope_theta},
              tie_word_embeddings=c.tie_embeddings, attn_implementation="sdpa")
    if c.family == "qwen2":  # Qwen2 always has q/k/v biases
        return transformers.Qwen2Model(transformers.Qwen2Config(**kw))
    return transformers.LlamaModel(transformers.LlamaConfig(attention_bias=c.qkv_bias, **kw))


class Backbone(nn.Module):
    def __init__(self, c: CronusConfig):
        super().__init__()
        self.vits = nn.ModuleList([build_vit(c.dino), build_vit(c.siglip)])  # DINOv2 first, as FusedFeaturizer
        for i, vc in enumerate((c.dino, c.siglip)):
            self.register_buffer(f"mean{i}", torch.tensor(vc.pixel_mean).view(1, 3, 1, 1), persistent=False)
            self.register_buffer(f"std{i}", torch.tensor(vc.pixel_std).view(1, 3, 1, 1), persistent=False)
        v, d = c.vision_width, c.llm.width
        self.projector = nn.Sequential(nn.Linear(v, 4 * v), nn.GELU(), nn.Linear(4 * v, d), nn.GELU(), nn.Linear(d, d))
        self.llm = build_llm(c.llm)

    def forward(self, pixels: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """pixels (N, 3, S, S) in [0, 1], ids (N, T) -> the feature (N, D) at the last (cognition) position."""
        dtype = self.projector[0].weight.dtype
        feats = []
        for i, vit in enumerate(self.vits):
            x = ((pixels.float() - getattr(self, f"mean{i}").float()) / getattr(self, f"std{i}").float()).to(dtype)
            feats.append(vit.forward_features(x)[:, vit.num_prefix_tokens:])
        patches = self.projector(torch.cat(feats, dim=-1))
        text = self.llm.embed_tokens(ids)
        embeds = torch.cat([text[:, :1], patches.to(text.dtype), text[:, 1:]], dim=1)
        # Every benchmark prompt is full length, so no padding mask: SDPA runs its plain causal path.
        return self.llm(inputs_embeds=embeds, use_cache=False).last_hidden_state[:, -1]


class Attention(nn.Module):
    """Fused-qkv self-attention, or cross-attention (q from x, kv from the condition), through SDPA."""

    def __init__(self, width: int, heads: int, cross: bool):
        super().__init__()
        self.heads = heads
        self.qkv = None if cross else nn.Linear(width, 3 * width)
        self.q, self.kv = (nn.Linear(width, width), nn.Linear(width, 2 * width)) if cross else (None, None)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        b, t, w = x.shape
        if context is None:
            q, k, v = self.qkv(x).view(b, t, 3, self.heads, -1).permute(2, 0, 3, 1, 4)
        else:
            q = self.q(x).view(b, t, self.heads, -1).transpose(1, 2)
            k, v = self.kv(context).view(b, context.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, t, w))


class DiTBlock(nn.Module):
    def __init__(self, width: int, heads: int, mlp_ratio: float, eps: float):
        super().__init__()
        self.norms = nn.ModuleList([nn.LayerNorm(width, eps, elementwise_affine=False) for _ in range(3)])
        self.attn, self.cross_attn = Attention(width, heads, False), Attention(width, heads, True)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norms[0](x))
        x = x + self.cross_attn(self.norms[1](x), context)
        return x + self.mlp(self.norms[2](x))


class Head(nn.Module):
    """Uncondition + modulator (past_proj, DIV) + DiT, as cronus.predict_noise / modulator.py / dit.py."""

    def __init__(self, c: CronusConfig):
        super().__init__()
        d, dc, w, n = c.llm.width, c.decoder, c.decoder.width, c.num_div_chunks
        self.n, self.chunk = n, d // n
        self.uncondition = nn.Parameter(0.02 * torch.randn(c.num_frames, d))
        self.div, self.chunk_proj = nn.Linear(d, n * self.chunk), nn.Linear(self.chunk, w)
        self.past_proj = nn.Linear(d, w)
        self.cond_pos = nn.Parameter(w**-0.5 * torch.randn(c.num_condition_tokens, w))
        self.action_embedder = nn.Linear(dc.action_dim, w)
        self.t_fc1, self.t_fc2 = nn.Linear(256, w), nn.Linear(w, w)
        self.pos_embed = nn.Parameter(w**-0.5 * torch.randn(dc.chunk_length + 1, w))
        self.blocks = nn.ModuleList([DiTBlock(w, dc.heads, dc.mlp_ratio, dc.norm_eps) for _ in range(dc.depth)])
        self.final_norm = nn.LayerNorm(w, dc.norm_eps, elementwise_affine=False)
        self.final = nn.Linear(w, dc.action_dim)
        self.scale = c.diffusion.guidance_scale
        self.checkpoint_blocks = False  # set by enable_checkpointing

    def modulate(self, f: torch.Tensor) -> torch.Tensor:
        """(B, M, D) oldest first -> condition tokens (B, M - 1 + n, width)."""
        cur = F.gelu(self.div(f[:, -1])).view(f.shape[0], self.n, self.chunk)
        return torch.cat([self.past_proj(f[:, :-1]), self.chunk_proj(cur)], dim=1) + self.cond_pos

    def predict_noise(self, x, t, chunk, uncond) -> torch.Tensor:
        """noisy (B, K, A), t (B,), feature chunk (B, M, D), uncond (B,) bool -> eps (B, K, A) float32."""
        chunk = torch.where(uncond[:, None, None], self.uncondition.to(chunk.dtype), chunk)
        context = self.modulate(chunk)
        half = 128  # DiT's 256-dim [cos | sin] timestep features
        freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
        args = t.float()[:, None] * freqs
        dtype = self.final.weight.dtype
        step = self.t_fc2(F.silu(self.t_fc1(torch.cat([args.cos(), args.sin()], dim=-1).to(dtype))))
        h = torch.cat([step[:, None], self.action_embedder(x.to(dtype))], dim=1) + self.pos_embed
        for block in self.blocks:
            if self.checkpoint_blocks and torch.is_grad_enabled():
                h = torch.utils.checkpoint.checkpoint(block, h, context, use_reentrant=False)
            else:
                h = block(h, context)
        return self.final(self.final_norm(h))[:, 1:].float()


class Cronus(nn.Module):
    def __init__(self, c: CronusConfig):
        super().__init__()
        self.config = c
        self.backbone, self.head = Backbone(c), Head(c)
        d = c.diffusion  # training's q_sample table (float64 schedule, as diffusion.make_schedule)
        betas = torch.tensor(beta_schedule(d.beta_schedule, d.train_steps))
        self.register_buffer("train_acp", torch.cumprod(1 - betas, 0).float(), persistent=False)


def enable_checkpointing(model: Cronus) -> None:
    """Activation checkpointing as a PyTorch user turns it on: timm's and transformers' own switches for the ViT
    and LLM blocks, and torch.utils.checkpoint around each DiT block. Each block keeps only its inputs and
    recomputes the rest in the backward pass, which lets a larger batch fit (the JAX step's remat)."""
    for vit in model.backbone.vits:
        vit.set_grad_checkpointing(True)
    llm = model.backbone.llm
    if hasattr(llm, "activation_checkpointing_enable"):  # transformers 5's name; 4's is deprecated there
        llm.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
    else:
        llm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    model.head.checkpoint_blocks = True


def ddim_plan(c: CronusConfig, device) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per DDIM step (highest first): the original timestep and sqrt coefficients, from the same float64
    schedule as diffusion.make_schedule, as device tensors so one compiled graph serves every step."""
    d = c.diffusion
    acp = torch.tensor(beta_schedule(d.beta_schedule, d.train_steps), dtype=torch.float64)
    acp = torch.cumprod(1 - acp, 0)
    ts = respaced_timesteps(d.train_steps, d.sample_steps)
    plan = []
    for i in reversed(range(len(ts))):
        a, prev = acp[ts[i]].item(), acp[ts[i - 1]].item() if i > 0 else 1.0
        coef = torch.tensor([math.sqrt(a), math.sqrt(1 - a), math.sqrt(prev), math.sqrt(1 - prev)], device=device)
        plan.append((torch.tensor(int(ts[i]), device=device), coef))
    return plan


# ---------------------------------------------------------------------------------------------------- inference

def encode_stage(model: Cronus, images, ids, history, count):
    """Backbone on the current frame, FIFO chunk (step.fifo_chunk's front padding), doubled for guidance."""
    current = model.backbone(images, ids)
    p = history.shape[1]
    first_real = p - count
    oldest = history.gather(1, first_real.clamp(max=p - 1)[:, None, None].expand(-1, 1, history.shape[2]))[:, 0]
    oldest = torch.where((count > 0)[:, None], oldest, current.to(history.dtype))
    real = torch.arange(p, device=count.device)[None] >= first_real[:, None]
    past = torch.where(real[..., None], history, oldest[:, None])
    chunk = torch.cat([past, current[:, None].to(past.dtype)], dim=1)
    dc = model.config.decoder
    noise = torch.randn(images.shape[0], dc.chunk_length, dc.action_dim, device=images.device)
    return current, torch.cat([chunk, chunk]), noise


def denoise_stage(model: Cronus, x, chunk2, t, coef):
    """One guided DDIM step (eta 0): conditional and unconditional rows in one 2B DiT call."""
    b = x.shape[0]
    uncond = torch.arange(2 * b, device=x.device) >= b
    eps = model.head.predict_noise(torch.cat([x, x]), t.expand(2 * b), chunk2, uncond)
    eps = eps[b:] + model.head.scale * (eps[:b] - eps[b:])
    return coef[2] * (x - coef[1] * eps) / coef[0] + coef[3] * eps


def finish_stage(x, current, history, count, chunks, ecount, alpha: float = 0.1):
    """inference.actions.ensemble_step over the stored chunks, then step.fifo_push."""
    h = chunks.shape[1]
    chunks = torch.cat([x[:, None].float(), chunks[:, :-1]], dim=1)
    ecount = (ecount + 1).clamp(max=h)
    age = torch.arange(h, device=x.device)
    preds = chunks[:, age, age.clamp(max=x.shape[1] - 1)]  # a chunk made i steps ago gives its i-th action
    newest = preds[:, :1]
    cosine = (preds * newest).sum(-1) / (preds.norm(dim=-1) * newest.norm(dim=-1) + 1e-7)
    logits = torch.where(age[None] < ecount[:, None], alpha * cosine, -torch.inf)
    action = (torch.softmax(logits, -1)[..., None] * preds).sum(1)
    history = torch.cat([history[:, 1:], current[:, None].to(history.dtype)], dim=1)
    return action, history, (count + 1).clamp(max=history.shape[1]), chunks, ecount


def timed(fn, sync, warmup: int, iters: int) -> tuple[list[float], float]:
    """Per-step wall time, synchronised after each step as bench/inference.py's block_until_ready;
    also the first call's time (compilation, in compile mode)."""
    t0 = time.perf_counter()
    fn()
    sync()
    first = time.perf_counter() - t0
    for _ in range(warmup - 1):
        fn()
        sync()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return times, first


def summary(times: list[float]) -> dict:
    median, p10, p90 = spread(times, 1e3)
    return {"median_ms": median, "p10_ms": p10, "p90_ms": p90}


def peak_gib(device) -> float | None:
    """Peak allocated GiB, or None on CPU, where torch keeps no statistics (keeps the JSON strict)."""
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None


def reset_peak(device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def sync_fn(device):
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


def mark_graph_step(mode: str, device) -> None:
    """Under CUDA graphs (compile mode on the GPU): a new step begins, so the last replay's outputs may be
    overwritten."""
    if mode == "compile" and device.type == "cuda":
        torch.compiler.cudagraph_mark_step_begin()


def denoise_all(denoise, plan, x, chunk2):
    """The guided DDIM steps of `plan`, highest timestep first, from noise `x`."""
    for t, coef in plan:
        x = denoise(x, chunk2, t, coef)
    return x


def part_times_ms(encode, denoise, plan, images, ids, state, mode: str, device, iters: int) -> dict[str, float]:
    """Median ms of the step's two halves, as bench/inference.py's --parts, with the step's own compiled stages (no
    graph is built again): the current frame's backbone pass (with the FIFO's few gathers), and the 10 guided DDIM
    steps over that frame's feature chunk."""
    def backbone():
        mark_graph_step(mode, device)
        return encode(images, ids, state[0], state[1])

    _, chunk2, noise = backbone()
    chunk2, noise = chunk2.clone(), noise.clone()  # outlive the next replay of the backbone's graph

    def sampler():
        mark_graph_step(mode, device)
        return denoise_all(denoise, plan, noise, chunk2)

    sync = sync_fn(device)
    return {"backbone_ms": 1e3 * statistics.median(timed(backbone, sync, warmup=3, iters=iters)[0]),
            "sampler_ms": 1e3 * statistics.median(timed(sampler, sync, warmup=3, iters=iters)[0])}


def bench_inference(variant: str, args, device) -> list[dict]:
    c = CronusConfig.from_dict(model_preset(variant))
    with torch.device(device):
        model = Cronus(c).to(torch.bfloat16).eval()
    weight_bytes = sum(p.numel() * p.element_size() for p in model.parameters())
    plan = ddim_plan(c, device)
    rows = []
    for mode in args.modes:
        torch._dynamo.reset()
        stages = [functools.partial(encode_stage, model), functools.partial(denoise_stage, model), finish_stage]
        if mode == "compile":
            stages = [torch.compile(s, mode=args.compile_mode, dynamic=False) for s in stages]
        encode, denoise, finish = stages
        for batch in args.batches:
            base = {"framework": "torch", "mode": mode, "variant": variant, "batch": batch,
                    "compile_mode": args.compile_mode if mode == "compile" else None}
            try:
                with torch.inference_mode():
                    s = c.image_size
                    images = torch.rand(batch, 3, s, s, device=device)
                    ids = torch.randint(0, min(1000, c.llm.vocab_size), (batch, PROMPT_TOKENS), device=device)
                    state = [torch.zeros(batch, c.num_past_frames, c.llm.width, device=device, dtype=torch.bfloat16),
                             torch.zeros(batch, dtype=torch.long, device=device),
                             torch.zeros(batch, ENSEMBLE_HORIZON, c.decoder.chunk_length, c.decoder.action_dim,
                                         device=device),
                             torch.zeros(batch, dtype=torch.long, device=device)]

                    def step():
                        mark_graph_step(mode, device)
                        current, chunk2, x = encode(images, ids, state[0], state[1])
                        x = denoise_all(denoise, plan, x, chunk2)
                        action, *new = finish(x, current, state[0], state[1], state[2], state[3])
                        # CUDA-graph outputs are overwritten by the next replay; the carried state must not be.
                        state[:] = [v.clone() for v in new] if mode == "compile" else new
                        return action

                    reset_peak(device)
                    times, first = timed(step, sync_fn(device), warmup=3, iters=args.iters)
                    row = {**base, **summary(times), "steps_per_s": batch / statistics.median(times),
                           "first_step_s": first, "weight_bytes": weight_bytes, "peak_memory_gib": peak_gib(device)}
                    if args.parts:
                        try:  # the step's row stands even where timing its halves alone fails
                            row.update(part_times_ms(encode, denoise, plan, images, ids, state, mode, device,
                                                     args.iters))
                        except Exception as e:
                            row["parts_error"] = f"{type(e).__name__}: {str(e)[:300]}"
            except Exception as e:  # a compile failure or OOM is a result; larger batches are skipped
                row = {**base, "error": type(e).__name__, "message": str(e)[:300]}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if "error" in row:
                break
    del model
    gc.collect()
    return rows


# ---------------------------------------------------------------------------------------------------- training

def head_loss(model: Cronus, chunk, actions):
    """cronus.diffusion_loss: repeated_steps (noise, timestep, guidance-drop) draws per sample."""
    d = model.config.diffusion
    chunk = chunk.repeat_interleave(d.repeated_steps, 0)
    x0 = actions.float().repeat_interleave(d.repeated_steps, 0)
    n = x0.shape[0]
    noise = torch.randn_like(x0)
    t = torch.randint(0, d.train_steps, (n,), device=x0.device)
    drop = torch.rand(n, device=x0.device) < d.cfg_dropout
    acp = model.train_acp[t][:, None, None]
    eps = model.head.predict_noise(acp.sqrt() * x0 + (1 - acp).sqrt() * noise, t, chunk, drop)
    return F.mse_loss(eps, noise)


def analytic_flops(model: Cronus, batch: int) -> float:
    """6 x N x tokens for the trained passes (current frame through the backbone, the DiT's repeats) +
    2 x N x tokens for the frozen past frames' forward; N counts Linear/Conv weights only (embedding
    lookups, attention scores (~4% of the backbone's matmul work at these lengths) and elementwise work
    are left out, so MFU reads a little low). The modulator and the DiT's cross-attention K/V projections
    are counted at the DiT's sequence length, K + 1, which over-counts by under 0.1% of the total."""
    c = model.config

    def dense(module):
        return sum(m.weight.numel() for m in module.modules() if isinstance(m, (nn.Linear, nn.Conv2d)))

    p, bb = c.dino.num_patches, model.backbone
    frame = (dense(bb.vits[0]) * (p + c.dino.num_prefix_tokens) + dense(bb.vits[1]) * (p + c.siglip.num_prefix_tokens)
             + dense(bb.projector) * p + dense(bb.llm) * (p + TRAIN_PROMPT_TOKENS))
    head = dense(model.head) * (c.decoder.chunk_length + 1) * c.diffusion.repeated_steps
    return float(batch * (6 * frame + 2 * c.num_past_frames * frame + 6 * head))


def bench_train(variant: str, args, device, matmul_rate: float) -> list[dict]:
    c = CronusConfig.from_dict(model_preset(variant))
    jax_flops = {}
    if args.jax_flops_json:
        for r in json.loads(Path(args.jax_flops_json).read_text()).get("rows", []):
            if r.get("variant", variant) == variant and "flops" in r:
                jax_flops[r["per_device_batch"]] = r["flops"]
    with torch.device(device):
        model = Cronus(c).train()  # fp32 master weights
    if args.train_checkpointing:
        enable_checkpointing(model)
    params = [p for p in model.parameters()]
    opt = torch.optim.AdamW(params, lr=4e-5, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0,
                            fused=device.type == "cuda")
    rows = []
    for mode in args.modes:
        torch._dynamo.reset()
        backbone, loss_fn = model.backbone, functools.partial(head_loss, model)
        if mode == "compile":  # backbone graphs (with and without grad) and the loss graph, fwd + bwd
            backbone = torch.compile(backbone, mode=args.train_compile_mode, dynamic=False)
            loss_fn = torch.compile(loss_fn, mode=args.train_compile_mode, dynamic=False)
        for batch in args.train_batches:
            base = {"framework": "torch", "mode": mode, "variant": variant, "stage": "post_train",
                    "per_device_batch": batch, "compile_mode": args.train_compile_mode if mode == "compile" else None,
                    "checkpointing": args.train_checkpointing}
            try:
                m, s = c.num_frames, c.image_size
                images = torch.randint(0, 255, (batch, m, 3, s, s), dtype=torch.uint8, device=device)
                ids = torch.randint(0, min(1000, c.llm.vocab_size), (batch, TRAIN_PROMPT_TOKENS), device=device)
                actions = torch.rand(batch, c.decoder.chunk_length, c.decoder.action_dim, device=device) * 2 - 1

                def step():
                    pixels = images.float() / 255.0
                    with torch.autocast(device.type, dtype=torch.bfloat16):
                        current = backbone(pixels[:, -1], ids)
                        with torch.no_grad():  # the past frames build no backward pass at all
                            past = backbone(pixels[:, :-1].flatten(0, 1), ids.repeat_interleave(m - 1, 0))
                        chunk = torch.cat([past.view(batch, m - 1, -1), current[:, None].to(past.dtype)], dim=1)
                        loss = loss_fn(chunk, actions)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(params, 1.0)
                    opt.step()
                    opt.zero_grad(set_to_none=True)
                    return loss

                reset_peak(device)
                times, first = timed(step, sync_fn(device), warmup=2, iters=args.iters)
                median, p10, p90 = spread(times)
                if batch in jax_flops:
                    flops, source = jax_flops[batch], "jax"
                else:
                    flops, source = analytic_flops(model, batch), "analytic"
                row = {**base, "median_s": median, "p10_s": p10, "p90_s": p90,
                       "samples_per_s": batch / median, "first_step_s": first, "flops": flops, "flops_source": source,
                       "mfu_measured_peak": flops / median / matmul_rate, "peak_memory_gib": peak_gib(device)}
            except Exception as e:  # out of memory marks the largest batch that fits
                row = {**base, "error": type(e).__name__, "message": str(e)[:300]}
                opt.zero_grad(set_to_none=True)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if "error" in row:
                break
    gc.collect()  # the model and optimiser go with this frame
    return rows


# ---------------------------------------------------------------------------------------------------- main

def matmul_rate(device) -> float:
    """Measured dense bf16 matmul FLOP/s (the MFU denominator, as bench/inference.py's device_ceilings)."""
    size = 8192 if device.type == "cuda" else 512
    a, b = (torch.randn(size, size, device=device, dtype=torch.bfloat16) for _ in range(2))
    sync = sync_fn(device)
    a @ b
    sync()
    per_call = []
    for _ in range(7):  # ten back to back per wait, as bench/inference.py's back_to_back_seconds
        t0 = time.perf_counter()
        for _ in range(10):
            a @ b
        sync()
        per_call.append((time.perf_counter() - t0) / 10)
    return 2 * size**3 / statistics.median(per_call)


def _by_kind(train, inference):
    """A cell of a training row (seconds, samples/s) or of an inference row (milliseconds, steps/s); an error row's
    is empty."""
    return lambda r: "" if "error" in r else (train if "per_device_batch" in r else inference)(r)


_MEDIAN = _by_kind(lambda r: f"{r['median_s']:9.3f}s", lambda r: f"{r['median_ms']:8.2f}ms")


def _peak_gib(r: dict) -> str:
    return gib(r["peak_memory_gib"])  # None on CPU


# An error row shows its error where the median would be.
TABLE = [("variant", "variant", "8"), ("mode", "mode", "8"),
         ("batch", lambda r: r.get("batch", r.get("per_device_batch")), "5d"),
         ("median", lambda r: f"{r['error']}: {r['message'][:80]}" if "error" in r else _MEDIAN(r), ">10"),
         ("p10", _by_kind(lambda r: f"{r['p10_s']:8.3f}s", lambda r: f"{r['p10_ms']:7.2f}ms"), ">9"),
         ("p90", _by_kind(lambda r: f"{r['p90_s']:8.3f}s", lambda r: f"{r['p90_ms']:7.2f}ms"), ">9"),
         ("per s", _by_kind(lambda r: f"{r['samples_per_s']:9.1f}", lambda r: f"{r['steps_per_s']:9.1f}"), ">9"),
         ("MFU", _by_kind(lambda r: f"{r['mfu_measured_peak']:6.1%}", lambda r: ""), ">6"),
         ("peak GiB", _by_kind(_peak_gib, _peak_gib), ">9")]


def sweep_failure(rows: list[dict]) -> str | None:
    """Why a run of `rows` failed, or None: running out of memory only marks the largest batch that fits, but any
    other error, or no row measured at all, is a failure (a bench that exits 0 then reads as a result)."""
    for row in rows:
        if "error" in row and not (row["error"] == "OutOfMemoryError" or is_out_of_memory(row["message"])):
            batch = row.get("batch", row.get("per_device_batch"))
            return (f"torch_baseline: {row['variant']} {row['mode']} batch {batch} failed with {row['error']}: "
                    f"{row['message']}")
    if not any("error" not in row for row in rows):
        return "torch_baseline: no batch was measured" + (f" ({rows[0]['error']}: {rows[0]['message']})" if rows else "")
    return None


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variants", "--config", nargs="+", default=None, help="default: qwen05b llama7b; with --train: qwen05b")
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 8, 64])
    parser.add_argument("--modes", nargs="+", default=["eager", "compile"], choices=("eager", "compile"))
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--parts", action="store_true", help="also time the backbone and the sampler alone")
    parser.add_argument("--compile_mode", default="reduce-overhead",
                        choices=("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs"))
    parser.add_argument("--train", action="store_true", help="time the post-training step instead of inference")
    parser.add_argument("--train_batches", nargs="+", type=int, default=[8, 16, 32])
    parser.add_argument("--train_compile_mode", default="default",
                        choices=("default", "max-autotune", "max-autotune-no-cudagraphs"))
    parser.add_argument("--train_checkpointing", action="store_true",
                        help="with --train: every ViT, LLM and DiT block recomputed in the backward pass")
    parser.add_argument("--jax_flops_json", default=None, help="bench/train_step.py --out file: its XLA FLOP counts")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if args.iters < 1:
        parser.error(f"--iters {args.iters}; expected at least 1 timed step.")
    variants = args.variants or (["qwen05b"] if args.train else ["qwen05b", "llama7b"])
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(0)
    info = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "torch": torch.__version__, "transformers": transformers.__version__, "timm": timm.__version__,
            "python": platform.python_version()}
    rate = matmul_rate(device)
    print(json.dumps({**info, "bf16_flops_per_s": rate}), flush=True)
    rows = []
    for variant in variants:
        rows += bench_train(variant, args, device, rate) if args.train else bench_inference(variant, args, device)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    print_table(rows, TABLE)
    write_result(args.out, {"bf16_flops_per_s": rate, "rows": rows}, environment=info)
    failure = sweep_failure(rows)
    if failure:
        sys.exit(failure)


if __name__ == "__main__":
    main()
