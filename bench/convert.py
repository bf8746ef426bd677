"""How long converting and loading a full-size official checkpoint takes on this machine (CPU).

    python bench/convert.py --variant qwen05b --workdir /tmp/convert_bench

Writes a random official-layout `.pt` of the variant's exact shapes (bfloat16, as a 3 GB file for
qwen05b), then times `python -m cronus_jax.weights.convert --from official:...` as a user runs it, then
`store.load_converted` of the result, and checks that the inferred config is the preset's.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import ml_dtypes
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cronus_jax.model.config import CronusConfig  # noqa: E402
from cronus_jax.model.cronus import CronusVLA, abstract_params  # noqa: E402
from cronus_jax.model.presets import model_preset  # noqa: E402
from cronus_jax.weights import official, store  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import write_result  # noqa: E402


def write_random_checkpoint(config: CronusConfig, path: Path) -> int:
    import torch

    rng = np.random.default_rng(0)
    tree = jax.tree_util.tree_map(
        lambda s: (0.02 * rng.standard_normal(s.shape, np.float32)).astype(ml_dtypes.bfloat16),
        abstract_params(CronusVLA(config)))
    parts = official.params_to_official(tree, config)
    del tree
    to_torch = lambda a: torch.from_numpy(np.ascontiguousarray(a).view(np.int16)).view(torch.bfloat16)  # noqa: E731
    model = {part: {k: to_torch(v) for k, v in sd.items()} for part, sd in parts.items()}
    count = sum(v.numel() for sd in model.values() for v in sd.values())
    torch.save({"model": model}, path)
    return count


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--variant", "--config", default="qwen05b", help="model preset (tiny, qwen05b, llama7b)")
    parser.add_argument("--workdir", default="/tmp/convert_bench")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    config = CronusConfig.from_dict(model_preset(args.variant))
    pt = work / "checkpoint.pt"
    count = write_random_checkpoint(config, pt)
    convert_s, load_s = [], []
    for i in range(args.repeats):
        out = work / f"converted_{i}"
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "cronus_jax.weights.convert", "--from", f"official:{pt}",
                        "--out", str(out)], check=True, capture_output=True)
        convert_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        meta, params = store.load_converted(out)
        jax.block_until_ready(params)
        load_s.append(time.perf_counter() - t0)
        assert CronusConfig.from_dict(meta["model"]) == config, "inferred config differs from the preset"
        del params
        shutil.rmtree(out)
    result = {"variant": args.variant, "parameters": count, "checkpoint_gb": round(pt.stat().st_size / 1e9, 2),
              "convert_s_median": round(statistics.median(convert_s), 1), "convert_s": [round(x, 1) for x in convert_s],
              "load_s_median": round(statistics.median(load_s), 1), "load_s": [round(x, 1) for x in load_s]}
    write_result(None, result)
    pt.unlink()


if __name__ == "__main__":
    main()
