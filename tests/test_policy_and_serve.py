"""Export -> bundle -> Policy, the adaptive ensemble, unnormalisation, and the localhost server."""

import dataclasses
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cronus_jax.inference import actions as act
from cronus_jax.inference.policy import Policy
from cronus_jax.inference.server import PolicyClient, make_server
from cronus_jax.weights import store

ROOT = Path(__file__).resolve().parents[1]


def test_ensemble_matches_the_release_rule():
    rng = np.random.default_rng(0)
    chunks = rng.normal(size=(4, 1, 5, 3)).astype(np.float32)  # 4 steps of (B=1, K=5, A=3)
    state = act.ensemble_init(1, 3, 5, 3)
    for t in range(4):
        action, state = act.ensemble_step(state, jnp.asarray(chunks[t]), alpha=0.1)
    # at t=3 the horizon-3 window holds the chunks of t=3, 2, 1; each contributes its action for now
    preds = np.stack([chunks[3][0, 0], chunks[2][0, 1], chunks[1][0, 2]])
    cos = preds @ preds[0] / (np.linalg.norm(preds, axis=1) * np.linalg.norm(preds[0]))
    w = np.exp(0.1 * cos) / np.exp(0.1 * cos).sum()
    np.testing.assert_allclose(np.asarray(action)[0], (w[:, None] * preds).sum(0), rtol=1e-5, atol=1e-6)
    first, _ = act.ensemble_step(act.ensemble_init(1, 3, 5, 3), jnp.asarray(chunks[0]))
    np.testing.assert_allclose(np.asarray(first)[0], chunks[0][0, 0], rtol=1e-6)  # nothing stored: itself


def test_unnormalize_follows_q01_q99_and_binarises_the_gripper():
    q01, q99 = jnp.array([-0.1, 0.0, 1.0]), jnp.array([0.1, 2.0, 1.0])
    mask = jnp.array([True, True, False])
    out = act.unnormalize(jnp.array([[1.5, 0.0, 0.7], [-1.0, 0.5, 0.2]]), q01, q99, mask)
    np.testing.assert_allclose(np.asarray(out), [[0.1, 1.0, 1.0], [-0.1, 1.5, 0.0]], atol=1e-6)


def test_export_writes_a_bf16_bundle(bundle):
    meta, params = store.load_converted(bundle)
    assert meta["kind"] == "bundle" and meta["tokenizer"] == {"kind": "bytes"} and meta["prompt_format"] == "bytes"
    assert {str(np.asarray(x).dtype) for x in __import__("jax").tree_util.tree_leaves(params)} == {"bfloat16"}


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (300, 400, 3), dtype=np.uint8) for _ in range(n)]


def test_camera_frames_are_resized_as_the_training_pipeline_resizes(bundle):
    """Serving resamples a camera frame as training resampled the dataset's frames (TensorFlow's lanczos3
    with antialiasing, the reference), within one grey level; OpenCV's INTER_AREA, used before, is not."""
    import cv2

    from cronus_jax.data.pipeline import resize

    policy = Policy.load(bundle)
    size = policy.config.image_size
    rng = np.random.default_rng(3)
    for shape in [(300, 400), (size + 5, size - 3), (size, size)]:
        frames = rng.integers(0, 256, (2, *shape, 3), dtype=np.uint8)
        ours = policy.prepare(frames)
        want = np.round(resize(frames, size).numpy() * 255)
        assert ours.shape == (2, size, size, 3) and ours.dtype == np.uint8
        assert np.abs(ours - want).max() <= 1 and np.mean(ours != want) < 1e-3, shape
    wide = rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)
    area = cv2.resize(wide, (size, size), interpolation=cv2.INTER_AREA).astype(int)
    assert np.abs(area - policy.prepare(wide)[0]).mean() > 2  # the two resamplings differ on a noisy frame


def test_centre_crop_equals_tensorflow_crop_and_resize():
    """The evaluation centre crop (LIBERO-style) samples as `tf.image.crop_and_resize` does on the centred box
    of that area, within one grey level; area 1 is the identity."""
    import tensorflow as tf

    from cronus_jax.inference.frames import center_crop

    frames = np.random.default_rng(4).integers(0, 256, (2, 224, 224, 3), dtype=np.uint8)
    for area in (0.9, 0.5):
        side = area ** 0.5
        lo, hi = (1 - side) / 2, (1 + side) / 2
        want = tf.image.crop_and_resize(frames.astype(np.float32), [[lo, lo, hi, hi]] * 2, [0, 1], (224, 224))
        want = np.clip(np.round(want.numpy()), 0, 255)
        ours = np.asarray(center_crop(frames, area))
        assert ours.dtype == np.uint8 and np.abs(ours - want).max() <= 1 and np.mean(ours != want) < 1e-3, area
    np.testing.assert_array_equal(np.asarray(center_crop(frames, 1.0)), frames)


def test_policy_steps_and_resets_on_a_new_instruction(bundle):
    policy = Policy.load(bundle)
    frames = _frames(3)
    a0 = policy.step(frames[0], "push the red block to the green square")
    assert a0.shape == (7,) and np.all(np.isfinite(a0))
    policy.step(frames[1], "push the red block to the green square")
    assert int(policy.state.fifo.count[0]) == 2
    policy.step(frames[2], "move the red block onto the green square")
    assert int(policy.state.fifo.count[0]) == 1 and int(policy.state.ensemble.count[0]) == 1
    with pytest.raises(ValueError, match=r"expected uint8 RGB"):
        policy.step(frames[0].astype(np.float32), "push")


def test_server_round_trip_equals_the_in_process_policy(bundle):
    local, served = Policy.load(bundle), Policy.load(bundle)
    server = make_server(served, port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        client = PolicyClient(port=server.server_address[1])
        assert client.health()["status"] == "ok"
        for frame in _frames(2, seed=1):
            want = local.step(frame, "push the red block to the green square")
            got, timing = client.act(frame, "push the red block to the green square")
            np.testing.assert_array_equal(got.astype(np.float32), want.astype(np.float32))
            assert timing["total"] >= timing["policy"] > 0

        import http.client
        conn = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=30)
        conn.request("POST", "/act", body=b"\xc1 not msgpack")
        resp = conn.getresponse()
        assert resp.status == 400 and b"not valid msgpack" in resp.read()
        bad = {"shape": [4, 4], "dtype": "uint8", "data": b"x" * 16}
        status, reply = client._call("POST", "/act", {"image": bad, "instruction": "push"})
        assert status == 400 and reply["error"].startswith("image shape [4, 4]")
        with pytest.raises(RuntimeError, match=r"server error 400: image dtype 'float32'"):
            client.act(np.zeros((8, 8, 3), np.float32), "push")
        assert client.health()["status"] == "ok"  # still serving
    finally:
        server.shutdown()
        server.server_close()


def test_served_policy_closes_over_its_weights_and_acts_as_the_in_process_one(bundle, tmp_path):
    """`python -m cronus_jax.inference.server` has JAX hoist closed-over constants, so its step closes over the weights and a call
    hands over only the state and inputs; it acts exactly as an in-process Policy that hands them over as arguments
    (this process imported JAX without that setting)."""
    local = Policy.load(bundle)
    assert not local.closes_over_params
    env = {k: v for k, v in os.environ.items() if k != "JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS"}
    with open(tmp_path / "stderr", "w") as stderr:  # a file, not a pipe that JAX's logging could fill and block
        server = subprocess.Popen([sys.executable, "-m", "cronus_jax.inference.server", "--bundle", str(bundle), "--port", "0"],
                                  cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=stderr, text=True)
    try:
        line = server.stdout.readline()
        assert line, (tmp_path / "stderr").read_text()[-3000:]
        client = PolicyClient(port=int(json.loads(line)["serving"].rsplit(":", 1)[1]), timeout=600)
        assert client.health()["model"]["weights_closed_over"] is True
        for frame in _frames(2, seed=4):
            want = local.step(frame, "put the spoon on the towel")
            got, _ = client.act(frame, "put the spoon on the towel")
            np.testing.assert_array_equal(got.astype(np.float32), want.astype(np.float32))
    finally:
        server.terminate()
        server.wait(timeout=60)


def test_serve_cli_refuses_bad_inference_settings_in_one_line(bundle, capsys):
    from cronus_jax.inference.server import main

    assert main(["--bundle", str(bundle), "--crop_area", "1.5"]) == 2
    err = capsys.readouterr().err
    assert err == "error: crop_area=1.5 must be in (0, 1] (the fraction of the frame kept).\n"
    assert main(["--bundle", str(bundle), "--execution", "chunky"]) == 2
    assert "execution='chunky'; expected one of ('ensemble', 'chunk')" in capsys.readouterr().err
    assert main(["--bundle", str(bundle), "--gemms", "cublas"]) == 2
    assert capsys.readouterr().err == "error: gemms='cublas'; expected one of xla, cublaslt.\n"
    assert main(["--bundle", str(bundle), "--graphs", "parallel"]) == 2
    assert capsys.readouterr().err == "error: graphs='parallel'; expected one of serial, concurrent.\n"
    assert main(["--bundle", str(bundle), "--max_clients", "0"]) == 2
    assert capsys.readouterr().err == "error: max_clients=0; expected at least 1.\n"
    assert main(["--bundle", str(bundle), "--attention", "flash"]) == 2
    assert capsys.readouterr().err == "error: attention='flash'; expected one of auto, xla, cudnn.\n"
    if jax.default_backend() != "gpu":  # cuDNN's attention would otherwise fail at compile, naming no flag
        assert main(["--bundle", str(bundle), "--attention", "cudnn"]) == 2
        assert capsys.readouterr().err == ("error: attention='cudnn' needs an NVIDIA GPU (cuDNN); this process "
                                           f"runs on {jax.default_backend()}, so use attention='xla' or 'auto'.\n")


def test_policy_with_fused_dit_kernels_acts_as_with_xla(bundle):
    """`Policy(dit_kernels="reduce")` and `"pallas"` (what `serve --dit_kernels ...` and `eval.py --dit_kernels=...`
    load) give the XLA policy's actions, step after step (float32, so rounding does not hide a difference)."""
    xla, *fused = (Policy.load(bundle, dtype=jnp.float32, dit_kernels=k) for k in ("xla", "reduce", "pallas"))
    assert [policy.model.impl.dit_kernels for policy in fused] == ["reduce", "pallas"]
    # One training step leaves the zero-initialised final DiT layer near zero, and actions near the noise
    # whatever the blocks compute: give it weights, the same in both.
    final = xla.params["params"]["dit"]["final"]
    final["kernel"] = 0.3 * jax.random.normal(jax.random.key(0), final["kernel"].shape)
    for policy in fused:
        policy.params = xla.params
    for frame in _frames(2, seed=2):
        want = xla.step(frame, "push the red block to the green square")
        for policy in fused:
            got = policy.step(frame, "push the red block to the green square")
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5, err_msg=policy.model.impl.dit_kernels)
    with pytest.raises(ValueError, match=r"dit_kernels='triton'; expected one of xla, reduce, pallas, auto, cudnn\."):
        Policy.load(bundle, dit_kernels="triton")
    off_gpu = r"dit_kernels='cudnn' needs an NVIDIA GPU \(cuDNN\); this process runs on cpu"
    with pytest.raises(ValueError, match=off_gpu):
        Policy.load(bundle, dit_kernels="cudnn")
    with pytest.raises(ValueError, match=r"gemms='cublas'; expected one of xla, cublaslt\."):
        Policy.load(bundle, gemms="cublas")


def test_eval_and_the_server_read_the_same_inference_flags():
    """One binder (`settings.define_flags`/`from_flags`): the same command-line words give eval.py and the server
    the same PolicyOptions, and a flag either one adds to it exists in both."""
    from cronus_jax.inference.server import server_flags
    from cronus_jax.inference.settings import INFERENCE_FLAG_NAMES, PolicyOptions, from_flags

    words = ["--execution=chunk", "--chunk_steps=4", "--crop_area=0.9", "--sample_steps=3", "--clip_denoised",
             "--unnorm_key=bridge_orig", "--dit_kernels=xla", "--horizon=2"]
    code = ("import json, sys, eval; from cronus_jax.inference.settings import from_flags; "
            f"eval.FLAGS(['eval.py'] + {words!r}); print(json.dumps(__import__('dataclasses').asdict(from_flags(eval.FLAGS))))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr[-2000:]
    from_eval = json.loads(done.stdout.strip().splitlines()[-1])
    fv = server_flags()
    fv(["server", *words])
    served = from_flags(fv)
    assert from_eval == json.loads(json.dumps(dataclasses.asdict(served)))
    assert served.settings.execution == "chunk" and served.settings.horizon == 2 and served.settings.clip_denoised
    assert served.unnorm_key == "bridge_orig" and served.dit_kernels == "xla"
    defaults = server_flags()
    defaults(["server"])
    assert from_flags(defaults) == PolicyOptions()  # the flags' defaults are the policy's
    assert set(INFERENCE_FLAG_NAMES) <= set(defaults)
