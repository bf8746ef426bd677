"""Declared standardisations (cronus_jax/data/declared.py): the registry's bridge, fractal and LIBERO entries give
the samples they gave before, each action convention against hand-computed values, declaration files' one-sentence
errors, and an RLDS dataset outside the registry read through its declaration exactly as the registry entry of the
same convention reads it."""

import hashlib
import json

import numpy as np
import pytest

from cronus_jax.data import DatasetError, declared, oxe, pipeline, stats, writer
from cronus_jax.data.synthetic import canonical_episodes
from cronus_jax.data.windowing import Normalizer, numeric_windows

# What the registry entries gave before declarations existed: their statistics' cache-key parts, and a digest of
# the windows and proprio of canonical episodes (recorded with the code as it was; see _windows_digest).
BUILT_IN = {
    "bridge": (oxe.BRIDGE, {"standardization": "bridge", "revision": 1, "fields": ["observation/state", "action"],
                            "mask": [True] * 6 + [False]}, "0c5b515a969a3556"),
    "fractal": (oxe.FRACTAL, {"standardization": "fractal", "revision": 1,
                              "fields": ["action/world_vector", "action/rotation_delta",
                                         "action/gripper_closedness_action", "observation/base_pose_tool_reached",
                                         "observation/gripper_closed"],
                              "mask": [True] * 6 + [False]}, "0949afe3f56c7242"),
    "libero": (oxe.LIBERO, {"standardization": "libero", "revision": 1, "fields": ["observation/state", "action"],
                            "mask": [True] * 6 + [False]}, "2b4efb32fc7a0a74"),
}


def native_fields(layout, episode):
    """A canonical episode's steps as the layout's RLDS fields."""
    state, action = episode["state"], episode["action"]
    if layout == "fractal":
        return {"action/world_vector": action[:, :3], "action/rotation_delta": action[:, 3:6],
                "action/gripper_closedness_action": action[:, 6:7],
                "observation/base_pose_tool_reached": state[:, :7], "observation/gripper_closed": state[:, 7:8]}
    return {"observation/state": state, "action": action}


def _windows_digest(layout, std):
    episodes = [native_fields(layout, e) for e in canonical_episodes(layout, 3, 9, 16, seed=4)]
    pairs = [std.transform(f) for f in episodes]
    normalizer = Normalizer.from_statistics(
        stats.dataset_statistics([a for a, _ in pairs], [p for _, p in pairs], std.normalization_mask))
    digest = hashlib.sha256()
    for fields in episodes:
        for array in numeric_windows(fields, std, normalizer, 3, 5):
            digest.update(np.ascontiguousarray(np.round(np.asarray(array, np.float64), 5)).tobytes())
    digest.update(np.round(np.concatenate([p for _, p in pairs]).astype(np.float64), 5).tobytes())
    return digest.hexdigest()[:16]


@pytest.mark.parametrize("layout", sorted(BUILT_IN))
def test_the_registry_entries_give_the_samples_they_gave_before(layout):
    std, fingerprint, digest = BUILT_IN[layout]
    assert oxe.BY_LAYOUT[layout] is std and std.declaration is None and std.layout == layout
    assert std.fingerprint() == fingerprint  # so statistics cached before stay valid
    assert _windows_digest(layout, std) == digest


def _declaration(**convention):
    return {"name": "my_arm", "cameras": {"primary": "observation.images.front"}, "state": "observation.state",
            "action": "action", "action_convention": {"motion": "delta", "rotation": "euler", "gripper_open": 1.0,
                                                      "gripper_closed": 0.0, **convention}}


def test_delta_conventions_against_hand_computed_actions():
    quarter = np.pi / 2
    rows = np.float32([[0.1, 0.2, 0.3, 0.0, 0.0, quarter, 1.0], [0.0, 0.0, -0.1, quarter, 0.0, 0.0, 0.25]])
    fields = {"observation.state": np.zeros((2, 5), np.float32), "action": rows}
    euler = declared.standardization(_declaration(), "test")
    action, proprio = euler.transform(fields)
    np.testing.assert_array_equal(action, rows)  # Euler deltas pass through
    assert proprio.shape == (2, 5)
    axis_angle = declared.standardization(_declaration(rotation="axis_angle"), "test")
    action, _ = axis_angle.transform(fields)  # a quarter turn about z is yaw pi/2; about x, roll pi/2
    np.testing.assert_allclose(action[:, 3:6], [[0, 0, quarter], [quarter, 0, 0]], atol=1e-6)
    quaternion = declared.standardization(_declaration(rotation="quaternion"), "test")
    half = np.sqrt(0.5)
    q = np.float32([[0, 0, 0, 0, 0, half, half, -1.0], [0, 0, 0, half, 0, 0, half, 1.0]])  # x, y, z, w; gripper 7
    action, _ = quaternion.transform({"observation.state": np.zeros((2, 1), np.float32), "action": q})
    np.testing.assert_allclose(action[:, 3:6], [[0, 0, quarter], [quarter, 0, 0]], atol=1e-6)
    assert quaternion.widths == {"action": 8}


def test_absolute_targets_become_deltas_from_the_reached_pose():
    std = declared.standardization(_declaration(motion="absolute", gripper_open=-1.0, gripper_closed=1.0), "test")
    state = np.float32([[0.5, 0.0, 0.2, 0.0, 0.0, 0.3], [0.6, 0.1, 0.2, 0.1, 0.0, 0.0]])
    target = np.float32([[0.6, 0.1, 0.2, 0.0, 0.0, 0.5, -1.0], [0.6, 0.1, 0.1, 0.1, 0.0, -0.2, 0.0]])
    action, proprio = std.transform({"observation.state": state, "action": target})
    np.testing.assert_allclose(action[:, :3], [[0.1, 0.1, 0.0], [0.0, 0.0, -0.1]], atol=1e-6)
    # same roll and pitch: the turn between the poses is the yaw difference alone
    np.testing.assert_allclose(action[:, 3:6], [[0, 0, 0.2], [0, 0, -0.2]], atol=1e-6)
    np.testing.assert_allclose(action[:, 6], [1.0, 0.5])  # -1 open, +1 closed
    np.testing.assert_array_equal(proprio, state)
    assert std.widths == {"action": 7, "observation.state": 6}


def test_a_declaration_changes_the_statistics_key_and_defaults_are_spelled_out():
    a = declared.standardization(_declaration(), "a")
    b = declared.standardization(_declaration(gripper_open=0.0, gripper_closed=1.0), "b")
    assert a.fingerprint() != b.fingerprint()
    assert a.declaration["action_convention"]["orientation"] == [3, 6] and a.declaration["instruction"] == "task"
    assert a.declaration == declared.standardization(a.declaration, "again").declaration  # canonical is a fixpoint


@pytest.mark.parametrize("change, message", [
    ({"action_convention": {"motion": "relative", "rotation": "euler", "gripper_open": 1, "gripper_closed": 0}},
     r"test: action_convention.motion is 'relative'; expected one of \['delta', 'absolute'\]\."),
    ({"action_convention": {"motion": "delta", "rotation": "euler", "gripper_open": 1}},
     r"test: action_convention has no gripper_closed; expected gripper_closed"),
    ({"action_convention": {"motion": "delta", "rotation": "euler", "gripper_open": 1, "gripper_closed": 1}},
     r"gripper_open and gripper_closed are both 1.0; expected two different values"),
    ({"action_convention": {"motion": "delta", "rotation": "quaternion", "gripper_open": 1, "gripper_closed": 0,
                            "orientation": [3, 6]}},
     r"action_convention.orientation is \[3, 6\]; expected \[start, stop\) of 4 values"),
    ({"camera": {"primary": "x"}}, r"the declaration has the unknown field\(s\) \['camera'\]"),
    ({"name": "bridge_dataset"}, r"name 'bridge_dataset' is a built-in registry entry"),
    ({"name": "my arm:2"}, r"name is 'my arm:2'; expected letters, digits"),
    ({"cameras": {"wrist": "observation.images.wrist"}}, r"cameras is .*; expected a mapping with primary"),
])
def test_bad_declarations_are_one_sentence_naming_the_field(change, message):
    with pytest.raises(DatasetError, match=message):
        declared.standardization({**_declaration(), **change}, "test")


def test_declaration_files_yaml_and_json(tmp_path):
    (tmp_path / "one.yaml").write_text(
        "name: my_arm\ncameras: {primary: observation.images.front}\nstate: observation.state\naction: action\n"
        "action_convention: {motion: delta, rotation: euler, gripper_open: 1.0, gripper_closed: 0.0}\n")
    (tmp_path / "two.json").write_text(json.dumps([{**_declaration(), "name": "other_arm"}]))
    found = declared.load(f"{tmp_path / 'one.yaml'}, {tmp_path / 'two.json'}")
    assert sorted(found) == ["my_arm", "other_arm"]
    assert found["my_arm"].declaration == declared.standardization(_declaration(), "x").declaration
    with pytest.raises(DatasetError, match="declares 'my_arm' again"):
        declared.load([tmp_path / "one.yaml", tmp_path / "one.yaml"])
    (tmp_path / "bad.yaml").write_text("name: [unclosed\n")
    with pytest.raises(DatasetError, match=r"bad.yaml does not parse \(.*\); expected YAML or JSON\."):
        declared.load(str(tmp_path / "bad.yaml"))
    with pytest.raises(DatasetError, match=r"ends in '.txt'; expected .yaml, .yml or .json"):
        (tmp_path / "arm.txt").write_text("{}")
        declared.load(str(tmp_path / "arm.txt"))
    with pytest.raises(DatasetError, match="missing.yaml does not exist"):
        declared.load(str(tmp_path / "missing.yaml"))
    written = declared.write(tmp_path / "out.yaml", found["my_arm"].declaration)
    assert declared.load(str(written))["my_arm"].declaration == found["my_arm"].declaration


LIBERO_AS_DECLARED = {  # the registry's LIBERO convention, for a Franka dataset that is not in the registry
    "name": "my_franka", "cameras": {"primary": "image", "wrist": "observation/wrist_image"},
    "state": "observation/state", "action": "action", "instruction": "language_instruction",
    "action_convention": {"motion": "delta", "rotation": "euler", "gripper_open": -1.0, "gripper_closed": 1.0}}


def test_an_rlds_dataset_outside_the_registry_reads_through_its_declaration(tmp_path):
    episodes = list(canonical_episodes("libero", 3, 7, 32, seed=5))  # grippers -1 / +1: both conventions agree
    for name in ("libero_10_no_noops", "my_franka"):
        writer.write_dataset(iter(episodes), "libero", tmp_path, name=name)
    (tmp_path / "franka.yaml").write_text(json.dumps(LIBERO_AS_DECLARED))

    def batches(name):
        spec = pipeline.PipelineSpec(data_dir=str(tmp_path), mixture=((name, 1.0),), num_frames=2, chunk_length=3,
                                     image_size=24, shuffle_buffer=8, statistics_dir=str(tmp_path / "statistics"),
                                     cameras=("primary", "wrist"), declarations=(str(tmp_path / "franka.yaml"),))
        p = pipeline.Pipeline(spec)
        it = p.batches(0, 6)
        return p.members[0], [next(it) for _ in range(3)]

    (registry, expected), (declared_member, got) = batches("libero_10_no_noops"), batches("my_franka")
    assert declared_member.standardization.layout == oxe.DECLARED_LAYOUT
    assert declared_member.statistics["action"]["q99"] == registry.statistics["action"]["q99"]
    for a, b in zip(expected, got):
        for key in ("actions", "action_pad_mask", "observation_pad_mask", "instruction"):
            np.testing.assert_array_equal(a[key], b[key])
        for camera in ("primary", "wrist"):
            np.testing.assert_array_equal(a["images"][camera], b["images"][camera])


def test_a_declared_rlds_field_of_the_wrong_form_is_one_sentence(tmp_path):
    writer.write_dataset(canonical_episodes("bridge", 1, 3, 32), "bridge", tmp_path, name="my_widowx")
    declaration = {**LIBERO_AS_DECLARED, "name": "my_widowx", "cameras": {"primary": "image_0"},
                   "action_convention": {**LIBERO_AS_DECLARED["action_convention"], "gripper": 7}}
    (tmp_path / "widowx.json").write_text(json.dumps(declaration))
    spec = pipeline.PipelineSpec(data_dir=str(tmp_path), mixture=(("my_widowx", 1.0),),
                                 statistics_dir=str(tmp_path / "statistics"),
                                 declarations=(str(tmp_path / "widowx.json"),))
    with pytest.raises(DatasetError, match=r"my_widowx/1.0.0: steps/action is a tensor of shape \(7,\) float32; "
                                           r"expected a float32 vector of at least 8 values \(the declaration of "
                                           r"my_widowx\)\."):
        pipeline.Pipeline(spec)
    (tmp_path / "widowx.json").write_text(json.dumps({**declaration, "cameras": {"primary": "image_9"},
                                                      "action_convention": LIBERO_AS_DECLARED["action_convention"]}))
    with pytest.raises(DatasetError, match=r"has no steps/observation/image_9; expected an encoded image feature"):
        pipeline.Pipeline(spec)
    with pytest.raises(DatasetError, match="no standardisation is registered for dataset 'my_widowx'.*declarations"):
        pipeline.Pipeline(pipeline.PipelineSpec(data_dir=str(tmp_path), mixture=(("my_widowx", 1.0),)))
    assert not (tmp_path / "statistics").exists()  # nothing was written
