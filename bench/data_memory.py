"""Peak memory of streaming one whole epoch of a LeRobot dataset through the training pipeline: the reader streams
episodes, so the peak should not grow with the dataset's length.

    python bench/data_memory.py write --out /tmp/lr_long --episodes 2000     # 2,000 x 50 steps, 64 px, v3.0
    python bench/data_memory.py stream --dataset /tmp/lr_long/sim_widowx_bridge

`write` makes a bridge-layout dataset of procedural episodes with the project's LeRobot writer; `stream` opens it (a
LeRobot dataset, or an RLDS one for the baseline) with M = 4, K = 16, augmentation, a 1,000-element shuffle buffer
and 2 threads, takes one epoch of batches of 64, and reports the resident memory after opening, at every tenth of
the epoch, and at its peak (VmHWM).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

from report import print_table, write_result  # noqa: E402

EPISODE_STEPS, FRAME_SIZE, BATCH = 50, 64, 64


def resident_mb(field: str = "VmRSS") -> float:
    """This process's resident memory (or, with "VmHWM", its peak) in MiB, from /proc."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"/proc/self/status has no {field}; this bench needs Linux.")


def write(out: str, episodes: int) -> dict:
    from cronus_jax.data import lerobot_writer
    from cronus_jax.data.synthetic import canonical_episodes

    start = time.perf_counter()
    root = lerobot_writer.write_layout(canonical_episodes("bridge", episodes, EPISODE_STEPS, FRAME_SIZE, seed=0),
                                       "bridge", out, name="sim_widowx_bridge")
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 2**20
    return {"dataset": str(root), "episodes": episodes, "frames": episodes * EPISODE_STEPS, "disk_mb": size,
            "write_s": time.perf_counter() - start}


def stream(dataset: str) -> dict:
    from cronus_jax.data import pipeline

    root = Path(dataset)
    entry = ("lerobot:" if (root / "meta" / "info.json").is_file() else "") + root.name
    spec = pipeline.PipelineSpec(data_dir=str(root.parent), mixture=((entry, 1.0),), num_frames=4, chunk_length=16,
                                 image_size=FRAME_SIZE, shuffle_buffer=1000, augment=True,
                                 statistics_dir=str(root.parent / "statistics"), threads=2, ram_budget_gb=1.0)
    source = pipeline.Pipeline(spec)
    steps = source.statistics[root.name]["num_transitions"] // BATCH  # one epoch
    opened, during, start = resident_mb(), [], time.perf_counter()
    batches = source.batches(0, BATCH)
    for step in range(steps):
        next(batches)
        if step % max(steps // 10, 1) == 0:
            during.append(resident_mb())
    return {"entry": entry, "elements": steps * BATCH, "seconds": time.perf_counter() - start,
            "rss_mb_opened": opened, "rss_mb_during": during, "peak_rss_mb": resident_mb("VmHWM")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    w = sub.add_parser("write")
    w.add_argument("--out", required=True)
    w.add_argument("--episodes", type=int, default=2000)
    s = sub.add_parser("stream")
    s.add_argument("--dataset", required=True)
    p.add_argument("--result", default=None, help="write the result here as JSON")
    args = p.parse_args(argv)
    if args.command == "write" and args.episodes < 1:
        p.error(f"--episodes={args.episodes} must be >= 1.")
    if args.command == "write":
        result = write(args.out, args.episodes)
        print_table([result], [("episodes", "episodes", "9d"), ("frames", "frames", "8d"),
                               ("disk MiB", "disk_mb", "9.1f"), ("write s", "write_s", "8.1f")])
    else:
        result = stream(args.dataset)
        print_table([result], [("elements", "elements", "9d"), ("RSS opened MiB", "rss_mb_opened", "15.0f"),
                               ("RSS at the end MiB", lambda r: r["rss_mb_during"][-1], "19.0f"),
                               ("peak MiB", "peak_rss_mb", "9.0f"), ("seconds", "seconds", "8.1f")])
    write_result(args.result, {"bench": "data_memory", "command": args.command, **result}, environment={})
    sys.stdout.flush()
    os._exit(0)  # tf.data's threads can hang the interpreter's shutdown


if __name__ == "__main__":
    main()
