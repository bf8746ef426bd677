"""Serving's camera-frame resize (`policy.resize_frames`: lanczos3 + antialias, as training resizes), jitted
and op by op, against OpenCV's INTER_AREA (what serving used before; faster, but 8-16 grey levels away from
the training frames on textured images). Median of 20 after one warm-up call.

    python bench/resize.py --height 480 --width 640 --size 224
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cronus_jax.inference.frames import resize_frames  # noqa: E402


def median_ms(fn, iters: int = 20) -> float:
    fn()
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--size", type=int, default=224)
    a = p.parse_args()
    frame = np.random.default_rng(0).integers(0, 256, (1, a.height, a.width, 3), dtype=np.uint8)
    row = {"frame": [a.height, a.width], "size": a.size,
           "jitted_ms": median_ms(lambda: np.asarray(resize_frames(frame, a.size))),
           "op_by_op_ms": median_ms(lambda: np.asarray(resize_frames.__wrapped__(frame, a.size))),
           "cv2_inter_area_ms": median_ms(lambda: cv2.resize(frame[0], (a.size, a.size), interpolation=cv2.INTER_AREA))}
    print(json.dumps({k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()}))


if __name__ == "__main__":
    main()
