"""Training-step benchmark: the jitted, donated post-training (or stage-1) step of a variant, fed from
device arrays, at several per-device batch sizes.

    python bench/train_step.py --variant qwen05b --stage post_train --batches 8 16 32 --out train.json
    python bench/train_step.py --variant tiny --batches 2 --iters 2        # CPU smoke run
    python bench/train_step.py --variant tiny --depth 12 --scan-layers     # compile time against depth
    python bench/train_step.py --variant qwen05b --batches 16 32 --remat --remat-policy dots_with_no_batch_dims_saveable

Reports the step's compilation time, the median step time, samples/s, the step's matmul FLOPs counted from
the weights (XLA's count beside it), MFU against the measured bf16 matmul rate and against the card's
nominal dense bf16 peak (known for the cards in NOMINAL_BF16_TFLOPS, or given with --peak-tflops), and
memory: the measured peak (GPU) beside what XLA's buffer assignment plans for the compiled step before it
runs (on the CPU that plan does not show what remat saves; `bench/train_memory.py` counts it).
`--remat --remat-policy` trades memory for recomputation. `--profile N` also traces N steps and splits their
device time by model part, forward and backward, and kernel kind (bench/profile_trace.py).
The last line printed is the whole result as one JSON object. Running out of memory ends the sweep at the
largest batch that fits; any other failure, or no batch measured at all, exits non-zero.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import (add_split_rows_argument, compiled_memory_gib, device_ceilings, forward_flops,  # noqa: E402
                       peak_memory_gib, random_params, timed)
from profile_trace import PROFILE_HELP, profile_fields, steps_argument  # noqa: E402
from report import gib, jax_environment, print_table, write_result  # noqa: E402
from sweep import is_out_of_memory  # noqa: E402

from cronus_jax.model import cronus  # noqa: E402
from cronus_jax.model.config import ATTENTION_IMPLEMENTATIONS  # noqa: E402
from cronus_jax.model.layers import REMAT_POLICIES  # noqa: E402
from cronus_jax.train.config import base_config  # noqa: E402
from cronus_jax.train.loop import setup  # noqa: E402
from cronus_jax.train.sharding import put_batch  # noqa: E402

# Dense bf16 tensor-core peaks from the vendors' data sheets (SXM parts), by `device_kind`.
NOMINAL_BF16_TFLOPS = {"NVIDIA H100 80GB HBM3": 989.4, "NVIDIA H200": 989.4, "NVIDIA A100-SXM4-80GB": 312.0}


TEXT_TOKENS = 64  # prompt (and, at stage 1, action) tokens of the synthetic batch


def analytic_train_flops(params, config, stage: str, batch: int) -> float:
    """Matmul and attention FLOPs of one training step (`inference.forward_flops`): 3 x forward for passes
    with gradients, 1 x for the past frames' backbone forward (no gradient), the DiT at each of its repeated
    noise draws; stage 1 adds the LM head at the action tokens (`cronus.pretrain_loss`) instead of the DiT."""
    frame, head = forward_flops(params, config, TEXT_TOKENS)
    if stage == "pretrain":
        return float(batch * 3 * (frame + 2 * config.decoder.action_dim * config.llm.vocab_size * config.llm.width))
    return float(batch * (3 * frame + config.num_past_frames * frame + 3 * config.diffusion.repeated_steps * head))


def bench_config(variant: str, stage: str, batch: int, scan_layers: bool, remat_policy: str | None,
                 attention: str = "xla", split_rows: int | None = None):
    """The training config this bench and the counting benches run: `batch` samples in all, each layer
    rematerialised keeping what `remat_policy` names, or no remat if it is None, the backbone's attention as
    `attention`, q/k/v split from `split_rows` rows on (`train.split_projection_rows`; None: never)."""
    config = base_config(stage, variant)
    if stage == "pretrain":
        config.model.num_past_frames = 0
    config.data.batch_size = batch
    config.train.scan_layers = scan_layers
    config.train.remat = remat_policy is not None
    config.train.attention = attention
    config.train.remat_policy = remat_policy or config.train.remat_policy
    config.train.split_projection_rows = split_rows or 0
    return config


def abstract_step(config):
    """`setup(config)` on one device, with its params, train state and a synthetic batch as abstract values:
    what the counting benches trace, with nothing allocated."""
    s = setup(config, devices=jax.devices()[:1])
    params = jax.eval_shape(lambda: cronus.init_params(s.model, jax.random.key(0)))
    state = jax.eval_shape(s.make_state, params)
    data = jax.eval_shape(lambda: synthetic_batch(config.stage, s.plan.model_config, config.data.batch_size))
    return s, params, state, data


def synthetic_batch(stage: str, model, batch: int):
    """Random device arrays in the layout of cronus.PostTrainBatch / PretrainBatch."""
    s, t = model.image_size, TEXT_TOKENS
    key = jax.random.key(0)
    ids = jax.random.randint(key, (batch, t), 0, min(1000, model.llm.vocab_size))  # ids past the vocab read NaN
    mask = jnp.ones((batch, t), bool)
    if stage == "pretrain":
        target = jnp.zeros((batch, t), bool).at[:, -8:-1].set(True)
        return cronus.PretrainBatch(jnp.zeros((batch, s, s, 3), jnp.uint8) + 100, ids, mask, target)
    images = jax.random.randint(key, (batch, model.num_frames, s, s, 3), 0, 255).astype(jnp.uint8)
    actions = jax.random.uniform(key, (batch, model.decoder.chunk_length, model.decoder.action_dim), minval=-1, maxval=1)
    return cronus.PostTrainBatch(images, ids, mask, actions)


TABLE = [("variant", "variant", "8"), ("stage", "stage", "10"), ("batch", "per_device_batch", "5d"),
         ("median s", "median_s", "9.4f"), ("samples/s", "samples_per_s", "10.1f"), ("MFU", "mfu_measured_peak", "6.1%"),
         ("nominal", lambda r: f"{r['mfu_nominal_peak']:7.1%}" if "mfu_nominal_peak" in r else "n/a", ">7"),
         ("peak GiB", lambda r: gib(r["peak_memory_gib"]), ">9")]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variant", "--config", default="qwen05b", help="model preset (tiny, qwen05b, llama7b)")
    parser.add_argument("--stage", default="post_train", choices=("pretrain", "post_train"))
    parser.add_argument("--batches", nargs="+", type=int, default=[8, 16, 32])
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--remat", action="store_true")
    parser.add_argument("--remat-policy", default="nothing_saveable", choices=REMAT_POLICIES,
                        help="with --remat: what each layer keeps for the backward pass")
    parser.add_argument("--scan-layers", action="store_true", help="each layer stack as one lax.scan")
    parser.add_argument("--depth", type=int, default=None,
                        help="every layer stack (both ViTs, the LLM, the DiT) at this depth: compile-time scaling")
    parser.add_argument("--attention", default="xla", choices=ATTENTION_IMPLEMENTATIONS)
    add_split_rows_argument(parser)
    parser.add_argument("--peak-tflops", type=float, default=None,
                        help="the card's nominal dense bf16 TFLOP/s, for cards NOMINAL_BF16_TFLOPS does not know")
    parser.add_argument("--profile", type=steps_argument, default=0, metavar="STEPS", help=PROFILE_HELP)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    ceilings = device_ceilings()
    print(json.dumps({**jax_environment(), **ceilings}), flush=True)
    nominal_tflops = args.peak_tflops or NOMINAL_BF16_TFLOPS.get(jax.devices()[0].device_kind)
    rows, failure = [], None
    for batch in args.batches:
        config = bench_config(args.variant, args.stage, batch * jax.device_count(), args.scan_layers,
                              args.remat_policy if args.remat else None, args.attention, args.split_rows)
        if args.depth is not None:
            for stack in ("siglip", "dino", "llm", "decoder"):
                config.model[stack].depth = args.depth
        try:
            s = setup(config)
            # Random weights, not the model's initialisers: XLA takes minutes to compile those at this size.
            state = cronus.run_once(s.make_state, random_params(s.model), out_shardings=s.state_shardings)
            data = put_batch(s.mesh, jax.device_get(synthetic_batch(args.stage, s.plan.model_config, config.data.batch_size)))
            start = time.perf_counter()
            compiled = s.step_fn.lower(state, data).compile()
            compile_s = time.perf_counter() - start
            memory = compiled.memory_analysis()
            cost = compiled.cost_analysis()
            xla_flops = float((cost[0] if isinstance(cost, list) else cost).get("flops", float("nan")))
            flops = analytic_train_flops(state.params, s.plan.model_config, args.stage, config.data.batch_size)
            holder = {"state": state}

            def step(d):
                holder["state"], metrics = compiled(holder["state"], d)
                holder["loss"] = metrics["loss"]
                return metrics["loss"]

            times = timed(step, data, warmup=2, iters=args.iters)
        except Exception as e:
            failure = {"batch": batch, "error": type(e).__name__, "message": str(e)[:300],
                       "out_of_memory": is_out_of_memory(e)}
            print(json.dumps(failure), flush=True)
            break
        median = statistics.median(times)
        row = {"variant": args.variant, "stage": args.stage, "per_device_batch": batch, "attention": args.attention,
               "remat": args.remat, "remat_policy": args.remat_policy if args.remat else None,
               "scan_layers": args.scan_layers, "depth": args.depth, "split_rows": args.split_rows,
               "compile_s": compile_s, "median_s": median, "loss": float(holder["loss"]),
               "samples_per_s": config.data.batch_size / median, "flops": flops, "xla_flops": xla_flops,
               "mfu_measured_peak": flops / median / ceilings["bf16_flops_per_s"],
               "peak_memory_gib": peak_memory_gib(), "compiled_memory_gib": compiled_memory_gib(memory)}
        if nominal_tflops:
            row["mfu_nominal_peak"] = flops / median / (nominal_tflops * 1e12)
        row.update(profile_fields(lambda: step(data), compiled.as_text(), args.profile))
        rows.append(row)
        print(json.dumps(row), flush=True)
        del state
        holder.clear()
    print_table(rows, TABLE)
    write_result(args.out, {"ceilings": ceilings, "nominal_bf16_tflops": nominal_tflops, "rows": rows,
                            "failure": failure})
    if failure and not (failure["out_of_memory"] and rows):
        sys.exit(f"train_step: batch {failure['batch']} failed with {failure['error']}: {failure['message']}")


if __name__ == "__main__":
    main()
