"""Load bench of the policy server: K concurrent clients on loopback, each with its own frames and instruction,
sending a fixed number of /act requests in rounds (every client's request i before any client's i + 1), so that
their requests interleave on the server.

    python bench/serve_load.py --config tiny --clients 4 8 --requests 20 --out serve_load.json
    python bench/serve_load.py --bundle bundles/tiny --clients 16 --requests 50

Per number of clients: the request latencies' p50, p90 and p99 (nearest rank; a request's round trip as its
client sees it, queueing for the accelerator included), the median of the server's own step time, requests/s over
the timed rounds, and the requests that failed. The server runs in this process
on its own threads, as `python -m cronus_jax.inference.server` runs it (its step closing over the weights), the clients on
others; warm-up requests, one per instruction, compile the step first. Frames are at the model's resolution. The
last line printed is the whole result as one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

# As `python -m cronus_jax.inference.server`: the policy's step closes over its weights (inference.compile.constants_are_hoisted).
os.environ.setdefault("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cronus_jax.inference.server import PolicyClient, make_server  # noqa: E402

INSTRUCTIONS = ("put the carrot on the plate", "stack the green block on the yellow block",
                "put the spoon on the towel", "put the eggplant in the basket", "open the drawer",
                "close the drawer", "pick the coke can", "move the sponge near the apple")


@dataclasses.dataclass(frozen=True)
class ClientStream:
    """What one client sends: its id, its instruction, and its frames in order."""

    client: str
    instruction: str
    frames: list[np.ndarray]


@dataclasses.dataclass
class ClientRun:
    """What one client got back: an action and the server's step time (ms) per answered request, every request's
    round trip (s), and the errors."""

    actions: list[np.ndarray] = dataclasses.field(default_factory=list)
    policy_ms: list[float] = dataclasses.field(default_factory=list)
    latencies: list[float] = dataclasses.field(default_factory=list)
    errors: list[str] = dataclasses.field(default_factory=list)


def client_streams(clients: int, requests: int, frame_shape: tuple[int, int, int]) -> list[ClientStream]:
    """`clients` streams of `requests` random frames each, every client its own frames (seeded by its index)."""
    return [ClientStream(f"robot-{i}", INSTRUCTIONS[i % len(INSTRUCTIONS)],
                         [np.random.default_rng(i).integers(0, 256, frame_shape, np.uint8) for _ in range(requests)])
            for i in range(clients)]


def drive_clients(port: int, streams: list[ClientStream], timeout: float = 600.0) -> list[ClientRun]:
    """Each stream's client on its own thread, from a /reset of its history through its frames: all clients send
    their request i at once and wait for every one's answer before i + 1 (a barrier), so the server interleaves
    them. A failed request is recorded, not raised."""
    runs = [ClientRun() for _ in streams]
    rounds = threading.Barrier(len(streams))

    def run(stream: ClientStream, out: ClientRun) -> None:
        client = PolicyClient(port=port, timeout=timeout, client=stream.client)
        try:
            client.reset()
        except Exception as e:  # the client's requests still run, so the others' barriers are met
            out.errors.append(f"reset: {e}")
        for frame in stream.frames:
            rounds.wait()
            start = time.perf_counter()
            try:
                action, timing_ms = client.act(frame, stream.instruction)
                out.actions.append(action)
                out.policy_ms.append(timing_ms["policy"])
            except Exception as e:
                out.errors.append(str(e))
            out.latencies.append(time.perf_counter() - start)

    threads = [threading.Thread(target=run, args=(s, r), daemon=True) for s, r in zip(streams, runs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return runs


def percentile(times: list[float], q: float) -> float:
    """The nearest-rank q-th percentile: the smallest time with at least q% of the times at or below it."""
    ordered = sorted(times)
    return ordered[max(math.ceil(q / 100 * len(ordered)), 1) - 1]


def load_row(runs: list[ClientRun], wall_s: float) -> dict:
    """The latency percentiles (ms), the server's median step, requests/s and failures of one load run."""
    latencies = [t for r in runs for t in r.latencies]
    steps_ms = [t for r in runs for t in r.policy_ms]
    return {"clients": len(runs), "requests": len(latencies), "failed": sum(len(r.errors) for r in runs),
            **{f"p{q}_ms": 1e3 * percentile(latencies, q) for q in (50, 90, 99)},
            "step_p50_ms": percentile(steps_ms, 50) if steps_ms else None,
            "requests_per_s": len(latencies) / wall_s, "wall_s": wall_s}


def tiny_policy(variant: str):
    """A Policy of the named config with random weights (bench/inference.py's), the bytes tokenizer."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from inference import random_params

    from cronus_jax import text
    from cronus_jax.model import cronus
    from cronus_jax.model.config import CronusConfig
    from cronus_jax.model.presets import model_preset
    from cronus_jax.inference.policy import Policy

    config = CronusConfig.from_dict(model_preset(variant))
    return Policy(config, random_params(cronus.CronusVLA(config)), text.ByteTokenizer(), "bytes")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    model = parser.add_mutually_exclusive_group()
    model.add_argument("--bundle", help="an exported bundle (or a converted checkpoint) to serve")
    model.add_argument("--config", default="tiny", help="else a model of this config with random weights")
    parser.add_argument("--clients", type=int, nargs="+", default=[4, 8], help="concurrent clients, one run each")
    parser.add_argument("--requests", type=int, default=20, help="/act requests per client")
    parser.add_argument("--out", default=None, help="also write the JSON result here")
    args = parser.parse_args(argv)
    if args.requests < 1 or min(args.clients) < 1:
        parser.error(f"--clients {args.clients} and --requests {args.requests}; expected positive counts.")

    from cronus_jax.inference.policy import Policy

    policy = Policy.load(args.bundle) if args.bundle else tiny_policy(args.config)
    frame_shape = (policy.config.image_size, policy.config.image_size, 3)
    server = make_server(policy, port=0, max_clients=max(args.clients) + 1)  # + 1: the warm-up client
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    try:
        start = time.perf_counter()
        warmup = PolicyClient(port=port, timeout=3600, client="warm-up")
        for stream in client_streams(max(args.clients), 1, frame_shape):  # every prompt length's program compiled
            warmup.act(stream.frames[0], stream.instruction)
        print(f"# warm-up (compile) {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)
        rows = []
        for clients in args.clients:
            streams = client_streams(clients, args.requests, frame_shape)
            start = time.perf_counter()
            runs = drive_clients(port, streams)
            rows.append({**load_row(runs, time.perf_counter() - start), "requests_per_client": args.requests})
    finally:
        server.shutdown()
        server.server_close()
    result = {"device": jax.devices()[0].device_kind, "model": args.bundle or args.config,
              "weights_closed_over": policy.closes_over_params, "rows": rows}
    print(f"{'clients':>7} {'requests':>8} {'failed':>6} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'req/s':>7} "
          f"{'step p50 ms':>11}")
    for r in rows:
        print(f"{r['clients']:7d} {r['requests']:8d} {r['failed']:6d} {r['p50_ms']:8.1f} {r['p90_ms']:8.1f} "
              f"{r['p99_ms']:8.1f} {r['requests_per_s']:7.2f} {r['step_p50_ms'] or float('nan'):11.1f}")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
