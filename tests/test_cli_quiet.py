"""`cli.quiet_startup`, which train.py and eval.py run first: libraries' start-up chatter is left out of a normal
run's output, while progress bars, errors and real warnings, Python's and native ones, still show."""

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SCRIPT = textwrap.dedent("""
    import os, sys, warnings
    from cronus_jax import cli
    cli.quiet_startup()
    os.write(2, b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR\\n")
    os.write(2, b"I0000 00:00:1798176811.766434    5874 cudart_stub.cc:31] Could not find cuda drivers\\n")
    sys.stderr.write("\\r 10%|progress")
    sys.stderr.flush()
    os.write(2, b"W0000 00:00:1798176911.320066    5874 op_level_cost_estimator.cc:703] Error in PredictCost() x\\n")
    os.write(2, b"W0000 00:00:1798176911.320066    5874 some_kernel.cc:12] a native warning\\n")
    warnings.warn("a Python warning")
    from absl import logging as absl_logging
    absl_logging.warning("CheckpointManagerOptions.read_only=True, setting create=False.")
    absl_logging.warning("an orbax warning")
    import mujoco.mjx  # prints that its optional Warp backend is absent
    print("result")
    print("error: one line", file=sys.stderr)
    sys.exit(2)
""")


def _run(env_extra: dict) -> subprocess.CompletedProcess:
    import os

    env = {**os.environ, "JAX_PLATFORMS": "cpu", **env_extra}
    return subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)


def test_quiet_startup_leaves_out_the_chatter_and_keeps_warnings_errors_and_progress():
    done = _run({"CRONUS_JAX_VERBOSE": "0"})
    assert done.returncode == 2
    assert done.stdout.splitlines() == ["result"]
    assert "InitializeLog" not in done.stderr and "cudart_stub" not in done.stderr
    assert "PredictCost" not in done.stderr and "read_only=True" not in done.stderr
    for kept in (" 10%|progress", "some_kernel.cc:12] a native warning", "UserWarning: a Python warning",
                 "an orbax warning", "error: one line"):
        assert kept in done.stderr, kept


def test_cronus_jax_verbose_keeps_everything():
    done = _run({"CRONUS_JAX_VERBOSE": "1"})
    assert "InitializeLog" in done.stderr and "PredictCost" in done.stderr and "error: one line" in done.stderr
    assert "read_only=True" in done.stderr
