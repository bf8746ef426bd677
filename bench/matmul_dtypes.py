"""The training step's matmul FLOPs by operand dtypes, counted from its jaxpr: nothing is compiled or
allocated, so the full-size variants run on the CPU in a minute.

    python bench/matmul_dtypes.py --variant qwen05b --stage post_train --batch 8
    python bench/matmul_dtypes.py --variant tiny --batch 2          # CI's smoke run
    python bench/matmul_dtypes.py --variant qwen05b --batch 16 --remat-policy dots_with_no_batch_dims_saveable

Two checks on the GPU training numbers that need no GPU:
- the bf16 policy holds at full size: a matmul with a float32 operand runs at a fraction of the bf16 rate
  on the GPU, so the share of FLOPs that is not bf16 x bf16 bounds what such matmuls can cost;
- the FLOPs that `bench/train_step.py`'s MFU divides by (counted from the weights) against this independent
  count of every `dot_general` the step executes, backward pass included, dead code not;
- what a remat policy costs: with `--remat-policy`, the count includes the matmuls recomputed in the
  backward pass (the analytic count, and MFU, leave them out).
The last line printed is the whole result as one JSON object.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import Counter
from pathlib import Path

import jax
from jax._src.interpreters import partial_eval
from jax.extend import core as jax_core

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import write_result  # noqa: E402
from train_step import abstract_step, analytic_train_flops, bench_config  # noqa: E402

from cronus_jax.model.layers import REMAT_POLICIES  # noqa: E402


def _dot_flops(eqn) -> float:
    (lhs_contracting, _), _ = eqn.params["dimension_numbers"]
    lhs, out = eqn.invars[0].aval, eqn.outvars[0].aval
    return 2.0 * math.prod(out.shape) * math.prod(lhs.shape[i] for i in lhs_contracting)


def _sub_jaxprs(value):
    for item in value if isinstance(value, (list, tuple)) else (value,):
        if isinstance(item, jax_core.ClosedJaxpr):
            yield item.jaxpr
        elif isinstance(item, jax_core.Jaxpr):
            yield item


def matmul_flops(jaxpr, times: float = 1.0) -> tuple[Counter, Counter, int]:
    """(FLOPs by (lhs dtype, rhs dtype), FLOPs by (dtypes, lhs shape, rhs shape), while loops seen) of every
    `dot_general` in `jaxpr` and the jaxprs inside it. A scan's body counts `length` times, a conditional
    its costliest branch; a while loop's body counts once, since its trip count is not in the jaxpr."""
    by_dtype, by_shape, while_loops = Counter(), Counter(), 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            lhs, rhs = eqn.invars[0].aval, eqn.invars[1].aval
            dtypes, flops = (str(lhs.dtype), str(rhs.dtype)), times * _dot_flops(eqn)
            by_dtype[dtypes] += flops
            by_shape[dtypes, tuple(lhs.shape), tuple(rhs.shape)] += flops
            continue
        if name == "cond":
            branches = [matmul_flops(b.jaxpr, times) for b in eqn.params["branches"]]
            costliest = max(branches, key=lambda b: sum(b[0].values()))
            by_dtype.update(costliest[0]), by_shape.update(costliest[1])
            while_loops += costliest[2]
            continue
        while_loops += name == "while"
        inner_times = times * (eqn.params["length"] if name == "scan" else 1)
        for value in eqn.params.values():
            for sub in _sub_jaxprs(value):
                d, s, w = matmul_flops(sub, inner_times)
                by_dtype.update(d), by_shape.update(s)
                while_loops += w
    return by_dtype, by_shape, while_loops


def step_jaxpr(variant: str, stage: str, batch: int, scan_layers: bool, precision: str, remat_policy: str | None):
    """The jitted training step of `bench/train_step.py` (one device), traced on abstract values, less the
    equations no output depends on: each ViT's blocks after its feature block, final norm and pooling head are
    traced, so that their parameters exist, and XLA drops them (tiny: 8% of the traced matmul FLOPs)."""
    config = bench_config(variant, stage, batch, scan_layers, remat_policy)
    config.train.precision = precision
    s, params, state, data = abstract_step(config)
    closed = jax.make_jaxpr(s.step_fn)(state, data)
    # jax has no public dead-code elimination for jaxprs, so its internal pass; XLA removes the same code.
    used, _ = partial_eval.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))
    return jax_core.ClosedJaxpr(used, closed.consts), params, s.plan.model_config


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variant", "--config", default="qwen05b", help="model preset (tiny, qwen05b, llama7b)")
    parser.add_argument("--stage", default="post_train", choices=("pretrain", "post_train"))
    parser.add_argument("--batch", type=int, default=8, help="per-device batch")
    parser.add_argument("--scan-layers", action="store_true", help="each layer stack as one lax.scan")
    parser.add_argument("--precision", default="bfloat16", choices=("bfloat16", "float32"))
    parser.add_argument("--remat-policy", default=None, choices=REMAT_POLICIES,
                        help="rematerialise every layer, keeping what this policy names (default: no remat)")
    parser.add_argument("--top", type=int, default=8, help="how many of the costliest other-dtype matmuls to list")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    closed, params, model_config = step_jaxpr(args.variant, args.stage, args.batch, args.scan_layers, args.precision,
                                              args.remat_policy)
    by_dtype, by_shape, while_loops = matmul_flops(closed.jaxpr)
    total = sum(by_dtype.values())
    analytic = analytic_train_flops(params, model_config, args.stage, args.batch)
    bf16 = by_dtype[("bfloat16", "bfloat16")]
    others = [{"dtypes": list(d), "lhs": list(a), "rhs": list(b), "flops": f}
              for (d, a, b), f in by_shape.most_common() if d != ("bfloat16", "bfloat16")][:args.top]
    result = {"variant": args.variant, "stage": args.stage, "per_device_batch": args.batch,
              "scan_layers": args.scan_layers, "precision": args.precision, "remat_policy": args.remat_policy,
              "matmul_flops": total, "bf16_share": bf16 / total, "analytic_flops": analytic,
              "analytic_over_counted": analytic / total, "while_loops": while_loops,
              "by_dtype": [{"dtypes": list(d), "flops": f} for d, f in by_dtype.most_common()],
              "costliest_not_bf16": others}
    remat = f", remat {args.remat_policy}" if args.remat_policy else ""
    print(f"{args.variant} {args.stage}{remat}, per-device batch {args.batch}: {total / 1e12:.3f} TFLOP of matmuls "
          f"per step (analytic count {analytic / 1e12:.3f}, ratio {analytic / total:.3f})")
    for d, f in by_dtype.most_common():
        print(f"  {d[0]:>9} x {d[1]:<9} {f / 1e12:9.3f} TFLOP {f / total:7.1%}")
    for o in others:
        print(f"  not bf16: {o['dtypes']} {o['lhs']} x {o['rhs']}: {o['flops'] / 1e9:.1f} GFLOP")
    write_result(args.out, result)


if __name__ == "__main__":
    main()
