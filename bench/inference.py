"""Inference benchmark: one CronusVLA control step (backbone on the current frame, modulator, DDIM with
guidance, FIFO update, adaptive ensemble) with random bf16 weights, against the device's physical floor.

    python bench/inference.py --variants qwen05b llama7b --batches 1 8 64 --out results.json
    python bench/inference.py --variants tiny --batches 1 --iters 3        # CPU smoke run
    python bench/inference.py --variants qwen05b --batches 1 --profile 5   # where the step's time goes
    python bench/inference.py --variants qwen05b --batches 1 --dit-kernels xla reduce   # a lever beside its baseline

The last line printed is the whole result as one JSON object.

Per variant and batch: median step latency over many timed steps after warm-up, steps/s, the step's
matmul FLOPs counted from the weights (XLA's own count beside it), peak device memory; and per device:
measured copy bandwidth and bf16 matmul rate, from which the floors max(weight bytes read / bandwidth,
FLOPs / matmul rate) follow (the DiT's weights are read once per DDIM step); and the device operations one
step executes (on the GPU, kernel launches), read from the compiled program, with the step time per
operation. `--profile N` also traces N steps and splits their device time by model part, kernel kind and
the device's idle time between kernels (bench/profile_trace.py). Needs only jax and flax (no TensorFlow,
no ml_collections), so it runs on the GPU image as it is.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import os
import statistics
import sys
import time
from pathlib import Path

# --closed-params needs JAX to pass closed-over arrays as hoisted arguments of the program rather than embed them
# in it (1 GB of weights as constants), and JAX reads that setting once, when it is imported (policy.py).
if "--closed-params" in sys.argv:
    os.environ.setdefault("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cronus_jax.inference.compile import DOTS, GEMMS, GRAPHS, constants_are_hoisted, gpu_compiler_options  # noqa: E402
from cronus_jax.inference.settings import InferenceSettings  # noqa: E402
from cronus_jax.inference.step import act_init, act_step  # noqa: E402
from cronus_jax.model import cronus  # noqa: E402
from cronus_jax.model.config import DIT_KERNELS, CronusConfig  # noqa: E402
from cronus_jax.model.config import ATTENTION_IMPLEMENTATIONS  # noqa: E402
from cronus_jax.model.layers import Implementation  # noqa: E402
from cronus_jax.model.presets import model_preset  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hlo_launches import executed_operations, parse_computations  # noqa: E402
from profile_trace import PROFILE_HELP, operations_by_part, profile_fields, steps_argument  # noqa: E402
from report import gib, jax_environment, print_table, write_result  # noqa: E402
from spread import spread  # noqa: E402

# The parameters as Policy runs them (`cronus.inference_params`: the LLM's q/k/v and gate/up joined, DINOv2's layer
# scales folded in, once at load) or as stored and trained.
LAYOUTS = ("inference", "stored")
PROMPT_TOKENS = 32  # "In: What action should the robot take to ...?\nOut: " + cognition suffix, padded


def timed(fn, *args, warmup: int = 3, iters: int = 30) -> list[float]:
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times


def back_to_back_seconds(fn, *args, calls: int = 10, groups: int = 7) -> float:
    """Median seconds per call of `calls` dispatched back to back and waited on once: the device's time for
    the work, without the host's round trip per call (about 0.1-0.3 ms, which is a third of a 1 GB copy on an
    H100 and spread the ceilings of two runs on one card by 40%)."""
    jax.block_until_ready(fn(*args))
    per_call = []
    for _ in range(groups):
        t0 = time.perf_counter()
        outs = [fn(*args) for _ in range(calls)]
        jax.block_until_ready(outs)
        per_call.append((time.perf_counter() - t0) / calls)
    return statistics.median(per_call)


def round_trip_ms(args: tuple, iters: int) -> dict[str, float]:
    """Median ms of one trivial kernel called with the step's `args`, and with its last argument alone. Their
    difference is the host's cost of handing the step its buffers (about a thousand parameter leaves), which the
    step pays on every call and which counts where the step is host-bound (batch 1)."""
    probe = jax.jit(lambda *a: a[-1] + 1)
    medians = {name: 1e3 * statistics.median(timed(probe, *a, iters=iters))
               for name, a in (("round_trip_ms", args), ("empty_round_trip_ms", args[-1:]))}
    return {**medians, "argument_ms": medians["round_trip_ms"] - medians["empty_round_trip_ms"],
            "arguments": len(jax.tree_util.tree_leaves(args))}


def device_ceilings() -> dict[str, float]:
    """Measured device-to-device bandwidth (bytes read + written) and dense bf16 matmul rate."""
    n = 1 << 28 if jax.default_backend() != "cpu" else 1 << 22
    x = jax.random.normal(jax.random.key(0), (n,), jnp.bfloat16)
    t = back_to_back_seconds(jax.jit(lambda v: v * jnp.bfloat16(1.5)), x)
    size = 8192 if jax.default_backend() != "cpu" else 1024
    a = jax.random.normal(jax.random.key(1), (size, size), jnp.bfloat16)
    b = jax.random.normal(jax.random.key(2), (size, size), jnp.bfloat16)
    tm = back_to_back_seconds(jax.jit(lambda p, q: p @ q), a, b)
    return {"bandwidth_bytes_per_s": 2 * n * 2 / t, "bf16_flops_per_s": 2 * size**3 / tm}


def peak_memory_gib() -> float | None:
    """Peak bytes in use on the first device, or None where the backend keeps no statistics (CPU)."""
    peak = (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def compiled_memory_gib(memory) -> float | None:
    """What XLA's buffer assignment holds at once for the compiled step (arguments, outputs and temporaries,
    donated buffers counted once), known before it runs; None where the backend does not say."""
    if memory is None:
        return None
    held = memory.argument_size_in_bytes + memory.output_size_in_bytes + memory.temp_size_in_bytes
    return (held - memory.alias_size_in_bytes) / 2**30


# Leaves up to this size are drawn on the host: norms and biases come in many distinct shapes, and on the
# device each shape is its own compiled program (30 of them took 14-22 s of a tiny-config CPU bench).
HOST_DRAWN_MAX_ELEMENTS = 1 << 16


@functools.partial(jax.jit, static_argnums=(1, 2))
def _scaled_normal(key: jax.Array, shape: tuple[int, ...], dtype) -> jax.Array:
    return 0.02 * jax.random.normal(key, shape, dtype)


def random_params(model: cronus.CronusVLA, dtype=None) -> dict:
    """N(0, 0.02) weights of the right shapes in `dtype` (default: each parameter's own). Large leaves are
    drawn on the device directly, one small program per distinct shape (a single program drawing every leaf
    took XLA minutes to compile); small ones on the host."""
    leaves, tree = jax.tree_util.tree_flatten(cronus.abstract_params(model))
    keys = jax.random.split(jax.random.key(0), len(leaves))
    host = np.random.default_rng(0)

    def draw(key, leaf):
        leaf_dtype = dtype or leaf.dtype
        if leaf.size > HOST_DRAWN_MAX_ELEMENTS:
            return _scaled_normal(key, leaf.shape, leaf_dtype)
        return jax.device_put((0.02 * host.standard_normal(leaf.shape, np.float32)).astype(leaf_dtype))

    return jax.tree_util.tree_unflatten(tree, [draw(k, s) for k, s in zip(keys, leaves)])


UNREAD_AT_INFERENCE = frozenset({"lm_head", "embed_tokens", "attn_pool"})  # see `used_weights`


def used_weights(params, config: CronusConfig):
    """(component, name, leaf) for every weight one control step reads: all but the LM head (no logits at
    inference), the token embedding table (the prompt's few rows are gathered, not the table read),
    SigLIP's pooling head, and each encoder's last block and final norm (the feature is the second-to-last
    block's). Components: dino, siglip, projector, llm, modulator, dit, uncondition."""
    last = {"dino": f"blocks_{config.dino.depth - 1}", "siglip": f"blocks_{config.siglip.depth - 1}"}
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        keys = [getattr(k, "key", "") for k in path]
        vit = keys[3] if keys[2:3] == ["vision"] else None
        if UNREAD_AT_INFERENCE.intersection(keys) or (vit and keys[4] in (last[vit], "norm")):
            continue
        component = vit or (keys[2] if keys[1] == "backbone" else keys[1])
        yield component, keys[-1], leaf


def used_weight_bytes(params, config: CronusConfig, dtype_bytes: int, dit_reads: int = 1) -> int:
    """Bytes of the used weights, each read once, or the DiT's `dit_reads` times: a control step reads
    them once per DDIM step, since qwen05b's DiT-B (228 MB in bf16) is far larger than an H100's 50 MB L2.
    The modulator's output is step-invariant and computed once."""
    return sum(leaf.size * dtype_bytes * (dit_reads if component == "dit" else 1)
               for component, _, leaf in used_weights(params, config))


def forward_flops(params, config: CronusConfig, text_tokens: int) -> tuple[float, float]:
    """Forward FLOPs of one frame through the backbone (both encoders to their feature block, projector,
    LLM over patches + text) and of one DiT evaluation for one row (chunk + condition token; the small
    modulator rides along): 2 x weights x tokens for every matmul weight, plus the attention scores
    (4 x tokens^2 x width per layer) of the encoders and the LLM. XLA's own count cannot serve: it
    counts a while loop's body once (the DDIM scan), and on the GPU it also missed most of the backbone
    (it gave 1.25x, not 8x, batch 1's FLOPs at batch 8). On CPU the training step's count agrees with XLA's
    within 10% (tests/test_bench.py)."""
    c, p = config, config.dino.num_patches
    tokens = {"dino": p + c.dino.num_prefix_tokens, "siglip": p + c.siglip.num_prefix_tokens, "projector": p,
              "llm": p + text_tokens, "modulator": c.decoder.chunk_length + 1, "dit": c.decoder.chunk_length + 1}
    frame = head = 0.0
    for component, name, leaf in used_weights(params, config):
        if name == "kernel" and leaf.ndim >= 2:
            flops = 2 * tokens[component] * leaf.size
            if component in ("modulator", "dit"):
                head += flops
            else:
                frame += flops
    for name, vit in (("dino", c.dino), ("siglip", c.siglip)):  # every block up to the feature block
        frame += 4 * tokens[name] ** 2 * vit.width * (vit.depth - 1)
    frame += 4 * tokens["llm"] ** 2 * c.llm.width * c.llm.depth
    return frame, head


def analytic_step_flops(params, config: CronusConfig, batch: int, prompt_tokens: int = PROMPT_TOKENS) -> float:
    """One control step: the current frame's backbone pass, then both guidance rows at every DDIM step."""
    frame, head = forward_flops(params, config, prompt_tokens)
    return float(batch * (frame + 2 * config.diffusion.sample_steps * head))


def control_step(model: cronus.CronusVLA, settings: InferenceSettings, unroll: bool, gemms: str = "xla",
                 graphs: str = "serial", dots: str = "separate", closed_params=None):
    """`act_step` jitted as the bench times it: (params, state, images, ids, mask, rng), state donated,
    its matmuls and CUDA graphs compiled as `gemms`, `graphs` and `dots` say (`gpu_compiler_options`).
    With `closed_params`, the step closes over them and takes (state, images, ids, mask, rng): JAX then hands them
    to the program as hoisted constants (`constants_are_hoisted`), prepared once, not checked every call."""
    options = gpu_compiler_options(gemms, graphs, dots)
    if closed_params is not None:
        return jax.jit(lambda s, x, i, m, r: act_step(model, closed_params, s, x, i, m, r, settings,
                                                             unroll=unroll), donate_argnums=(0,),
                       compiler_options=options)
    return jax.jit(lambda p, s, x, i, m, r: act_step(model, p, s, x, i, m, r, settings, unroll=unroll),
                   donate_argnums=(1,), compiler_options=options)


def part_times_ms(model, params, images, ids, mask, unroll: bool, iters: int, options: dict | None
                  ) -> dict[str, float]:
    """Median ms of the step's two halves, each jitted alone with the step's compiler `options`: the current
    frame's backbone pass, and DDIM with guidance over a feature chunk (what the step costs besides: FIFO,
    ensemble, dispatch)."""
    backbone = jax.jit(lambda p, x, i, m: model.apply(p, cronus.to_unit_pixels(x), i, m,
                                                      method=cronus.CronusVLA.features), compiler_options=options)
    chunk = jnp.zeros((images.shape[0], model.config.num_frames, model.config.llm.width), jnp.bfloat16)
    sampler = jax.jit(lambda p, c, r: cronus.sample_actions(model, p, c, r, unroll=unroll), compiler_options=options)
    return {"backbone_ms": 1e3 * statistics.median(timed(backbone, params, images, ids, mask, iters=iters)),
            "sampler_ms": 1e3 * statistics.median(timed(sampler, params, chunk, jax.random.key(4), iters=iters))}


def bench_variant(variant: str, batches: list[int], iters: int, unroll: bool = False, parts: bool = False,
                  kernel_choices: list[tuple[str, str, str, str, str, str]] = (
                      ("xla", "auto", "cublaslt", "serial", "separate", "inference"),),
                  profile_steps: int = 0, closed_params: bool = False, split_rows: int | None = None) -> list[dict]:
    """Rows for each batch and each (attention, dit_kernels, gemms, graphs, dots, layout) of `kernel_choices`, all on
    the same random weights drawn once (the choices share one parameter tree; the "inference" layout gets it
    through `cronus.inference_params`, as `Policy` does), so a lever and its baseline are compared in one process
    on one card. `closed_params`: each row also times the same step closing over its weights (`control_step`),
    compiled and timed right after the row, in `closed_*` fields. `split_rows`: every model's
    `layers.Implementation.split_projection_rows`."""
    config = CronusConfig.from_dict(model_preset(variant))
    models = {(attention, dit_kernels, layout): cronus.CronusVLA(config, Implementation(
        jnp.bfloat16, attention=attention, dit_kernels=dit_kernels, inference_layout=layout == "inference",
        split_projection_rows=split_rows)) for attention, dit_kernels, *_, layout in kernel_choices}
    start = time.perf_counter()
    stored_params = jax.block_until_ready(random_params(cronus.CronusVLA(config, Implementation(jnp.bfloat16)), jnp.bfloat16))
    print(f"# {variant}: random weights drawn in {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)
    weight_bytes = used_weight_bytes(stored_params, config, 2)
    streamed_bytes = used_weight_bytes(stored_params, config, 2, dit_reads=config.diffusion.sample_steps)
    layouts = {"stored": stored_params}
    if any(choice[-1] == "inference" for choice in kernel_choices):
        # Eagerly: the untouched leaves stay the stored ones, not a second copy of every weight.
        layouts["inference"] = jax.block_until_ready(cronus.inference_params(stored_params))
    rows = []
    for batch, (attention, dit_kernels, gemms, graphs, dots, layout) in itertools.product(batches, kernel_choices):
        model, params = models[attention, dit_kernels, layout], layouts[layout]
        s = config.image_size
        images = jax.random.uniform(jax.random.key(1), (batch, s, s, 3), jnp.float32)
        ids = jax.random.randint(jax.random.key(2), (batch, PROMPT_TOKENS), 0, min(1000, config.llm.vocab_size))
        mask = jnp.ones((batch, PROMPT_TOKENS), bool)
        settings = InferenceSettings()  # the paper's: DDIM 10, guidance 1.5, ensemble of 7
        state = act_init(batch, config, 7, settings)
        step = control_step(model, settings, unroll, gemms, graphs, dots)
        start = time.perf_counter()
        compiled = step.lower(params, state, images, ids, mask, jax.random.key(3)).compile()
        compile_s = time.perf_counter() - start
        print(f"# {variant} batch {batch} ({attention}, {dit_kernels}, {gemms}, {graphs}, {dots}): "
              f"compiled in {compile_s:.1f} s", file=sys.stderr, flush=True)
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        xla_flops = float(cost.get("flops", float("nan")))
        operations = executed_operations(compiled.as_text())
        carried = {"state": state}

        def run(p, x, i, m, r):
            carried["action"], carried["state"] = compiled(p, carried["state"], x, i, m, r)
            return carried["action"]

        times = timed(run, params, images, ids, mask, jax.random.key(3), iters=iters)
        median, p10, p90 = spread(times)
        rows.append({"variant": variant, "batch": batch, "unroll_ddim": unroll, "attention": attention,
                     "dit_kernels": dit_kernels, "gemms": gemms, "graphs": graphs, "dots": dots,
                     "layout": layout, "split_rows": split_rows,
                     "median_ms": 1e3 * median, "actions_finite": bool(jnp.all(jnp.isfinite(carried["action"]))),
                     "p10_ms": 1e3 * p10, "p90_ms": 1e3 * p90,
                     "steps_per_s": batch / median, "flops": analytic_step_flops(stored_params, config, batch),
                     "xla_flops": xla_flops, "weight_bytes": weight_bytes,
                     "streamed_weight_bytes": streamed_bytes,
                     # launch-bound or not: device operations (on the GPU, kernels) per step, and time per one
                     "operations": operations["operations"], "us_per_operation": 1e6 * median / operations["operations"],
                     "operations_by_kind": dict(list(operations["by_kind"].items())[:8]),
                     "operations_by_part": operations_by_part(compiled.as_text()),
                     # the process's peak so far, and the compiled step's own buffers
                     "peak_memory_gib": peak_memory_gib(),
                     "planned_memory_gib": compiled_memory_gib(compiled.memory_analysis())})
        if parts:
            rows[-1].update(part_times_ms(model, params, images, ids, mask, unroll, iters,
                                          gpu_compiler_options(gemms, graphs, dots)))
        rows[-1].update(round_trip_ms((params, carried["state"], images, ids, mask, jnp.float32(0)), iters))
        if closed_params:
            rows[-1].update(closed_params_fields(model, settings, unroll, (gemms, graphs, dots), params, carried,
                                                 (images, ids, mask, jax.random.key(3)), iters))
        rows[-1].update(profile_fields(lambda: run(params, images, ids, mask, jax.random.key(3)),
                                       compiled.as_text(), profile_steps))
        print(json.dumps(rows[-1]), flush=True)
    del params, layouts, stored_params
    return rows


def program_parameters(compiled) -> int:
    """The compiled program's entry parameters: every buffer a call hands it, hoisted constants included."""
    entry, computations = parse_computations(compiled.as_text())
    return sum(opcode == "parameter" for _, opcode, _ in computations[entry])


def closed_params_fields(model, settings, unroll: bool, kernel_options: tuple, params, carried: dict, inputs: tuple,
                         iters: int) -> dict:
    """The row's step closing over `params` (its weights handed over as hoisted constants): its median and spread,
    compile seconds, the arguments it takes per call, the compiled program's parameters (the weights among them
    unless JAX embedded them), and whether its actions are finite."""
    step = control_step(model, settings, unroll, *kernel_options, closed_params=params)
    start = time.perf_counter()
    compiled = step.lower(carried["state"], *inputs).compile()
    compile_s = time.perf_counter() - start

    def run(*args):
        carried["action"], carried["state"] = compiled(carried["state"], *args)
        return carried["action"]

    median, p10, p90 = spread(timed(run, *inputs, iters=iters))
    return {"closed_program_parameters": program_parameters(compiled),
            "closed_median_ms": 1e3 * median, "closed_p10_ms": 1e3 * p10, "closed_p90_ms": 1e3 * p90,
            "closed_compile_s": compile_s, "closed_arguments": len(jax.tree_util.tree_leaves((carried["state"],
                                                                                              *inputs))),
            "closed_actions_finite": bool(jnp.all(jnp.isfinite(carried["action"])))}


def require_hoisted_constants(parser: argparse.ArgumentParser, what: str) -> None:
    """Stop with a usage error unless JAX hoists closed-over constants, without which closed-over weights would be
    embedded in the program."""
    if not constants_are_hoisted():
        parser.error(f"{what} needs JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=1 set before JAX is imported (this script sets "
                     "it unless the environment says otherwise); without it the weights would be embedded in the "
                     "program.")


def add_split_rows_argument(parser: argparse.ArgumentParser) -> None:
    """--split-rows: `layers.Implementation.split_projection_rows` of every model the bench builds."""
    parser.add_argument("--split-rows", type=int, default=None,
                        help="from this many rows on, a fused q/k/v projection runs as one matmul per block of its "
                             "weight's columns (layers.Implementation.split_projection_rows; default: never)")


TABLE = [("variant", "variant", "8"), ("batch", "batch", "5d"), ("attention", "attention", ">9"),
         ("dit", "dit_kernels", ">6"), ("gemms", "gemms", ">8"), ("graphs", "graphs", ">10"), ("dots", "dots", ">8"),
         ("layout", "layout", ">9"), ("median ms", "median_ms", "10.2f"), ("steps/s", "steps_per_s", "9.1f"),
         ("floor ms (bytes|flops)", lambda r: f"{r['floor_ms_bytes']:11.2f} | {r['floor_ms_flops']:9.2f}", ">24"),
         ("peak GiB", lambda r: gib(r["peak_memory_gib"]), ">9"), ("operations", "operations", "10d"),
         ("us/op", "us_per_operation", "6.1f"), ("args ms", "argument_ms", "7.3f"),
         ("closed ms", lambda r: r.get("closed_median_ms", float("nan")), "9.2f")]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variants", "--config", nargs="+", default=["qwen05b", "llama7b"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 8, 64])
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--unroll-ddim", action="store_true", help="DDIM steps as straight-line code, not a loop")
    parser.add_argument("--parts", action="store_true", help="also time the backbone and the sampler alone")
    # Several values of these six: every combination, each a row, on the same weights in this one process.
    parser.add_argument("--attention", nargs="+", default=["xla"], choices=ATTENTION_IMPLEMENTATIONS,
                        help="cudnn: the backbone's attentions as cuDNN's fused kernel")
    parser.add_argument("--dit-kernels", nargs="+", default=["auto"], choices=DIT_KERNELS,
                        help="reduce: the DiT attentions as XLA's fused products and sums; pallas: as Pallas kernels; "
                             "auto (Policy's default): pallas on a GPU; elsewhere reduce up to batch 8, xla's matmuls "
                             "past it")
    parser.add_argument("--gemms", nargs="+", default=["cublaslt"], choices=GEMMS,
                        help="cublaslt: every matmul a cuBLASLt call with its epilogue (gpu_compiler_options)")
    parser.add_argument("--graphs", nargs="+", default=["serial"], choices=GRAPHS,
                        help="concurrent: CUDA-graph kernels ordered only by the buffers they share "
                             "(gpu_compiler_options)")
    parser.add_argument("--dots", nargs="+", default=["separate"], choices=DOTS,
                        help="merged: XLA's dot merger, which copies the weights it joins every step "
                             "(gpu_compiler_options)")
    parser.add_argument("--layout", nargs="+", default=["inference"], choices=LAYOUTS,
                        help="the parameters as Policy runs them (cronus.inference_params) or as stored")
    add_split_rows_argument(parser)
    parser.add_argument("--profile", type=steps_argument, default=0, metavar="STEPS", help=PROFILE_HELP)
    parser.add_argument("--closed-params", action="store_true",
                        help="also time each row's step closing over its weights, which JAX then hands to the "
                             "program as hoisted constants instead of checking ~1,000 argument buffers a call (JAX "
                             "then hoists closed-over constants in every row's program)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    if args.closed_params:
        require_hoisted_constants(parser, "--closed-params")
    ceilings = device_ceilings()
    print(json.dumps({**jax_environment(), **ceilings}), flush=True)
    rows = []
    for variant in args.variants:
        choices = list(itertools.product(args.attention, args.dit_kernels, args.gemms, args.graphs, args.dots,
                                         args.layout))
        rows += bench_variant(variant, args.batches, args.iters, args.unroll_ddim, args.parts, choices, args.profile,
                              args.closed_params, args.split_rows)
    for r in rows:
        r["floor_ms_bytes"] = 1e3 * r["streamed_weight_bytes"] / ceilings["bandwidth_bytes_per_s"]
        r["floor_ms_flops"] = 1e3 * r["flops"] / ceilings["bf16_flops_per_s"]
    print_table(rows, TABLE)
    write_result(args.out, {"ceilings": ceilings, "rows": rows})


if __name__ == "__main__":
    main()
