"""Multi-device post-training: the sharded train step on a `data x fsdp` mesh over the first n devices
of the host, for each n, plus the two correctness checks a scaled run needs.

    python bench/scaling.py --config qwen05b --devices 1,2,4,8 --per_device_batch 16 --fsdp 8 --out scaling.json
    XLA_FLAGS=--xla_force_host_platform_device_count=8 python bench/scaling.py --config tiny --devices 1,8 \
        --per_device_batch 1 --matmul_precision highest         # CPU: 8 fake devices

1. Weak scaling: per n, the median step time at `per_device_batch` rows per device (global batch
   n x per_device_batch), samples/s, MFU against n times the measured bf16 matmul rate of one device,
   peak memory per device, and the efficiency samples/s(n) / (n x samples/s(1)).
2. Loss equality: from the same initial state, `check_steps` steps on the largest mesh and on one device
   with the same global batch (`check_batch`): the losses of each step and the largest parameter
   difference after them.
3. A checkpoint across a change of mesh: the largest mesh's state after the check is saved with orbax
   (`train.checkpoint`), restored onto one device (`restore_state` with a one-device layout, and the
   serving path `restore_params`), compared leaf by leaf with what was saved, and stepped once more on one
   device: that loss is compared with the same step on the largest mesh.

Batches are random device arrays (`train_step.synthetic_batch`), not tf.data. The mesh of n devices is
data = n / f, fsdp = f with f = min(n, --fsdp). The last line printed is the whole result as one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference import device_ceilings, random_params, timed  # noqa: E402
from report import gib, jax_environment, print_table, write_result  # noqa: E402
from train_step import analytic_train_flops, synthetic_batch  # noqa: E402

from cronus_jax.model import cronus  # noqa: E402
from cronus_jax.model.config import ConfigError  # noqa: E402
from cronus_jax.train import checkpoint  # noqa: E402
from cronus_jax.train.config import base_config  # noqa: E402
from cronus_jax.train.loop import setup  # noqa: E402
from cronus_jax.train.sharding import put_batch  # noqa: E402


def mesh_shape(n: int, fsdp: int) -> tuple[int, int]:
    f = min(n, fsdp)
    if n % f:
        raise ConfigError(f"--fsdp={fsdp}: min(n, fsdp) = {f} does not divide n = {n} devices.")
    return n // f, f


class Runs:
    """One `train.loop.setup` per (devices, global batch): its jitted step compiles once and is reused."""

    def __init__(self, variant: str, fsdp: int):
        self.variant, self.fsdp, self._setups = variant, fsdp, {}

    def setup(self, n: int, global_batch: int):
        key = (n, global_batch)
        if key not in self._setups:
            config = base_config("post_train", self.variant)
            config.data.batch_size = global_batch
            config.train.mesh.data, config.train.mesh.fsdp = mesh_shape(n, self.fsdp)
            self._setups[key] = (setup(config, jax.devices()[:n]), config)
        return self._setups[key]

    def fresh_state(self, n: int, global_batch: int):
        s, _ = self.setup(n, global_batch)
        return cronus.run_once(s.make_state, random_params(s.model), out_shardings=s.state_shardings)

    def batch(self, n: int, global_batch: int):
        s, _ = self.setup(n, global_batch)
        return put_batch(s.mesh, jax.device_get(synthetic_batch("post_train", s.plan.model_config, global_batch)))


def peak_memory_per_device_gib(n: int) -> float | None:
    """The largest peak bytes in use over the first n devices, or None where the backend keeps none (CPU)."""
    peaks = [(d.memory_stats() or {}).get("peak_bytes_in_use") for d in jax.devices()[:n]]
    return None if None in peaks else max(peaks) / 2**30


def time_mesh(runs: Runs, n: int, per_device_batch: int, iters: int, flops_per_s: float) -> dict:
    global_batch = n * per_device_batch
    s, _ = runs.setup(n, global_batch)
    holder = {"state": runs.fresh_state(n, global_batch)}
    data = runs.batch(n, global_batch)

    def step(d):
        holder["state"], metrics = s.step_fn(holder["state"], d)
        holder["loss"] = metrics["loss"]
        return metrics["loss"]

    times = timed(step, data, warmup=2, iters=iters)
    median = statistics.median(times)
    flops = analytic_train_flops(holder["state"].params, s.plan.model_config, "post_train", global_batch)
    data_axis, fsdp_axis = mesh_shape(n, runs.fsdp)
    return {"devices": n, "mesh": {"data": data_axis, "fsdp": fsdp_axis}, "per_device_batch": per_device_batch,
            "global_batch": global_batch, "median_s": median, "loss": float(holder["loss"]),
            "samples_per_s": global_batch / median,
            "flops": flops, "mfu_measured_peak": flops / median / (n * flops_per_s),
            "peak_memory_per_device_gib": peak_memory_per_device_gib(n)}


def run_steps(runs: Runs, n: int, global_batch: int, state, steps: int):
    s, _ = runs.setup(n, global_batch)
    data, losses = runs.batch(n, global_batch), []
    for _ in range(steps):
        state, metrics = s.step_fn(state, data)
        losses.append(float(metrics["loss"]))
    return state, losses


def max_abs_diff(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def check_equality_and_checkpoint(runs: Runs, n: int, global_batch: int, steps: int, workdir: Path) -> dict:
    """Steps on n devices vs one with the same global batch; then the n-device state through a checkpoint
    onto one device."""
    many, many_losses = run_steps(runs, n, global_batch, runs.fresh_state(n, global_batch), steps)
    one, one_losses = run_steps(runs, 1, global_batch, runs.fresh_state(1, global_batch), steps)
    result = {"devices": n, "global_batch": global_batch, "steps": steps, "losses_many": many_losses,
              "losses_one": one_losses,
              "loss_max_rel_diff": max(abs(a - b) / max(abs(b), 1e-12) for a, b in zip(many_losses, one_losses)),
              "params_max_abs_diff": max_abs_diff(many.params, one.params)}
    del one
    s_many, config = runs.setup(n, global_batch)
    s_one, _ = runs.setup(1, global_batch)
    saved = jax.device_get(many)
    mgr = checkpoint.manager(workdir, keep_last=1, keep_every=None)
    checkpoint.save(mgr, steps, many, {"config": config.to_dict(), "model": s_many.plan.model_config.to_dict()})
    one_layout = jax.tree_util.tree_map(lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
                                        s_one.abstract_state, s_one.state_shardings)
    step, restored = checkpoint.restore_state(mgr, one_layout)
    mgr.close()
    served, _ = checkpoint.restore_params(workdir)
    on_one_device = {d for x in jax.tree_util.tree_leaves(restored) for d in x.sharding.device_set}
    result.update({"restored_step": step, "restored_devices": len(on_one_device),
                   "restore_max_abs_diff": max_abs_diff(saved, jax.device_get(restored)),
                   "restore_params_max_abs_diff": max_abs_diff(saved.params if saved.ema is None else saved.ema,
                                                               jax.device_get(served))})
    _, next_many = run_steps(runs, n, global_batch, many, 1)  # both states are donated from here on
    _, next_one = run_steps(runs, 1, global_batch, restored, 1)
    result.update({"next_loss_many": next_many[0], "next_loss_restored_one": next_one[0]})
    return result


TABLE = [("devices", "devices", "7d"), ("mesh", lambda r: f"{r['mesh']['data']:>3}x{r['mesh']['fsdp']:<3}", ">7"),
         ("global", "global_batch", "6d"), ("median s", "median_s", "9.4f"), ("samples/s", "samples_per_s", "10.1f"),
         ("MFU", "mfu_measured_peak", "6.1%"),
         ("scaling", lambda r: "n/a" if r["scaling_efficiency"] is None else f"{r['scaling_efficiency']:.1%}", ">8"),
         ("peak GiB/dev", lambda r: gib(r["peak_memory_per_device_gib"]), ">12")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", "--config", default="qwen05b", help="model preset (tiny, qwen05b, llama7b)")
    p.add_argument("--devices", default="1,2,4,8", help="mesh sizes to time; those above the host's are skipped")
    p.add_argument("--per_device_batch", type=int, default=16)
    p.add_argument("--fsdp", type=int, default=8, help="fsdp axis: min(n, this); data takes the rest")
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--check_steps", type=int, default=3, help="steps of the equality check (0: no checks)")
    p.add_argument("--check_batch", type=int, default=0,
                   help="global batch of the checks (0: per_device_batch rounded up to a multiple of the largest "
                        "mesh, so the one-device side reuses the timed 1-device program)")
    p.add_argument("--matmul_precision", default="default", choices=("default", "high", "highest"))
    p.add_argument("--workdir", default=None, help="where the check's checkpoint goes (default: a temporary dir)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    try:
        sizes = [int(x) for x in args.devices.split(",")]
    except ValueError:
        sys.exit(f"--devices={args.devices!r}; expected comma-separated device counts, e.g. 1,2,4,8.")
    available = jax.device_count()
    sizes = [n for n in sizes if 1 <= n <= available]
    if not sizes or args.per_device_batch < 1:
        sys.exit(f"--devices={args.devices!r} with {available} devices here and --per_device_batch="
                 f"{args.per_device_batch}: expected at least one size in [1, {available}] and a batch >= 1.")
    ceilings = device_ceilings()
    meta = {"device_count": available, **ceilings}
    print(json.dumps({**jax_environment(), **meta}), flush=True)
    runs = Runs(args.variant, args.fsdp)
    rows = []
    for n in sizes:
        try:
            rows.append(time_mesh(runs, n, args.per_device_batch, args.iters, ceilings["bf16_flops_per_s"]))
        except ConfigError as e:
            sys.exit(f"error: {e}")
        print(json.dumps(rows[-1]), flush=True)
    base = next((r for r in rows if r["devices"] == 1), None)
    for r in rows:
        r["scaling_efficiency"] = None if base is None else r["samples_per_s"] / (r["devices"] * base["samples_per_s"])
    check = None
    if args.check_steps > 0 and max(sizes) > 1:
        with tempfile.TemporaryDirectory() as tmp:
            workdir = Path(args.workdir or tmp)
            n = max(sizes)
            check_batch = args.check_batch or -(-args.per_device_batch // n) * n
            check = check_equality_and_checkpoint(runs, n, check_batch, args.check_steps, workdir)
        print(json.dumps(check), flush=True)
    print_table(rows, TABLE)
    if check:
        print(f"check on {check['devices']} devices vs 1, global batch {check['global_batch']}: loss max rel diff "
              f"{check['loss_max_rel_diff']:.2e}, params max abs diff {check['params_max_abs_diff']:.2e}; "
              f"checkpoint {check['devices']} -> 1 device: max abs diff {check['restore_max_abs_diff']:.2e}")
    write_result(args.out, {**meta, "variant": args.variant, "rows": rows, "check": check})


if __name__ == "__main__":
    main()
