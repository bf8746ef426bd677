"""LeRobot datasets (cronus_jax/data/lerobot.py, lerobot_writer.py, convert.py): datasets written by the `lerobot`
package itself and by our writer (v3.0 and v2.1, H.264 and AV1) read back with the right frames, actions,
instructions and episode boundaries; their samples equal the RLDS path's for the same episodes; statistics are
cached as for RLDS; bad data is one sentence and nothing is written; generate --format lerobot and the
converter; and a mixture of an RLDS and a LeRobot dataset trains."""

import json
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cronus_jax.data import DatasetError, convert, declared, generate, lerobot, lerobot_writer, oxe, pipeline, writer
from cronus_jax.data.synthetic import canonical_episodes

ROOT = Path(__file__).resolve().parents[1]
LENGTHS = (5, 7, 6)
TASKS = ("pick up the red cube", "put the red cube in the bowl", "pick up the red cube")
ARM = {"name": "lerobot_arm", "cameras": {"primary": "observation.images.front", "wrist": "observation.images.wrist"},
       "state": "observation.state", "action": "action",
       "action_convention": {"motion": "delta", "rotation": "euler", "gripper_open": 1.0, "gripper_closed": 0.0}}


def arm_episodes():
    """Three episodes whose frames are all distinct (a white square moving over a gradient, seen by two cameras),
    with random vectors."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:32, 0:32]
    for e, length in enumerate(LENGTHS):
        front = np.empty((length, 32, 32, 3), np.uint8)
        for t in range(length):
            front[t] = np.stack([x * 6, y * 6, np.full_like(x, 40 * e)], -1).astype(np.uint8)
            front[t, 4 + 3 * t:10 + 3 * t, 4 + 2 * e:10 + 2 * e] = 255
        wrist = np.ascontiguousarray(front[:, ::-2, ::2])  # another view, at half the size
        yield {"front": front, "wrist": wrist, "state": rng.normal(size=(length, 6)).astype(np.float32),
               "action": rng.uniform(-1, 1, (length, 7)).astype(np.float32), "task": TASKS[e]}


def decode(jpeg: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def assert_frames_match(decoded, written, tolerance=12.0):
    """Each decoded frame is within codec tolerance of the frame written at its step, and nearer to it than to any
    other frame of the episode (so it is that frame, not a neighbour)."""
    decoded = np.stack([decode(d) if isinstance(d, bytes) else d for d in decoded]).astype(np.float64)
    written = np.asarray(written, np.float64)
    error = np.abs(decoded[:, None] - written[None]).mean(axis=(2, 3, 4))  # (decoded, written)
    np.testing.assert_array_equal(error.argmin(1), np.arange(len(written)))
    assert error.diagonal().max() < tolerance, error.diagonal()


def read_all(root, std, cameras=("primary",)):
    dataset = lerobot.open_dataset(root, std, cameras)
    return dataset, [lerobot.read_trajectory(dataset, e) for e in dataset.episodes]


# ----------------------------------------------------------------------------------------------------
# Datasets written by the lerobot package


@pytest.fixture(scope="module")
def lerobot_package_dataset(tmp_path_factory):
    """The arm episodes written by lerobot's own LeRobotDataset (v3.0, H.264 video and a PNG image feature)."""
    lerobot_dataset = pytest.importorskip(
        "lerobot.datasets.lerobot_dataset",
        reason="the lerobot package (test only; its torch<2.11 pin conflicts with torch 2.14.1, so install it with "
               "`pip install --no-deps lerobot==0.4.4 'datasets>=4.0,<4.2' pandas accelerate dill multiprocess "
               "xxhash`)")
    root = tmp_path_factory.mktemp("lerobot_package") / "lerobot_arm"
    features = {"observation.state": {"dtype": "float32", "shape": (6,), "names": None},
                "action": {"dtype": "float32", "shape": (7,), "names": None},
                "observation.images.front": {"dtype": "video", "shape": (32, 32, 3),
                                             "names": ["height", "width", "channels"]},
                "observation.images.wrist": {"dtype": "image", "shape": (16, 16, 3),
                                             "names": ["height", "width", "channels"]}}
    dataset = lerobot_dataset.LeRobotDataset.create("local/lerobot_arm", fps=10, features=features, root=root,
                                                    use_videos=True, vcodec="h264")
    episodes = list(arm_episodes())
    for episode in episodes:
        for t in range(len(episode["action"])):
            dataset.add_frame({"observation.state": episode["state"][t], "action": episode["action"][t],
                               "observation.images.front": episode["front"][t],
                               "observation.images.wrist": episode["wrist"][t], "task": episode["task"]})
        dataset.save_episode()
    dataset.finalize()
    return root, episodes


def test_a_dataset_written_by_the_lerobot_package_reads_back(lerobot_package_dataset, tmp_path):
    root, episodes = lerobot_package_dataset
    std = declared.standardization(ARM, "test")
    dataset, trajectories = read_all(root, std, ("primary", "wrist"))
    assert dataset.version == "v3.0" and dataset.aggregated and dataset.fps == 10
    assert [e.length for e in dataset.episodes] == list(LENGTHS)  # episode boundaries
    for trajectory, episode in zip(trajectories, episodes):
        np.testing.assert_array_equal(trajectory["fields"]["action"], episode["action"])
        np.testing.assert_array_equal(trajectory["fields"]["observation.state"], episode["state"])
        assert set(trajectory["instruction"]) == {episode["task"].encode()}
        assert_frames_match(trajectory["images"]["primary"], episode["front"])
        wrist = np.stack([decode(png) for png in trajectory["images"]["wrist"]])
        np.testing.assert_array_equal(wrist, episode["wrist"])  # PNG: exact
    # through the pipeline: every step's windows respect its episode's boundaries
    (tmp_path / "arm.yaml").write_text(json.dumps(ARM))
    spec = pipeline.PipelineSpec(data_dir=str(root.parent), mixture=(("lerobot:lerobot_arm", 1.0),), num_frames=3,
                                 chunk_length=4, image_size=32, shuffle_buffer=1, augment=False,
                                 statistics_dir=str(tmp_path / "statistics"),
                                 declarations=(str(tmp_path / "arm.yaml"),))
    batch = next(pipeline.Pipeline(spec).batches(0, sum(LENGTHS)))
    found = sorted(zip(batch["observation_pad_mask"].sum(1).tolist(), batch["action_pad_mask"].sum(1).tolist()))
    expected = sorted((min(t + 1, 3), min(length - t, 4)) for length in LENGTHS for t in range(length))
    assert found == expected


def test_lerobots_own_reader_loads_what_our_writer_writes(lerobot_package_dataset, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    episodes = list(canonical_episodes("libero", 3, 6, 32, seed=2))
    root = lerobot_writer.write_layout(iter(episodes), "libero", tmp_path, name="sim_libero_spatial")
    theirs = LeRobotDataset("local/sim_libero_spatial", root=root, video_backend="pyav")
    assert theirs.meta.total_episodes == 3 and theirs.meta.total_frames == 18 and theirs.fps == 20
    assert sorted(theirs.meta.video_keys) == ["observation.images.image", "observation.images.wrist_image"]
    for index, episode in enumerate(episodes):
        row = theirs.meta.episodes[index]
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (6 * index, 6 * index + 6)
        assert row["videos/observation.images.image/to_timestamp"] - \
            row["videos/observation.images.image/from_timestamp"] == pytest.approx(6 / 20)
        frames = theirs.hf_dataset.select(range(6 * index, 6 * index + 6))
        np.testing.assert_array_equal(np.stack([np.asarray(a) for a in frames["action"]]), episode["action"])
        assert theirs.meta.tasks.iloc[int(frames["task_index"][0])].name == episode["instruction"]


# ----------------------------------------------------------------------------------------------------
# Our writer, against the same reader


@pytest.mark.parametrize("version, codec", [("v3.0", "h264"), ("v2.1", "h264"), ("v3.0", "av1")])
def test_our_writer_reads_back_with_the_frames_actions_and_boundaries(tmp_path, version, codec):
    episodes = list(arm_episodes())
    lerobot_episodes = ({"vectors": {"observation.state": e["state"], "action": e["action"]},
                         "frames": {"observation.images.front": e["front"], "observation.images.wrist": e["wrist"]},
                         "task": e["task"]} for e in episodes)
    root = lerobot_writer.write_episodes(lerobot_episodes, tmp_path, "lerobot_arm", fps=10, version=version,
                                         codec=codec)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == version and info["features"]["observation.images.front"]["info"][
        "video.codec"] == codec
    dataset, trajectories = read_all(root, declared.standardization(ARM, "test"), ("primary", "wrist"))
    assert [e.length for e in dataset.episodes] == list(LENGTHS) and dataset.tasks == {0: TASKS[0], 1: TASKS[1]}
    for trajectory, episode in zip(trajectories, episodes):
        np.testing.assert_array_equal(trajectory["fields"]["action"], episode["action"])
        assert set(trajectory["instruction"]) == {episode["task"].encode()}
        assert_frames_match(trajectory["images"]["primary"], episode["front"])
        assert_frames_match(trajectory["images"]["wrist"], episode["wrist"])
    if version == "v3.0":
        assert len(list((root / "videos" / "observation.images.front").rglob("*.mp4"))) == 1  # aggregated


def test_lerobot_samples_equal_the_rlds_samples_of_the_same_episode(tmp_path):
    episode = next(canonical_episodes("libero", 1, 7, 32, seed=1))
    writer.write_dataset([episode], "libero", tmp_path, name="libero_10_no_noops")
    lerobot_writer.write_layout([episode], "libero", tmp_path, name="sim_libero_10")

    def batch(entry):
        spec = pipeline.PipelineSpec(data_dir=str(tmp_path), mixture=((entry, 1.0),), num_frames=3, chunk_length=4,
                                     image_size=32, shuffle_buffer=1, augment=False, cameras=("primary", "wrist"),
                                     statistics_dir=str(tmp_path / "statistics"))
        return next(pipeline.Pipeline(spec).batches(0, 7))

    rlds_batch, lerobot_batch = batch("libero_10_no_noops"), batch("lerobot:sim_libero_10")
    assert set(rlds_batch) == set(lerobot_batch)
    for key in ("actions", "action_pad_mask", "observation_pad_mask", "instruction", "dataset_index"):
        np.testing.assert_array_equal(rlds_batch[key], lerobot_batch[key])
        assert rlds_batch[key].dtype == lerobot_batch[key].dtype
    for camera in ("primary", "wrist"):
        a, b = rlds_batch["images"][camera], lerobot_batch["images"][camera]
        assert a.shape == b.shape == (7, 3, 32, 32, 3) and a.dtype == b.dtype == np.uint8
        assert np.abs(a.astype(int) - b).mean() < 8  # JPEG against H.264 then JPEG


def test_statistics_are_computed_once_and_cached(tmp_path, monkeypatch):
    episodes = list(canonical_episodes("bridge", 3, 6, 32, seed=3))
    root = lerobot_writer.write_layout(iter(episodes), "bridge", tmp_path, name="sim_widowx_bridge")
    beside = json.loads((root / lerobot.STATISTICS_FILE).read_text())
    dataset = lerobot.open_dataset(root, oxe.BRIDGE)
    assert beside["cache_key"] == lerobot.statistics_key(dataset) and beside["num_transitions"] == 15
    monkeypatch.setattr(lerobot, "compute_statistics", lambda *a, **k: pytest.fail("recomputed"))
    assert lerobot.load_statistics(dataset, tmp_path / "cache") == beside  # the writer's file is reused
    monkeypatch.undo()
    (root / lerobot.STATISTICS_FILE).unlink()
    first = lerobot.load_statistics(dataset, tmp_path / "cache", skip_unlabeled=False)
    assert len(list((tmp_path / "cache").glob("dataset_statistics_*.json"))) == 1
    monkeypatch.setattr(lerobot, "compute_statistics", lambda *a, **k: pytest.fail("recomputed"))
    assert lerobot.load_statistics(dataset, tmp_path / "cache", skip_unlabeled=False) == first
    assert first["action"]["q99"] == beside["action"]["q99"]


def test_splits_and_processes_divide_the_episodes():
    episodes = tuple(lerobot.Episode(i, 3, Path(f"e{i}"), {}) for i in range(10))
    dataset = lerobot.Dataset(Path("d"), "v3.0", 10.0, {}, {"train": "0:10"}, {}, episodes, oxe.BRIDGE, ())
    assert [e.index for e in lerobot.split_episodes(dataset, "train[:80%]")] == list(range(8))
    assert [e.index for e in lerobot.split_episodes(dataset, "train[8:]")] == [8, 9]
    parts = [lerobot.process_episodes(episodes, i, 3) for i in range(3)]
    assert [len(p) for p in parts] == [3, 3, 4] and sorted(e.index for p in parts for e in p) == list(range(10))
    with pytest.raises(DatasetError, match=r"split 'test' of d cannot be read; expected one of \['train'\]"):
        lerobot.split_episodes(dataset, "test")
    assert pipeline.parse_mixture("bridge_dataset,lerobot:arms/so100:2,lerobot:/data/x") == (
        ("bridge_dataset", 1.0), ("lerobot:arms/so100", 2.0), ("lerobot:/data/x", 1.0))
    from ml_collections import ConfigDict

    alone = ConfigDict({"source": "lerobot", "dir": "/data/my_robot", "datasets": ""})
    assert pipeline.config_mixture(alone) == ("/data", (("lerobot:/data/my_robot", 1.0),))
    mixed = ConfigDict({"source": "lerobot", "dir": "/data", "datasets": "bridge_dataset,lerobot:my_robot:3"})
    assert pipeline.config_mixture(mixed) == ("/data", (("bridge_dataset", 1.0), ("lerobot:my_robot", 3.0)))
    with pytest.raises(DatasetError, match="data.source='lerobot' needs data.dir, the LeRobot dataset's directory"):
        pipeline.config_mixture(ConfigDict({"source": "lerobot", "dir": "", "datasets": ""}))


# ----------------------------------------------------------------------------------------------------
# Bad data


def _snapshot(root):
    return {p: p.stat().st_mtime_ns for p in sorted(root.rglob("*"))}


@pytest.fixture
def small(tmp_path):
    root = lerobot_writer.write_layout(canonical_episodes("bridge", 2, 4, 32, seed=1), "bridge", tmp_path,
                                       name="sim_widowx_bridge", version="v2.1")
    return root


def _edit_info(root, change):
    info = json.loads((root / "meta" / "info.json").read_text())
    change(info)
    (root / "meta" / "info.json").write_text(json.dumps(info))


def test_bad_lerobot_data_is_one_sentence_naming_the_file(small, tmp_path):
    root = small
    with pytest.raises(DatasetError, match=r"nowhere/meta/info.json does not exist; expected a LeRobot dataset"):
        lerobot.open_dataset(tmp_path / "nowhere", oxe.BRIDGE)
    _edit_info(root, lambda info: info.update(codebase_version="v1.6"))
    with pytest.raises(DatasetError, match=r"info.json has codebase_version 'v1.6'; expected one of "
                                           r"\['v2.0', 'v2.1', 'v3.0'\]\."):
        lerobot.open_dataset(root, oxe.BRIDGE)
    _edit_info(root, lambda info: (info.update(codebase_version="v2.1"), info["features"]["action"].update(shape=[6])))
    with pytest.raises(DatasetError, match=r"info.json: feature 'action' has dtype 'float32' shape \[6\]; expected "
                                           r"a float32/float64 vector of 7 values \(bridge\)\."):
        lerobot.open_dataset(root, oxe.BRIDGE)
    _edit_info(root, lambda info: info["features"]["action"].update(shape=[7]))
    with pytest.raises(DatasetError, match=r"has no feature 'observation.images.image_3' \(camera 'wrist' of "
                                           r"bridge\); expected a video or image feature"):
        lerobot.open_dataset(root, oxe.BRIDGE, ("primary", "wrist"))
    video = root / "videos" / "chunk-000" / "observation.images.image_0" / "episode_000001.mp4"
    video.rename(tmp_path / "moved.mp4")
    with pytest.raises(DatasetError, match=r"episode_000001.mp4 does not exist; expected its "
                                           r"observation.images.image_0 video for episode 1"):
        lerobot.open_dataset(root, oxe.BRIDGE)
    (tmp_path / "moved.mp4").rename(video)
    data = root / "data" / "chunk-000" / "episode_000000.parquet"
    table = pq.read_table(data)
    narrow = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(4 * 6, np.float32)), 6)
    pq.write_table(table.set_column(table.column_names.index("action"), "action", narrow), data)
    dataset = lerobot.open_dataset(root, oxe.BRIDGE)
    with pytest.raises(DatasetError, match=r"episode_000000.parquet: column 'action' holds \[6\] values a frame; "
                                           r"expected 7 values a frame"):
        lerobot.read_trajectory(dataset, dataset.episodes[0])


def test_timestamps_outside_the_video_stop_the_pipeline_with_one_sentence(small, tmp_path):
    root = small
    data = root / "data" / "chunk-000" / "episode_000001.parquet"
    table = pq.read_table(data)
    late = pa.array(np.asarray(table.column("timestamp")) + np.float32(5.0))
    pq.write_table(table.set_column(table.column_names.index("timestamp"), "timestamp", late), data)
    before = _snapshot(root)
    spec = pipeline.PipelineSpec(data_dir=str(root.parent), mixture=(("lerobot:sim_widowx_bridge", 1.0),),
                                 num_frames=1, chunk_length=1, image_size=32, shuffle_buffer=1,
                                 statistics_dir=str(tmp_path / "statistics"))
    with pytest.raises(DatasetError, match=r"^\S*episode_000001.mp4 has no frame within 0.0001 s of 5.0000 s, the "
                                           r"timestamp of frame 0 of observation.images.image_0 in episode 1 \(its "
                                           r"last frame is at 0.6000 s\); expected a frame at every recorded "
                                           r"timestamp\.$"):
        it = pipeline.Pipeline(spec).batches(0, 4)
        for _ in range(4):
            next(it)
    assert _snapshot(root) == before  # the dataset is left as it was


# ----------------------------------------------------------------------------------------------------
# generate --format lerobot, the converter, and training


def _fake_rollout():
    def expert_episodes(suite, episodes, seed, image_size, batch_size=16, **options):
        for episode in canonical_episodes("bridge", episodes, 5, image_size, seed):
            yield dict(episode, images={"3rd_view": episode["images"]["image_0"]})

    return types.SimpleNamespace(expert_episodes=expert_episodes)


def test_generate_writes_a_lerobot_dataset(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, generate.ROLLOUT_MODULE, _fake_rollout())
    args = ["--suite", "widowx_bridge", "--episodes", "2", "--out", str(tmp_path), "--image-size", "32",
            "--format", "lerobot"]
    assert generate.main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {"dataset": str(tmp_path / "sim_widowx_bridge"), "name": "sim_widowx_bridge",
                       "layout": "bridge", "format": "lerobot", "episodes": 2, "transitions": 8}
    dataset, trajectories = read_all(tmp_path / "sim_widowx_bridge", oxe.BRIDGE)
    assert dataset.fps == lerobot_writer.LAYOUT_FPS["bridge"]
    assert [len(t["instruction"]) for t in trajectories] == [5, 5]
    assert generate.main(args) == 2 and "already holds a dataset" in capsys.readouterr().err


def test_conversion_to_rlds_and_back_keeps_the_samples(tmp_path):
    episodes = list(canonical_episodes("fractal", 2, 5, 32, seed=6))
    source = lerobot_writer.write_layout(iter(episodes), "fractal", tmp_path / "lerobot", name="sim_google_pick")
    assert convert.main(["--from", f"lerobot:{source}", "--to", f"rlds:{tmp_path / 'rlds'}"]) == 0
    assert convert.main(["--from", f"rlds:{tmp_path / 'rlds' / 'sim_google_pick'}",
                         "--to", f"lerobot:{tmp_path / 'back'}", "--lerobot-version", "v2.1"]) == 0

    def actions(entry, data_dir):
        spec = pipeline.PipelineSpec(data_dir=str(data_dir), mixture=((entry, 1.0),), num_frames=1, chunk_length=2,
                                     image_size=32, shuffle_buffer=1, augment=False,
                                     statistics_dir=str(tmp_path / "statistics"))
        batch = next(pipeline.Pipeline(spec).batches(0, 10))
        return sorted(map(tuple, batch["actions"].reshape(10, -1).tolist()))

    original = actions("lerobot:sim_google_pick", tmp_path / "lerobot")
    assert actions("sim_google_pick", tmp_path / "rlds") == original
    assert actions("lerobot:sim_google_pick", tmp_path / "back") == original
    assert convert.main(["--from", f"lerobot:{source}", "--to", f"lerobot:{tmp_path}"]) == 2


def test_a_declared_dataset_converts_with_its_declaration_rewritten(tmp_path):
    (tmp_path / "arm.yaml").write_text(json.dumps(ARM))
    episodes = ({"vectors": {"observation.state": e["state"], "action": e["action"]},
                 "frames": {"observation.images.front": e["front"]}, "task": e["task"]} for e in arm_episodes())
    source = lerobot_writer.write_episodes(episodes, tmp_path / "lerobot", "lerobot_arm", fps=10)
    arm = str(tmp_path / "arm.yaml")
    assert convert.main(["--from", f"lerobot:{source}", "--to", f"rlds:{tmp_path / 'rlds'}",
                         "--declarations", arm]) == 0
    rewritten = tmp_path / "rlds" / "lerobot_arm" / "1.0.0" / convert.DECLARATION_FILE
    assert declared.load(str(rewritten))["lerobot_arm"].declaration == {
        **declared.standardization(ARM, "x").declaration, "cameras": {"primary": "front"},
        "state": "observation/state", "instruction": "language_instruction"}

    def steps(entry, data_dir, declaration):
        spec = pipeline.PipelineSpec(data_dir=str(data_dir), mixture=((entry, 1.0),), num_frames=1, chunk_length=1,
                                     image_size=32, shuffle_buffer=1, augment=False, declarations=(declaration,),
                                     statistics_dir=str(tmp_path / "statistics"))
        batch = next(pipeline.Pipeline(spec).batches(0, sum(LENGTHS)))
        return sorted(zip(batch["instruction"].tolist(), batch["actions"][:, 0].tolist()))

    assert steps("lerobot_arm", tmp_path / "rlds", str(rewritten)) == steps("lerobot:lerobot_arm",
                                                                            tmp_path / "lerobot", arm)


def test_a_mixture_of_an_rlds_and_a_lerobot_dataset_trains(tmp_path):
    import importlib.util

    from cronus_jax.train import checkpoint
    from cronus_jax.train.loop import train

    writer.write_dataset(canonical_episodes("bridge", 3, 6, 32, seed=1), "bridge", tmp_path / "data",
                         name="sim_widowx_bridge")
    lerobot_writer.write_layout(canonical_episodes("libero", 3, 6, 32, seed=2), "libero", tmp_path / "data",
                                name="sim_libero_10")
    spec = importlib.util.spec_from_file_location("post_train", ROOT / "configs" / "post_train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config("tiny")
    config.data.update(source="rlds", dir=str(tmp_path / "data"), batch_size=2, shuffle_buffer=16,
                       datasets="sim_widowx_bridge:1.0,lerobot:sim_libero_10:1.0",
                       statistics_dir=str(tmp_path / "statistics"))
    config.train.update(steps=2, log_every=1, checkpoint_every=2)
    metrics = train(config, tmp_path / "run", progress=False)
    assert metrics["step"] == 2 and np.isfinite(metrics["loss"])
    _, assets = checkpoint.restore_params(tmp_path / "run")
    assert sorted(assets["statistics"]["datasets"]) == ["sim_libero_10", "sim_widowx_bridge"]
