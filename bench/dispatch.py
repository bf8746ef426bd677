"""The host's cost, per call, of handing a policy's weights to its jitted step: as about a thousand argument buffers,
or closed over, which JAX then hands to the program as hoisted constants prepared once (what `Policy` does where
JAX hoists them, `inference.compile.constants_are_hoisted`).

    python bench/dispatch.py --variants tiny qwen05b

Each probe is a trivial program that reads one element of every weight, so that every buffer reaches the program;
the weights are zeros in the inference layout (bf16), so nothing is drawn and the model is never compiled. Per
variant: the median ms of a call with the weights as arguments, closed over, and with no weights at all; the
difference is the host's share that closing over saves. Sets JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=1 unless the
environment says otherwise. The last line printed is the whole result as one JSON object.
"""

from __future__ import annotations

import os

# Read by JAX once, when it is imported (inference.compile.constants_are_hoisted).
os.environ.setdefault("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cronus_jax.model import cronus  # noqa: E402
from cronus_jax.model.config import CronusConfig  # noqa: E402
from cronus_jax.model.presets import model_preset  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import program_parameters, require_hoisted_constants, timed  # noqa: E402
from report import print_table, write_result  # noqa: E402
from spread import spread  # noqa: E402

TABLE = [("variant", "variant", "8"), ("leaves", "weight_leaves", "7d"), ("as arguments ms", "arguments_ms", "16.3f"),
         ("closed over ms", "closed_ms", "15.3f"), ("no weights ms", "no_weights_ms", "14.3f"),
         ("saved ms", "saved_ms", "9.3f")]


def zero_inference_params(variant: str):
    """The variant's weights as Policy holds them (inference layout, bf16), all zeros."""
    model = cronus.CronusVLA(CronusConfig.from_dict(model_preset(variant)))
    abstract = jax.eval_shape(cronus.inference_params, cronus.abstract_params(model))
    return jax.tree_util.tree_map(lambda leaf: jnp.zeros(leaf.shape, jnp.bfloat16), abstract)


def read_every_leaf(params) -> jax.Array:
    return sum(leaf.reshape(-1)[0].astype(jnp.float32) for leaf in jax.tree_util.tree_leaves(params))


def dispatch_row(variant: str, iters: int, groups: int) -> dict:
    params = jax.block_until_ready(zero_inference_params(variant))
    scalar = jnp.float32(0)
    as_arguments = jax.jit(lambda p, x: read_every_leaf(p) + x).lower(params, scalar).compile()
    closed_over = jax.jit(lambda x: read_every_leaf(params) + x).lower(scalar).compile()
    alone = jax.jit(lambda x: x + 1).lower(scalar).compile()
    probes = {"arguments_ms": (as_arguments, params, scalar), "closed_ms": (closed_over, scalar),
              "no_weights_ms": (alone, scalar)}
    # Interleaved groups, each probe's median the median of its groups' medians: the host's speed drifts.
    medians = {name: [] for name in probes}
    for _ in range(groups):
        for name, (fn, *args) in probes.items():
            medians[name].append(1e3 * spread(timed(fn, *args, iters=iters))[0])
    row = {"variant": variant, "weight_leaves": len(jax.tree_util.tree_leaves(params)),
           "closed_program_parameters": program_parameters(closed_over),
           **{name: spread(values)[0] for name, values in medians.items()}}
    row["saved_ms"] = row["arguments_ms"] - row["closed_ms"]
    return row


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variants", "--config", nargs="+", default=["tiny", "qwen05b"])
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--groups", type=int, default=5)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    require_hoisted_constants(parser, "bench/dispatch.py")
    rows = [dispatch_row(variant, args.iters, args.groups) for variant in args.variants]
    print_table(rows, TABLE)
    write_result(args.out, {"rows": rows})

if __name__ == "__main__":
    main()
