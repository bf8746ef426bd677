"""Reading RLDS datasets from local disk with `tfds.builder_from_directory`, with a schema check up front.

A dataset is `<dir>/<name>/<version>/` (dataset_info.json, features.json, tfrecord shards). Before anything is
read, the fields the dataset's standardisation needs are checked against the layout they must have; a missing
directory, a missing key, or a wrong shape or dtype is one `DatasetError` sentence naming the path or key and
the expected form.

Trajectories are read with the step images left as encoded bytes (tfds.decode.SkipDecoding): windowing copies
M frames per sample, and only the frames that reach the model are decoded, in the frame stage.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from cronus_jax.data import DatasetError, oxe, stats
from cronus_jax.data.tf_runtime import tf, tfds

STATISTICS_FILE = "dataset_statistics.json"


@dataclasses.dataclass(frozen=True)
class Field:
    """The form one step field must have: an encoded image (H, W, 3) uint8, a text, or a fixed-shape tensor."""

    kind: str  # "image" | "text" | "tensor"
    shape: tuple[int | None, ...] = ()
    dtype: str = "float32"

    def describe(self) -> str:
        """This form in words, its own shape and dtype included: what was expected, or what a dataset holds."""
        if self.kind == "image":
            return f"an encoded image feature of shape {_image_shape_text(self.shape)} {self.dtype}"
        if self.kind == "text":
            return "a text (string) feature"
        return f"a tensor of shape {self.shape} {self.dtype}"


def _image_shape_text(shape: tuple[int | None, ...]) -> str:
    """(None, None, 3) -> '(H, W, 3)': an unfixed height or width by its name, as the expected form writes it."""
    names = ("H", "W")
    parts = [names[i] if d is None and i < 2 else str(d) for i, d in enumerate(shape)]
    return f"({', '.join(parts)})"


IMAGE, TEXT, FLAG = Field("image", (None, None, 3), "uint8"), Field("text", (), "string"), Field("tensor", (), "bool")


def vector(n: int) -> Field:
    return Field("tensor", (n,), "float32")


# Per layout: what the standardisation reads (paths under `steps`); cameras are added as they are requested.
REQUIRED: dict[str, dict[str, Field]] = {
    "bridge": {"observation/state": vector(7), "action": vector(7), "language_instruction": TEXT,
               "is_first": FLAG, "is_last": FLAG},
    "fractal": {"action/world_vector": vector(3), "action/rotation_delta": vector(3),
                "action/gripper_closedness_action": vector(1), "observation/base_pose_tool_reached": vector(7),
                "observation/gripper_closed": vector(1), "observation/natural_language_instruction": TEXT,
                "is_first": FLAG, "is_last": FLAG},
    "libero": {"observation/state": vector(8), "action": vector(7), "language_instruction": TEXT,
               "is_first": FLAG, "is_last": FLAG},
}


# ----------------------------------------------------------------------------------------------------
# Finding and opening


def resolve_dataset_dir(root: str | Path, name: str) -> Path:
    """`<root>/<name>/<version>/` for the only (or the highest) version present; `root` may also be the version
    directory itself."""
    root = Path(root).expanduser()
    if (root / "dataset_info.json").is_file():
        return root
    base = root / name
    if not base.is_dir():
        raise DatasetError(f"dataset directory {base} does not exist; expected a TFDS dataset at "
                           f"{base}/<version>/ (dataset_info.json, features.json and tfrecord files).")
    versions = [p for p in base.iterdir() if p.is_dir() and (p / "dataset_info.json").is_file()]
    if not versions:
        raise DatasetError(f"{base} holds no prepared version; expected a subdirectory such as {base}/1.0.0/ with "
                           "dataset_info.json and features.json.")
    return max(versions, key=lambda p: tuple(int(x) if x.isdigit() else -1 for x in p.name.split(".")))


def open_dataset(path: str | Path, standardization: oxe.Standardization,
                 cameras: Sequence[str] = ("primary",)) -> Any:
    """The tfds builder of the prepared dataset at `path`, its schema checked for `standardization`."""
    builder = open_builder(path)
    check_schema(builder, standardization, cameras, str(path))
    return builder


def open_builder(path: str | Path) -> Any:
    """The tfds builder of the prepared dataset directory at `path`, or one DatasetError saying what is not there."""
    path = Path(path)
    if not (path / "dataset_info.json").is_file() or not (path / "features.json").is_file():
        raise DatasetError(f"{path} is not a prepared TFDS dataset directory; expected dataset_info.json and "
                           "features.json there (the <name>/<version>/ directory tfds writes).")
    try:
        builder = tfds.builder_from_directory(str(path))
    except Exception as e:  # tfds raises many types for unreadable metadata; one sentence is what a user needs
        raise DatasetError(f"{path} could not be opened as a TFDS dataset ({type(e).__name__}: "
                           f"{str(e).splitlines()[0] if str(e) else ''}); expected the directory tfds writes.") from e
    return builder


def required_fields(standardization: oxe.Standardization, cameras: Sequence[str]) -> dict[str, Field]:
    fields = dict(REQUIRED[standardization.layout])
    for camera in cameras:
        key = standardization.cameras.get(camera)
        if key is None:
            raise DatasetError(f"camera {camera!r} is not part of the {standardization.name} layout; expected one "
                               f"of {[c for c, k in standardization.cameras.items() if k]}.")
        fields[f"observation/{key}"] = IMAGE
    return fields


def check_schema(builder: Any, standardization: oxe.Standardization, cameras: Sequence[str], where: str) -> None:
    """Raise one DatasetError for the first required field that is missing or has the wrong form."""
    features = builder.info.features
    if "steps" not in features or not isinstance(features["steps"], tfds.features.Dataset):
        raise DatasetError(f"dataset {where} has no 'steps' sequence; expected an RLDS dataset (episodes with a "
                           "'steps' Dataset feature).")
    steps = features["steps"].feature
    layout = f"the {standardization.name} layout"
    for path, want in required_fields(standardization, cameras).items():
        feature = _lookup(steps, path)
        if feature is None:
            raise DatasetError(f"dataset {where} has no steps/{path}; expected {want.describe()} ({layout}).")
        got = _form(feature)
        if not _matches(got, want):
            raise DatasetError(f"dataset {where}: steps/{path} is {got.describe()}; expected {want.describe()} "
                               f"({layout}).")


def _lookup(features: Any, path: str) -> Any:
    node = features
    for part in path.split("/"):
        if not isinstance(node, tfds.features.FeaturesDict) or part not in node:
            return None
        node = node[part]
    return node


def _form(feature: Any) -> Field:
    dtype = feature.tf_dtype.name if hasattr(feature, "tf_dtype") else "?"
    shape = tuple(feature.shape) if hasattr(feature, "shape") else ()
    if isinstance(feature, tfds.features.Image):
        return Field("image", shape, dtype)
    if isinstance(feature, tfds.features.Text) or dtype == "string":
        return Field("text", shape, "string")
    if isinstance(feature, tfds.features.Tensor):
        return Field("tensor", shape, dtype)
    return Field(type(feature).__name__, shape, dtype)


def _matches(got: Field, want: Field) -> bool:
    if got.kind != want.kind or got.dtype != want.dtype or len(got.shape) != len(want.shape):
        return False
    return all(w is None or g == w for g, w in zip(got.shape, want.shape))


# ----------------------------------------------------------------------------------------------------
# Reading trajectories


def process_split(split: str, process_index: int, process_count: int) -> Any:
    """This process's part of `split`: the episodes are divided evenly and disjointly between processes."""
    if not 0 <= process_index < process_count:
        raise DatasetError(f"process_index={process_index} is outside 0..{process_count - 1}.")
    return split if process_count == 1 else tfds.even_splits(split, process_count)[process_index]


def is_labelled(instruction: Any) -> Any:
    """A trajectory's instruction is its first step's; an empty one (or no steps at all) is unlabelled."""
    return tf.reduce_any(tf.strings.length(instruction[:1]) > 0)


def _get(tree: Any, path: str) -> Any:
    for part in path.split("/"):
        tree = tree[part]
    return tree


def select(episode: dict, standardization: oxe.Standardization, cameras: Sequence[str]) -> dict:
    """One raw episode (steps as whole-trajectory tensors) -> what the pipeline uses from it."""
    steps = episode["steps"]
    return {"fields": {path: _get(steps, path) for path in standardization.fields},
            "images": {cam: steps["observation"][standardization.cameras[cam]] for cam in cameras},
            "instruction": _get(steps, standardization.instruction)}


def read_trajectories(builder: Any, standardization: oxe.Standardization, *, split: Any = "train",
                      cameras: Sequence[str] = ("primary",), shuffle_files: bool = False, seed: int = 0,
                      options: Any = None, parallel_reads: int | None = None) -> Any:
    """tf.data of trajectories {"fields": {path: (T, ...)}, "images": {camera: (T,) encoded bytes},
    "instruction": (T,) string}; file order shuffled with `seed` when asked (deterministic)."""
    parallel = {} if parallel_reads is None else {"interleave_cycle_length": parallel_reads,
                                                  "num_parallel_calls_for_interleave_files": parallel_reads}
    read_config = tfds.ReadConfig(options=options, try_autocache=False, shuffle_seed=seed, **parallel)
    try:
        episodes = builder.as_dataset(split=split, shuffle_files=shuffle_files, read_config=read_config,
                                      decoders={"steps": tfds.decode.SkipDecoding()})
    except (ValueError, KeyError, AssertionError) as e:
        raise DatasetError(f"split {split!r} of {builder.info.name} cannot be read ({e}); expected one of "
                           f"{sorted(builder.info.splits)}, possibly sliced (e.g. 'train[:90%]').") from e
    return episodes.map(lambda ep: select(ep, standardization, cameras), num_parallel_calls=parallel_reads)


# ----------------------------------------------------------------------------------------------------
# Statistics


def dataset_identity(builder: Any) -> dict[str, Any]:
    """What identifies the data on disk: name, version and every split's episode count, bytes and shards."""
    info = builder.info
    return {"name": info.name, "version": str(info.version),
            "splits": {k: [int(s.num_examples), int(s.num_bytes), [int(n) for n in s.shard_lengths]]
                       for k, s in sorted(info.splits.items())}}


def statistics_key(builder: Any, standardization: oxe.Standardization, split: str = "train",
                   skip_unlabeled: bool = True) -> str:
    return stats.cache_key(dataset_identity(builder), standardization.fingerprint(),
                           {"split": split, "skip_unlabeled": skip_unlabeled})


def standardized_numeric(builder: Any, standardization: oxe.Standardization, split: str = "train",
                         skip_unlabeled: bool = True) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(action, proprio) of every kept trajectory, standardised, in file order (images are not decoded)."""
    def numeric_only(traj):
        return {"fields": traj["fields"], "labelled": is_labelled(traj["instruction"])}

    ds = read_trajectories(builder, standardization, split=split, cameras=()).map(numeric_only)
    for traj in ds.as_numpy_iterator():
        if skip_unlabeled and not traj["labelled"]:
            continue
        action, proprio = standardization.transform(traj["fields"])
        if len(action):
            yield action, proprio


def compute_statistics(builder: Any, standardization: oxe.Standardization, split: str = "train",
                       skip_unlabeled: bool = True) -> dict[str, Any]:
    """The statistics dict of stats.dataset_statistics, plus the cache key it belongs to."""
    pairs = list(standardized_numeric(builder, standardization, split, skip_unlabeled))
    if not pairs:
        raise DatasetError(f"dataset {builder.info.name} split {split!r} has no labelled trajectory with at least "
                           "one transition; expected some (unlabelled ones are skipped unless "
                           "skip_unlabeled is off).")
    actions, proprios = zip(*pairs)
    out = stats.dataset_statistics(actions, proprios, standardization.normalization_mask)
    out["cache_key"] = statistics_key(builder, standardization, split, skip_unlabeled)
    return out


def load_statistics(builder: Any, path: str | Path, standardization: oxe.Standardization, cache_dir: str | Path,
                    split: str = "train", skip_unlabeled: bool = True) -> dict[str, Any]:
    """The dataset's statistics, computed once: `dataset_statistics.json` beside the dataset when it was made for
    these exact data and transforms (the writer's), else the hash-keyed cache in `cache_dir`, else computed."""
    key = statistics_key(builder, standardization, split, skip_unlabeled)
    beside = Path(path) / STATISTICS_FILE
    if beside.is_file():
        found = json.loads(beside.read_text())
        if found.get("cache_key") == key:
            return found
    return stats.cached_statistics(cache_dir, key,
                                   lambda: compute_statistics(builder, standardization, split, skip_unlabeled))
