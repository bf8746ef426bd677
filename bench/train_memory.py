"""What the training step holds in device memory, counted from its trace: the train state (weights,
optimizer moments) and the residuals the forward pass keeps for the backward, per remat policy and batch.
Nothing is compiled or allocated, so it plans a GPU's batch sizes on the CPU:

    python bench/train_memory.py --variant qwen05b --batches 8 16 32 --scan-layers \
        --policies none nothing_saveable dots_with_no_batch_dims_saveable
    python bench/train_memory.py --variant tiny --batches 2 --policies none nothing_saveable   # CI's smoke run

State plus residuals is a lower bound of the step's peak: the backward's working set of one layer and XLA's
temporaries come on top. (XLA's CPU buffer assignment is no guide here: it plans more memory with remat than
without.) The last line printed is the whole result as one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import re
import sys
from collections import Counter
from pathlib import Path

import jax
import jax.ad_checkpoint
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import print_table, write_result  # noqa: E402
from train_step import abstract_step, bench_config  # noqa: E402

from cronus_jax.model.layers import REMAT_POLICIES  # noqa: E402
from cronus_jax.train.state import loss_and_metrics  # noqa: E402

GIB = 2**30
# One line of jax.ad_checkpoint.print_saved_residuals: "bf16[8,256,1152] output of dot_general from ...".
_RESIDUAL = re.compile(r"^(?:(bool)|[a-z]+(\d+))\[([\d,]*)\]\s+(.*)$")


def residuals(f, *args) -> list[tuple[int, str]]:
    """(bytes, where it comes from) of each residual that the forward of `f(*args)` keeps for its backward,
    leaving out the arguments themselves (they are held anyway)."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        jax.ad_checkpoint.print_saved_residuals(f, *args)
    kept = []
    for line in printed.getvalue().splitlines():
        match = _RESIDUAL.match(line)
        if match is None:
            if line.startswith("key<"):  # a PRNG key: a few bytes
                continue
            raise ValueError(f"cannot read the residual {line!r}; expected 'dtype[shape] source'.")
        is_bool, bits, shape, source = match.groups()
        if source.startswith("from the argument"):
            continue
        size = math.prod(int(n) for n in shape.split(",") if n)
        kept.append((size * (1 if is_bool else int(bits) // 8), source))
    return kept


def step_memory(variant: str, stage: str, batch: int, scan_layers: bool, policy: str | None) -> dict:
    """The state's and the residuals' bytes of `bench/train_step.py`'s step (one device)."""
    s, params, state, data = abstract_step(bench_config(variant, stage, batch, scan_layers, policy))
    kept = residuals(lambda p, d: loss_and_metrics(s.model, stage, p, d, jax.random.key(0))[0], params, data)
    by_source = Counter()
    for size, source in kept:
        by_source[source] += size
    state_bytes = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state))
    residual_bytes = sum(size for size, _ in kept)
    return {"variant": variant, "stage": stage, "per_device_batch": batch, "scan_layers": scan_layers,
            "remat_policy": policy, "state_gib": state_bytes / GIB, "residual_gib": residual_bytes / GIB,
            "lower_bound_gib": (state_bytes + residual_bytes) / GIB,
            "largest_residuals": [{"gib": b / GIB, "source": src} for src, b in by_source.most_common(3)]}


TABLE = [("batch", "per_device_batch", "5d"), ("remat policy", lambda r: r["remat_policy"] or "none", "34"),
         ("state GiB", "state_gib", "9.2f"), ("residual GiB", "residual_gib", "12.2f"),
         ("at least GiB", "lower_bound_gib", "12.2f")]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variant", "--config", default="qwen05b", help="model preset (tiny, qwen05b, llama7b)")
    parser.add_argument("--stage", default="post_train", choices=("pretrain", "post_train"))
    parser.add_argument("--batches", nargs="+", type=int, default=[8, 16, 32], help="per-device batches")
    parser.add_argument("--policies", nargs="+", default=["none", "nothing_saveable"],
                        choices=("none",) + REMAT_POLICIES, help="'none' (no remat) or what each layer keeps")
    parser.add_argument("--scan-layers", action="store_true", help="each layer stack as one lax.scan")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    rows = []
    for batch in args.batches:
        for policy in args.policies:
            row = step_memory(args.variant, args.stage, batch, args.scan_layers, None if policy == "none" else policy)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print_table(rows, TABLE)
    write_result(args.out, {"variant": args.variant, "stage": args.stage, "scan_layers": args.scan_layers,
                            "rows": rows})

if __name__ == "__main__":
    main()
