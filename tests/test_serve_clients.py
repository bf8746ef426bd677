"""The server keeps one history per client: concurrent clients each get the actions of an in-process Policy fed
their frames alone; /reset resets only the named client; idle and excess clients are evicted; /health is JSON."""

import http.client
import json
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from cronus_jax.inference.policy import Policy, episode_nbytes
from cronus_jax.inference.server import MAX_CLIENT_ID, Clients, PolicyClient, make_server

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from serve_load import client_streams, drive_clients, load_row  # noqa: E402

FRAME = (300, 400, 3)  # a camera's frame, resized by the step
INSTRUCTION = "put the carrot on the plate"  # in the streams' prompt bucket: no other program to compile


@pytest.fixture(scope="module")
def final_layer(bundle):
    """One training step leaves the zero-initialised final DiT layer near zero and the actions near the noise,
    whatever the frames: weights for it, so that a client's actions depend on its frames and history."""
    final = Policy.load(bundle).params["params"]["dit"]["final"]["kernel"]
    return (0.3 * jax.random.normal(jax.random.key(0), final.shape)).astype(final.dtype)


def _policy(bundle, final_layer) -> Policy:
    policy = Policy.load(bundle)
    params = policy.params
    params["params"]["dit"]["final"]["kernel"] = final_layer
    policy.params = params
    return policy


@pytest.fixture(scope="module")
def served(bundle, final_layer):
    return _policy(bundle, final_layer)


@pytest.fixture(scope="module")
def reference(bundle, final_layer):
    return _policy(bundle, final_layer)


def _alone(policy: Policy, frames, instruction) -> list[np.ndarray]:
    """The actions of `policy` fed these frames alone, from a reset."""
    policy.reset()
    return [policy.step(frame, instruction) for frame in frames]


@pytest.fixture
def serving(served):
    """-> start(**make_server options) -> port; every server started is shut down after the test."""
    servers = []

    def start(**options) -> int:
        server = make_server(served, port=0, **options)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return server.server_address[1]

    yield start
    for server in servers:
        server.shutdown()
        server.server_close()


def test_concurrent_clients_each_get_the_actions_of_their_frames_alone(serving, reference):
    streams = client_streams(3, 4, FRAME)  # each client its own frames (seeded by client) and instruction
    port = serving()
    start = time.perf_counter()
    runs = drive_clients(port, streams, timeout=120)  # each request bounded, the first round compiling the step
    row = load_row(runs, time.perf_counter() - start)
    print(f"\n{row['requests']} requests of {row['clients']} clients, the first round compiling: p50 {row['p50_ms']:.0f} ms, "
          f"p90 {row['p90_ms']:.0f} ms, p99 {row['p99_ms']:.0f} ms, {row['requests_per_s']:.1f} requests/s")
    assert row["failed"] == 0, [r.errors for r in runs]
    assert row["p50_ms"] <= row["p90_ms"] <= row["p99_ms"]
    wants = {s.client: _alone(reference, s.frames, s.instruction) for s in streams}
    for stream, run in zip(streams, runs):
        assert len(run.actions) == len(stream.frames)
        for i, (got, want) in enumerate(zip(run.actions, wants[stream.client])):
            np.testing.assert_array_equal(got.astype(np.float32), want.astype(np.float32),
                                          err_msg=f"{stream.client}, request {i}")
    # One history for all would not give these actions: the clients' requests fed to one policy act otherwise.
    reference.reset()
    shared = [[reference.step(s.frames[i], s.instruction) for s in streams] for i in range(len(streams[0].frames))]
    assert any(not np.allclose(shared[i][c], wants[s.client][i], atol=1e-3)
               for i in range(1, len(shared)) for c, s in enumerate(streams))


def test_reset_resets_only_the_named_client(serving, reference):
    a, b = client_streams(2, 3, FRAME)
    port = serving()
    robot_a, robot_b = (PolicyClient(port=port, client=s.client) for s in (a, b))
    for i in range(2):
        robot_a.act(a.frames[i], a.instruction)
        robot_b.act(b.frames[i], b.instruction)
    robot_a.reset()
    got_a, _ = robot_a.act(a.frames[2], a.instruction)
    got_b, _ = robot_b.act(b.frames[2], b.instruction)
    np.testing.assert_array_equal(got_a.astype(np.float32), _alone(reference, a.frames[2:], a.instruction)[0])
    np.testing.assert_array_equal(got_b.astype(np.float32), _alone(reference, b.frames, b.instruction)[2])


def test_the_least_recently_used_and_idle_clients_are_evicted(serving, reference):
    streams = client_streams(3, 2, FRAME)
    port = serving(max_clients=2)
    robots = [PolicyClient(port=port, client=s.client) for s in streams]
    for robot, s in zip(robots, streams):
        robot.act(s.frames[0], s.instruction)
    assert robots[0].health()["clients"] == 2  # the first was evicted when the third came
    got, _ = robots[0].act(streams[0].frames[1], streams[0].instruction)  # a new history, which evicts the second
    np.testing.assert_array_equal(got.astype(np.float32), _alone(reference, streams[0].frames[1:],
                                                                 streams[0].instruction)[0])
    got, _ = robots[2].act(streams[2].frames[1], streams[2].instruction)  # still held
    np.testing.assert_array_equal(got.astype(np.float32), _alone(reference, streams[2].frames,
                                                                 streams[2].instruction)[1])

    idle_port = serving(client_idle_s=0.5)
    robot = PolicyClient(port=idle_port, client="idle")
    robot.act(streams[0].frames[0], streams[0].instruction)
    assert robot.health()["clients"] == 1
    time.sleep(0.7)
    assert robot.health()["clients"] == 0


def test_clients_table_evicts_by_idle_time_and_recency():
    now = [0.0]
    clients = Clients(lambda: "new", max_clients=2, idle_s=10.0, clock=lambda: now[0])
    clients.put("a", "episode a")
    now[0] = 5.0
    clients.put("b", "episode b")
    assert clients.get("a") == "episode a" and clients.ids() == ["a", "b"]
    clients.put("a", "episode a2")  # a is now the most recently used
    clients.put("c", "episode c")
    assert clients.ids() == ["a", "c"] and clients.get("b") == "new"
    now[0] = 15.5  # a was last used at 5.0, c at 5.0: both idle past 10 s
    assert clients.ids() == [] and clients.get("a") == "new"
    with pytest.raises(ValueError, match=r"max_clients=0; expected at least 1\."):
        Clients(lambda: None, max_clients=0)


def test_health_is_json_with_the_clients_and_their_memory(serving, served):
    port = serving()
    PolicyClient(port=port, client="one").act(np.zeros(FRAME, np.uint8), INSTRUCTION)
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request("GET", "/health")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.getheader("Content-Type") == "application/json"
    health = json.loads(resp.read())
    assert health["status"] == "ok" and health["clients"] == 1 and health["max_clients"] >= 1
    config, horizon = served.config, served.horizon
    chunk, action = config.decoder.chunk_length, config.decoder.action_dim
    # The documented bytes of one client: 4 * ((M - 1) * D + (h + 1) * K * A + 3).
    want = 4 * ((config.num_frames - 1) * config.llm.width + (horizon + 1) * chunk * action + 3)
    assert health["client_state_bytes"] == want == episode_nbytes(served.new_episode(1))
    assert episode_nbytes(served.new_episode(3)) == 3 * want


def test_a_malformed_client_id_gets_400_naming_the_field(serving):
    port = serving()
    robot = PolicyClient(port=port)
    frame = {"shape": list(FRAME), "dtype": "uint8", "data": bytes(int(np.prod(FRAME)))}
    too_long = "r" * (MAX_CLIENT_ID + 1)
    for bad, got in [(7, "type int"), ("", "0 characters"), (too_long, f"{MAX_CLIENT_ID + 1} characters"),
                     (None, "type NoneType")]:
        for path, body in [("/act", {"image": frame, "instruction": INSTRUCTION}), ("/reset", {})]:
            status, reply = robot._call("POST", path, {**body, "client": bad})
            assert status == 400 and reply["error"] == ("'client' must be a non-empty string of at most "
                                                        f"{MAX_CLIENT_ID} characters; got {got}."), (path, bad)
    action, _ = robot.act(np.zeros(FRAME, np.uint8), INSTRUCTION)  # still serving, the default client
    assert action.shape == (7,) and robot.health()["clients"] == 1


def test_an_episode_step_leaves_its_episode_as_it_was(served):
    frame = client_streams(1, 1, FRAME)[0].frames[0]
    episode = served.new_episode()
    first, after = served.episode_step(episode, frame, INSTRUCTION)
    again, _ = served.episode_step(episode, frame, INSTRUCTION)
    np.testing.assert_array_equal(first, again)
    assert (episode.steps, int(episode.act.fifo.count[0])) == (0, 0)
    assert (after.steps, int(after.act.fifo.count[0]), after.instructions) == (1, 1, (INSTRUCTION,))
