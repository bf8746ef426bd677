"""Write episodes as an RLDS dataset (a TFDS directory that `tfds.builder_from_directory` reads) in exactly the
feature layout of one of the real datasets of the Open X-Embodiment collection
(https://github.com/google-deepmind/open_x_embodiment):

- `bridge`: bridge_dataset 1.0.0 (WidowX): `image_0..image_3` (jpeg; missing views are zero images),
  `depth_0` (uint16 png), `state` (7), `action` (7), `is_first`, `is_last`, step-level `language_instruction`,
  and `episode_metadata` (`file_path`, `has_image_0..3`, `has_depth_0`, `has_language`). This converter writes
  no reward, discount or is_terminal.
- `fractal`: fractal20220817_data 0.1.0 (Google robot, RT-1): `observation/image` (jpeg),
  `observation/natural_language_instruction` and `_embedding`, the other RT-1 observation fields, the action
  dict (`world_vector`, `rotation_delta`, `gripper_closedness_action`, `terminate_episode` int32 one-hot, base
  displacement), `is_first/is_last/is_terminal`, `reward`, and the episode-level `aspects` and `attributes`
  (this dataset has no `episode_metadata`).
- `libero`: LIBERO `libero_*_no_noops` 1.0.0 (Franka): `image`, `wrist_image` (jpeg), `state` (8),
  `joint_state` (7), `action` (7), `discount`, `reward`, `is_first/is_last/is_terminal`, step-level
  `language_instruction`, and `episode_metadata/file_path`.

Image sizes follow the data (the real copies are 256x256, 480x640 or 256x320). Fields the canonical episode
does not carry are written with the neutral value the real converters use for missing data (zeros, empty text).

The input is a canonical episode, a dict of numpy arrays:
    {"images": {camera: (T, H, W, 3) uint8}, "state": (T, P) float, "action": (T, 7) float in the robot's
     native convention, "instruction": str, ...optional extras}
where the extras a layout can store are listed in its `Layout.extras` (e.g. `file_path`, bridge's `depth_0`,
LIBERO's `joint_state`, fractal's RT-1 observation fields); any other key is ignored.
with the camera names of the layout (`image_0` for the WidowX third-person view; `image` / `wrist_image` for
the others) and P = 7 (bridge: xyz, rpy, gripper), 8 (fractal: tool xyz + quaternion, gripper_closed), 8
(libero: EEF pose 6 + 2 gripper fingers). The native actions are: bridge delta xyz, delta rpy, absolute gripper
in [0, 1] with 1 = open; fractal world_vector, rotation_delta, relative gripper (+1 close, -1 open, 0 hold);
libero delta pose and gripper -1 open / +1 close.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from cronus_jax.data import DatasetError, oxe, publish, rlds
from cronus_jax.data.tf_runtime import tfds

F = tfds.features
Episode = Mapping[str, Any]
Example = dict[str, Any]

RT1_OBSERVATION_EXTRAS = {  # name -> per-step shape of the RT-1 fields a simulator may fill in
    "gripper_closedness_commanded": (1,), "height_to_bottom": (1,), "orientation_box": (2, 3),
    "orientation_start": (4,), "robot_orientation_positions_box": (3, 3), "rotation_delta_to_go": (3,),
    "src_rotation": (4,), "vector_to_go": (3,), "workspace_bounds": (3, 3),
}


@dataclasses.dataclass(frozen=True)
class Layout:
    name: str  # the real dataset's name (the default name of a written one)
    version: str
    cameras: tuple[str, ...]  # every image key of the layout, in order
    required_cameras: tuple[str, ...]
    state_dim: int
    extras: tuple[str, ...]  # optional canonical keys this layout can store
    features: Callable[[tuple[int, int, int]], Any]  # image shape -> tfds FeaturesDict
    example: Callable[[Episode, int], Example]  # checked canonical episode, index -> the RLDS example


def _image(shape, doc: str):
    return F.Image(shape=shape, dtype=np.uint8, encoding_format="jpeg", doc=doc)


def _flag(doc: str):
    return F.Scalar(dtype=np.bool_, doc=doc)


def _file_path(episode: Episode, index: int) -> str:
    return str(episode.get("file_path", f"generated/episode_{index:06d}"))


def _zeros_like_camera(episode: Episode, dtype=np.uint8, channels: int = 3) -> np.ndarray:
    first = next(iter(episode["images"].values()))
    return np.zeros(first.shape[1:3] + (channels,), dtype)


# ----------------------------------------------------------------------------------------------------
# bridge_dataset 1.0.0


def bridge_features(image_shape: tuple[int, int, int]):
    h, w, _ = image_shape
    return F.FeaturesDict({
        "steps": F.Dataset({
            "observation": F.FeaturesDict({
                "image_0": _image(image_shape, "Main camera RGB observation (fixed position)."),
                "image_1": _image(image_shape, "Side camera RGB observation (varied position)."),
                "image_2": _image(image_shape, "Side camera RGB observation (varied position)."),
                "image_3": _image(image_shape, "Wrist camera RGB observation."),
                "depth_0": F.Image(shape=(h, w, 1), dtype=np.uint16, encoding_format="png",
                                   doc="Main camera depth observation (fixed position)."),
                "state": F.Tensor(shape=(7,), dtype=np.float32,
                                  doc="Robot end effector state, consists of [3x XYZ, 3x roll-pitch-yaw, 1x gripper]"),
            }),
            "action": F.Tensor(shape=(7,), dtype=np.float32, doc="Robot action, consists of [3x XYZ delta, "
                               "3x roll-pitch-yaw delta, 1x gripper absolute]."),
            "is_first": _flag("True on first step of the episode."),
            "is_last": _flag("True on last step of the episode."),
            "language_instruction": F.Text(doc="Language Instruction."),
        }),
        "episode_metadata": F.FeaturesDict({
            "file_path": F.Text(doc="Path to the original data file."),
            **{f"has_image_{i}": _flag(f"True if image{i} exists in observation, otherwise dummy value.")
               for i in range(4)},
            "has_depth_0": _flag("True if depth0 exists in observation, otherwise dummy value."),
            "has_language": _flag("True if language exists in observation, otherwise empty string."),
        }),
    })


def bridge_example(episode: Episode, index: int) -> Example:
    images, state, action = episode["images"], episode["state"], episode["action"]
    instruction, t_len = episode["instruction"], len(action)
    blank = _zeros_like_camera(episode)
    depth = episode.get("depth_0")
    no_depth = _zeros_like_camera(episode, np.uint16, 1)
    steps = [{
        "observation": {**{cam: images[cam][t] if cam in images else blank for cam in LAYOUTS["bridge"].cameras},
                        "depth_0": depth[t] if depth is not None else no_depth,
                        "state": state[t]},
        "action": action[t],
        "is_first": t == 0,
        "is_last": t == t_len - 1,
        "language_instruction": instruction,
    } for t in range(t_len)]
    metadata = {"file_path": _file_path(episode, index),
                **{f"has_image_{i}": f"image_{i}" in images for i in range(4)},
                "has_depth_0": depth is not None, "has_language": bool(instruction)}
    return {"steps": steps, "episode_metadata": metadata}


# ----------------------------------------------------------------------------------------------------
# fractal20220817_data 0.1.0


def fractal_features(image_shape: tuple[int, int, int]):
    vector = lambda *shape: F.Tensor(shape=shape, dtype=np.float32)  # noqa: E731
    return F.FeaturesDict({
        "aspects": F.FeaturesDict({k: F.Tensor(shape=(), dtype=np.bool_) for k in
                                   ("already_success", "feasible", "has_aspects", "success", "undesirable")}),
        "attributes": F.FeaturesDict({
            **{k: F.Tensor(shape=(), dtype=np.int64) for k in _RT1_ATTRIBUTES},
            **{f"{k}_name": F.Tensor(shape=(), dtype=np.str_) for k in _RT1_ATTRIBUTES},
        }),
        "steps": F.Dataset({
            "action": F.FeaturesDict({
                "base_displacement_vector": vector(2),
                "base_displacement_vertical_rotation": vector(1),
                "gripper_closedness_action": F.Tensor(shape=(1,), dtype=np.float32, doc="continuous gripper position"),
                "rotation_delta": F.Tensor(shape=(3,), dtype=np.float32,
                                           doc="rpy commanded orientation displacement, in base-relative frame"),
                "terminate_episode": F.Tensor(shape=(3,), dtype=np.int32),
                "world_vector": F.Tensor(shape=(3,), dtype=np.float32,
                                         doc="commanded end-effector displacement, in base-relative frame"),
            }),
            "is_first": F.Tensor(shape=(), dtype=np.bool_),
            "is_last": F.Tensor(shape=(), dtype=np.bool_),
            "is_terminal": F.Tensor(shape=(), dtype=np.bool_),
            "observation": F.FeaturesDict({
                "base_pose_tool_reached": F.Tensor(shape=(7,), dtype=np.float32,
                                                   doc="end-effector base-relative position+quaternion pose"),
                "gripper_closed": vector(1),
                "image": F.Image(shape=image_shape, dtype=np.uint8, encoding_format="jpeg"),
                "natural_language_embedding": vector(512),
                "natural_language_instruction": F.Tensor(shape=(), dtype=np.str_),
                **{k: vector(*shape) for k, shape in RT1_OBSERVATION_EXTRAS.items()},
            }),
            "reward": F.Scalar(dtype=np.float32),
        }),
    })


_RT1_ATTRIBUTES = ("collection_mode", "data_type", "env", "location", "objects_family", "task_family")
_RT1_ASPECTS = {"already_success": False, "feasible": True, "has_aspects": False, "success": True,
                "undesirable": False}  # a scripted demonstration: feasible and successful


def fractal_example(episode: Episode, index: int) -> Example:
    image, state, action = episode["images"]["image"], episode["state"], episode["action"]
    t_len = len(action)
    embedding = np.broadcast_to(np.asarray(episode.get("natural_language_embedding", np.zeros(512)), np.float32),
                                (t_len, 512))
    rt1 = {k: np.broadcast_to(np.asarray(episode[k], np.float32), (t_len,) + shape) if k in episode
           else np.zeros((t_len,) + shape, np.float32) for k, shape in RT1_OBSERVATION_EXTRAS.items()}
    steps = [{
        "action": {
            "base_displacement_vector": np.zeros(2, np.float32),
            "base_displacement_vertical_rotation": np.zeros(1, np.float32),
            "gripper_closedness_action": action[t, 6:7],
            "rotation_delta": action[t, 3:6],
            # RT-1's one-hot (terminate, continue, -): continue on every step but the last
            "terminate_episode": np.array([1, 0, 0] if t == t_len - 1 else [0, 1, 0], np.int32),
            "world_vector": action[t, :3],
        },
        "is_first": t == 0,
        "is_last": t == t_len - 1,
        "is_terminal": t == t_len - 1,
        "observation": {
            "base_pose_tool_reached": state[t, :7],
            "gripper_closed": state[t, 7:8],
            "image": image[t],
            "natural_language_embedding": embedding[t],
            "natural_language_instruction": episode["instruction"],
            **{k: v[t] for k, v in rt1.items()},
        },
        "reward": np.float32(t == t_len - 1),
    } for t in range(t_len)]
    attributes = {**{k: 0 for k in _RT1_ATTRIBUTES}, **{f"{k}_name": "" for k in _RT1_ATTRIBUTES},
                  **dict(episode.get("attributes", {}))}
    return {"aspects": {**_RT1_ASPECTS, **dict(episode.get("aspects", {}))}, "attributes": attributes,
            "steps": steps}


# ----------------------------------------------------------------------------------------------------
# LIBERO *_no_noops 1.0.0


def libero_features(image_shape: tuple[int, int, int]):
    return F.FeaturesDict({
        "steps": F.Dataset({
            "observation": F.FeaturesDict({
                "image": _image(image_shape, "Main camera RGB observation."),
                "wrist_image": _image(image_shape, "Wrist camera RGB observation."),
                "state": F.Tensor(shape=(8,), dtype=np.float32, doc="Robot EEF state (6D pose, 2D gripper)."),
                "joint_state": F.Tensor(shape=(7,), dtype=np.float32, doc="Robot joint angles."),
            }),
            "action": F.Tensor(shape=(7,), dtype=np.float32, doc="Robot EEF action."),
            "discount": F.Scalar(dtype=np.float32, doc="Discount if provided, default to 1."),
            "reward": F.Scalar(dtype=np.float32, doc="Reward if provided, 1 on final step for demos."),
            "is_first": _flag("True on first step of the episode."),
            "is_last": _flag("True on last step of the episode."),
            "is_terminal": _flag("True on last step of the episode if it is a terminal step, True for demos."),
            "language_instruction": F.Text(doc="Language Instruction."),
        }),
        "episode_metadata": F.FeaturesDict({"file_path": F.Text(doc="Path to the original data file.")}),
    })


def libero_example(episode: Episode, index: int) -> Example:
    images, state, action, t_len = episode["images"], episode["state"], episode["action"], len(episode["action"])
    blank = _zeros_like_camera(episode)
    joints = episode.get("joint_state")
    steps = [{
        "observation": {
            "image": images["image"][t],
            "wrist_image": images["wrist_image"][t] if "wrist_image" in images else blank,
            "state": state[t],
            "joint_state": joints[t] if joints is not None else np.zeros(7, np.float32),
        },
        "action": action[t],
        "discount": np.float32(1.0),
        "reward": np.float32(t == t_len - 1),
        "is_first": t == 0,
        "is_last": t == t_len - 1,
        "is_terminal": t == t_len - 1,
        "language_instruction": episode["instruction"],
    } for t in range(t_len)]
    return {"steps": steps, "episode_metadata": {"file_path": _file_path(episode, index)}}


LAYOUTS: dict[str, Layout] = {
    "bridge": Layout("bridge_dataset", "1.0.0", ("image_0", "image_1", "image_2", "image_3"), ("image_0",), 7,
                     ("file_path", "depth_0"), bridge_features, bridge_example),
    "fractal": Layout("fractal20220817_data", "0.1.0", ("image",), ("image",), 8,
                      ("natural_language_embedding", "aspects", "attributes", *RT1_OBSERVATION_EXTRAS),
                      fractal_features, fractal_example),
    "libero": Layout("libero_spatial_no_noops", "1.0.0", ("image", "wrist_image"), ("image",), 8,
                     ("file_path", "joint_state"), libero_features, libero_example),
}


# ----------------------------------------------------------------------------------------------------
# The canonical episode, checked


def layout(name: str) -> Layout:
    if name not in LAYOUTS:
        raise DatasetError(f"unknown layout {name!r}; expected one of {sorted(LAYOUTS)}.")
    return LAYOUTS[name]


def check_episode(episode: Episode, layout_name: str, index: int,
                  image_shape: tuple[int, ...] | None = None) -> dict[str, Any]:
    """The canonical episode with arrays as numpy float32 / uint8, or a one-sentence DatasetError."""
    spec = layout(layout_name)
    where = f"episode {index} ({layout_name} layout)"
    if not isinstance(episode, Mapping):
        raise DatasetError(f"{where} is a {type(episode).__name__}; expected a dict with images, state, action "
                           "and instruction.")
    missing = sorted({"images", "state", "action", "instruction"} - set(episode))
    if missing:
        raise DatasetError(f"{where} lacks {missing}; expected images, state, action, instruction and optionally "
                           f"{list(spec.extras)} (other keys, such as a simulator's task or trial id, are ignored).")
    images = episode["images"]
    if not isinstance(images, Mapping) or not set(spec.required_cameras) <= set(images) \
            or not set(images) <= set(spec.cameras):
        got = sorted(images) if isinstance(images, Mapping) else type(images).__name__
        raise DatasetError(f"{where} has images {got}; expected a dict with {list(spec.required_cameras)} and "
                           f"optionally the others of {list(spec.cameras)}.")
    action = np.asarray(episode["action"])
    t_len = len(action) if action.ndim else 0
    if action.ndim != 2 or action.shape[1] != 7 or t_len < 1 or not np.issubdtype(action.dtype, np.floating):
        raise DatasetError(f"{where}: action has shape {action.shape} {action.dtype}; expected (T, 7) float32 "
                           "with T >= 1 steps.")
    state = np.asarray(episode["state"])
    if state.shape != (t_len, spec.state_dim) or not np.issubdtype(state.dtype, np.floating):
        raise DatasetError(f"{where}: state has shape {state.shape} {state.dtype}; expected ({t_len}, "
                           f"{spec.state_dim}) float32 (one row per action).")
    shape = tuple(image_shape) if image_shape is not None else None
    checked_images = {}
    for cam, frames in images.items():
        frames = np.asarray(frames)
        ok = frames.dtype == np.uint8 and frames.ndim == 4 and frames.shape[0] == t_len and frames.shape[3] == 3
        if not ok or (shape is not None and frames.shape[1:] != shape):
            want = f"({t_len}, {shape[0]}, {shape[1]}, 3)" if shape else f"({t_len}, H, W, 3)"
            raise DatasetError(f"{where}: images[{cam!r}] has shape {frames.shape} {frames.dtype}; expected {want} "
                               "uint8, one frame per action, the same size in every camera and episode.")
        shape = frames.shape[1:]
        checked_images[cam] = frames
    if not isinstance(episode["instruction"], str):
        raise DatasetError(f"{where}: instruction is a {type(episode['instruction']).__name__}; expected a str.")
    checked = dict(episode)
    checked.update(images=checked_images, state=state.astype(np.float32), action=action.astype(np.float32))
    for key in ("depth_0", "joint_state"):
        if key in checked and key in spec.extras:
            checked[key] = _checked_extra(checked[key], key, where, t_len, shape)
    return checked


def _checked_extra(value: Any, key: str, where: str, t_len: int, image_shape: tuple[int, ...]) -> np.ndarray:
    x = np.asarray(value)
    if key == "depth_0":
        want, dtype = (t_len,) + tuple(image_shape[:2]) + (1,), np.uint16
    else:
        want, dtype = (t_len, 7), np.float32
    if x.shape != want:
        raise DatasetError(f"{where}: {key} has shape {x.shape}; expected {want} {np.dtype(dtype).name}.")
    return x.astype(dtype)


# ----------------------------------------------------------------------------------------------------
# Writing


class _EpisodeBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """A builder for one write: its name, version and features are given, its one split `train` is the episodes.
    (tfds orders them by a hash of their keys, as in every real dataset, so reading order is fixed but is not
    the writing order; marking the dataset ordered instead would forbid parallel reads.)"""

    def __init__(self, *, name: str, version: str, features: Any, examples: Iterable[tuple[str, Example]],
                 data_dir: str):
        self.name = name
        self.VERSION = tfds.core.Version(version)  # noqa: N803 - tfds's attribute name
        self._features, self._examples = features, examples
        super().__init__(data_dir=data_dir)

    # tfds looks for a checksums file beside the builder's source code, which needs the optional
    # `importlib_resources` package; this builder downloads nothing, so it has no source code to look beside.
    @tfds.core.utils.classproperty
    @classmethod
    def code_path(cls):
        return None

    # tfds prints "downloading and preparing ... to <dir>" to stdout; here <dir> is the temporary staging
    # directory, which would mislead, and stdout belongs to the caller (generate prints its summary there).
    def _log_download_bytes(self) -> None:
        pass

    def _log_download_done(self) -> None:
        pass

    def _info(self):
        return tfds.core.DatasetInfo(builder=self, features=self._features,
                                     description=f"Episodes written by cronus_jax in the {self.name} layout.")

    def _split_generators(self, dl_manager):
        del dl_manager
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        yield from self._examples


def dataset_dir(out_dir: str | Path, name: str, version: str) -> Path:
    """Where a dataset lives: `<out_dir>/<name>/<version>/`, the layout tfds and Octo/OpenVLA expect."""
    return Path(out_dir).absolute() / name / version


def check_output_free(out_dir: str | Path, layout_name: str, name: str | None = None, force: bool = False) -> Path:
    """The dataset directory a write would fill; refuses (FileExistsError) a non-empty one without `force`."""
    spec = layout(layout_name)
    target = dataset_dir(out_dir, name or spec.name, spec.version)
    if target.exists() and (not target.is_dir() or any(target.iterdir())) and not force:
        raise FileExistsError(f"{target} already holds a dataset; choose another output directory or pass "
                              "force=True (--force) to replace it.")
    return target


def write_dataset(episodes: Iterable[Episode], layout_name: str, out_dir: str | Path, *, name: str | None = None,
                  force: bool = False) -> Path:
    """Write canonical episodes into `<out_dir>/<name>/<version>/` in `layout_name`'s exact feature layout, with
    `dataset_statistics.json` (BOUNDS_Q99 statistics of the standardised actions) beside it; returns the path.

    Everything is written into a temporary sibling directory that is renamed into place at the end, so an
    interrupted write leaves no half dataset. An existing non-empty dataset is replaced only with `force`."""
    spec = layout(layout_name)
    name = name or spec.name
    target = check_output_free(out_dir, layout_name, name, force)
    stream = iter(episodes)
    first = next(stream, None)
    if first is None:
        raise DatasetError(f"no episodes to write to {target}; expected at least one.")
    first = check_episode(first, layout_name, 0)
    image_shape = next(iter(first["images"].values())).shape[1:]

    def examples():
        for index, episode in enumerate(itertools.chain([first], stream)):
            checked = first if index == 0 else check_episode(episode, layout_name, index, image_shape)
            yield f"{index:08d}", spec.example(checked, index)

    return write_examples(examples(), spec.features(image_shape), out_dir, name, spec.version,
                          lambda path: write_statistics(path, oxe.BY_LAYOUT[layout_name]))


def write_examples(examples: Iterable[tuple[str, Example]], features: Any, out_dir: str | Path, name: str,
                   version: str, finish: Callable[[Path], Any] | None = None) -> Path:
    """The writing itself, for any features: (key, example) pairs -> `<out_dir>/<name>/<version>/`, built in a
    temporary sibling directory, `finish(path)` run on it there, then renamed into place (replacing what was
    there: callers check `check_output_free` first)."""
    target = dataset_dir(out_dir, name, version)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{name}-{version}.", dir=target.parent))
    try:
        builder = _EpisodeBuilder(name=name, version=version, features=features, examples=examples,
                                  data_dir=str(staging))
        builder.download_and_prepare(download_config=tfds.download.DownloadConfig())
        publish(staging / name / version, target, staging, finish)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def write_statistics(path: Path, standardization: oxe.Standardization) -> dict[str, Any]:
    """`dataset_statistics.json` of the dataset at `path`, computed by the reader's own code (so the pipeline's
    cache key matches and it reuses the file instead of reading the dataset again)."""
    builder = rlds.open_dataset(path, standardization)
    stats = rlds.compute_statistics(builder, standardization)
    (path / rlds.STATISTICS_FILE).write_text(json.dumps(stats, indent=1))
    return stats
