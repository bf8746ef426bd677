"""A policy server on localhost: msgpack over HTTP, one history per client, a JSON health check and the timing in
each reply.

    python -m cronus_jax.inference.server --bundle bundle/ --port 8765
    python -m cronus_jax.inference.server --bundle libero_bundle/ --execution chunk --chunk_steps 8 --crop_area 0.9
    python -m cronus_jax.inference.server --bundle bundle/ --max_clients 16 --client_idle_s 300

The inference flags are eval.py's (DDIM steps, guidance, ensemble or chunk execution, centre crop), so a
served policy acts as it was evaluated. The returned action is unnormalised, its gripper in the dataset
convention (1 = open); the robot's own gripper command is the client's to make.

    GET  /health  -> JSON {"status": "ok", "clients", "max_clients", "client_idle_s", "client_state_bytes",
                           "model": {..., "settings"}}
    POST /reset   {"client": str, "batch": 1}        -> {"status": "ok"}
    POST /act     {"client": str, "image": {"shape", "dtype", "data"}, "instruction": str}
                                                     -> {"action": [...], "timing_ms": {"policy", "total"}}

`client` names whose history a request continues (a robot, a simulator worker); without it a request is the
client "default". Each client's history (the `policy.Episode`: its FIFO of past features, action ensemble,
executing chunk, instruction and step count) is its own, kept between requests and stepped by the pure
`Policy.episode_step`, so a client's actions are those of an in-process `Policy` fed its frames alone; `/reset`
resets only the named client. A client idle for `--client_idle_s` seconds is evicted, and past `--max_clients` the
least recently used one is; an evicted client's next request starts a new history. A client of batch B holds
B * 4 * ((M - 1) * D + (h + 1) * K * A + 3) bytes of arrays (`policy.episode_nbytes`; `client_state_bytes` in
/health is it for B = 1) for M frames of the backbone's width D (the FIFO), an ensemble horizon h and chunks of
K actions of A numbers, plus its instruction's text, so the clients' arrays stay under max_clients times that.

A malformed request gets HTTP 400 with {"error": "..."}; the server keeps serving. Requests are served
one at a time on the accelerator. `PolicyClient` is the matching client.
"""

from __future__ import annotations

import collections
import dataclasses
import http.client
import json
import os
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable

import msgpack
import numpy as np

MAX_BODY = 64 << 20
DEFAULT_CLIENT = "default"  # the client of a request that names none
MAX_CLIENT_ID = 128  # characters
MAX_CLIENTS = 64
CLIENT_IDLE_S = 600.0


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


def decode_client(req: dict[str, Any]) -> str:
    """The request's client id, DEFAULT_CLIENT where it names none."""
    client = req.get("client", DEFAULT_CLIENT)
    if not isinstance(client, str) or not 0 < len(client) <= MAX_CLIENT_ID:
        got = f"{len(client)} characters" if isinstance(client, str) else f"type {type(client).__name__}"
        raise BadRequest(f"'client' must be a non-empty string of at most {MAX_CLIENT_ID} characters; got {got}.")
    return client


def decode_batch(req: dict[str, Any]) -> int:
    batch = req.get("batch", 1)
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise BadRequest(f"'batch' must be a positive integer; got {batch!r}.")
    return batch


class Clients:
    """Each client's episode, least recently used first. A client idle for over `idle_s` seconds is evicted, and
    past `max_clients` the least recently used one, so at most `max_clients` episodes are held; an unknown (or
    evicted) client gets `new_episode()`. Safe to call from the server's threads."""

    def __init__(self, new_episode: Callable[[], Any], max_clients: int = MAX_CLIENTS,
                 idle_s: float = CLIENT_IDLE_S, clock: Callable[[], float] = time.monotonic):
        if max_clients < 1:
            raise ValueError(f"max_clients={max_clients}; expected at least 1.")
        if not idle_s > 0:
            raise ValueError(f"client_idle_s={idle_s}; expected a positive number of seconds.")
        self.new_episode, self.max_clients, self.idle_s, self.clock = new_episode, max_clients, idle_s, clock
        self._held: collections.OrderedDict[str, tuple[Any, float]] = collections.OrderedDict()  # (episode, used at)
        self._lock = threading.Lock()

    def _evict_idle(self, now: float) -> None:
        while self._held and now - next(iter(self._held.values()))[1] > self.idle_s:  # oldest first
            self._held.popitem(last=False)

    def get(self, client: str) -> Any:
        with self._lock:
            self._evict_idle(self.clock())
            held = self._held.get(client)
            return self.new_episode() if held is None else held[0]

    def put(self, client: str, episode: Any) -> None:
        with self._lock:
            self._held[client] = (episode, self.clock())
            self._held.move_to_end(client)
            while len(self._held) > self.max_clients:
                self._held.popitem(last=False)

    def ids(self) -> list[str]:
        """The clients held, least recently used first."""
        with self._lock:
            self._evict_idle(self.clock())
            return list(self._held)


def make_handler(policy, info: dict[str, Any], clients: Clients):
    from cronus_jax.inference.policy import episode_nbytes  # here: the entry point sets JAX's flags before JAX is imported

    step_lock = threading.Lock()  # one step at a time on the accelerator
    client_state_bytes = episode_nbytes(policy.new_episode(1))

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args):  # quiet: one line per request is noise for a control loop
            pass

        def _send(self, code: int, content_type: str, data: bytes) -> None:
            self.send_response(code)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def _reply(self, code: int, body: dict[str, Any]) -> None:
            self._send(code, "application/msgpack", msgpack.packb(body, use_bin_type=True))

        def _reply_json(self, code: int, body: dict[str, Any]) -> None:  # what curl shows
            self._send(code, "application/json", json.dumps(body).encode() + b"\n")

        def do_GET(self):
            if self.path == "/health":
                self._reply_json(200, {"status": "ok", "clients": len(clients.ids()),
                                       "max_clients": clients.max_clients, "client_idle_s": clients.idle_s,
                                       "client_state_bytes": client_state_bytes, "model": info})
            else:
                self._reply_json(404, {"error": f"no route GET {self.path}; expected /health."})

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
                    client, batch = decode_client(req), decode_batch(req)
                    with step_lock:  # after the client's step in flight, not overwritten by it
                        clients.put(client, policy.new_episode(batch))
                    self._reply(200, {"status": "ok"})
                elif self.path == "/act":
                    client = decode_client(req)
                    image = decode_image(req.get("image"))
                    instruction = req.get("instruction")
                    if not isinstance(instruction, (str, list)) or not instruction:
                        raise BadRequest("'instruction' must be a non-empty string (or a list, one per image).")
                    with step_lock:  # the client's get, step and put together: its requests follow one another
                        t0 = time.perf_counter()
                        action, episode = policy.episode_step(clients.get(client), image, instruction)
                        clients.put(client, episode)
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


class PolicyServer(ThreadingHTTPServer):
    request_queue_size = 128  # clients connecting at once: past the default backlog of 5 they wait 1 s to retry


def make_server(policy, host: str = "127.0.0.1", port: int = 0, info: dict | None = None, *,
                max_clients: int = MAX_CLIENTS, client_idle_s: float = CLIENT_IDLE_S) -> PolicyServer:
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise ValueError(f"host {host!r}: the policy server binds to localhost only.")
    clients = Clients(policy.new_episode, max_clients, client_idle_s)
    return PolicyServer((host, port), make_handler(policy, info or {}, clients))


class PolicyClient:
    """One client of the server: `client` names its history there."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, timeout: float = 60.0,
                 client: str = DEFAULT_CLIENT):
        self.host, self.port, self.timeout, self.client = host, port, timeout, client

    def _call(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
        conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
        try:
            data = msgpack.packb(body, use_bin_type=True) if body is not None else None
            conn.request(method, path, body=data, headers={"Content-Type": "application/msgpack"})
            resp = conn.getresponse()
            payload = resp.read()
            if resp.getheader("Content-Type") == "application/json":
                return resp.status, json.loads(payload)
            return resp.status, msgpack.unpackb(payload, raw=False)
        finally:
            conn.close()

    def health(self) -> dict:
        return self._call("GET", "/health")[1]

    def reset(self, batch: int = 1) -> None:
        status, reply = self._call("POST", "/reset", {"client": self.client, "batch": batch})
        if status != 200:
            raise RuntimeError(f"server error {status}: {reply.get('error')}")

    def act(self, image: np.ndarray, instruction: str) -> tuple[np.ndarray, dict]:
        status, reply = self._call("POST", "/act", {"client": self.client, "image": encode_image(image),
                                                    "instruction": instruction})
        if status != 200:
            raise RuntimeError(f"server error {status}: {reply.get('error')}")
        return np.asarray(reply["action"]), reply["timing_ms"]


def server_flags() -> Any:
    """The server's flags: where it listens, its clients' bound, the diffusion seed, and the inference flags that
    eval.py defines too (`settings.define_flags`)."""
    from absl import flags

    from cronus_jax.inference.settings import define_flags

    fv = flags.FlagValues()
    flags.DEFINE_string("bundle", None, "an exported bundle or a converted CronusVLA checkpoint", flag_values=fv)
    flags.DEFINE_integer("port", 8765, "port on localhost (0: any free one, printed at start)", flag_values=fv)
    flags.DEFINE_string("host", "127.0.0.1", "localhost only: 127.0.0.1, localhost or ::1", flag_values=fv)
    flags.DEFINE_integer("seed", 0, "seed of the diffusion noise", flag_values=fv)
    flags.DEFINE_integer("max_clients", MAX_CLIENTS, "clients whose histories are held; past it the least recently "
                         "used is evicted", flag_values=fv)
    flags.DEFINE_float("client_idle_s", CLIENT_IDLE_S, "seconds after its last request that a client's history is "
                       "evicted", flag_values=fv)
    define_flags(fv)
    return fv


def main(argv: list[str] | None = None) -> int:
    from absl import flags

    fv = server_flags()
    argv = sys.argv[1:] if argv is None else argv
    if "--help" in argv or "-h" in argv:
        print(__doc__ + "\n" + fv.get_help())
        return 0
    try:
        fv(["python -m cronus_jax.inference.server", *argv])
        if not fv.bundle:
            raise ValueError("--bundle is not set; expected an exported bundle or a converted CronusVLA directory.")
    except (flags.Error, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from cronus_jax.inference.policy import Policy
    from cronus_jax.inference.settings import from_flags

    try:
        policy = Policy.load(fv.bundle, seed=fv.seed, **from_flags(fv).policy_kwargs())
        server = make_server(policy, fv.host, fv.port, {"bundle": fv.bundle,
                                                        "image_size": policy.config.image_size,
                                                        "unnorm_key": policy.unnorm_key,
                                                        "settings": dataclasses.asdict(policy.settings),
                                                        "weights_closed_over": policy.closes_over_params},
                             max_clients=fv.max_clients, client_idle_s=fv.client_idle_s)
    except (FileNotFoundError, ValueError) as e:  # ConfigError (bad settings) is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"serving": f"http://{fv.host}:{server.server_address[1]}"}), flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    # Before JAX is imported, so that the policy's step closes over its weights (compile.constants_are_hoisted).
    os.environ.setdefault("JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS", "1")
    from cronus_jax.cli import run_plain

    run_plain(main)
