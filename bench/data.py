"""Data-pipeline benchmark: samples per second out of the RLDS pipeline into the model, and what the data costs
the tiny training step on the same CPU.

    python bench/data.py --workdir /tmp/data_bench --threads 2 --train-steps 30

1. Writes a bridge-layout dataset of procedural episodes (256x256 jpeg frames, like the resized OXE copies).
2. Streams post-training batches (M=4 frames at 224 px with the release's augmentation, K=16 actions,
   tokenised prompts) and reports the median samples/s over several timed windows after a warm-up.
3. Optionally runs the tiny training step on these batches and on the in-memory synthetic source (no
   pipeline), alternately, and reports per step the wait for data and the step time: the stall, and what the
   pipeline's threads cost the step by sharing the CPU.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cronus_jax.data import make_source, pipeline, writer  # noqa: E402
from cronus_jax.data.synthetic import canonical_episodes  # noqa: E402
from cronus_jax.data.tf_runtime import tf, tfds  # noqa: E402
from cronus_jax.train.config import base_config  # noqa: E402

NAME = "sim_widowx_bridge"
SETTLE = 8  # steps of each round not timed: more than the prefetched batches


def write(workdir: Path, episodes: int, length: int, size: int) -> Path:
    target = writer.dataset_dir(workdir, NAME, "1.0.0")
    if not target.exists():
        writer.write_dataset(canonical_episodes("bridge", episodes, length, size), "bridge", workdir, name=NAME)
    return target


def data_config(workdir: Path, threads: int, shuffle_buffer: int, batch: int, prefetch: int):
    config = base_config("post_train", "tiny")
    config.data.update(source="rlds", dir=str(workdir), datasets=f"{NAME}:1.0", threads=threads, prefetch=prefetch,
                       shuffle_buffer=shuffle_buffer, batch_size=batch, statistics_dir=str(workdir / "statistics"))
    return config


def rlds_source(config):
    return pipeline.source_from_config(config.data, "post_train", _model(config))


def pipeline_throughput(config, batch: int, warmup: int, windows: int, per_window: int) -> dict:
    source = rlds_source(config)
    step = 0
    for _ in range(warmup):
        source.batch(step, batch)
        step += 1
    rates = []
    for _ in range(windows):
        start = time.perf_counter()
        for _ in range(per_window):
            out = source.batch(step, batch)
            step += 1
        rates.append(batch * per_window / (time.perf_counter() - start))
    return {"samples_per_s_median": statistics.median(rates), "samples_per_s_windows": [round(r, 1) for r in rates],
            "batch_shapes": {k: list(getattr(out, k).shape) for k in out._fields}}


def _model(config):
    from cronus_jax.model.config import CronusConfig

    return CronusConfig.from_dict(config.model)


def training_steps(config, steps: int, rounds: int) -> dict:
    """The tiny training step fed from the RLDS source and from the in-memory synthetic source (no pipeline),
    alternately (`rounds` x `steps` steps each, the first SETTLE of each round untimed, one compiled step),
    timing apart, per step: the wait for the
    batch (the loop stalled on data) and the step itself run to completion (slower with the pipeline only
    because its threads share the CPU)."""
    import jax

    from cronus_jax.train import loop, sharding

    s = loop.setup(config)
    state = loop.initial_state(s, config)
    synthetic = config.copy_and_resolve_references()
    synthetic.data.source = "synthetic"
    sources = {name: make_source(c.data, s.plan.stage, s.plan.model_config)
               for name, c in (("rlds", config), ("synthetic", synthetic))}
    batch = s.plan.local_batch
    times = {name: {"wait": [], "step": []} for name in sources}
    position = {name: 0 for name in sources}
    for round_ in range(rounds + 1):  # round 0 compiles and warms up
        for name, source in sources.items():
            for i in range(steps):
                start = time.perf_counter()
                data = source.batch(position[name], batch)
                fetched = time.perf_counter()
                state, metrics = s.step_fn(state, sharding.put_batch(s.mesh, data))
                jax.block_until_ready(metrics)
                done = time.perf_counter()
                position[name] += 1
                if round_ and i >= SETTLE:  # the pipeline refilled its prefetch while the other source ran
                    times[name]["wait"].append(fetched - start)
                    times[name]["step"].append(done - fetched)
    return {f"{name}_{kind}_s_median": round(statistics.median(v), 4)
            for name, kinds in times.items() for kind, v in kinds.items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--length", type=int, default=40)
    parser.add_argument("--stored-size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--shuffle-buffer", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--prefetch", type=int, default=pipeline.PipelineSpec.prefetch)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--windows", type=int, default=5)
    parser.add_argument("--per-window", type=int, default=10)
    parser.add_argument("--train-steps", type=int, default=0, help="also time this many tiny training steps per "
                        "source and round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="data_bench."))
    workdir.mkdir(parents=True, exist_ok=True)
    import jax

    print(json.dumps({"python": platform.python_version(), "tensorflow": tf.__version__, "tfds": tfds.__version__,
                      "jax": jax.__version__, "cpus": len(__import__("os").sched_getaffinity(0))}), flush=True)
    write(workdir, args.episodes, args.length, args.stored_size)
    config = data_config(workdir, args.threads, args.shuffle_buffer, args.batch, args.prefetch)
    row = {"images": f"{args.stored_size}px jpeg -> 224 px, augmented", "M": 4, "K": 16, "batch": args.batch,
           "threads": args.threads, "prefetch": args.prefetch,
           **pipeline_throughput(config, args.batch, args.warmup, args.windows, args.per_window)}
    print(json.dumps(row), flush=True)
    if args.train_steps:
        print(json.dumps({"train_steps": args.train_steps, "rounds": args.rounds,
                          **training_steps(config, args.train_steps, args.rounds)}), flush=True)


if __name__ == "__main__":
    main()
