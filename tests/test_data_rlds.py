"""Writing and reading RLDS: the real feature layouts, atomic and non-overwriting writes, the schema check's
one-sentence errors, statistics and their cache, and per-process sharding."""

import json
import re

import numpy as np
import pytest

from cronus_jax.data import DatasetError, oxe, rlds, stats, writer
from cronus_jax.data.synthetic import canonical_episodes
from cronus_jax.data.tf_runtime import tfds

F = tfds.features


def _flat(features, prefix=""):
    """features.json as {path: (kind, shape, dtype, encoding)}."""
    out = {}
    for key, feature in features.items():
        path = prefix + key
        if isinstance(feature, F.Dataset):
            out.update(_flat(feature.feature, path + "/"))
        elif isinstance(feature, F.FeaturesDict):
            out.update(_flat(feature, path + "/"))
        else:
            kind = type(feature).__name__
            encoding = feature.encoding_format if isinstance(feature, F.Image) else None
            out[path] = (kind, tuple(feature.shape), feature.tf_dtype.name, encoding)
    return out


JPEG = ("Image", (32, 32, 3), "uint8", "jpeg")
BRIDGE_LAYOUT = {  # bridge_dataset 1.0.0 (https://github.com/google-deepmind/open_x_embodiment)
    **{f"steps/observation/image_{i}": JPEG for i in range(4)},
    "steps/observation/depth_0": ("Image", (32, 32, 1), "uint16", "png"),
    "steps/observation/state": ("Tensor", (7,), "float32", None),
    "steps/action": ("Tensor", (7,), "float32", None),
    "steps/is_first": ("Scalar", (), "bool", None), "steps/is_last": ("Scalar", (), "bool", None),
    "steps/language_instruction": ("Text", (), "string", None),
    "episode_metadata/file_path": ("Text", (), "string", None),
    **{f"episode_metadata/has_{k}": ("Scalar", (), "bool", None)
       for k in ("image_0", "image_1", "image_2", "image_3", "depth_0", "language")},
}
FRACTAL_KEYS = {  # fractal20220817_data 0.1.0 (the TFDS catalog)
    *(f"aspects/{k}" for k in ("already_success", "feasible", "has_aspects", "success", "undesirable")),
    *(f"attributes/{k}{s}" for k in ("collection_mode", "data_type", "env", "location", "objects_family",
                                      "task_family") for s in ("", "_name")),
    *(f"steps/action/{k}" for k in ("base_displacement_vector", "base_displacement_vertical_rotation",
                                     "gripper_closedness_action", "rotation_delta", "terminate_episode",
                                     "world_vector")),
    "steps/is_first", "steps/is_last", "steps/is_terminal", "steps/reward",
    *(f"steps/observation/{k}" for k in (
        "base_pose_tool_reached", "gripper_closed", "gripper_closedness_commanded", "height_to_bottom", "image",
        "natural_language_embedding", "natural_language_instruction", "orientation_box", "orientation_start",
        "robot_orientation_positions_box", "rotation_delta_to_go", "src_rotation", "vector_to_go",
        "workspace_bounds")),
}
LIBERO_KEYS = {
    "steps/observation/image", "steps/observation/wrist_image", "steps/observation/state",
    "steps/observation/joint_state", "steps/action", "steps/discount", "steps/reward", "steps/is_first",
    "steps/is_last", "steps/is_terminal", "steps/language_instruction", "episode_metadata/file_path",
}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlds")
    paths = {layout: writer.write_dataset(canonical_episodes(layout, 6, 5, 32), layout, root)
             for layout in ("bridge", "fractal", "libero")}
    return root, paths


def test_written_datasets_have_the_real_feature_layouts(written):
    _, paths = written
    assert paths["bridge"].relative_to(paths["bridge"].parents[1]).as_posix() == "bridge_dataset/1.0.0"
    assert paths["fractal"].name == "0.1.0" and paths["libero"].name == "1.0.0"
    flat = {k: _flat(tfds.builder_from_directory(str(p)).info.features) for k, p in paths.items()}
    assert flat["bridge"] == BRIDGE_LAYOUT
    assert set(flat["fractal"]) == FRACTAL_KEYS
    assert flat["fractal"]["steps/action/terminate_episode"] == ("Tensor", (3,), "int32", None)
    assert flat["fractal"]["steps/observation/image"] == JPEG
    assert flat["fractal"]["steps/observation/natural_language_instruction"][2] == "string"
    assert set(flat["libero"]) == LIBERO_KEYS
    assert flat["libero"]["steps/observation/wrist_image"] == JPEG
    assert flat["libero"]["steps/observation/state"] == ("Tensor", (8,), "float32", None)


def test_written_steps_carry_the_episode_and_its_flags(written):
    _, paths = written
    episode = next(canonical_episodes("bridge", 1, 5, 32))
    ds = tfds.builder_from_directory(str(paths["bridge"])).as_dataset(split="train")
    by_path = {ep["episode_metadata"]["file_path"].numpy().decode(): ep for ep in ds}
    ep = by_path["generated/episode_000000"]
    steps = list(ep["steps"].as_numpy_iterator())
    assert [s["is_first"] for s in steps] == [True, False, False, False, False]
    assert [s["is_last"] for s in steps] == [False, False, False, False, True]
    np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), episode["action"])
    assert steps[0]["language_instruction"].decode() == episode["instruction"]
    assert np.abs(steps[2]["observation"]["image_0"].astype(int) - episode["images"]["image_0"][2]).mean() < 4
    assert not steps[0]["observation"]["image_1"].any()  # a missing view is a zero image
    meta = {k: bool(v) for k, v in ep["episode_metadata"].items() if k.startswith("has_")}
    assert meta == {"has_image_0": True, "has_image_1": False, "has_image_2": False, "has_image_3": False,
                    "has_depth_0": False, "has_language": True}


def test_statistics_beside_the_dataset_are_those_of_the_standardised_actions(written):
    _, paths = written
    found = json.loads((paths["bridge"] / rlds.STATISTICS_FILE).read_text())
    pairs = [oxe.bridge_transform({"observation/state": e["state"], "action": e["action"]})
             for e in canonical_episodes("bridge", 6, 5, 32)]
    expected = stats.dataset_statistics([a for a, _ in pairs], [p for _, p in pairs], [True] * 6 + [False])
    assert found["num_transitions"] == 6 * 4 and found["num_trajectories"] == 6  # relabelling drops the last step
    assert found["action"]["mask"] == [True] * 6 + [False]  # the gripper stays unnormalised
    for key in ("q01", "q99", "mean", "std"):
        np.testing.assert_allclose(found["action"][key], expected["action"][key], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(found["proprio"]["q99"], expected["proprio"]["q99"], rtol=1e-5)


def test_statistics_are_computed_once_and_cached_under_a_key(written, tmp_path, monkeypatch):
    _, paths = written
    builder = rlds.open_dataset(paths["libero"], oxe.LIBERO)
    calls = []
    real = rlds.compute_statistics
    monkeypatch.setattr(rlds, "compute_statistics", lambda *a, **k: calls.append(1) or real(*a, **k))
    beside = rlds.load_statistics(builder, paths["libero"], oxe.LIBERO, tmp_path)  # the writer's file: no reading
    assert calls == [] and beside["cache_key"] == rlds.statistics_key(builder, oxe.LIBERO)
    first = rlds.load_statistics(builder, paths["libero"], oxe.LIBERO, tmp_path, skip_unlabeled=False)
    again = rlds.load_statistics(builder, paths["libero"], oxe.LIBERO, tmp_path, skip_unlabeled=False)
    assert calls == [1] and first == again  # other transforms: computed once, then read from the cache
    assert (tmp_path / f"dataset_statistics_{first['cache_key']}.json").is_file()


def test_writing_refuses_to_overwrite_and_bad_episodes_are_named(written):
    root, paths = written
    with pytest.raises(FileExistsError, match="already holds a dataset; .*--force"):
        writer.write_dataset(canonical_episodes("libero", 1, 3, 32), "libero", root)
    assert {p.name for p in paths["libero"].parent.iterdir()} == {"1.0.0"}  # no staging directory left behind
    episode = next(canonical_episodes("bridge", 1, 4, 32))
    bad = [dict(episode, state=episode["state"][:, :6]),
           dict(episode, images={"image_0": episode["images"]["image_0"].astype(np.float32)}),
           {k: v for k, v in episode.items() if k != "instruction"},
           dict(episode, images={"image_9": episode["images"]["image_0"]})]
    messages = ("state has shape (4, 6) float32; expected (4, 7) float32", "images['image_0'] has shape",
                "lacks ['instruction']", "has images ['image_9']")
    for episode_, message in zip(bad, messages):
        with pytest.raises(DatasetError, match=message.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
            writer.write_dataset([episode_], "bridge", root / "bad", force=True)


def test_force_replaces_a_dataset_and_keys_the_layout_cannot_store_are_ignored(tmp_path):
    first = writer.write_dataset(canonical_episodes("libero", 2, 3, 32), "libero", tmp_path)
    with_metadata = [dict(e, task="push", trial_id=i, success=True)  # what a simulator adds
                     for i, e in enumerate(canonical_episodes("libero", 3, 3, 32))]
    again = writer.write_dataset(with_metadata, "libero", tmp_path, force=True)
    assert first == again
    assert tfds.builder_from_directory(str(again)).info.splits["train"].num_examples == 3


def _bridge_like(root, change):
    """A one-episode dataset in the bridge layout with one field changed: (path, feature or None, value)."""
    path, feature, value = change
    features = dict(writer.bridge_features((32, 32, 3))["steps"].feature["observation"].items())
    step_features = {"action": F.Tensor(shape=(7,), dtype=np.float32), "is_first": F.Scalar(dtype=np.bool_),
                     "is_last": F.Scalar(dtype=np.bool_), "language_instruction": F.Text()}
    episode = next(canonical_episodes("bridge", 1, 3, 32))
    steps = writer.bridge_example(writer.check_episode(episode, "bridge", 0), 0)["steps"]
    group, key = ("observation", path.split("/")[1]) if path.startswith("observation/") else (None, path)
    table = features if group else step_features
    for step in steps:
        target = step["observation"] if group else step
        if feature is None:
            del target[key]
        else:
            target[key] = value
    if feature is None:
        del table[key]
    else:
        table[key] = feature
    all_features = F.FeaturesDict({"steps": F.Dataset({**step_features, "observation": F.FeaturesDict(features)})})
    return writer.write_examples([("0", {"steps": steps})], all_features, root, "bridge_dataset", "1.0.0")


@pytest.mark.parametrize("change, message", [
    (("observation/state", None, None), r"has no steps/observation/state; expected a tensor of shape \(7,\) float32"),
    (("observation/state", F.Tensor(shape=(6,), dtype=np.float32), np.zeros(6, np.float32)),
     r"steps/observation/state is a tensor of shape \(6,\) float32; expected a tensor of shape \(7,\) float32"),
    (("action", F.Tensor(shape=(7,), dtype=np.float64), np.zeros(7)),
     r"steps/action is a tensor of shape \(7,\) float64; expected a tensor of shape \(7,\) float32"),
    (("language_instruction", None, None), "has no steps/language_instruction; expected a text"),
    (("observation/image_0", F.Tensor(shape=(32, 32, 3), dtype=np.uint8), np.zeros((32, 32, 3), np.uint8)),
     r"steps/observation/image_0 is a tensor of shape \(32, 32, 3\) uint8; expected an encoded image feature"),
])
def test_a_wrong_schema_is_one_sentence_naming_the_key_and_the_expected_form(tmp_path, change, message):
    path = _bridge_like(tmp_path, change)
    with pytest.raises(DatasetError, match=message) as info:
        rlds.open_dataset(rlds.resolve_dataset_dir(tmp_path, "bridge_dataset"), oxe.BRIDGE)
    text = str(info.value)
    assert str(path) in text and "(the bridge layout)." in text and "\n" not in text


def test_a_missing_directory_is_one_sentence_naming_the_path(tmp_path):
    with pytest.raises(DatasetError, match=f"dataset directory {tmp_path}/bridge_dataset does not exist; expected"):
        rlds.resolve_dataset_dir(tmp_path, "bridge_dataset")
    (tmp_path / "bridge_dataset" / "1.0.0").mkdir(parents=True)
    with pytest.raises(DatasetError, match="holds no prepared version; expected a subdirectory"):
        rlds.resolve_dataset_dir(tmp_path, "bridge_dataset")
    with pytest.raises(DatasetError, match="is not a prepared TFDS dataset directory; expected dataset_info.json"):
        rlds.open_dataset(tmp_path / "bridge_dataset" / "1.0.0", oxe.BRIDGE)


def test_each_process_reads_a_disjoint_part(written):
    _, paths = written
    builder = rlds.open_dataset(paths["bridge"], oxe.BRIDGE)

    def file_paths(index, count):
        split = rlds.process_split("train", index, count)
        episodes = builder.as_dataset(split=split, decoders={"steps": tfds.decode.SkipDecoding()})
        return {ep["episode_metadata"]["file_path"] for ep in episodes.as_numpy_iterator()}

    everything = file_paths(0, 1)
    parts = [file_paths(i, 3) for i in range(3)]
    assert len(everything) == 6 and all(len(p) == 2 for p in parts)
    assert set().union(*parts) == everything and sum(len(p) for p in parts) == len(everything)
    with pytest.raises(DatasetError, match="process_index=3 is outside 0..2"):
        rlds.process_split("train", 3, 3)


@pytest.mark.parametrize("feature, value, found", [
    (F.Image(shape=(32, 32, 4), encoding_format="png"), np.zeros((32, 32, 4), np.uint8), r"\(32, 32, 4\) uint8"),
    (F.Image(shape=(32, 32, 3), dtype=np.uint16, encoding_format="png"), np.zeros((32, 32, 3), np.uint16),
     r"\(32, 32, 3\) uint16"),
])
def test_a_wrong_image_feature_is_named_as_found_and_as_expected(tmp_path, feature, value, found):
    """The message gives the image feature's own shape and dtype, then the expected (H, W, 3) uint8."""
    _bridge_like(tmp_path, ("observation/image_0", feature, value))
    with pytest.raises(DatasetError) as info:
        rlds.open_dataset(rlds.resolve_dataset_dir(tmp_path, "bridge_dataset"), oxe.BRIDGE)
    assert re.search(rf"steps/observation/image_0 is an encoded image feature of shape {found}; expected an encoded "
                     r"image feature of shape \(H, W, 3\) uint8 \(the bridge layout\)\.$", str(info.value)), info.value
