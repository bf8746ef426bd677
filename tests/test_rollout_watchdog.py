"""The CPU rollout stall and its guards: the physics steps one trial at a time on the CPU (no batched LAPACK call,
which jaxlib 0.10.2 splits over XLA's thread pool and can deadlock), the loop runs in chunks that beat a heartbeat,
and the watchdog stops a run that neither beats nor computes, naming its stage (docs/simulation.md)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cronus_jax.model.config import ConfigError
from cronus_jax.sim import rollout

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from test_eval_loop import StillEnv  # noqa: E402


def test_quiet_since_restarts_at_a_beat_at_cpu_use_or_after_a_pause():
    # 10 s polls: 0.1 CPU-seconds is under 5% of a core (quiet), 2 CPU-seconds is over (busy)
    assert rollout.quiet_since(0.0, (10.0, 1.0), (20.0, 1.1), beat_at=0.0, poll_s=10) == 0.0
    assert rollout.quiet_since(0.0, (10.0, 1.0), (20.0, 3.0), beat_at=0.0, poll_s=10) == 20.0
    assert rollout.quiet_since(0.0, (10.0, 1.0), (20.0, 1.1), beat_at=15.0, poll_s=10) == 15.0
    assert rollout.quiet_since(18.0, (10.0, 1.0), (20.0, 1.1), beat_at=15.0, poll_s=10) == 18.0
    # the watchdog's own poll came 10 minutes late (the process was suspended): that time proves nothing
    assert rollout.quiet_since(0.0, (10.0, 1.0), (610.0, 1.1), beat_at=0.0, poll_s=10) == 610.0


def test_chunks_cover_the_episode_in_order():
    assert rollout.chunk_bounds(25, 10) == [(0, 10), (10, 20), (20, 25)]
    assert rollout.chunk_bounds(10, 10) == [(0, 10)] and rollout.chunk_bounds(0, 10) == []


def test_stall_seconds_come_from_the_environment(monkeypatch):
    monkeypatch.delenv(rollout.STALL_ENV, raising=False)
    assert rollout.stall_seconds() == rollout.DEFAULT_STALL_S  # these tests run on the CPU
    monkeypatch.setenv(rollout.STALL_ENV, "0")
    assert rollout.stall_seconds() is None
    monkeypatch.setenv(rollout.STALL_ENV, "45")
    assert rollout.stall_seconds() == 45.0
    monkeypatch.setenv(rollout.STALL_ENV, "soon")
    with pytest.raises(ConfigError, match=r"CRONUS_JAX_STALL_S='soon'; expected a number of seconds"):
        rollout.stall_seconds()


def test_the_watchdog_reports_a_blocked_stage_and_spares_a_busy_one():
    """In-process, with `on_stall` recording: a stage that spins the CPU without beating is left alone past the
    limit; one that waits on a lock nobody releases is reported once, by name, after about the limit."""
    heartbeat, stalls = rollout.Heartbeat(), []
    with rollout.Watchdog(heartbeat, 0.6, on_stall=lambda message: stalls.append((time.monotonic(), message)),
                          poll_s=0.1):
        heartbeat.beat("a busy stage")
        end = time.monotonic() + 1.5
        while time.monotonic() < end:  # computing: over 5% of a core
            sum(i * i for i in range(1000))
        assert stalls == []
        heartbeat.beat("a blocked stage")
        blocked = time.monotonic()
        threading.Event().wait(1.5)  # waiting: no CPU
    assert len(stalls) == 1, stalls
    when, message = stalls[0]
    assert 0.6 <= when - blocked < 1.5
    assert message.startswith("the rollout stalled: a blocked stage has neither finished nor used CPU for 1 s"), message


CHILD = textwrap.dedent("""
    import threading
    from cronus_jax import cli
    cli.quiet_startup()  # stderr through the filter thread, as in eval.py and train.py
    from cronus_jax.sim import rollout

    def stuck_stage():
        threading.Event().wait()  # a stage that never finishes and never computes

    heartbeat = rollout.Heartbeat()
    with rollout.Watchdog(heartbeat, 1.0, poll_s=0.2):
        heartbeat.beat("batch 2 of 4 (24 trials): control steps 10-20 of 60")
        stuck_stage()
    print("unreachable")
""")


def test_the_watchdog_stops_a_blocked_process_with_every_stack_and_one_sentence():
    """The real exit path in a child process: every thread's stack and state reach stderr through the quiet-startup
    filter, the last line names the stage, and the process exits with STALL_EXIT_STATUS instead of hanging."""
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == rollout.STALL_EXIT_STATUS, (done.returncode, done.stderr[-3000:])
    assert "unreachable" not in done.stdout
    err = done.stderr
    assert re.search(r'File ".*<string>", line \d+ in stuck_stage', err), err[-3000:]  # the main thread, where it waits
    assert "Thread 0x" in err and "in pump" in err  # every Python thread's stack: the stderr filter's too
    threads = re.findall(r"^  thread \d+ \S+: state [A-Z], \d+\.\d s CPU, waiting in \S+", err, re.MULTILINE)
    assert len(threads) >= 3, err[-3000:]  # and every thread of the process, native ones included
    last = err.strip().splitlines()[-1]
    assert re.fullmatch(r"error: the rollout stalled: batch 2 of 4 \(24 trials\): control steps 10-20 of 60 has "
                        r"neither finished nor used CPU for \d+ s \(every thread waiting, resident memory "
                        r"\d+\.\d GiB\); expected it to finish or to compute \(CRONUS_JAX_STALL_S sets the limit, 0 "
                        r"turns the watchdog off\)\.", last), last
    assert time.monotonic() - start < 100


def test_the_driver_beats_per_chunk_and_chunks_leave_the_results_unchanged():
    trials = {"trial_id": jnp.arange(3), "episode_steps": jnp.asarray([7, 5, 3])}
    heartbeat = rollout.Heartbeat()
    chunked = rollout.make_rollout(StillEnv(), rollout.random_policy(), 9, record=("actions",), keep_actions=True,
                                   chunk_steps=3)(trials, 0, label="batch 1 of 1 (3 trials)", heartbeat=heartbeat)
    assert heartbeat.stages == ["batch 1 of 1 (3 trials): the reset (its first run compiles it)",
                                "batch 1 of 1 (3 trials): control steps 0-3 of 7 (its first run compiles it)",
                                "batch 1 of 1 (3 trials): control steps 3-6 of 7",
                                "batch 1 of 1 (3 trials): control steps 6-7 of 7",
                                "batch 1 of 1 (3 trials): reading out the results (its first run compiles it)",
                                "batch 1 of 1 (3 trials): done"]
    whole = rollout.make_rollout(StillEnv(), rollout.random_policy(), 9, record=("actions",), keep_actions=True,
                                 chunk_steps=9)(trials, 0)
    assert set(chunked) == set(whole)
    for k in whole:
        np.testing.assert_array_equal(chunked[k], whole[k])
    actions = np.asarray(chunked["actions"])
    assert np.all(actions[:, 7:] == 0) and np.all(np.abs(actions[:, :7]).sum(-1) > 0)  # the batch stops at step 7


def _lapack_operands(lowered_text: str) -> list[str]:
    """The operand types of every LAPACK custom call of a lowered (StableHLO) program, e.g. 'tensor<24x32x32xf32>'."""
    return re.findall(r"custom_call @lapack_\w+\((?:[^()]|\([^()]*\))*\)[^\n]*?: \((tensor<[^>]+>)", lowered_text)


def test_the_cpu_physics_hands_lapack_single_matrices():
    """Vmapped over 24 trials, the env step factors (24, 32, 32) batches, which jaxlib 0.10.2 splits over XLA's
    thread pool and waits for (a deadlock once both pool threads wait); stepped one by one it hands LAPACK single
    matrices only, which it factors inline."""
    from cronus_jax.sim.env import ManipulationEnv
    from cronus_jax.sim.tasks import make_task

    env = ManipulationEnv(make_task("widowx_bridge"), render_images=False)
    ids = np.arange(24) % env.num_trials
    trials = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)[ids]), env.task.trials)
    states = jax.eval_shape(jax.vmap(env.reset), rollout.trial_keys(0, trials["trial_id"]), trials)
    actions = jax.ShapeDtypeStruct((24, 7), jnp.float32)
    nv = env.model.nv
    batched = _lapack_operands(jax.jit(rollout.batched_step(env, False)).lower(states, actions).as_text())
    assert f"tensor<24x{nv}x{nv}xf32>" in batched, batched  # the hazard the test looks for is there
    single = _lapack_operands(jax.jit(rollout.batched_step(env, True)).lower(states, actions).as_text())
    assert single and all(re.fullmatch(r"tensor<\d+x\d+xf32>", t) for t in single), single
    assert rollout.steps_one_by_one()  # the default on the CPU
