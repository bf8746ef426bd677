"""The GPU benchmark scripts run on CPU at the tiny config, as CI's smoke run: each prints a table and, as
its last line, one strict JSON object whose rows carry the measured fields."""

from __future__ import annotations

import collections
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _reject_constant(name):
    raise ValueError(f"non-standard JSON constant {name}")


def run_bench(script: str, *args: str, env: dict | None = None) -> dict:
    """Runs bench/<script> and parses its last output line as strict JSON (no NaN or Infinity)."""
    done = subprocess.run([sys.executable, str(ROOT / "bench" / script), *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=900, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert len(lines) > 2, done.stdout  # the table comes before the JSON line
    return json.loads(lines[-1], parse_constant=_reject_constant)


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def test_inference_bench_reports_latency_floors_and_flops():
    result = run_bench("inference.py", "--config", "tiny", "--batches", "1", "2", "--iters", "3", "--profile", "2",
                       "--dit-kernels", "xla", "reduce")
    assert result["device"] == "cpu" and _positive(result["ceilings"]["bandwidth_bytes_per_s"])
    from cronus_jax.inference.settings import InferenceSettings
    from cronus_jax.inference.step import act_init
    from cronus_jax.model import cronus
    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.presets import model_preset
    config = CronusConfig.from_dict(model_preset("tiny"))
    params = jax.eval_shape(cronus.inference_params, cronus.abstract_params(cronus.CronusVLA(config)))
    state = jax.eval_shape(lambda: act_init(1, config, 7, InferenceSettings()))
    step_arguments = len(jax.tree_util.tree_leaves((params, state))) + 4  # images, ids, mask, one scalar
    assert step_arguments > 100
    # Each batch with each DiT attention, on the same weights: the same arithmetic and bytes, other kernels.
    assert [(r["variant"], r["batch"], r["dit_kernels"], r["gemms"], r["graphs"]) for r in result["rows"]] == [
        ("tiny", b, k, "cublaslt", "serial") for b in (1, 2) for k in ("xla", "reduce")]  # Policy's GPU defaults
    for xla, reduce in zip(result["rows"][::2], result["rows"][1::2]):
        assert (reduce["flops"], reduce["weight_bytes"]) == (xla["flops"], xla["weight_bytes"])
        assert reduce["operations_by_kind"] != xla["operations_by_kind"]
    for r in result["rows"]:
        assert all(_positive(r[k]) for k in ("median_ms", "steps_per_s", "flops", "xla_flops", "weight_bytes",
                                               "floor_ms_bytes", "floor_ms_flops"))
        assert r["p10_ms"] <= r["median_ms"] <= r["p90_ms"]
        assert r["actions_finite"]  # a bench on NaNs (e.g. token ids past the vocabulary) is no measurement
        assert r["peak_memory_gib"] is None  # CPU keeps no device memory statistics
        assert _positive(r["planned_memory_gib"])  # the compiled step's own buffers
        assert r["operations"] >= sum(r["operations_by_kind"].values()) > 0
        assert sum(r["operations_by_part"].values()) == r["operations"]
        assert r["us_per_operation"] == pytest.approx(1e3 * r["median_ms"] / r["operations"])
        # The host's share: a trivial kernel called with every one of the step's argument buffers, and with one.
        assert r["arguments"] == step_arguments
        assert _positive(r["round_trip_ms"]) and _positive(r["empty_round_trip_ms"])
        assert r["argument_ms"] == pytest.approx(r["round_trip_ms"] - r["empty_round_trip_ms"])
        # The profile's thunks are the compiled program's: each is found in its HLO and named by model part,
        # nearly as many as the count read from that HLO (which adds a kernel per loop condition), the DiT's
        # once per DDIM step and block at least.
        profile = r["profile"]
        assert profile["steps"] == 2 and profile["unmatched_kernels"] == 0
        assert 0.8 * r["operations"] < profile["kernels"] <= r["operations"]
        assert {"dino", "siglip", "llm", "dit"} <= set(profile["by_part"])
        assert profile["by_part"]["dit"]["kernels"] >= 10 * 2  # sample steps x the tiny DiT's depth
        assert sum(p["kernels"] for p in profile["by_part"].values()) == pytest.approx(profile["kernels"])
        assert sum(p["ms"] for p in profile["by_part"].values()) == pytest.approx(profile["kernel_ms"])
        assert 0 < profile["busy_ms"] <= profile["wall_ms"]
        assert profile["idle_ms"] == pytest.approx(profile["wall_ms"] - profile["busy_ms"])
    # Twice the batch is twice the arithmetic of one step; the weights read stay the same. XLA counts the
    # DDIM loop's body once, so the counted FLOPs exceed its figure.
    rows = result["rows"][::2]
    assert all(r["flops"] > r["xla_flops"] for r in rows)
    assert rows[1]["flops"] == pytest.approx(2 * rows[0]["flops"], rel=0.05)
    assert rows[1]["weight_bytes"] == rows[0]["weight_bytes"]
    # The bytes floor counts the DiT's weights once per DDIM step, the backbone's once.
    for r in rows:
        assert r["streamed_weight_bytes"] > r["weight_bytes"]
        assert r["floor_ms_bytes"] == pytest.approx(1e3 * r["streamed_weight_bytes"]
                                                    / result["ceilings"]["bandwidth_bytes_per_s"])


def test_inference_bench_times_the_step_closing_over_its_weights_as_hoisted_constants():
    """--closed-params: the same step, its weights closed over and handed to the program as hoisted constants, so a
    call takes only the state and inputs; the weights stay program parameters (not embedded values)."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS"}
    result = run_bench("inference.py", "--config", "tiny", "--batches", "1", "--iters", "2", "--dit-kernels", "xla",
                       "--closed-params", env=env)
    (row,) = result["rows"]
    from cronus_jax.inference.settings import InferenceSettings
    from cronus_jax.inference.step import act_init
    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.presets import model_preset
    config = CronusConfig.from_dict(model_preset("tiny"))
    state_leaves = len(jax.tree_util.tree_leaves(jax.eval_shape(
        lambda: act_init(1, config, 7, InferenceSettings()))))
    assert row["closed_arguments"] == state_leaves + 4  # images, ids, mask, the key: no weights
    # Every weight the step reads is still a parameter of the program: at least the ~1,000-minus-unused leaves.
    assert row["closed_program_parameters"] > row["arguments"] - 50 > 100
    assert row["closed_actions_finite"] and _positive(row["closed_median_ms"]) and _positive(row["closed_compile_s"])
    assert row["closed_p10_ms"] <= row["closed_median_ms"] <= row["closed_p90_ms"]
    # Told not to hoist, the bench refuses rather than embed the weights in the program.
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "inference.py"), "--config", "tiny", "--closed-params"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**env, "JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS": "0"})
    assert done.returncode == 2 and "JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=1" in done.stderr


def test_dispatch_bench_times_the_weights_as_arguments_and_closed_over():
    """bench/dispatch.py: a call reading every weight, the weights handed over as arguments or closed over (hoisted, so
    still every one a program parameter, not embedded values), and with none."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS"}
    (row,) = run_bench("dispatch.py", "--variants", "tiny", "--iters", "20", "--groups", "2", env=env)["rows"]
    assert row["closed_program_parameters"] == row["weight_leaves"] > 100
    assert all(_positive(row[k]) for k in ("arguments_ms", "closed_ms", "no_weights_ms"))
    assert row["saved_ms"] == pytest.approx(row["arguments_ms"] - row["closed_ms"])


def test_spread_gives_nearest_rank_percentiles_for_any_number_of_timings():
    """bench/spread.py, the p10/p90 of every bench: one timing is its own spread; of 20 shuffled timings
    the 10th and 90th percentiles are the 3rd and 18th smallest (nearest rank, the same index each side)."""
    sys.path.insert(0, str(ROOT / "bench"))
    from spread import spread
    assert spread([0.5], 1e3) == (500.0, 500.0, 500.0)
    times = list(np.random.default_rng(0).permutation(np.arange(1.0, 21.0)))
    assert spread(times) == (10.5, 3.0, 18.0)


_PROFILED_HLO = """HloModule jit_step, entry_computation_layout={()->f32[8]{0}}

%fused_computation (p0: f32[8]) -> f32[8] {
  %p0 = f32[8]{0} parameter(0)
  ROOT %add.3 = f32[8]{0} add(%p0, %p0), metadata={op_name="jit(step)/features/vision/dino/blocks_0/add"}
}

ENTRY %main.9 (x: f32[8]) -> f32[8] {
  %x = f32[8]{0} parameter(0)
  %fusion.1 = f32[8]{0} fusion(%x), kind=kLoop, calls=%fused_computation, metadata={op_name="jit(step)/add"}
  ROOT %custom-call.2 = f32[8]{0} custom-call(%fusion.1), custom_call_target="__cublas$gemm", \
metadata={op_name="jit(step)/features/llm/layers_0/mlp/dot_general"}
}
"""


def _gpu_like_trace() -> dict:
    """The layout of a GPU profile: host launches also tagged with their HLO op, kernels on two compute
    streams of the device, and a derived 'XLA Ops' line repeating them; one kernel of another program."""
    def meta(pid, name, tid=None):
        event = {"ph": "M", "pid": pid, "name": "thread_name" if tid is not None else "process_name",
                 "args": {"name": name}}
        return event if tid is None else {**event, "tid": tid}

    def op(pid, tid, ts, dur, hlo_op, module="jit_step"):
        return {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": f"kernel_{hlo_op}",
                "args": {"hlo_op": hlo_op, "hlo_module": module}}

    return {"traceEvents": [
        meta(1, "/host:CPU"), meta(2, "/device:GPU:0 (NVIDIA H100)"), meta(2, "Stream #7(Compute)", 10),
        meta(2, "Stream #8(Compute)", 12), meta(2, "XLA Ops", 11),
        op(1, 5, 0, 2, "fusion.1"), op(2, 11, 0, 10, "fusion.1"),
        # step 1: fusion 0-10, gemm 15-20; step 2: fusion 40-50 beside a gemm 45-55 on the other stream
        op(2, 10, 0, 10, "fusion.1"), op(2, 10, 15, 5, "custom-call.2"),
        op(2, 10, 40, 10, "fusion.1"), op(2, 12, 45, 10, "custom-call.2"),
        op(2, 10, 60, 100, "fusion.1", module="jit_other")]}


def test_profile_splits_device_time_by_model_part_kind_and_idle():
    """bench/profile_trace.py on a trace laid out as the GPU writes it: only the device's stream kernels of
    the profiled program count, overlapping kernels are busy once, a fusion whose own path is a bare add
    takes its fused computation's model part, and the idle time is the wall time not covered by kernels."""
    sys.path.insert(0, str(ROOT / "bench"))
    from profile_trace import device_operations, instruction_index, module_name, summarize

    index = instruction_index(_PROFILED_HLO)
    assert index["fusion.1"] == ("fusion", "jit(step)/features/vision/dino/blocks_0/add")
    assert index["custom-call.2"] == ("custom-call:__cublas$gemm", "jit(step)/features/llm/layers_0/mlp/dot_general")
    operations = device_operations(_gpu_like_trace(), module_name(_PROFILED_HLO))
    assert [(op["hlo_op"], op["start_us"]) for op in operations] == [
        ("fusion.1", 0), ("custom-call.2", 15), ("fusion.1", 40), ("custom-call.2", 45)]
    unnamed_streams = _gpu_like_trace()
    for event in unnamed_streams["traceEvents"]:
        if event["name"] == "thread_name" and event["args"]["name"].startswith("Stream"):
            event["args"]["name"] = f"Compute {event['tid']}"
    assert device_operations(unnamed_streams, "jit_step") == operations
    summary = summarize(operations, index, steps=2, wall_s=100e-6)
    assert summary["kernels"] == 2 and summary["unmatched_kernels"] == 0
    assert summary["kernel_ms"] == pytest.approx(35e-3 / 2) and summary["busy_ms"] == pytest.approx(30e-3 / 2)
    assert summary["wall_ms"] == pytest.approx(0.05) and summary["idle_ms"] == pytest.approx(0.05 - 0.015)
    assert summary["by_part"] == {"dino": {"kernels": 1, "ms": pytest.approx(0.01), "us_per_kernel": 10},
                                  "llm": {"kernels": 1, "ms": pytest.approx(0.0075), "us_per_kernel": 7.5}}
    assert list(summary["by_kind"]) == ["fusion", "custom-call:__cublas$gemm"]
    assert summary["top_ops"][0] == {"hlo_op": "fusion.1", "kind": "fusion", "part": "dino", "kernels": 1,
                                     "ms": pytest.approx(0.01)}
    # Kernels run inside a CUDA graph carry the graph's name; a fusion's kernel is named after its
    # instruction, a library kernel is not (it stays unmatched).
    graphed = [{"name": "fusion_1", "hlo_op": "command_buffer_3", "start_us": 0.0, "dur_us": 4.0},
               {"name": "sm90_xmma_gemm_bf16", "hlo_op": "command_buffer_3", "start_us": 5.0, "dur_us": 2.0}]
    summary = summarize(graphed, index, steps=1, wall_s=10e-6)
    assert summary["kernels"] == 2 and summary["unmatched_kernels"] == 1
    assert summary["by_part"]["dino"]["kernels"] == 1 and summary["by_kind"]["fusion"]["kernels"] == 1
    with pytest.raises(ValueError, match="no device operations of module 'jit_absent'.*jit_other"):
        device_operations(_gpu_like_trace(), "jit_absent")
    with pytest.raises(ValueError, match="HloModule"):
        module_name("ENTRY %main () -> f32[] {}")


def test_executed_operations_count_loop_bodies_per_iteration():
    """bench/hlo_launches.py on programs whose executed-operation counts follow from their structure: a
    loop's body runs once per iteration and its condition once more, nested loops multiply, and a
    conditional counts its larger branch."""
    sys.path.insert(0, str(ROOT / "bench"))
    import jax
    import jax.numpy as jnp
    from hlo_launches import executed_operations

    x = jnp.ones((8, 8))
    step = lambda i, x: jnp.tanh(x @ x) + jnp.sin(x)  # noqa: E731

    def count(fn, *args):
        return executed_operations(jax.jit(fn).lower(*args).compile().as_text())

    three, seven = (count(lambda x, n=n: jax.lax.fori_loop(0, n, step, x), x) for n in (3, 7))
    straight = count(lambda x: step(0, x), x)["operations"]
    assert three["unknown_trip_counts"] == seven["unknown_trip_counts"] == 0
    per_iteration = (seven["operations"] - three["operations"]) / 4
    assert per_iteration == int(per_iteration) and per_iteration >= straight  # body (+ counter) and condition
    assert three["operations"] - 3 * per_iteration < per_iteration  # the rest runs once
    nested = count(lambda x: jax.lax.fori_loop(0, 4, lambda i, x: jax.lax.fori_loop(0, 5, step, x), x), x)
    assert nested["operations"] >= 20 * straight
    big, small = (lambda x: jnp.tanh(x @ x) @ x + 1), (lambda x: x * 2)
    branched = count(lambda x, p: jax.lax.cond(p, big, small, x), x, True)["operations"]
    assert branched >= count(big, x)["operations"] > count(small, x)["operations"]
    with pytest.raises(ValueError, match="no ENTRY computation"):
        executed_operations("HloModule empty")


@pytest.mark.slow
def test_gpu_compile_counts_an_h100s_kernels_and_the_fused_dits_cut_the_dits():
    """bench/gpu_compile.py compiles qwen05b's batch-1 step for an H100 on this CPU-only machine, Triton
    kernels down to machine code, and counts the kernels by model part. With the XLA DiT, the DiT's 10 DDIM
    steps hold most of them; with the Pallas attention, each of a block's two attentions is one Triton call
    in place of XLA's five or six, and the rest of the program is unchanged; with the "reduce" attention and
    the matmuls as cuBLASLt calls (Policy's defaults), XLA fuses each attention into one kernel and the bias,
    GELU and residual adds become epilogues. (Compiling, not only lowering, is what caught a bf16 tanh that
    Triton refuses, in an earlier kernel.) Three compiles: "reduce" with Triton GEMMs, 13 kernels a block and
    step (BENCHMARKS.md), is not compiled here."""
    result = run_bench("gpu_compile.py", "--variants", "qwen05b", "--batches", "1", "--dit-kernels", "xla",
                       "pallas", "--gemms", "xla")
    assert result["target"] == "NVIDIA H100 80GB HBM3"
    xla, pallas = result["rows"]
    reduce_lt, = run_bench("gpu_compile.py", "--variants", "qwen05b", "--batches", "1", "--dit-kernels", "reduce")[
        "rows"]  # Policy's defaults
    assert [(r["dit_kernels"], r["gemms"]) for r in (xla, pallas, reduce_lt)] == [
        ("xla", "xla"), ("pallas", "xla"), ("reduce", "cublaslt")]
    for row in (xla, pallas, reduce_lt):
        assert sum(row["operations_by_part"].values()) == row["operations"]
        assert sum(row["operations_by_kind"].values()) == row["operations"]
        # gpu_compiler_options' dots="separate", and Policy's inference layout: no weights copied
        assert row["dots"] == "separate" and row["layout"] == "inference"
        assert row["argument_concatenations"]["count"] == 0
    for row in (xla, pallas):
        assert row["operations_by_kind"]["fusion:__triton_nested_gemm_fusion"] > 100  # matmuls as Triton GEMMs
    assert 3000 < xla["operations"] < 6000  # an H200 ran 3,978 of this program before its last fix (BENCHMARKS.md)
    assert xla["operations_by_part"]["dit"] > 0.6 * xla["operations"]
    for row in (xla, reduce_lt):
        assert "custom-call:__gpu$xla.gpu.triton" not in row["operations_by_kind"]
    blocks, sample_steps = 12, 10  # DiT-B; the paper's DDIM steps
    assert pallas["operations_by_kind"]["custom-call:__gpu$xla.gpu.triton"] == 2 * blocks * sample_steps
    # Per block, XLA's head splits, transposes, two batched matmuls and softmax give way to the two kernels
    # and the split matmuls' reductions, which XLA had fused into the transposes: 7 fewer (849 counted).
    saved = xla["operations_by_part"]["dit"] - pallas["operations_by_part"]["dit"]
    assert saved >= 7 * blocks * sample_steps, saved
    assert xla["operations_by_part"]["dit"] > 20 * blocks * sample_steps
    for part in ("dino", "siglip", "projector", "llm"):
        assert pallas["operations_by_part"][part] == xla["operations_by_part"][part] > 0
    # cuBLASLt: no Triton GEMM is left, and a block's matmuls take their bias, GELU and residual adds as
    # epilogues. The "reduce" DiT's 24 tokens need no padding for cuBLAS, and it has no head transposes: 11
    # kernels a block and step (LayerNorm, matmul and attention fusion for each attention, its projection, the
    # MLP's two matmuls), against XLA's 22. Its action embedder is a fused sum, not a cuBLAS call with its operands
    # padded: 1,400 kernels in all (with XLA's dot merger, which joins the blocks' cross-attention key-value
    # matmuls, 1,378 against 1,408).
    assert "fusion:__triton_nested_gemm_fusion" not in reduce_lt["operations_by_kind"]
    assert reduce_lt["operations_by_kind"]["custom-call:__cublas$lt$matmul"] > 1000
    assert reduce_lt["operations_by_part"]["dit"] <= (11 * blocks + 8) * sample_steps
    assert reduce_lt["operations"] < 0.7 * xla["operations"]  # reduce_lt: 2,469 (2,200 with cuDNN's attention)
    # DINOv2's 261 tokens run padded to 264 (vision.padded_token_count), so no block pads its four matmul inputs
    # for cuBLAS: 245 kernels in 24 blocks, where padding each input took 337.
    assert reduce_lt["operations_by_part"]["dino"] < 11 * 24
    # The LLM's q/k/v and gate/up fused at load, q and k rotated together: 294 kernels in 24 layers with cuBLASLt
    # (with HF's separate matmuls, about 14 a layer).
    assert reduce_lt["operations_by_part"]["llm"] < 13 * 24


def test_concurrent_graphs_reach_the_h100_compile_and_keep_independent_buffers_apart():
    """`graphs="concurrent"` (gpu_compiler_options) orders CUDA-graph kernels by the buffers they share. Two
    independent matmul chains compiled for an H100 on this CPU: serially the second reuses the first's scratch;
    concurrently each keeps its own, so the plan's scratch doubles. A value XLA does not know is refused."""
    sys.path.insert(0, str(ROOT / "bench"))
    import gpu_compile
    import jax
    import jax.numpy as jnp

    from cronus_jax.inference.compile import gpu_compiler_options

    device = gpu_compile.compile_only_gpu()
    x = jax.ShapeDtypeStruct((256, 1024), jnp.bfloat16, sharding=jax.sharding.SingleDeviceSharding(device))

    def two_chains(a, b):
        return jnp.tanh(a @ a.T).sum() + jnp.sin(b @ b.T).sum()

    def compiled(options):
        return jax.jit(two_chains, compiler_options=options).trace(x, x).lower().compile()

    def scratch(options):
        return compiled(options).memory_analysis().temp_size_in_bytes

    serial, concurrent = (scratch(gpu_compiler_options(graphs=g)) for g in ("serial", "concurrent"))
    assert gpu_compiler_options(graphs="serial") == {"xla_gpu_dot_merger_threshold_mb": 0}  # no other
    assert concurrent == 2 * serial > 0
    # The plan's peak is the inputs, the scalar output and the scratch, in both modes: serially it is XLA's own
    # figure; concurrently XLA's leaves the scratch out.
    inputs = 2 * 256 * 1024 * 2
    for options, temp in ((None, serial), (gpu_compiler_options(graphs="concurrent"), concurrent)):
        plan = gpu_compile.planned_memory(compiled(options))
        assert plan["peak_memory_gib"] * 2**30 == inputs + 2 + temp
    assert compiled(None).memory_analysis().peak_memory_in_bytes == inputs + 2 + serial
    with pytest.raises(Exception, match="'SOMETIMES' is not a valid enum value"):
        scratch({"xla_gpu_command_buffer_scheduling_mode": "SOMETIMES"})


def test_separate_dots_keep_the_h100_step_from_copying_its_weights():
    """XLA's dot merger (`dots="merged"`) joins two matmuls of one input by concatenating their weight matrices,
    the program's arguments, in a kernel every call; `dots="separate"` (gpu_compiler_options' default)
    keeps the two matmuls. Compiled for an H100 on this CPU; `argument_concatenations` finds that copy."""
    sys.path.insert(0, str(ROOT / "bench"))
    import gpu_compile
    import jax
    import jax.numpy as jnp

    from cronus_jax.inference.compile import gpu_compiler_options

    sharding = jax.sharding.SingleDeviceSharding(gpu_compile.compile_only_gpu())
    x = jax.ShapeDtypeStruct((288, 896), jnp.bfloat16, sharding=sharding)
    w = jax.ShapeDtypeStruct((896, 4864), jnp.bfloat16, sharding=sharding)

    def gated_mlp(h, gate, up):  # the LLM's MLP input side
        return jax.nn.silu(h @ gate) * (h @ up)

    def compiled(dots: str):
        options = gpu_compiler_options("cublaslt", dots=dots)
        return jax.jit(gated_mlp, compiler_options=options).trace(x, w, w).lower().compile().as_text()

    merged, separate = compiled("merged"), compiled("separate")
    assert gpu_compile.argument_concatenations(merged) == {"count": 1, "gib": 896 * 9728 * 2 / 2**30}
    assert gpu_compile.argument_concatenations(separate) == {"count": 0, "gib": 0.0}
    matmuls = [gpu_compile.count(t)["operations_by_kind"]["custom-call:__cublas$lt$matmul"] for t in (merged, separate)]
    assert matmuls == [1, 2]
    with pytest.raises(ValueError, match="dots=.joined.; expected one of separate, merged"):
        gpu_compiler_options(dots="joined")


def test_fused_projections_give_the_h100_layer_fewer_matmuls_and_no_weight_copies():
    """`Policy`'s LLM layout (`llm.fuse_projections`: q/k/v and gate/up joined once at load) compiles a qwen05b
    decoder layer for an H100 to four cuBLASLt matmuls where HF's separate projections take seven, and q and k
    rotate in one kernel; no weights are copied in either (the dot merger, which would join them by copying,
    is off)."""
    sys.path.insert(0, str(ROOT / "bench"))
    import gpu_compile
    import jax
    import jax.numpy as jnp

    from cronus_jax.inference.compile import gpu_compiler_options
    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.llm import DecoderLayer, fuse_projections
    from cronus_jax.model.presets import model_preset

    config = CronusConfig.from_dict(model_preset("qwen05b")).llm
    sharding = jax.sharding.SingleDeviceSharding(gpu_compile.compile_only_gpu())
    tokens = 288
    x = jax.ShapeDtypeStruct((1, tokens, config.width), jnp.bfloat16, sharding=sharding)
    tables = jax.ShapeDtypeStruct((1, tokens, config.head_dim), jnp.float32, sharding=sharding)
    mask = jax.ShapeDtypeStruct((1, tokens), bool, sharding=sharding)
    separate_layer = DecoderLayer(config, jnp.bfloat16, "cudnn")
    separate = jax.eval_shape(lambda: separate_layer.init(jax.random.key(0), jnp.zeros(x.shape, x.dtype),
                                                          jnp.zeros(tables.shape), jnp.zeros(tables.shape),
                                                          jnp.ones(mask.shape, bool)))
    fused = jax.eval_shape(lambda p: {"params": fuse_projections({"layers_0": p["params"]})["layers_0"]}, separate)

    def compiled(layer, params):
        params = jax.tree_util.tree_map(lambda p: jax.ShapeDtypeStruct(p.shape, jnp.bfloat16, sharding=sharding),
                                        params)
        step = jax.jit(layer.apply, compiler_options=gpu_compiler_options("cublaslt"))
        return gpu_compile.count(text := step.trace(params, x, tables, tables, mask).lower().compile().as_text()), text

    (fused_count, fused_text), (separate_count, separate_text) = (
        compiled(DecoderLayer(config, jnp.bfloat16, "cudnn", fused_projections=True), fused),
        compiled(separate_layer, separate))
    matmuls = [c["operations_by_kind"]["custom-call:__cublas$lt$matmul"] for c in (fused_count, separate_count)]
    assert matmuls == [4, 7]
    # Two matmuls fewer, and q and k rotated in one kernel (with v's slice) rather than two: 12 against 15.
    assert separate_count["operations"] - fused_count["operations"] >= 3
    for text in (fused_text, separate_text):
        assert gpu_compile.argument_concatenations(text)["count"] == 0


@pytest.mark.slow
def test_gpu_compile_counts_the_training_steps_kernels_and_the_scans_residual_copies():
    """`bench/gpu_compile.py --train` compiles the post-training step for an H100 on this CPU: scanned, the layer
    stacks save each layer's activations into stacked residuals (dynamic-update-slice kernels) that the unrolled
    step keeps where they were made, so it runs more kernels (tiny: 1,707 against 938; qwen05b at batch 8:
    14,982 against 9,787, BENCHMARKS.md)."""
    result = run_bench("gpu_compile.py", "--variants", "tiny", "--train", "--batches", "2", "--layers", "unrolled",
                       "scanned")
    assert result["target"] == "NVIDIA H100 80GB HBM3"
    unrolled, scanned = result["rows"]
    assert [(r["layers"], r["per_device_batch"], r["attention"]) for r in result["rows"]] == [
        ("unrolled", 2, "xla"), ("scanned", 2, "xla")]
    for row in result["rows"]:
        assert sum(row["operations_by_part"].values()) == row["operations"]
        assert row["operations_by_kind"]["custom-call:__cublas$lt$matmul"] > 50  # forward and backward matmuls
        assert "fusion:__triton_nested_gemm_fusion" not in row["operations_by_kind"]
        # The plan's peak holds the arguments (state and batch) and the activations besides.
        assert 0 < row["argument_gib"] < row["peak_memory_gib"] < 80
    assert unrolled["argument_gib"] == scanned["argument_gib"]  # the same state either way
    assert scanned["operations"] > 1.5 * unrolled["operations"]
    for part in ("dino", "siglip", "llm", "dit"):
        assert scanned["operations_by_part"][part] > unrolled["operations_by_part"][part] > 0


def test_cudnn_training_step_compiles_for_an_h100_with_an_odd_llm_sequence(monkeypatch):
    """The post-training step with `train.attention="cudnn"` (what "auto" picks on an NVIDIA GPU), compiled for an
    H100 on this CPU through jax's own cuDNN checks: a 33-token prompt makes the LLM's sequence 289 tokens, which
    jax refuses to differentiate through cuDNN's masked attention ("Unsupported sequence length Q 289, KV 289")
    unless `CausalLM` pads it; the ViTs' 256 tokens are padded by `padded_token_count` as well."""
    sys.path.insert(0, str(ROOT / "bench"))
    import gpu_compile
    import jax
    import train_step

    from cronus_jax.train.loop import plan

    monkeypatch.setattr(train_step, "TEXT_TOKENS", 33)
    device = gpu_compile.compile_only_gpu()
    config = train_step.bench_config("tiny", "post_train", 2, False, None, "cudnn")
    config.train.precision = "bfloat16"  # tiny trains in float32, which cuDNN's kernel does not take
    model_config = plan(config, [device]).model_config
    assert plan(config, [device]).attention == "cudnn"
    assert jax.eval_shape(lambda: train_step.synthetic_batch("post_train", model_config, 2)).token_ids.shape == (2, 33)
    text = gpu_compile.compile_training_config(config, device).as_text()
    calls = collections.Counter(re.findall(r'custom_call_target="__cudnn\$fmha(\w+)"', text))
    # The LLM's masked attention (a bias to cuDNN) over the current and the past frames, and its gradient for the
    # current one, in each of tiny's 2 layers; the ViTs' unmasked attention likewise, forward and backward.
    assert calls["ScaleBiasSoftmax"] == 2 * 2 and calls["ScaleBiasSoftmaxBackward"] == 2
    assert calls["Softmax"] >= 4 and calls["SoftmaxBackward"] >= 2


def test_cudnn_dit_compiles_each_attention_into_one_cudnn_kernel_for_an_h100(tiny_config):
    """`dit_kernels="cudnn"`, compiled for an H100 on this CPU through jax's cuDNN checks: in the DDIM loop's body each
    block's self- and cross-attention is one cuDNN call on the unpadded 17 tokens and the condition's tokens, where the
    matmul form ("xla") has none and runs its batched matmuls and head transposes instead."""
    sys.path.insert(0, str(ROOT / "bench"))
    import gpu_compile
    import jax
    import jax.numpy as jnp

    from cronus_jax.model import cronus
    from cronus_jax.inference.compile import gpu_compiler_options
    from cronus_jax.model.layers import Implementation

    device = gpu_compile.compile_only_gpu()
    chunk = jax.ShapeDtypeStruct((2, tiny_config.num_frames, tiny_config.llm.width), jnp.bfloat16,
                                 sharding=jax.sharding.SingleDeviceSharding(device))
    shapes = jax.eval_shape(lambda: cronus.init_params(cronus.CronusVLA(tiny_config), jax.random.key(0)))
    params = gpu_compile.abstract_on(shapes, device, jnp.bfloat16)

    def cudnn_calls(kernels):
        model = cronus.CronusVLA(tiny_config, Implementation(jnp.bfloat16, dit_kernels=kernels))
        sample = jax.jit(lambda p, c: cronus.sample_actions(model, p, c, jax.random.key(1)),
                         compiler_options=gpu_compiler_options("cublaslt", "serial"))  # Policy's
        text = sample.lower(params, chunk).compile().as_text()
        return re.findall(r'custom_call_target="__cudnn\$fmha(\w+)"', text)

    assert cudnn_calls("cudnn") == ["Softmax"] * (2 * tiny_config.decoder.depth)
    assert cudnn_calls("xla") == []


def test_train_step_bench_reports_mfu():
    result = run_bench("train_step.py", "--config", "tiny", "--batches", "2", "--iters", "2", "--profile", "1")
    (row,) = result["rows"]
    assert (row["variant"], row["stage"], row["per_device_batch"]) == ("tiny", "post_train", 2)
    assert _positive(row["median_s"]) and _positive(row["flops"]) and math.isfinite(row["loss"])
    assert row["samples_per_s"] == pytest.approx(2 / row["median_s"])
    assert 0 < row["mfu_measured_peak"] < 1
    assert row["remat_policy"] is None and _positive(row["compiled_memory_gib"])
    # The MFU numerator is counted from the weights; on CPU, XLA's count of the same step (which has no
    # loops to undercount) is the independent check. Elementwise work makes XLA's a little higher.
    assert 0.85 < row["flops"] / row["xla_flops"] < 1.05
    # The traced step has a forward and a backward through every tower, and the optimizer's work besides.
    profile = row["profile"]
    assert profile["unmatched_kernels"] == 0 and set(profile["by_phase"]) == {"forward", "backward", "other"}
    assert {"dino", "siglip", "llm", "dit"} <= set(profile["by_part"])
    assert sum(p["kernels"] for p in profile["by_phase"].values()) == pytest.approx(profile["kernels"])


def test_matmul_dtypes_bench_finds_the_bf16_step_and_the_flops_mfu_divides_by():
    """bench/matmul_dtypes.py on the tiny step in bf16: every matmul has bf16 operands except the attention
    backward's (float32 logit gradients against bf16 queries and keys, from jax's XLA attention), and its
    count of the step's dot_generals agrees with the analytic FLOPs that the training bench's MFU divides by."""
    result = run_bench("matmul_dtypes.py", "--variant", "tiny", "--batch", "2")
    assert result["precision"] == "bfloat16" and result["while_loops"] == 0
    assert _positive(result["matmul_flops"]) and 0.9 < result["bf16_share"] < 1
    assert 0.97 < result["analytic_over_counted"] < 1.05
    assert {tuple(d["dtypes"]) for d in result["by_dtype"]} == {("bfloat16", "bfloat16"), ("float32", "bfloat16")}
    for other in result["costliest_not_bf16"]:  # (B, kv heads, T, group, S) logit gradients
        assert other["dtypes"] == ["float32", "bfloat16"] and len(other["lhs"]) == 5 and other["lhs"][2] in other["rhs"]
    bf16 = sum(d["flops"] for d in result["by_dtype"] if d["dtypes"] == ["bfloat16", "bfloat16"])
    assert bf16 / result["matmul_flops"] == pytest.approx(result["bf16_share"])


def test_remat_policies_recompute_exactly_the_matmuls_they_do_not_keep():
    """train.remat_policy, counted from the matmuls the tiny bf16 step executes: keeping every matmul's
    output recomputes none, keeping the weight matmuls' recomputes the attention ones, keeping nothing
    recomputes them all."""
    sys.path.insert(0, str(ROOT / "bench"))
    from matmul_dtypes import matmul_flops, step_jaxpr

    from cronus_jax.model.layers import REMAT_POLICIES

    def executed(policy):
        return sum(matmul_flops(step_jaxpr("tiny", "post_train", 2, False, "bfloat16", policy)[0].jaxpr)[0].values())

    counts = {policy: executed(policy) for policy in (None,) + REMAT_POLICIES}
    assert counts["dots_saveable"] == counts[None]
    assert counts[None] < counts["dots_with_no_batch_dims_saveable"] < counts["nothing_saveable"]


def test_train_memory_bench_counts_state_and_residuals_and_remat_keeps_fewer():
    """bench/train_memory.py at tiny: the state is the weights plus two AdamW moments in float32, and full remat
    keeps fewer residuals for the backward pass than none."""
    result = run_bench("train_memory.py", "--variant", "tiny", "--batches", "2",
                       "--policies", "none", "nothing_saveable")
    plain, remat = result["rows"]
    assert (plain["remat_policy"], remat["remat_policy"]) == (None, "nothing_saveable")
    assert plain["state_gib"] == remat["state_gib"] and 0 < remat["residual_gib"] < plain["residual_gib"]
    assert plain["lower_bound_gib"] == pytest.approx(plain["state_gib"] + plain["residual_gib"])
    import jax

    from cronus_jax.model import cronus
    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.presets import model_preset

    model = cronus.CronusVLA(CronusConfig.from_dict(model_preset("tiny")))
    weights = sum(x.size for x in jax.tree_util.tree_leaves(cronus.abstract_params(model)))
    assert plain["state_gib"] * 2**30 == pytest.approx(3 * 4 * weights, rel=0.01)  # + step, rng and counters


def test_residuals_are_read_from_jax_with_their_bytes():
    """bench/train_memory.residuals on a hand-sized function: sin(x @ w) keeps cos(x @ w), 4 x 8 float32 and
    16 x 8 bfloat16 in two calls; the arguments are not counted."""
    sys.path.insert(0, str(ROOT / "bench"))
    import jax.numpy as jnp
    from train_memory import residuals

    def f(w, x):
        return jnp.sum(jnp.sin(x @ w))

    assert [size for size, _ in residuals(f, jnp.ones((3, 8)), jnp.ones((4, 3)))] == [4 * 8 * 4]
    bf16 = jnp.bfloat16
    assert [size for size, _ in residuals(f, jnp.ones((3, 8), bf16), jnp.ones((16, 3), bf16))] == [16 * 8 * 2]


def test_matmul_flops_counts_scan_bodies_per_step_and_the_costliest_branch():
    sys.path.insert(0, str(ROOT / "bench"))
    import jax
    import jax.numpy as jnp
    from matmul_dtypes import matmul_flops

    def f(a, b, x, flag):
        y = a @ b  # (4, 8) @ (8, 16) in bf16: 2 * 4 * 16 * 8 = 1,024
        _, ys = jax.lax.scan(lambda c, _: (c, c.astype(jnp.float32) @ x), y, None, length=3)  # 3 x 256
        z = jax.lax.cond(flag, lambda: y @ b.T, lambda: a)  # (4, 16) @ (16, 8): 1,024 in one branch only
        return ys, z

    bf16 = jnp.bfloat16
    closed = jax.make_jaxpr(f)(jnp.ones((4, 8), bf16), jnp.ones((8, 16), bf16), jnp.ones((16, 2)), True)
    by_dtype, by_shape, while_loops = matmul_flops(closed.jaxpr)
    assert by_dtype == {("bfloat16", "bfloat16"): 2048.0, ("float32", "float32"): 768.0} and while_loops == 0
    assert by_shape[("float32", "float32"), (4, 16), (16, 2)] == 768.0
    loop = jax.make_jaxpr(lambda v: jax.lax.while_loop(lambda c: c[0, 0] < 9, lambda c: c @ c, v))(jnp.ones((2, 2)))
    assert matmul_flops(loop.jaxpr)[2] == 1  # counted once and reported: its trip count is unknown


@pytest.mark.slow
def test_scaling_bench_on_eight_devices_equals_one_device_and_restores_onto_one(tmp_path):
    """bench/scaling.py on 8 fake CPU devices, mesh data 2 x fsdp 4: the steps' losses and parameters equal
    one device's with the same global batch, and a checkpoint written by the 8-device state restores
    exactly onto one device (train state and serving params) and steps on there as on the 8."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=8"}
    if "CRONUS_JAX_CACHE" in env:
        env["JAX_COMPILATION_CACHE_DIR"] = env["CRONUS_JAX_CACHE"]
    result = run_bench("scaling.py", "--config", "tiny", "--devices", "1,8", "--per_device_batch", "1",
                       "--fsdp", "4", "--iters", "2", "--check_steps", "2", "--matmul_precision", "highest",
                       "--workdir", str(tmp_path / "ckpt"), env=env)
    assert result["device_count"] == 8
    one, eight = result["rows"]
    assert (one["devices"], one["mesh"], one["global_batch"]) == (1, {"data": 1, "fsdp": 1}, 1)
    assert (eight["devices"], eight["mesh"], eight["global_batch"]) == (8, {"data": 2, "fsdp": 4}, 8)
    for r in (one, eight):
        assert _positive(r["median_s"]) and _positive(r["mfu_measured_peak"]) and math.isfinite(r["loss"])
    assert one["scaling_efficiency"] == 1.0 and _positive(eight["scaling_efficiency"])
    check = result["check"]
    assert check["devices"] == 8 and check["global_batch"] == 8 and len(check["losses_many"]) == 2
    np.testing.assert_allclose(check["losses_many"], check["losses_one"], rtol=1e-5)
    assert check["losses_many"][0] != check["losses_many"][1]  # the steps did train
    # Adam moves every weight by up to lr = 1e-3 a step whatever its gradient's size, so summation-order
    # noise in a near-zero gradient shows as up to ~1e-5..1e-4 here; a wrong sharding moves far more.
    assert check["params_max_abs_diff"] < 1e-4
    assert check["restored_step"] == 2 and check["restored_devices"] == 1
    assert check["restore_max_abs_diff"] == 0.0 and check["restore_params_max_abs_diff"] == 0.0
    np.testing.assert_allclose(check["next_loss_restored_one"], check["next_loss_many"], rtol=1e-5)


@pytest.mark.slow
def test_sim_bench_reads_every_rendered_frame():
    """bench/sim.py's rendered rows and bench/eval.py's expert baseline time the rendering only if
    something reads the frames: XLA drops work whose result nobody uses, and the scripted expert never
    looks at its images (before `reading_frames` the compiled rollout held no image-sized array). The
    per-trial frame mean it records is the mean of the rendered frames after the trial's disturbance."""
    sys.path.insert(0, str(ROOT / "bench"))
    import jax
    import jax.numpy as jnp
    from sim import frames_kept, reading_expert

    from cronus_jax import robustness
    from cronus_jax.sim import rollout
    from cronus_jax.sim.env import ManipulationEnv
    from cronus_jax.sim.tasks import make_task

    env = ManipulationEnv(make_task("widowx_bridge"), render_images=True, image_size=24)
    trials = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[[0, 77]]), env.task.trials)
    setting = robustness.parse_settings("gaussian_noise:1:0")[0]  # constant: step 0 is disturbed too
    trials["disturbance"] = robustness.trial_configs([robustness.Trial("carrot_on_plate", setting, e) for e in (0, 1)])
    policy, record = reading_expert(env, disturb=True)
    hlo, run = rollout.make_rollout(env, policy, 2, record).compile_for(trials)
    assert frames_kept(hlo, 2, 24), "the compiled rollout renders no frame"
    assert not frames_kept(hlo, 2, 32) and not frames_kept(hlo, 3, 24)  # it looks for these frames only
    means = np.asarray(run(trials, 0)["frame_mean"])
    assert means.shape == (2, 2) and np.all(means > 0)

    (camera,) = env.task.cameras

    @jax.jit  # one program for the reference: disturbing op by op compiled every primitive alone (15 s)
    def first_frames(trials):
        clean = jax.vmap(env.reset)(rollout.trial_keys(0, trials["trial_id"]), trials).obs[camera]
        disturbed, _ = jax.vmap(robustness.disturb)(clean, trials["disturbance"], robustness.init_state((24, 24, 3), 2),
                                                    jnp.zeros((2,), jnp.int32))
        return clean, disturbed

    clean, disturbed = first_frames(trials)
    expected = np.asarray(disturbed, np.float64).mean(axis=(1, 2, 3))
    assert not np.allclose(expected, np.asarray(clean, np.float64).mean(axis=(1, 2, 3)))  # the noise shows
    np.testing.assert_allclose(means[:, 0], expected, rtol=1e-5)


@pytest.mark.slow
def test_eval_bench_times_the_policy_in_the_loop():
    """bench/eval.py (the GPU job `eval`) at the tiny model: disturbed, rendered rollouts with the learned
    policy in the loop, reported as env steps/s and trials per minute of 60-step trials."""
    result = run_bench("eval.py", "--config", "tiny", "--policies", "learned", "--batches", "2", "--steps", "2",
                       "--repeats", "1")
    assert result["device"] == "cpu"
    (row,) = result["rows"]
    assert (row["policy"], row["variant"], row["batch"], row["steps"]) == ("learned", "tiny", 2, 2)
    assert row["disturbance"] == "gaussian_noise@1:1" and row["image_size"] == 224
    assert row["attention"] == "xla"  # "auto" on the CPU
    assert all(_positive(row[k]) for k in ("median_s", "env_steps_per_s", "physics_steps_per_s", "trials_per_min"))
    assert row["env_steps_per_s"] == pytest.approx(2 * 2 / row["median_s"])
    assert row["frames_kept"] is True  # the compiled rollout holds the rendered frames
    # A trial is 60 control steps, so trials per minute equal env steps per second in number.
    assert row["trials_per_min"] == pytest.approx(row["env_steps_per_s"])


def test_torch_baseline_bench_runs_the_same_architecture_eagerly():
    result = run_bench("torch_baseline.py", "--variants", "tiny", "--batches", "1", "--modes", "eager", "--iters", "2",
                       "--parts")
    (row,) = result["rows"]
    assert (row["framework"], row["mode"], row["variant"], row["batch"]) == ("torch", "eager", "tiny", 1)
    assert _positive(row["median_ms"]) and row["peak_memory_gib"] is None
    # --parts: the backbone and the 10 DDIM steps, each timed alone
    assert _positive(row["backbone_ms"]) and _positive(row["sampler_ms"])


def test_torch_baseline_fails_on_any_error_but_running_out_of_memory():
    """Out of memory ends a batch sweep as a result; any other error, or nothing measured, makes the bench fail."""
    sys.path.insert(0, str(ROOT / "bench"))
    from torch_baseline import sweep_failure

    measured = {"variant": "tiny", "mode": "eager", "batch": 1, "median_ms": 2.0}
    oom = {"variant": "tiny", "mode": "eager", "batch": 8, "error": "OutOfMemoryError",
           "message": "CUDA out of memory. Tried to allocate 2.00 GiB"}
    broken = {"variant": "tiny", "mode": "compile", "per_device_batch": 8, "error": "BackendCompilerFailed",
              "message": "backend='inductor' raised an error"}
    assert sweep_failure([measured, oom]) is None
    assert "tiny compile batch 8 failed with BackendCompilerFailed" in sweep_failure([measured, broken])
    assert sweep_failure([oom]).startswith("torch_baseline: no batch was measured (OutOfMemoryError")
    assert sweep_failure([]) == "torch_baseline: no batch was measured"


def test_torch_baseline_checkpointing_recomputes_every_block_kind_in_the_backward_pass():
    """--train_checkpointing: the MLPs of a ViT block, an LLM layer and a DiT block each run forward twice in a
    training step (once more while the backward pass recomputes them), and once without it; the gradients are the
    same."""
    sys.path.insert(0, str(ROOT / "bench"))
    import torch
    from torch_baseline import TRAIN_PROMPT_TOKENS, Cronus, enable_checkpointing, head_loss

    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.presets import model_preset

    c = CronusConfig.from_dict(model_preset("tiny"))
    torch.manual_seed(0)
    model = Cronus(c).train()
    # Each block's MLP: transformers checkpoints inside a decoder layer's own call, so the layer itself is called once.
    blocks = [model.backbone.vits[0].blocks[0].mlp, model.backbone.llm.layers[0].mlp, model.head.blocks[0].mlp]
    pixels = torch.rand(2, 3, c.image_size, c.image_size)
    ids = torch.randint(0, 100, (2, TRAIN_PROMPT_TOKENS))
    actions = torch.rand(2, c.decoder.chunk_length, c.decoder.action_dim) * 2 - 1

    def forward_calls_and_grads():
        calls = [0] * len(blocks)
        hooks = [b.register_forward_pre_hook(lambda *_, i=i: calls.__setitem__(i, calls[i] + 1))
                 for i, b in enumerate(blocks)]
        torch.manual_seed(1)
        chunk = model.backbone(pixels, ids)[:, None].repeat(1, c.num_frames, 1)
        model.zero_grad(set_to_none=True)
        head_loss(model, chunk, actions).backward()
        for hook in hooks:
            hook.remove()
        return calls, [p.grad.clone() for p in model.parameters() if p.grad is not None]

    plain_calls, plain_grads = forward_calls_and_grads()
    enable_checkpointing(model)
    calls, grads = forward_calls_and_grads()
    assert (plain_calls, calls) == ([1, 1, 1], [2, 2, 2])
    assert len(grads) == len(plain_grads)
    for a, b in zip(plain_grads, grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_gpu_jobs_name_existing_scripts_and_flags():
    """bench/gpu_jobs.sh runs only on a GPU machine, so CI checks statically that every job's script and
    flags exist (argparse would reject a stale flag only once the GPU machine had started)."""
    listed = subprocess.run(["bash", str(ROOT / "bench" / "gpu_jobs.sh"), "list"], capture_output=True, text=True,
                            timeout=60, check=True).stdout.strip().splitlines()
    assert {"eval", "sim", "train_post", "train_pre", "inf_base", "torch_inf"} <= {line.split()[0] for line in listed}
    for line in listed:
        script = line.split("python ", 1)[1].split()[0]
        source = (ROOT / script).read_text()
        # and the bench modules it imports, where shared flags are defined (inference.add_split_rows_argument)
        source += "".join((ROOT / "bench" / f"{module}.py").read_text()
                          for module in re.findall(r"^from (\w+) import", source, re.MULTILINE)
                          if (ROOT / "bench" / f"{module}.py").exists())
        for flag in re.findall(r"(--[\w-]+)", line.split("python ", 1)[1]):
            assert f'"{flag}"' in source, f"{line}: {script} has no {flag}"
    unknown = subprocess.run(["bash", str(ROOT / "bench" / "gpu_jobs.sh"), "nope"], capture_output=True, text=True)
    assert unknown.returncode == 2 and "unknown job 'nope'" in unknown.stderr


def test_train_step_bench_exits_non_zero_and_names_the_batch_when_no_batch_is_measured(monkeypatch):
    """A failure other than running out of memory (here cuDNN's attention asked for on a CPU) is not a result:
    the bench says which batch failed and why, and exits non-zero, so a GPU job is not reported as done."""
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "train_step.py"), "--config", "tiny", "--batches", "2",
                           "--attention", "cudnn"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    assert "batch 2 failed with ConfigError" in done.stderr and "cudnn" in done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["rows"] == [] and result["failure"]["out_of_memory"] is False
    monkeypatch.syspath_prepend(str(ROOT / "bench"))
    import train_step
    assert train_step.is_out_of_memory(RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 5 GiB"))
    assert not train_step.is_out_of_memory(RuntimeError("Unsupported sequence length Q 261, KV 261"))


def test_decoder_fit_bench_trains_the_decoder_and_scores_its_samples():
    result = run_bench("decoder_fit.py", "--steps", "40", "--at", "20", "--states", "64", "--batch", "16")
    assert [(r["step"], r["guidance"]) for r in result["rows"]] == [(20, 1.0), (20, 1.5), (40, 1.0), (40, 1.5)]
    first, last = result["rows"][0], result["rows"][-2]
    assert last["loss"] < first["loss"]  # the decoder learns
    for row in result["rows"]:
        assert 0.0 <= row["gripper_wrong"] <= 1.0 and row["first_action_mae"] >= 0.0


def test_decoder_fit_errors_score_motion_and_the_grippers_open_state():
    sys.path.insert(0, str(ROOT / "bench"))
    import decoder_fit

    features, targets = decoder_fit.conditioned_chunks(8, 4, 16, 5, 7)
    assert features.shape == (8, 4, 16) and targets.shape == (8, 5, 7)
    assert np.abs(targets[..., :6]).max() <= 1.0 and set(np.unique(targets[..., 6])) <= {0.0, 1.0}
    sampled = targets.copy()
    sampled[:, 0, 0] += 0.6  # one motion dim of the first action off by 0.6
    sampled[:, :, 6] = 1.0 - targets[:, :, 6]  # every gripper flipped
    errors = decoder_fit.sample_errors(sampled, targets)
    assert errors["first_action_mae"] == pytest.approx(0.1, abs=1e-6)  # 0.6 over 6 motion dims
    assert errors["motion_mae"] == pytest.approx(0.6 / 30, abs=1e-6)  # over 5 actions x 6 dims
    assert errors["gripper_wrong"] == 1.0


def test_data_memory_bench_streams_a_written_lerobot_dataset_for_one_epoch(tmp_path):
    written = run_bench("data_memory.py", "write", "--out", str(tmp_path), "--episodes", "4")
    assert written["frames"] == 200 and written["disk_mb"] > 0
    streamed = run_bench("data_memory.py", "stream", "--dataset", written["dataset"])
    assert streamed["entry"] == "lerobot:sim_widowx_bridge" and streamed["elements"] == 192  # 200 // 64 batches
    assert streamed["peak_rss_mb"] >= max(streamed["rss_mb_during"]) >= streamed["rss_mb_opened"] > 0
