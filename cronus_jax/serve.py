"""A policy server on localhost: msgpack over HTTP, with a health check and the timing in each reply.

    python -m cronus_jax.serve --bundle bundle/ --port 8765
    python -m cronus_jax.serve --bundle libero_bundle/ --execution chunk --chunk_steps 8 --crop_area 0.9

The inference flags are eval.py's (DDIM steps, guidance, ensemble or chunk execution, centre crop), so a
served policy acts as it was evaluated. The returned action is unnormalised, its gripper in the dataset
convention (1 = open); the robot's own gripper command is the client's to make.

    GET  /health                                     -> {"status": "ok", "model": {..., "settings"}}
    POST /reset  {"batch": 1}                        -> {"status": "ok"}
    POST /act    {"image": {"shape", "dtype", "data"}, "instruction": str}
                                                     -> {"action": [...], "timing_ms": {"policy", "total"}}

A malformed request gets HTTP 400 with {"error": "..."}; the server keeps serving. Requests are served
one at a time, since the policy keeps each episode's history. `PolicyClient` is the matching client.
"""

from __future__ import annotations

import argparse
import dataclasses
import http.client
import json
import os
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import msgpack
import numpy as np

MAX_BODY = 64 << 20


class BadRequest(ValueError):
    pass


def encode_image(image: np.ndarray) -> dict[str, Any]:
    image = np.ascontiguousarray(image)
    return {"shape": list(image.shape), "dtype": str(image.dtype), "data": image.tobytes()}


def decode_image(obj: Any) -> np.ndarray:
    if not isinstance(obj, dict) or not {"shape", "dtype", "data"} <= set(obj):
        raise BadRequest("'image' must be a map with 'shape', 'dtype' and 'data' (raw bytes).")
    if obj["dtype"] != "uint8":
        raise BadRequest(f"image dtype {obj['dtype']!r}; expected 'uint8'.")
    shape = tuple(obj["shape"])
    if len(shape) not in (3, 4) or shape[-1] != 3 or not isinstance(obj["data"], bytes) \
            or len(obj["data"]) != int(np.prod(shape)):
        raise BadRequest(f"image shape {list(shape)} with {len(obj['data']) if isinstance(obj['data'], bytes) else '?'} "
                         "bytes; expected (H, W, 3) or (B, H, W, 3) uint8 and matching bytes.")
    return np.frombuffer(obj["data"], np.uint8).reshape(shape)


def make_handler(policy, info: dict[str, Any]):
    lock = threading.Lock()

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):  # quiet: one line per request is noise for a control loop
            pass

        def _reply(self, code: int, body: dict[str, Any]) -> None:
            data = msgpack.packb(body, use_bin_type=True)
            self.send_response(code)
            self.send_header("Content-Type", "application/msgpack")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self):
            if self.path == "/health":
                self._reply(200, {"status": "ok", "model": info})
            else:
                self._reply(404, {"error": f"no route GET {self.path}; expected /health."})

        def do_POST(self):
            start = time.perf_counter()
            try:
                length = int(self.headers.get("Content-Length", 0))
                if not 0 < length <= MAX_BODY:
                    raise BadRequest(f"request body of {length} bytes; expected 1..{MAX_BODY}.")
                try:
                    req = msgpack.unpackb(self.rfile.read(length), raw=False)
                except Exception:
                    raise BadRequest("the body is not valid msgpack.") from None
                if not isinstance(req, dict):
                    raise BadRequest("the body must be a msgpack map.")
                if self.path == "/reset":
                    with lock:
                        policy.reset(int(req.get("batch", 1)))
                    self._reply(200, {"status": "ok"})
                elif self.path == "/act":
                    image = decode_image(req.get("image"))
                    instruction = req.get("instruction")
                    if not isinstance(instruction, (str, list)) or not instruction:
                        raise BadRequest("'instruction' must be a non-empty string (or a list, one per image).")
                    with lock:
                        t0 = time.perf_counter()
                        action = policy.step(image, instruction)
                        policy_ms = 1e3 * (time.perf_counter() - t0)
                    self._reply(200, {"action": np.asarray(action, np.float64).tolist(),
                                      "timing_ms": {"policy": policy_ms, "total": 1e3 * (time.perf_counter() - start)}})
                else:
                    self._reply(404, {"error": f"no route POST {self.path}; expected /act or /reset."})
            except (BadRequest, ValueError) as e:
                self._reply(400, {"error": str(e)})
            except Exception as e:  # never a traceback to the client, and the server stays up
                self._reply(500, {"error": f"{type(e).__name__}: {e}"})

    return Handler


def make_server(policy, host: str = "127.0.0.1", port: int = 0, info: dict | None = None) -> ThreadingHTTPServer:
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise ValueError(f"host {host!r}: the policy server binds to localhost only.")
    return ThreadingHTTPServer((host, port), make_handler(policy, info or {}))


class PolicyClient:
    def __init__(self, host: str = "127.0.0.1", port: int = 8765, timeout: float = 60.0):
        self.host, self.port, self.timeout = host, port, timeout

    def _call(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
        conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
        try:
            data = msgpack.packb(body, use_bin_type=True) if body is not None else None
            conn.request(method, path, body=data, headers={"Content-Type": "application/msgpack"})
            resp = conn.getresponse()
            return resp.status, msgpack.unpackb(resp.read(), raw=False)
        finally:
            conn.close()

    def health(self) -> dict:
        return self._call("GET", "/health")[1]

    def reset(self, batch: int = 1) -> None:
        status, reply = self._call("POST", "/reset", {"batch": batch})
        if status != 200:
            raise RuntimeError(reply.get("error"))

    def act(self, image: np.ndarray, instruction: str) -> tuple[np.ndarray, dict]:
        status, reply = self._call("POST", "/act", {"image": encode_image(image), "instruction": instruction})
        if status != 200:
            raise RuntimeError(f"server error {status}: {reply.get('error')}")
        return np.asarray(reply["action"]), reply["timing_ms"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cronus_jax.serve", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", required=True)
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--sample_steps", type=int, default=10, help="DDIM steps")
    parser.add_argument("--guidance_scale", type=float, default=1.5, help="classifier-free guidance scale")
    parser.add_argument("--release_guidance", action="store_true",
                        help="guide only the first action_dim chunk steps, as the official release")
    parser.add_argument("--execution", default="ensemble", help="'ensemble' (adaptive) or 'chunk' (LIBERO)")
    parser.add_argument("--horizon", type=int, default=7, help="ensemble horizon (Google robot: 2)")
    parser.add_argument("--chunk_steps", type=int, default=8, help="actions executed per chunk with --execution chunk")
    parser.add_argument("--crop_area", type=float, default=1.0,
                        help="centre-crop each frame to this fraction of its area first (LIBERO-style: 0.9)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the diffusion noise")
    parser.add_argument("--dit_kernels", default="auto",
                        help="'reduce' (fused products and sums: fewer GPU kernels), 'xla' (batched matmuls), "
                             "'pallas' (Pallas kernels, NVIDIA GPUs), 'auto' (pallas on a GPU; elsewhere reduce "
                             "up to batch 8, else xla), or "
                             "'cudnn' (cuDNN's fused kernel, NVIDIA GPUs): how the DiT's attentions compile")
    parser.add_argument("--attention", default="auto",
                        help="the backbone's attention: 'xla', 'cudnn' (cuDNN's fused kernel, NVIDIA GPUs), or 'auto' "
                             "(cuDNN's on an NVIDIA GPU, else XLA's)")
    parser.add_argument("--gemms", default="cublaslt",
                        help="'cublaslt' (every matmul a cuBLASLt call with its epilogue), or 'xla' (Triton GEMMs); "
                             "NVIDIA GPUs, no effect elsewhere")
    parser.add_argument("--graphs", default="serial",
                        help="'serial', or 'concurrent': CUDA-graph kernels ordered only by the buffers they share, so "
                             "independent ones run at once (NVIDIA GPUs)")
    args = parser.parse_args(argv)
    from cronus_jax.policy import InferenceSettings, Policy

    settings = InferenceSettings(sample_steps=args.sample_steps, guidance_scale=args.guidance_scale,
                                 release_guidance=args.release_guidance, execution=args.execution,
                                 horizon=args.horizon, chunk_steps=args.chunk_steps, crop_area=args.crop_area)
    try:
        policy = Policy.load(args.bundle, settings=settings, seed=args.seed, dit_kernels=args.dit_kernels,
                             attention=args.attention, gemms=args.gemms, graphs=args.graphs)
        server = make_server(policy, args.host, args.port, {"bundle": args.bundle,
                                                            "image_size": policy.config.image_size,
                                                            "settings": dataclasses.asdict(policy.settings),
                                                            "weights_closed_over": policy.closes_over_params})
    except (FileNotFoundError, ValueError) as e:  # ConfigError (bad settings) is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"serving": f"http://{args.host}:{server.server_address[1]}"}), flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    # Before JAX is imported, so that the policy's step closes over its weights (policy.constants_are_hoisted).
    os.environ.setdefault("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", "1")
    sys.exit(main())
