"""The training loop: exact resume, SIGTERM, NaN guard, malformed batches, stage transfer, config errors. (Sharded
equivalence on 8 devices and the 8 -> 1 checkpoint restore: tests/test_bench.py, through bench/scaling.py.)"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from cronus_jax.model.config import ConfigError
from cronus_jax.train import checkpoint
from cronus_jax.data import make_source
from cronus_jax.train.loop import TrainingDiverged, check_batch, initial_state, plan, setup, train

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(batch_size=2, episodes=4, episode_length=6)


def _config(module="post_train", steps=4, **train_overrides):
    import importlib.util

    spec = importlib.util.spec_from_file_location(module, ROOT / "configs" / f"{module}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    config = mod.get_config("tiny")
    config.data.source = "synthetic"  # the training machinery, not the data, is under test here
    config.data.update(SMALL)
    config.train.steps = steps
    config.train.log_every = 1
    config.train.checkpoint_every = 2
    config.train.update(train_overrides)
    return config


def _latest(workdir):
    mgr = checkpoint.manager(workdir, 3, None)
    step = mgr.latest_step()
    mgr.close()
    return step


def _restore(workdir):
    from cronus_jax.train.loop import setup

    config = _config()
    s = setup(config)
    mgr = checkpoint.manager(workdir, 3, None)
    step, state = checkpoint.restore_state(mgr, s.abstract_state)
    mgr.close()
    return step, state


def _assert_trees_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def four_steps(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("straight")
    metrics = train(_config(steps=4), workdir, progress=False)
    return workdir, metrics


def test_resume_equals_an_uninterrupted_run_bit_for_bit(four_steps, tmp_path):
    straight, metrics = four_steps
    assert metrics["step"] == 4 and np.isfinite(metrics["loss"])
    train(_config(steps=2), tmp_path, progress=False)  # "stopped" after 2 steps
    assert _latest(tmp_path) == 2
    train(_config(steps=4), tmp_path, progress=False)  # resumed to 4
    step_a, a = _restore(straight)
    step_b, b = _restore(tmp_path)
    assert step_a == step_b == 4 and int(a.step) == int(b.step) == 4
    _assert_trees_equal(a.params, b.params)
    _assert_trees_equal(a.opt_state, b.opt_state)


def test_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path):
    from cronus_jax.data.synthetic import SyntheticDemos, SyntheticSpec

    demos = SyntheticDemos(SyntheticSpec(episodes=4, episode_length=6, prompt_length=96))

    class Poisoned:
        def batch(self, step, size):
            b = demos.post_train_batch(step, size)
            return b._replace(actions=b.actions * np.nan) if step == 2 else b

    with pytest.raises(TrainingDiverged, match=r"training diverged at step 3: loss=nan.*last good checkpoint \(step 2\) is kept"):
        train(_config(steps=6), tmp_path, source=Poisoned(), progress=False)
    assert _latest(tmp_path) == 2
    step, state = _restore(tmp_path)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(state.params))


def test_a_malformed_source_batch_is_named_before_any_step_runs(tmp_path):
    from cronus_jax.model import cronus

    config = _config("pretrain", steps=2)
    p = plan(config)
    good = make_source(config.data, p.stage, p.model_config).batch(0, p.local_batch)
    check_batch(good, p, 0)  # the shipped source's batches pass
    target = np.asarray(good.target_mask).copy()
    target[0, np.flatnonzero(~target[0, 1:])[0] + 1] = True  # row 0 gets an eighth target
    extra = good._replace(target_mask=target)

    class Extra:
        def batch(self, step, size):
            return extra

    with pytest.raises(ValueError, match=r"step 0 has 8 target tokens in row 0; expected at most action_dim=7"):
        train(config, tmp_path, source=Extra(), progress=False)
    assert _latest(tmp_path) is None
    post = cronus.PostTrainBatch(good.images, good.token_ids, good.text_mask, np.zeros((2, 4, 7), np.float32))
    with pytest.raises(ValueError, match=r"step 3 is a PostTrainBatch; stage='pretrain' takes a cronus.PretrainBatch"):
        check_batch(post, p, 3)
    with pytest.raises(ValueError, match=r"has images of shape \(1, .*expected 2 rows, .*data.batch_size=2"):
        check_batch(good._replace(images=good.images[:1]), p, 0)


def test_stage1_to_stage2_keeps_the_backbone_bit_identical(tmp_path):
    stage1 = tmp_path / "stage1"
    train(_config("pretrain", steps=2), stage1, progress=False)
    s1_params, assets = checkpoint.restore_params(stage1)
    assert assets["config"]["stage"] == "pretrain"

    # Stage 2's first state, as train() builds it when its workdir holds no checkpoint (a step with lr = 0
    # would have shown the same, at the cost of compiling a training step of its own).
    config = _config(steps=1)
    config.init.checkpoint = str(stage1)
    s2_params = jax.device_get(initial_state(setup(config), config).params)
    _assert_trees_equal(s1_params["params"]["backbone"], s2_params["params"]["backbone"])
    # the decoder is not stage 1's (different frame count: stage 1 has one frame, stage 2 four)
    assert s1_params["params"]["uncondition"].shape != s2_params["params"]["uncondition"].shape


def _env():
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    if "CRONUS_JAX_CACHE" in env:
        env["JAX_COMPILATION_CACHE_DIR"] = env["CRONUS_JAX_CACHE"]
    return env


def test_sigterm_saves_a_restorable_checkpoint(tmp_path):
    workdir = tmp_path / "run"
    args = [sys.executable, "train.py", "--config", "configs/post_train.py:tiny", "--workdir", str(workdir),
            "--noprogress", "--config.train.steps=1000", "--config.train.checkpoint_every=1000",
            "--config.data.source=synthetic", "--config.data.batch_size=2", "--config.data.episodes=4",
            "--config.data.episode_length=6"]
    proc = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tb = workdir / "tensorboard"
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:  # wait until training steps are running
        if tb.is_dir() and any(tb.iterdir()):
            time.sleep(3)
            break
        time.sleep(1)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-3000:]
    step = json.loads(stdout.strip().splitlines()[-1])["step"]
    assert 0 < step < 1000
    assert _latest(workdir) == step
    restored_step, state = _restore(workdir)
    assert restored_step == step and int(state.step) == step


@pytest.mark.parametrize("edit, message", [
    (lambda c: c.update(stage="stage3"), r"stage='stage3'; expected one of"),
    (lambda c: c.data.update(batch_size=0), r"data.batch_size=0 must be a positive multiple"),
    (lambda c: c.train.update(precision="fp8"), r"train.precision='fp8'; expected one of"),
    (lambda c: c.train.update(attention="flash"),
     r"train.attention='flash'; expected one of \('auto', 'xla', 'cudnn'\)"),
    (lambda c: c.train.update(remat_policy="everything"),
     r"train.remat_policy='everything'; expected one of \('nothing_saveable'"),
    (lambda c: c.train.update(attention="cudnn"), r"train.attention='cudnn' needs an NVIDIA GPU"),
    (lambda c: c.train.update(steps=0), r"train.steps=0 must be >= 1"),
    (lambda c: c.init.update(parts=("vision",)), r"init.parts has 'vision'"),
    (lambda c: c.init.update(checkpoint="/no/such/run"), r"init.checkpoint='/no/such/run' does not exist"),
])
def test_config_errors_are_reported_before_compiling(edit, message):
    config = _config()
    edit(config)
    with pytest.raises(ConfigError, match=message):
        plan(config)


def test_auto_attention_plans_the_implementation_of_the_steps_devices():
    """train.attention defaults to "auto"; the plan resolves it for the devices the step will span, and
    setup's model is built with the resolved one."""
    config = _config()
    assert config.train.attention == "auto"
    assert plan(config).attention == "xla"  # CPU devices
    assert setup(config).model.impl.attention == "xla"


def test_train_cli_reports_a_bad_value_in_one_line(tmp_path):
    out = subprocess.run([sys.executable, "train.py", "--config", "configs/post_train.py:tiny", "--workdir",
                          str(tmp_path), "--config.optim.schedule=exponential"], cwd=ROOT, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1] == (
        "error: optim.schedule='exponential'; expected one of ('constant', 'linear', 'cosine').")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_train_as_one_process_with_two_devices(tmp_path):
    """train.py --distributed: 2 CPU processes (gloo), each feeding its own half of the global batch,
    give the params of one process over 2 devices with the same global batch."""
    common = ["train.py", "--config", "configs/post_train.py:tiny", "--noprogress", "--config.data.source=synthetic",
              "--config.data.batch_size=4", "--config.data.episodes=4", "--config.data.episode_length=6",
              "--config.train.steps=2", "--config.train.checkpoint_every=2"]
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, *common, "--workdir", str(tmp_path / "two"), "--distributed",
                               "--coordinator_address", f"localhost:{port}", "--num_processes", "2",
                               "--process_id", str(i)], cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    env = {**_env(), "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    single = subprocess.run([sys.executable, *common, "--workdir", str(tmp_path / "one")], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=900)
    outs = [p.communicate(timeout=900) for p in procs]
    assert single.returncode == 0, single.stderr[-3000:]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    losses = [json.loads(out.strip().splitlines()[-1])["loss"] for out, _ in outs]
    one = json.loads(single.stdout.strip().splitlines()[-1])["loss"]
    np.testing.assert_allclose(losses, [one, one], rtol=1e-5)
    (two_params, _), (one_params, _) = checkpoint.restore_params(tmp_path / "two"), checkpoint.restore_params(tmp_path / "one")
    for a, b in zip(jax.tree_util.tree_leaves(two_params), jax.tree_util.tree_leaves(one_params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-5)
