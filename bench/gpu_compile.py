"""Compile the control step (or, with --train, the training step) for an NVIDIA H100 on a machine without one, and
count the kernels it would run.

    python bench/gpu_compile.py --variants qwen05b --attention xla cudnn --gemms xla cublaslt  # every DiT kind
    python bench/gpu_compile.py --variants qwen05b --dit-kernels xla --save-hlo hlo/   # keep the programs
    python bench/gpu_compile.py --variants qwen05b --train --batches 8 --layers unrolled scanned   # training step

(`tiny`'s control step does not compile this way: without autotuning XLA finds no valid tile for one of its small
matmuls. The training step, with Triton GEMMs off as the GPU jobs run it, compiles for tiny and qwen05b.)

XLA can compile for a GPU that is described (a GpuTargetConfigProto) rather than attached; JAX exposes this as
the compile-only devices of a topology (`jax.experimental.topologies`). The program is the one the card would
run, except that nothing is autotuned: every matmul keeps XLA's default, a Triton GEMM, where on the card
about 100 of qwen05b's became cuBLAS calls. `hlo_launches` counts the operations one step executes, by kind
and, from their JAX source paths, by model part. On an H100 the qwen05b step at batch 1 executed 4,779;
compiled here the same program has 4,802 (BENCHMARKS.md, Inference). Since a batch-1 step costs a few
microseconds per operation on that card, levers that cut kernels can be weighed with no GPU at hand, and every
Triton kernel, the Pallas DiT kernels included, is compiled down to the card's machine code.

Needs the CUDA plugin matching jaxlib (the test extra has it: `pip install jax-cuda12-plugin==<jax version>`);
no GPU, driver or CUDA toolkit. The last line printed is the whole result as one JSON object.
"""

from __future__ import annotations

import os

# The host stays the CPU: the CUDA plugin is only asked for a topology, never for a device it cannot find.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse  # noqa: E402
import importlib.metadata  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import jaxlib.version  # noqa: E402
from jax.experimental import topologies  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cronus_jax.inference.compile import DOTS, GEMMS, GRAPHS  # noqa: E402
from cronus_jax.inference.settings import InferenceSettings  # noqa: E402
from cronus_jax.inference.step import act_init  # noqa: E402
from cronus_jax.model import cronus, dit_kernels  # noqa: E402
from cronus_jax.model.config import DIT_KERNELS, CronusConfig  # noqa: E402
from cronus_jax.model.config import ATTENTION_IMPLEMENTATIONS  # noqa: E402
from cronus_jax.model.layers import Implementation, REMAT_POLICIES  # noqa: E402
from cronus_jax.model.presets import model_preset  # noqa: E402
from cronus_jax.train.loop import setup  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hlo_launches import executed_operations, parse_computations  # noqa: E402
from inference import LAYOUTS, PROMPT_TOKENS, add_split_rows_argument, compiled_memory_gib, control_step  # noqa: E402
from profile_trace import operations_by_part  # noqa: E402
from report import print_table, write_result  # noqa: E402
from train_step import bench_config, synthetic_batch  # noqa: E402

# An H100 SXM5 80 GB (compute capability 9.0): the properties XLA's GPU compiler reads to choose fusions,
# tiles and kernels. cuDNN 9.10 is what the image's CUDA 12 stack carries; XLA asks for >= 8.9 to emit
# fused attention.
H100_SXM = """
gpu_device_info {
  cuda_compute_capability { major: 9 minor: 0 }
  core_count: 132
  fpus_per_core: 128
  threads_per_block_limit: 1024
  threads_per_warp: 32
  threads_per_core_limit: 2048
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  shared_memory_per_block: 49152
  shared_memory_per_block_optin: 232448
  shared_memory_per_core: 233472
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
  l2_cache_size: 52428800
  memory_bandwidth: 3352320000000
  clock_rate_ghz: 1.98
  device_memory_size: 84942979072
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 10 patch: 0 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""


def compile_only_gpu(target_config: str = H100_SXM) -> jax.Device:
    """A device to compile for (and never run on): one GPU described by `target_config`."""
    try:
        plugin = importlib.metadata.version("jax-cuda12-plugin")
    except importlib.metadata.PackageNotFoundError:
        plugin = None
    if plugin not in (None, jaxlib.version.__version__):
        raise RuntimeError(f"jax-cuda12-plugin {plugin} does not match jaxlib {jaxlib.version.__version__}; "
                           f"expected `pip install jax-cuda12-plugin=={jaxlib.version.__version__}`.")
    try:
        topology = topologies.get_topology_desc("cronus_jax", platform="cuda", topology="1x1x1",
                                                target_config=target_config)
    except NotImplementedError as error:
        raise RuntimeError(f"JAX has no CUDA plugin here ({error}); expected "
                           f"`pip install jax-cuda12-plugin=={jaxlib.version.__version__}`.") from None
    (device,) = topology.devices
    return device


def abstract_on(tree, device: jax.Device, dtype=None):
    """The tree's leaves as ShapeDtypeStructs placed on `device` (in `dtype` where given)."""
    sharding = jax.sharding.SingleDeviceSharding(device)
    return jax.tree_util.tree_map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, dtype or leaf.dtype,
                                                                    sharding=sharding), tree)


def compile_step(model: cronus.CronusVLA, batch: int, device: jax.Device, unroll: bool = False, gemms: str = "xla",
                 graphs: str = "serial", dots: str = "separate"):
    """`act_step` (the step bench/inference.py times) compiled for `device`, with bf16 weights."""
    config = model.config
    settings = InferenceSettings()
    size = config.image_size
    args = abstract_on((cronus.abstract_params(model),), device, jnp.bfloat16) + abstract_on(
        (jax.eval_shape(lambda: act_init(batch, config, 7, settings)),
         jax.ShapeDtypeStruct((batch, size, size, 3), jnp.float32),
         jax.ShapeDtypeStruct((batch, PROMPT_TOKENS), jnp.int32), jax.ShapeDtypeStruct((batch, PROMPT_TOKENS), bool),
         jax.eval_shape(lambda: jax.random.key(3))), device)
    with dit_kernels.lowering_for_gpu():
        traced = control_step(model, settings, unroll, gemms, graphs, dots).trace(*args)
    return traced.lower().compile()


def compile_train_step(variant: str, batch: int, device: jax.Device, scan_layers: bool, stage: str = "post_train",
                       remat_policy: str | None = None, attention: str = "xla", split_rows: int | None = None):
    """bench/train_step.py's training step (AdamW; each layer rematerialised keeping what `remat_policy` names, or
    no remat if None; the backbone's attention as `attention`) on one `device`, with Triton GEMMs off as the GPU
    jobs run it: without autotuning XLA finds no Triton tile for some of its matmuls."""
    return compile_training_config(bench_config(variant, stage, batch, scan_layers, remat_policy, attention, split_rows),
                                   device)


def compile_training_config(config, device: jax.Device):
    """The training step `config` sets up, on one `device`, on a synthetic batch of `config.data.batch_size`."""
    s = setup(config, devices=[device])
    params = jax.eval_shape(lambda: cronus.init_params(s.model, jax.random.key(0)))
    placed = lambda leaf, sharding: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=sharding)  # noqa: E731
    state = jax.tree_util.tree_map(placed, jax.eval_shape(s.make_state, params), s.state_shardings)
    batch = int(config.data.batch_size)
    data = abstract_on(jax.eval_shape(lambda: synthetic_batch(config.stage, s.plan.model_config, batch)), device)
    return s.step_fn.trace(state, data).lower().compile({"xla_gpu_enable_triton_gemm": False})


# Each model part's device operations, the last columns of both tables.
PART_COLUMNS = [(part, lambda r, part=part: r["operations_by_part"].get(part, 0), "9d")
                for part in ("dino", "siglip", "projector", "llm", "modulator", "dit", "other")]
INFERENCE_TABLE = [("variant", "variant", "8"), ("batch", "batch", "5d"), ("dit", "dit_kernels", ">6"),
                   ("attention", "attention", ">9"), ("gemms", "gemms", ">8"), ("graphs", "graphs", ">10"),
                   ("dots", "dots", ">8"), ("layout", "layout", ">9"), ("peak GiB", "peak_memory_gib", "8.2f"),
                   ("copied GiB", lambda r: r["argument_concatenations"]["gib"], "10.2f"),
                   ("operations", "operations", "10d"), *PART_COLUMNS]
TRAINING_TABLE = [("variant", "variant", "8"), ("stage", "stage", ">10"), ("batch", "per_device_batch", "5d"),
                  ("layers", "layers", ">8"), ("remat", lambda r: r["remat"][:16], ">16"),
                  ("attention", "attention", ">9"), ("peak GiB", "peak_memory_gib", "8.2f"),
                  ("operations", "operations", "10d"), *PART_COLUMNS]


def planned_memory(compiled) -> dict:
    """The compiled program's buffer plan, in GiB: its arguments (for a training step, the state and the batch),
    its scratch, and its peak, arguments included; what says whether a batch may fit the card before it runs
    there. It is this process's XLA, autotuning nothing: for stage 1 without remat an H100 running jax 0.11.2 asked
    for 1.2-1.34x this scratch (BENCHMARKS.md, Training), so such a plan is a lower bound."""
    stats = compiled.memory_analysis()
    # On a GPU the scratch is one allocation beside the arguments and the outputs not donated into them. With
    # serial CUDA graphs that sum is XLA's own peak; with concurrent ones XLA's peak leaves the scratch out.
    return {"argument_gib": stats.argument_size_in_bytes / 2**30, "temp_gib": stats.temp_size_in_bytes / 2**30,
            "peak_memory_gib": compiled_memory_gib(stats)}


DTYPE_BYTES = {"bf16": 2, "f16": 2, "f32": 4, "s32": 4, "u32": 4, "s8": 1, "u8": 1, "pred": 1, "f64": 8, "s64": 8}
ENTRY_FUSION = re.compile(r"^\s*%[\w.\-]+ = (\w+)\[([\d,]*)\]\S* fusion\(([^)]*)\), kind=kLoop, calls=%([\w.\-]+)")


def argument_concatenations(hlo_text: str) -> dict:
    """The step's kernels that only concatenate its arguments (XLA's dot merger joining weight matrices, `dots=
    "merged"`): each call copies those weights. -> {"count": kernels, "gib": what they write, GiB}."""
    entry, computations = parse_computations(hlo_text)
    parameters = {name for name, opcode, _ in computations[entry] if opcode == "parameter"}
    concatenating = {name for name, instructions in computations.items()
                     if {opcode for _, opcode, _ in instructions} == {"parameter", "concatenate"}}
    entry_text = hlo_text.split("\nENTRY ", 1)[1].split("\n}", 1)[0]
    count, written = 0, 0
    for line in entry_text.splitlines():
        match = ENTRY_FUSION.match(line)
        if not match or match.group(4) not in concatenating:
            continue
        operands = re.findall(r"%([\w.\-]+)", match.group(3))
        if operands and all(o in parameters for o in operands):
            count += 1
            written += DTYPE_BYTES[match.group(1)] * math.prod(int(d) for d in match.group(2).split(",") if d)
    return {"count": count, "gib": written / 2**30}


def count(hlo_text: str) -> dict:
    operations = executed_operations(hlo_text)
    return {"operations": operations["operations"], "operations_by_part": operations_by_part(hlo_text),
            "operations_by_kind": operations["by_kind"], "argument_concatenations": argument_concatenations(hlo_text)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variants", "--config", nargs="+", default=["qwen05b"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1])
    parser.add_argument("--dit-kernels", nargs="+", default=["xla", "reduce", "pallas"], choices=DIT_KERNELS)
    parser.add_argument("--attention", nargs="+", default=["xla"], choices=ATTENTION_IMPLEMENTATIONS)
    parser.add_argument("--gemms", nargs="+", default=["cublaslt"], choices=GEMMS,
                        help="how the matmuls compile (gpu_compiler_options)")
    parser.add_argument("--graphs", nargs="+", default=["serial"], choices=GRAPHS,
                        help="how CUDA-graph kernels are ordered (gpu_compiler_options)")
    parser.add_argument("--dots", nargs="+", default=["separate"], choices=DOTS,
                        help="whether XLA merges matmuls that share an input (gpu_compiler_options)")
    parser.add_argument("--layout", nargs="+", default=["inference"], choices=LAYOUTS,
                        help="the parameters as Policy runs them (cronus.inference_params) or as stored")
    parser.add_argument("--unroll-ddim", action="store_true", help="DDIM steps as straight-line code, not a loop")
    parser.add_argument("--train", action="store_true",
                        help="a training step instead (--stage), at per-device batches --batches, layers as --layers")
    parser.add_argument("--stage", default="post_train", choices=("pretrain", "post_train"), help="with --train")
    parser.add_argument("--layers", nargs="+", default=["unrolled"], choices=("unrolled", "scanned"),
                        help="with --train: each layer stack unrolled, or as one lax.scan (train.scan_layers)")
    parser.add_argument("--remat", nargs="+", default=["none"], choices=("none",) + REMAT_POLICIES,
                        help="with --train: each layer rematerialised keeping what the policy names, or not at all")
    add_split_rows_argument(parser)
    parser.add_argument("--save-hlo", default=None, metavar="DIR", help="also write each compiled program's HLO text")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    device = compile_only_gpu()
    if args.train:
        train_rows(args, device)
        return
    rows = []
    for variant in args.variants:
        config = CronusConfig.from_dict(model_preset(variant))
        for kernels, attention, layout in itertools.product(args.dit_kernels, args.attention, args.layout):
            model = cronus.CronusVLA(config, Implementation(
                jnp.bfloat16, attention=attention, dit_kernels=kernels, inference_layout=layout == "inference",
                split_projection_rows=args.split_rows))
            for gemms, graphs, dots, batch in itertools.product(args.gemms, args.graphs, args.dots, args.batches):
                start = time.perf_counter()
                compiled = compile_step(model, batch, device, args.unroll_ddim, gemms, graphs, dots)
                hlo_text = compiled.as_text()
                rows.append({"variant": variant, "batch": batch, "dit_kernels": kernels, "attention": attention,
                             "gemms": gemms, "graphs": graphs, "dots": dots, "layout": layout,
                             "unroll_ddim": args.unroll_ddim,
                             "compile_s": time.perf_counter() - start, **planned_memory(compiled),
                             **count(hlo_text)})
                if args.save_hlo:
                    Path(args.save_hlo).mkdir(parents=True, exist_ok=True)
                    name = f"{variant}_b{batch}_{kernels}_{attention}_{gemms}_{graphs}_{dots}_{layout}.hlo"
                    (Path(args.save_hlo) / name).write_text(hlo_text)
                print(json.dumps(rows[-1]), flush=True)
    print_table(rows, INFERENCE_TABLE,
                f"compiled for {device.device_kind}, no GPU attached; device operations per step")
    write_result(args.out, {"target": device.device_kind, "rows": rows})


def train_rows(args, device: jax.Device) -> None:
    rows = []
    for variant, layers, remat, attention, batch in itertools.product(args.variants, args.layers, args.remat,
                                                                       args.attention, args.batches):
        start = time.perf_counter()
        compiled = compile_train_step(variant, batch, device, layers == "scanned", args.stage,
                                      remat_policy=None if remat == "none" else remat, attention=attention,
                                      split_rows=args.split_rows)
        hlo_text = compiled.as_text()
        rows.append({"variant": variant, "stage": args.stage, "per_device_batch": batch, "layers": layers,
                     "remat": remat, "attention": attention, "compile_s": time.perf_counter() - start,
                     **planned_memory(compiled), **count(hlo_text)})
        if args.save_hlo:
            Path(args.save_hlo).mkdir(parents=True, exist_ok=True)
            name = f"{variant}_{args.stage}_b{batch}_{layers}_{remat}_{attention}.hlo"
            (Path(args.save_hlo) / name).write_text(hlo_text)
        print(json.dumps(rows[-1]), flush=True)
    print_table(rows, TRAINING_TABLE, f"compiled for {device.device_kind}, no GPU attached; device operations and "
                "planned peak memory per training step")
    write_result(args.out, {"target": device.device_kind, "rows": rows})


if __name__ == "__main__":
    main()
