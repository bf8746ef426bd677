"""Plot a training run's logged metrics (WORKDIR/metrics.jsonl) to a PNG.

    python -m cronus_jax.tools.plot_metrics --workdir runs/tiny --out docs/tiny_loss.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def read_metrics(workdir: str | Path) -> list[dict]:
    path = Path(workdir) / "metrics.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; expected a workdir written by train.py.")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    by_step = {r["step"]: r for r in rows}  # a resumed run may log a step twice: keep the last
    return [by_step[s] for s in sorted(by_step)]


def plot(rows: list[dict], out: str | Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], lw=1.2)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--title", default="training loss")
    args = parser.parse_args(argv)
    try:
        rows = read_metrics(args.workdir)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    plot(rows, args.out, args.title)
    print(json.dumps({"out": args.out, "first_loss": rows[0]["loss"], "last_loss": rows[-1]["loss"],
                      "steps": rows[-1]["step"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
