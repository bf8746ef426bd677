"""The RLDS pipeline end to end on small written datasets: exact windows, determinism and exact resume, mixture
proportions, one augmentation seed per sample, the model's batch layouts, the real bridge layout read like a
generated one, training from RLDS, the generate CLI, and TensorFlow kept out of the runtime."""

import json
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from cronus_jax.data import DatasetError, generate, pipeline, rlds, writer
from cronus_jax.data.synthetic import canonical_episodes
from cronus_jax.model.config import ConfigError
from cronus_jax.text import ByteTokenizer, encode_prompt, pad_batch
from test_data_standardize import HAND_ACTIONS, HAND_CHUNKS, HAND_OBSERVATIONS

ROOT = Path(__file__).resolve().parents[1]
COLOURS = (40, 130, 220)  # frame t of the hand-made episode is a solid red of COLOURS[t]


def _spec(root, mixture, tmp, **overrides):
    base = dict(data_dir=str(root), mixture=pipeline.parse_mixture(mixture), num_frames=3, chunk_length=4,
                image_size=28, shuffle_buffer=32, statistics_dir=str(tmp / "statistics"), threads=2)
    return pipeline.PipelineSpec(**{**base, **overrides})


def _take(p, count, batch, start=0):
    it = p.batches(start, batch)
    return [next(it) for _ in range(count)]


def _assert_batches_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for key in x:
            if key == "images":
                for cam in x[key]:
                    np.testing.assert_array_equal(x[key][cam], y[key][cam])
            else:
                np.testing.assert_array_equal(x[key], y[key])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two LIBERO-layout datasets with 36 and 18 transitions, and the hand-made three-step episode."""
    root = tmp_path_factory.mktemp("mixture")
    writer.write_dataset(canonical_episodes("libero", 4, 9, 32, seed=1), "libero", root, name="libero_10_no_noops")
    writer.write_dataset(canonical_episodes("libero", 2, 9, 32, seed=2), "libero", root, name="libero_goal_no_noops")
    frames = np.zeros((3, 32, 32, 3), np.uint8)
    frames[..., 0] = np.asarray(COLOURS, np.uint8)[:, None, None]
    hand = {"images": {"image": frames, "wrist_image": frames}, "state": np.zeros((3, 8), np.float32),
            "action": HAND_ACTIONS, "instruction": "pick up the hand made block"}
    path = writer.write_dataset([hand], "libero", root, name="libero_spatial_no_noops")
    statistics = json.loads((path / rlds.STATISTICS_FILE).read_text())
    statistics["action"].update(q01=[-1.0] * 6 + [0.0], q99=[3.0] * 6 + [1.0])  # normalise x to (x - 1) / 2
    (path / rlds.STATISTICS_FILE).write_text(json.dumps(statistics))
    return root


def test_pipeline_windows_equal_the_hand_computed_example(data, tmp_path):
    spec = _spec(data, "libero_spatial_no_noops:1", tmp_path, shuffle_buffer=1, augment=False,
                 cameras=("primary", "wrist"))
    first, second = _take(pipeline.Pipeline(spec), 2, 3)
    np.testing.assert_array_equal(first["actions"], HAND_CHUNKS)
    np.testing.assert_array_equal(first["action_pad_mask"].sum(1), [3, 2, 1])
    np.testing.assert_array_equal(first["observation_pad_mask"],
                                  [[False, False, True], [False, True, True], [True, True, True]])
    red = first["images"]["primary"][..., 0].mean(axis=(2, 3))  # (3 steps, 3 frames)
    frame = np.abs(red[..., None] - np.asarray(COLOURS)).argmin(-1)
    np.testing.assert_array_equal(frame, HAND_OBSERVATIONS)
    assert first["images"]["primary"].shape == (3, 3, 28, 28, 3) and first["images"]["primary"].dtype == np.uint8
    assert set(first["instruction"]) == {b"pick up the hand made block"}
    _assert_batches_equal([first], [second])  # the episode repeats, epoch after epoch


def test_two_runs_with_the_same_seed_give_identical_batches(data, tmp_path):
    mixture = "libero_10_no_noops:1,libero_goal_no_noops:1"
    a = _take(pipeline.Pipeline(_spec(data, mixture, tmp_path, seed=3)), 3, 4)
    b = _take(pipeline.Pipeline(_spec(data, mixture, tmp_path, seed=3)), 3, 4)
    _assert_batches_equal(a, b)
    c = _take(pipeline.Pipeline(_spec(data, mixture, tmp_path, seed=4)), 1, 4)
    assert not np.array_equal(a[0]["images"]["primary"], c[0]["images"]["primary"])


def test_resume_skips_ahead_to_exactly_the_uninterrupted_batches(data, tmp_path):
    spec = _spec(data, "libero_10_no_noops:1,libero_goal_no_noops:1", tmp_path, seed=5)
    prompts = pipeline.PromptEncoder(ByteTokenizer(), "bytes", 96)
    straight = pipeline.RLDSSource(spec, prompts)
    expected = [straight.raw_batch(step, 4) for step in range(4)]
    resumed = pipeline.RLDSSource(spec, prompts)
    _assert_batches_equal([resumed.raw_batch(2, 4), resumed.raw_batch(3, 4)], expected[2:])
    _assert_batches_equal([resumed.raw_batch(1, 4)], expected[1:2])  # a jump back rebuilds the stream too


def test_mixtures_follow_transitions_or_explicit_weights(data, tmp_path):
    mixture = "libero_10_no_noops:1,libero_goal_no_noops:{}"
    for weights, weighting, expected in ((1, "transitions", 36 / 54), (1 / 3, "explicit", 0.75)):
        spec = _spec(data, mixture.format(weights), tmp_path, weighting=weighting, num_frames=1, chunk_length=1,
                     augment=False, shuffle_buffer=8)
        p = pipeline.Pipeline(spec)
        np.testing.assert_allclose(pipeline.sampling_weights(p.members, weighting), [expected, 1 - expected])
        drawn = np.concatenate([b["dataset_index"] for b in _take(p, 40, 32)])
        assert abs(np.mean(drawn == 0) - expected) < 0.05, (weighting, np.mean(drawn == 0))


def test_one_augmentation_seed_per_sample_across_its_cameras_and_frames(data, tmp_path):
    spec = _spec(data, "libero_spatial_no_noops:1", tmp_path, shuffle_buffer=1, cameras=("primary", "wrist"))
    augmented = _take(pipeline.Pipeline(spec), 2, 3)
    plain = _take(pipeline.Pipeline(_spec(data, "libero_spatial_no_noops:1", tmp_path, shuffle_buffer=1,
                                          cameras=("primary", "wrist"), augment=False)), 1, 3)[0]
    for batch in augmented:
        primary, wrist = batch["images"]["primary"], batch["images"]["wrist"]
        np.testing.assert_array_equal(primary, wrist)  # the two cameras saw the same frames: same draw
        np.testing.assert_array_equal(primary[0, 0], primary[0, 2])  # padding frames stay copies of frame 0
        np.testing.assert_array_equal(primary[1, 0], primary[1, 1])
    assert np.abs(augmented[0]["images"]["primary"].astype(int) - plain["images"]["primary"]).mean() > 1.0
    first, second = (b["images"]["primary"][:, -1].astype(int) for b in augmented)
    assert np.abs(first - second).mean() > 1.0  # each sample draws its own augmentation


def test_sources_give_the_models_post_train_and_pretrain_batches(data, tmp_path, tiny_config):
    from cronus_jax.model import cronus

    spec = _spec(data, "libero_10_no_noops:1", tmp_path, num_frames=4, chunk_length=16, image_size=56)
    prompts = pipeline.PromptEncoder(ByteTokenizer(), "bytes", 96)
    batch = pipeline.RLDSSource(spec, prompts).batch(0, 3)
    assert isinstance(batch, cronus.PostTrainBatch)
    assert batch.images.shape == (3, 4, 56, 56, 3) and batch.images.dtype == np.uint8
    assert batch.actions.shape == (3, 16, 7) and batch.actions.dtype == np.float32
    assert np.all(np.abs(batch.actions[..., :6]) <= 1) and set(np.unique(batch.actions[..., 6])) <= {0.0, 1.0}
    raw = pipeline.RLDSSource(spec, prompts).raw_batch(0, 3)
    tok = ByteTokenizer()
    ids, mask = pad_batch([encode_prompt(i.decode(), tok) for i in raw["instruction"]], tok.pad_id, 96)
    np.testing.assert_array_equal(batch.token_ids, ids)
    np.testing.assert_array_equal(batch.text_mask, mask)

    one = _spec(data, "libero_10_no_noops:1", tmp_path, num_frames=1, chunk_length=1, image_size=56)
    tokenizer = cronus.action_tokenizer(tiny_config)
    stage1 = pipeline.RLDSSource(one, prompts, "pretrain", tokenizer).batch(0, 3)
    raw1 = pipeline.RLDSSource(one, prompts, "pretrain", tokenizer).raw_batch(0, 3)
    assert isinstance(stage1, cronus.PretrainBatch) and stage1.images.shape == (3, 56, 56, 3)
    assert stage1.target_mask.sum(1).tolist() == [7, 7, 7]
    targets = stage1.token_ids[stage1.target_mask].reshape(3, 7)
    np.testing.assert_allclose(np.asarray(tokenizer.decode(targets)), raw1["actions"][:, 0], atol=1 / 127)


def test_the_real_bridge_layout_reads_through_the_same_code_as_a_generated_one(tmp_path):
    for name in ("bridge_dataset", "sim_widowx_bridge"):
        writer.write_dataset(canonical_episodes("bridge", 3, 6, 32), "bridge", tmp_path, name=name)
    real, generated = (_take(pipeline.Pipeline(_spec(tmp_path, f"{name}:1", tmp_path, seed=1)), 2, 4)
                       for name in ("bridge_dataset", "sim_widowx_bridge"))
    _assert_batches_equal(real, generated)


def test_bad_pipeline_settings_are_one_sentence(data, tmp_path):
    with pytest.raises(DatasetError, match="weight that is not a number; expected 'name:weight'"):
        pipeline.parse_mixture("libero_10_no_noops:x")
    with pytest.raises(DatasetError, match=r"data.weighting='size'; expected one of \('transitions', 'explicit'\)"):
        pipeline.Pipeline(_spec(data, "libero_10_no_noops", tmp_path, weighting="size"))
    writer.write_dataset(canonical_episodes("fractal", 1, 3, 32), "fractal", tmp_path)
    with pytest.raises(DatasetError, match="camera 'wrist' is not part of the fractal layout"):
        pipeline.Pipeline(_spec(tmp_path, "fractal20220817_data", tmp_path, cameras=("primary", "wrist")))
    with pytest.raises(DatasetError, match="process 1 of 2 gets no episodes"):
        pipeline.Pipeline(_spec(data, "libero_spatial_no_noops", tmp_path, process_index=1, process_count=2))


def _tiny_train_config(data_dir, statistics_dir, datasets, steps=3):
    import importlib.util

    spec = importlib.util.spec_from_file_location("post_train", ROOT / "configs" / "post_train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config("tiny")
    config.data.update(source="rlds", dir=str(data_dir), datasets=datasets, batch_size=2, shuffle_buffer=16,
                       statistics_dir=str(statistics_dir))
    config.train.update(steps=steps, log_every=1, checkpoint_every=2)
    return config


@pytest.fixture(scope="module")
def rlds_run(tmp_path_factory):
    """Three tiny post-training steps on a written bridge-layout dataset."""
    from cronus_jax.train.loop import train

    root = tmp_path_factory.mktemp("rlds_train")
    path = writer.write_dataset(canonical_episodes("bridge", 4, 8, 32), "bridge", root / "data",
                                name="sim_widowx_bridge")
    metrics = train(_tiny_train_config(root / "data", root, "sim_widowx_bridge:1.0"), root / "straight",
                    progress=False)
    return root, path, metrics


def test_training_runs_on_an_rlds_dataset_and_keeps_its_statistics(rlds_run):
    from cronus_jax.train import checkpoint

    root, path, metrics = rlds_run
    assert metrics["step"] == 3 and np.isfinite(metrics["loss"])
    _, assets = checkpoint.restore_params(root / "straight")
    written = json.loads((path / rlds.STATISTICS_FILE).read_text())
    assert assets["statistics"]["action"]["q99"] == written["action"]["q99"]
    assert assets["statistics"]["dataset"] == "sim_widowx_bridge" and assets["tokenizer"] == {"kind": "bytes"}


def test_a_resumed_rlds_run_equals_the_uninterrupted_one_bit_for_bit(rlds_run):
    import jax

    from cronus_jax.train import checkpoint
    from cronus_jax.train.loop import setup, train

    root, _, _ = rlds_run
    # "stopped" after step 2: the straight run's own step-2 checkpoint, which is what a stopped run leaves
    shutil.copytree(root / "straight", root / "resumed")
    shutil.rmtree(root / "resumed" / "checkpoints" / "3")
    train(_tiny_train_config(root / "data", root, "sim_widowx_bridge:1.0", steps=3), root / "resumed",
          progress=False)  # resumes at step 2: the source skips ahead to step 2's batch
    s = setup(_tiny_train_config(root / "data", root, "sim_widowx_bridge:1.0"))
    states = []
    for run in ("straight", "resumed"):
        mgr = checkpoint.manager(root / run, 3, None)
        states.append(checkpoint.restore_state(mgr, s.abstract_state))
        mgr.close()
    (step_a, a), (step_b, b) = states
    assert step_a == step_b == 3
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_missing_dataset_stops_training_before_anything_is_compiled(tmp_path):
    from cronus_jax.train.loop import train

    with pytest.raises(DatasetError, match="sim_widowx_bridge does not exist; expected a TFDS dataset"):
        train(_tiny_train_config(tmp_path, tmp_path, "sim_widowx_bridge:1.0"), tmp_path / "run", progress=False)


def _fake_rollout(calls):
    def expert_episodes(suite, episodes, seed, image_size, batch_size=16, tasks=None):
        calls.append((suite, episodes, seed, image_size))
        layout = {"widowx_bridge": "bridge"}.get(suite, "fractal" if suite.startswith("google_") else "libero")
        for episode in canonical_episodes(layout, episodes, 4, image_size, seed):
            if layout == "bridge":  # a simulator's own name for its one camera, and its own metadata
                episode = dict(episode, images={"3rd_view": episode["images"]["image_0"]}, trial_id=0)
            yield episode

    return types.SimpleNamespace(expert_episodes=expert_episodes)


def test_generate_writes_the_suites_layout(tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setitem(sys.modules, generate.ROLLOUT_MODULE, _fake_rollout(calls))
    args = ["--episodes", "3", "--out", str(tmp_path), "--image-size", "32", "--seed", "7"]
    assert generate.main(["--suite", "widowx_bridge", *args]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["dataset"] == str(tmp_path / "sim_widowx_bridge" / "1.0.0") and summary["layout"] == "bridge"
    assert summary["episodes"] == 3 and summary["transitions"] == 9 and calls == [("widowx_bridge", 3, 7, 32)]
    assert generate.main(["--suite", "google_pick_coke_can", *args]) == 0
    assert (tmp_path / "sim_google_pick_coke_can" / "0.1.0" / "features.json").is_file()
    builder = rlds.open_dataset(tmp_path / "sim_google_pick_coke_can" / "0.1.0", pipeline.oxe.FRACTAL)
    assert builder.info.splits["train"].num_examples == 3
    capsys.readouterr()
    assert generate.main(["--suite", "widowx_bridge", *args]) == 2  # refuses to overwrite, before any rollout
    assert "already holds a dataset" in capsys.readouterr().err and len(calls) == 2


def test_generate_without_a_simulator_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(generate, "ROLLOUT_MODULE", "cronus_jax.sim.no_such_rollout_module")
    assert generate.main(["--suite", "widowx_bridge", "--episodes", "1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: the simulator for suite 'widowx_bridge' is not available") and "\n" not in err
    assert generate.main(["--suite", "franka", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "unknown suite 'franka'" in capsys.readouterr().err


def test_tensorflow_stays_out_of_the_runtime():
    code = ("import sys, cronus_jax.train.loop, cronus_jax.inference.policy, cronus_jax.inference.server, cronus_jax.data.oxe, "
            "cronus_jax.data.generate, cronus_jax.data.synthetic; print('tensorflow' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"


@pytest.mark.slow
def test_the_sim_source_generates_real_expert_demos_once_then_reuses_them(tmp_path, monkeypatch):
    """data.source='sim' (the tiny default): MJX experts -> RLDS in the cache -> training; a second run reuses
    the finished set (no simulation), and a half-written one is never taken for it."""
    from cronus_jax.data import demos
    from cronus_jax.train.loop import train

    config = _tiny_train_config(tmp_path / "cache", tmp_path / "stats", "", steps=2)
    config.data.update(source="sim", episodes=2, sim_tasks="carrot_on_plate", sim_image_size=32, sim_max_steps=30)
    key = demos.cache_key("widowx_bridge", ("carrot_on_plate",), 2, 32, 0, 30)
    (tmp_path / "cache" / f"{key}.partial-1").mkdir(parents=True)  # debris of an interrupted run: ignored
    metrics = train(config, tmp_path / "run", progress=False)
    assert metrics["step"] == 2 and np.isfinite(metrics["loss"])
    found = demos.dataset_dir(tmp_path / "cache" / key, "widowx_bridge")
    statistics = json.loads((found / "dataset_statistics.json").read_text())
    assert statistics["num_trajectories"] == 2 and statistics["num_transitions"] > 4
    import tensorflow_datasets as tfds

    episodes = tfds.builder_from_directory(str(found)).as_dataset(split="train")
    gripper = np.concatenate([np.stack([step["action"][6] for step in episode["steps"].as_numpy_iterator()])
                              for episode in episodes])
    # bridge_dataset's convention, not the WidowX controller's +1 open / -1 close: the grasp closes (0), it starts open (1)
    assert gripper.min() == 0.0 and gripper.max() == 1.0, np.unique(gripper)
    with pytest.raises(ConfigError, match="data.sim_tasks='fly_away'"):
        demos.ensure_demos(str(tmp_path / "cache"), "widowx_bridge", ("fly_away",), 2, 32)
    monkeypatch.setattr("cronus_jax.data.generate.generate", lambda *a, **k: pytest.fail("regenerated a cached set"))
    assert demos.ensure_demos(str(tmp_path / "cache"), "widowx_bridge", ("carrot_on_plate",), 2, 32, 0, 30)[0] == \
        str(tmp_path / "cache" / key)
