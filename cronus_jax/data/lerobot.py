"""Reading LeRobot datasets (https://github.com/huggingface/lerobot) from local disk, as trajectories in the form the
RLDS reader gives (cronus_jax/data/rlds.py), so they go through the same standardisation, statistics, windows,
mixtures and augmentation (cronus_jax/data/pipeline.py).

The format, codebase versions v2.0/v2.1 and v3.0:
- `meta/info.json`: `codebase_version`, `fps`, `features` ({key: {dtype, shape, ...}}; dtype `video` and `image`
  are cameras), `splits` (`{"train": "0:N"}`, episode ranges), `chunks_size`, and the `data_path` /
  `video_path` templates.
- episodes: v2.x `meta/episodes.jsonl` ({episode_index, tasks, length}), one Parquet file and one MP4 file per
  camera per episode; v3.0 `meta/episodes/chunk-*/file-*.parquet`, whose rows name the data file (`data/chunk_index`,
  `data/file_index`) and, per camera, the video file and the episode's span in it (`videos/<key>/from_timestamp`,
  `to_timestamp`); one file aggregates many episodes.
- tasks (the instructions): v2.x `meta/tasks.jsonl` ({task_index, task}); v3.0 `meta/tasks.parquet` (the task
  strings are its pandas index).
- per-frame Parquet columns: every non-video feature, with `timestamp` (seconds from the episode's start),
  `frame_index`, `episode_index`, `index` and `task_index`; a vector feature is a (fixed-size) list column.

Frames are decoded from the video at the recorded timestamps (v3.0: plus the episode's `from_timestamp`), each
matched to the frame whose presentation time is within LeRobot's own tolerance, 1e-4 s. Libraries: pyarrow reads
Parquet column by column and one episode's row groups at a time (LeRobot writes a row group per episode), so
reading does not load a whole aggregated file; PyAV (FFmpeg) decodes both codecs LeRobot records, AV1 (its default,
through libdav1d) and H.264, with seeking to the keyframe before an episode, and needs no torch (torchcodec,
LeRobot's own decoder, is tied to torch's version). A decoded frame is encoded as JPEG (quality 95) at once: the
pipeline's shuffle buffer then holds compact frames as it does for RLDS, whose frames are JPEG too, and the
reader holds one episode's encoded frames at a time.

Keys: a declared dataset (cronus_jax/data/declared.py) names its columns itself. The registry's layouts (bridge,
fractal, LIBERO: what `python -m cronus_jax.data.generate --format lerobot` writes) are stored as LeRobot datasets
with one `observation.state` and one `action` vector and the cameras as `observation.images.<camera>`;
`LAYOUT_COLUMNS` says which part of which column each of their fields is.

Bad data is one DatasetError sentence naming the file and what was expected: a missing info.json, data file or
video, an unknown codebase version, a feature of the wrong shape or dtype, timestamps outside the video.
Nothing is written, except the statistics cache (cronus_jax/data/stats.py).
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from cronus_jax.data import DatasetError, oxe, stats

CODEBASE_VERSIONS = ("v2.0", "v2.1", "v3.0")  # v2.0 has v2.1's layout (only its statistics files differ)
INFO_FILE = "meta/info.json"
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobotDataset's tolerance_s: the data it accepts, this accepts
FRAME_JPEG_QUALITY = 95
STATISTICS_FILE = "dataset_statistics.json"  # beside the data, as for RLDS (rlds.STATISTICS_FILE)
PREFIX = "lerobot:"  # a mixture entry `lerobot:<dir>` names a LeRobot dataset
CAMERA_PREFIX = "observation.images."
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
VECTOR_DTYPES = ("float32", "float64")

# The LeRobot form of the registry's layouts: each field path of the layout's standardisation -> (column, start,
# stop). The columns hold the canonical episode's `state` and native `action` (cronus_jax/data/writer.py).
LAYOUT_COLUMNS: dict[str, dict[str, tuple[str, int, int]]] = {
    "bridge": {"observation/state": ("observation.state", 0, 7), "action": ("action", 0, 7)},
    "fractal": {"action/world_vector": ("action", 0, 3), "action/rotation_delta": ("action", 3, 6),
                "action/gripper_closedness_action": ("action", 6, 7),
                "observation/base_pose_tool_reached": ("observation.state", 0, 7),
                "observation/gripper_closed": ("observation.state", 7, 8)},
    "libero": {"observation/state": ("observation.state", 0, 8), "action": ("action", 0, 7)},
}
LAYOUT_WIDTHS = {"bridge": {"observation.state": 7, "action": 7}, "fractal": {"observation.state": 8, "action": 7},
                 "libero": {"observation.state": 8, "action": 7}}


# ----------------------------------------------------------------------------------------------------
# What a standardisation reads, in LeRobot's keys


def column_map(std: oxe.Standardization) -> dict[str, tuple[str, int | None, int | None]]:
    """Field path -> (column, start, stop) for a registry layout; a declared field is its whole column."""
    if std.layout in LAYOUT_COLUMNS:
        return dict(LAYOUT_COLUMNS[std.layout])
    return {path: (path, None, None) for path in std.fields}


def column_widths(std: oxe.Standardization) -> dict[str, tuple[int, bool]]:
    """Column -> (width, exact): a registry layout fixes each width, a declaration sets the least one."""
    if std.layout in LAYOUT_WIDTHS:
        return {column: (width, True) for column, width in LAYOUT_WIDTHS[std.layout].items()}
    return {path: (int(std.widths.get(path, 1)), False) for path in std.fields}


def camera_key(std: oxe.Standardization, camera: str) -> str:
    """The LeRobot feature of a canonical camera: a declared key as given, a layout's camera under
    observation.images."""
    key = std.cameras.get(camera)
    if key is None:
        raise DatasetError(f"camera {camera!r} is not part of the {std.name} standardisation; expected one of "
                           f"{[c for c, k in std.cameras.items() if k]}.")
    return key if key.startswith("observation.") else CAMERA_PREFIX + key


def is_entry(name: str) -> bool:
    return name.startswith(PREFIX)


def entry_path(name: str, data_dir: str | Path) -> Path:
    """`lerobot:<dir>` -> the dataset's directory: absolute as given, else under `data_dir`."""
    path = Path(name[len(PREFIX):]).expanduser()
    return path if path.is_absolute() else Path(data_dir).expanduser() / path


# ----------------------------------------------------------------------------------------------------
# The dataset's metadata


@dataclasses.dataclass(frozen=True)
class Video:
    """One camera's stream of one episode: the file, and where the episode starts in it (v3.0 files hold many)."""

    path: Path
    start: float = 0.0  # v3.0's from_timestamp
    end: float | None = None  # v3.0's to_timestamp


@dataclasses.dataclass(frozen=True)
class Episode:
    index: int
    length: int
    data: Path
    videos: Mapping[str, Video]  # video feature key -> its stream


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A LeRobot dataset opened and checked for one standardisation and set of cameras."""

    root: Path
    version: str
    fps: float
    features: Mapping[str, Mapping[str, Any]]
    splits: Mapping[str, str]
    tasks: Mapping[int, str]
    episodes: tuple[Episode, ...]
    standardization: oxe.Standardization
    cameras: tuple[str, ...]

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def aggregated(self) -> bool:
        """v3.0: one data file and one video per camera hold many episodes."""
        return self.version == "v3.0"


def _json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path} could not be read as JSON ({type(e).__name__}); expected {what}.") from None


def read_info(root: Path) -> dict[str, Any]:
    """meta/info.json, checked: a known codebase version, fps and features."""
    path = root / INFO_FILE
    if not path.is_file():
        raise DatasetError(f"{path} does not exist; expected a LeRobot dataset in {root} (meta/info.json with "
                           "codebase_version, fps and features).")
    info = _json(path, "LeRobot's info.json")
    version = info.get("codebase_version") if isinstance(info, dict) else None
    if version not in CODEBASE_VERSIONS:
        raise DatasetError(f"{path} has codebase_version {version!r}; expected one of {list(CODEBASE_VERSIONS)}.")
    for key, kind in (("fps", (int, float)), ("features", dict), ("data_path", str)):
        if not isinstance(info.get(key), kind) or isinstance(info.get(key), bool):
            raise DatasetError(f"{path} has {key}={info.get(key)!r}; expected the {key} of a LeRobot "
                               f"{version} dataset.")
    if info["fps"] <= 0:
        raise DatasetError(f"{path} has fps={info['fps']}; expected a positive frame rate.")
    return info


def _feature_text(feature: Mapping[str, Any]) -> str:
    return f"dtype {feature.get('dtype')!r} shape {list(feature.get('shape', []))}"


def check_features(info: Mapping[str, Any], std: oxe.Standardization, cameras: Sequence[str], where: Path) -> None:
    """Every column the standardisation reads, every requested camera and the default columns are in
    `features` with the dtype and shape expected; else one sentence naming the feature."""
    features = info["features"]
    for key in ("timestamp", "frame_index", "episode_index", "task_index"):
        if key not in features:
            raise DatasetError(f"{where} has no feature {key!r}; expected LeRobot's default features "
                               f"{list(DEFAULT_FEATURES)}.")
    for column, (width, exact) in column_widths(std).items():
        feature = features.get(column)
        wanted = f"a {'/'.join(VECTOR_DTYPES)} vector of {'' if exact else 'at least '}{width} values " \
                 f"({std.name})"
        if feature is None:
            raise DatasetError(f"{where} has no feature {column!r}; expected {wanted}.")
        shape = list(feature.get("shape", []))
        ok = (feature.get("dtype") in VECTOR_DTYPES and len(shape) == 1
              and (shape[0] == width if exact else shape[0] >= width))
        if not ok:
            raise DatasetError(f"{where}: feature {column!r} has {_feature_text(feature)}; expected {wanted}.")
    for camera in cameras:
        key = camera_key(std, camera)
        feature = features.get(key)
        if feature is None:
            found = sorted(k for k, f in features.items() if f.get("dtype") in ("video", "image"))
            raise DatasetError(f"{where} has no feature {key!r} (camera {camera!r} of {std.name}); expected a video "
                               f"or image feature; the dataset's cameras are {found}.")
        shape = list(feature.get("shape", []))
        if feature.get("dtype") not in ("video", "image") or len(shape) != 3 or 3 not in (shape[0], shape[2]):
            raise DatasetError(f"{where}: feature {key!r} has {_feature_text(feature)}; expected a video or image "
                               "feature of shape [height, width, 3].")
    if std.instruction != "task" and std.layout == oxe.DECLARED_LAYOUT:
        raise DatasetError(f"the declaration of {std.name} gives instruction {std.instruction!r}; expected 'task' "
                           "for a LeRobot dataset (its instructions are its tasks, meta/tasks).")


def frame_size(feature: Mapping[str, Any]) -> tuple[int, int]:
    """(height, width) of a camera feature, whose shape is [h, w, 3] (or [3, h, w] in some older datasets)."""
    shape = list(feature["shape"])
    return (shape[0], shape[1]) if shape[2] == 3 else (shape[1], shape[2])


def read_tasks(root: Path, version: str) -> dict[int, str]:
    """task_index -> task text."""
    if version == "v3.0":
        import pyarrow.parquet as pq

        path = root / "meta" / "tasks.parquet"
        if not path.is_file():
            raise DatasetError(f"{path} does not exist; expected the tasks of a LeRobot v3.0 dataset.")
        table = pq.read_table(path)
        texts = [n for n in table.column_names if n != "task_index" and _is_text(table.schema.field(n).type)]
        if "task_index" not in table.column_names or not texts:
            raise DatasetError(f"{path} has columns {table.column_names}; expected task_index and the task text "
                               "(a 'task' column or the pandas index).")
        text = "task" if "task" in texts else texts[0]
        return dict(zip((int(i) for i in table.column("task_index").to_pylist()), table.column(text).to_pylist()))
    path = root / "meta" / "tasks.jsonl"
    rows = _jsonl(path, "the tasks of a LeRobot v2 dataset ({task_index, task} per line)")
    try:
        return {int(row["task_index"]): str(row["task"]) for row in rows}
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"{path} has a line without task_index and task; expected {{task_index, task}} "
                           "per line.") from None


def _is_text(arrow_type: Any) -> bool:
    import pyarrow as pa

    return pa.types.is_string(arrow_type) or pa.types.is_large_string(arrow_type)


def _jsonl(path: Path, what: str) -> list[dict]:
    if not path.is_file():
        raise DatasetError(f"{path} does not exist; expected {what}.")
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except ValueError:
        raise DatasetError(f"{path} has a line that is not JSON; expected {what}.") from None


def _formatted(template: str, where: Path, key: str, **values: Any) -> str:
    try:
        return template.format(**values)
    except (KeyError, IndexError, ValueError):
        raise DatasetError(f"{where}: {key} {template!r} does not fill in from {sorted(values)}; expected "
                           f"LeRobot's {key} template.") from None


def read_episodes(root: Path, info: Mapping[str, Any], video_keys: Sequence[str]) -> tuple[Episode, ...]:
    """Every episode with its data file and the streams of `video_keys`, by episode index."""
    where = root / INFO_FILE
    if video_keys and not isinstance(info.get("video_path"), str):
        raise DatasetError(f"{where} has video_path={info.get('video_path')!r}; expected the video path template "
                           f"of the video features {list(video_keys)}.")
    if info["codebase_version"] == "v3.0":
        return _episodes_v3(root, info, video_keys)
    chunks = int(info.get("chunks_size") or 1000)
    episodes = []
    for row in _jsonl(root / "meta" / "episodes.jsonl", "one {episode_index, tasks, length} line per episode"):
        index, length = int(row["episode_index"]), int(row["length"])
        chunk = index // chunks
        data = root / _formatted(info["data_path"], where, "data_path", episode_chunk=chunk, episode_index=index)
        videos = {key: Video(root / _formatted(info["video_path"], where, "video_path", episode_chunk=chunk,
                                               video_key=key, episode_index=index)) for key in video_keys}
        episodes.append(Episode(index, length, data, videos))
    return tuple(sorted(episodes, key=lambda e: e.index))


def _episodes_v3(root: Path, info: Mapping[str, Any], video_keys: Sequence[str]) -> tuple[Episode, ...]:
    import pyarrow.parquet as pq

    where = root / INFO_FILE
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise DatasetError(f"{root / 'meta' / 'episodes'} holds no chunk-*/file-*.parquet; expected the episodes "
                           "of a LeRobot v3.0 dataset.")
    needed = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    for key in video_keys:
        needed += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
    episodes = []
    for path in files:
        schema = pq.read_schema(path)
        missing = [c for c in needed if c not in schema.names]
        if missing:
            raise DatasetError(f"{path} has no column {missing[0]!r}; expected the episode columns {needed}.")
        rows = pq.read_table(path, columns=needed).to_pylist()
        for row in rows:
            data = root / _formatted(info["data_path"], where, "data_path", chunk_index=row["data/chunk_index"],
                                     file_index=row["data/file_index"])
            videos = {}
            for key in video_keys:
                file = root / _formatted(info["video_path"], where, "video_path", video_key=key,
                                         chunk_index=row[f"videos/{key}/chunk_index"],
                                         file_index=row[f"videos/{key}/file_index"])
                videos[key] = Video(file, float(row[f"videos/{key}/from_timestamp"]),
                                    float(row[f"videos/{key}/to_timestamp"]))
            episodes.append(Episode(int(row["episode_index"]), int(row["length"]), data, videos))
    return tuple(sorted(episodes, key=lambda e: e.index))


def check_files(episodes: Sequence[Episode]) -> None:
    """Every data file and video an episode names exists (each is looked at once)."""
    seen: set[Path] = set()
    for episode in episodes:
        for path, what in [(episode.data, "its frames (Parquet)")] + [
                (v.path, f"its {key} video") for key, v in episode.videos.items()]:
            if path in seen:
                continue
            if not path.is_file():
                raise DatasetError(f"{path} does not exist; expected {what} for episode {episode.index} "
                                   f"(meta/info.json's path templates).")
            seen.add(path)


def video_duration(path: Path) -> float:
    """The end of a video's last frame, in seconds."""
    with _open_video(path) as container:
        stream = container.streams.video[0]
        if stream.duration is not None:
            return float((stream.start_time or 0) * stream.time_base + stream.duration * stream.time_base)
        return float(container.duration or 0) / 1e6


def check_spans(episodes: Sequence[Episode], fps: float) -> None:
    """v3.0: every episode's span lies inside its video file (opened once a file)."""
    ends: dict[Path, tuple[float, int]] = {}
    for episode in episodes:
        for video in episode.videos.values():
            if video.end is not None and video.end > ends.get(video.path, (-1.0, 0))[0]:
                ends[video.path] = (video.end, episode.index)
    for path, (end, index) in ends.items():
        duration = video_duration(path)
        if end > duration + 0.5 / fps:
            raise DatasetError(f"{path} lasts {duration:.3f} s; expected at least {end:.3f} s, the "
                               f"to_timestamp of episode {index} (meta/episodes).")


def open_dataset(root: str | Path, standardization: oxe.Standardization,
                 cameras: Sequence[str] = ("primary",)) -> Dataset:
    """The LeRobot dataset in `root`, checked for `standardization` and `cameras` before anything is read."""
    root = Path(root).expanduser().absolute()
    info = read_info(root)
    check_features(info, standardization, cameras, root / INFO_FILE)
    keys = [camera_key(standardization, c) for c in cameras]
    video_keys = tuple(dict.fromkeys(k for k in keys if info["features"][k]["dtype"] == "video"))
    episodes = read_episodes(root, info, video_keys)
    check_files(episodes)
    if info["codebase_version"] == "v3.0":
        check_spans(episodes, float(info["fps"]))
    splits = info.get("splits") or {"train": f"0:{len(episodes)}"}
    return Dataset(root, info["codebase_version"], float(info["fps"]), info["features"], dict(splits),
                   read_tasks(root, info["codebase_version"]), episodes, standardization, tuple(cameras))


# ----------------------------------------------------------------------------------------------------
# Splits and processes


_SLICE = re.compile(r"^(?P<name>[^\[\]]+)(\[(?P<start>-?\d*%?):(?P<stop>-?\d*%?)\])?$")


def split_episodes(dataset: Dataset, split: str) -> tuple[Episode, ...]:
    """The episodes of `split`: a name of info.json's `splits` ("train": "0:N" is episodes 0..N-1), optionally
    sliced as TFDS slices, by count or percent ("train[:90%]", "train[10:]")."""
    match = _SLICE.match(split.strip())
    ranges = dataset.splits
    if not match or match["name"] not in ranges:
        raise DatasetError(f"split {split!r} of {dataset.root} cannot be read; expected one of {sorted(ranges)}, "
                           "possibly sliced (e.g. 'train[:90%]').")
    try:
        low, high = (int(x) for x in str(ranges[match["name"]]).split(":"))
    except ValueError:
        raise DatasetError(f"{dataset.root / INFO_FILE}: splits.{match['name']} is {ranges[match['name']]!r}; "
                           "expected 'start:stop' episode indices.") from None
    chosen = [e for e in dataset.episodes if low <= e.index < high]
    n = len(chosen)

    def bound(text: str | None, default: int) -> int:
        if not text:
            return default
        value = round(float(text[:-1]) * n / 100) if text.endswith("%") else int(text)
        return max(0, min(n, value + n if value < 0 else value))

    return tuple(chosen[bound(match["start"], 0):bound(match["stop"], n)])


def process_episodes(episodes: Sequence[Episode], process_index: int, process_count: int) -> tuple[Episode, ...]:
    """This process's contiguous part of `episodes`, the parts differing in size by at most one (as TFDS's
    even_splits divides a split)."""
    if not 0 <= process_index < process_count:
        raise DatasetError(f"process_index={process_index} is outside 0..{process_count - 1}.")
    n = len(episodes)
    return tuple(episodes[process_index * n // process_count:(process_index + 1) * n // process_count])


# ----------------------------------------------------------------------------------------------------
# One episode


def _table(dataset: Dataset, episode: Episode, columns: Sequence[str]) -> Any:
    """The episode's rows of `columns` (an aggregated file is filtered on episode_index, row group by row group)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        schema = pq.read_schema(episode.data)
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise DatasetError(f"{episode.data} has no column {missing[0]!r}; expected the features meta/info.json "
                               f"lists ({list(columns)}).")
        wanted = list(dict.fromkeys([*columns, "episode_index"]))
        filters = [("episode_index", "=", episode.index)] if dataset.aggregated else None
        table = pq.read_table(episode.data, columns=wanted, filters=filters)
    except (pa.ArrowException, OSError) as e:
        raise DatasetError(f"{episode.data} could not be read as Parquet ({type(e).__name__}); expected the frames "
                           f"of episode {episode.index}.") from None
    if table.num_rows != episode.length:
        raise DatasetError(f"{episode.data} holds {table.num_rows} frames of episode {episode.index}; expected "
                           f"{episode.length} (its length in meta/episodes).")
    return table


def _vectors(table: Any, column: str, width: int, exact: bool, where: Path) -> np.ndarray:
    """A (fixed-size) list column -> (T, D) float32; a scalar column -> (T, 1)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    values = table.column(column).combine_chunks()
    expected = f"{'' if exact else 'at least '}{width} values a frame (meta/info.json's shape)"
    if values.null_count:
        raise DatasetError(f"{where}: column {column!r} has missing values; expected {expected}.")
    if pa.types.is_list(values.type) or pa.types.is_large_list(values.type) or \
            pa.types.is_fixed_size_list(values.type):
        lengths = np.asarray(pc.list_value_length(values))
        found = set(lengths.tolist())
        if len(found) > 1 or (found and (next(iter(found)) != width if exact else next(iter(found)) < width)):
            raise DatasetError(f"{where}: column {column!r} holds {sorted(found)} values a frame; expected "
                               f"{expected}.")
        size = int(lengths[0]) if len(lengths) else width
        flat = values.flatten().to_numpy(zero_copy_only=False)
        return np.asarray(flat, np.float32).reshape(len(values), size)
    if width > 1:
        raise DatasetError(f"{where}: column {column!r} holds one value a frame; expected {expected}.")
    return np.asarray(values.to_numpy(zero_copy_only=False), np.float32).reshape(-1, 1)


def _instructions(dataset: Dataset, table: Any, episode: Episode) -> np.ndarray:
    indices = np.asarray(table.column("task_index").to_numpy(zero_copy_only=False)).reshape(-1)
    unknown = sorted(set(int(i) for i in indices) - set(dataset.tasks))
    if unknown:
        raise DatasetError(f"{episode.data}: episode {episode.index} has task_index {unknown[0]}, which "
                           "meta/tasks does not list; expected one of its task indices.")
    return np.asarray([dataset.tasks[int(i)].encode("utf-8") for i in indices], object)


def read_numeric(dataset: Dataset, episode: Episode) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """(fields {path: (T, D) float32}, instructions (T,) bytes, timestamps (T,) float64) of one episode, in frame
    order; no frame is decoded."""
    std = dataset.standardization
    columns = column_map(std)
    widths = column_widths(std)
    table = _table(dataset, episode, [*dict.fromkeys(c for c, _, _ in columns.values()), "timestamp",
                                      "frame_index", "task_index"])
    order = np.argsort(np.asarray(table.column("frame_index").to_numpy(zero_copy_only=False)).reshape(-1),
                       kind="stable")
    if not np.array_equal(order, np.arange(len(order))):
        table = table.take(order)
    vectors = {c: _vectors(table, c, *widths[c], episode.data) for c in widths}
    fields = {path: vectors[c][:, start:stop] for path, (c, start, stop) in columns.items()}
    timestamps = np.asarray(table.column("timestamp").to_numpy(zero_copy_only=False), np.float64).reshape(-1)
    return fields, _instructions(dataset, table, episode), timestamps


def encode_jpeg(rgb: np.ndarray) -> bytes:
    import cv2

    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY,
                                                                           FRAME_JPEG_QUALITY])
    if not ok:
        raise DatasetError(f"a frame of shape {rgb.shape} could not be encoded as JPEG; expected (H, W, 3) uint8.")
    return data.tobytes()


def _open_video(path: Path) -> Any:
    import av

    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as e:
        raise DatasetError(f"{path} could not be opened as a video ({type(e).__name__}); expected an MP4 file "
                           "(AV1 or H.264).") from None
    if not container.streams.video:
        container.close()
        raise DatasetError(f"{path} has no video stream; expected an MP4 file (AV1 or H.264).")
    return container


def video_frames(video: Video, timestamps: np.ndarray, size: tuple[int, int], where: str,
                 encode: Callable[[np.ndarray], Any] = encode_jpeg) -> list[Any]:
    """`encode(rgb)` of the frame shown at each timestamp (seconds from the episode's start), decoding from the
    keyframe before the first one on, one frame at a time. A timestamp without a frame within
    TIMESTAMP_TOLERANCE_S, or frames of another size than `size` (height, width), is one DatasetError."""
    import av

    targets = video.start + np.asarray(timestamps, np.float64)
    order = np.argsort(targets, kind="stable")
    out: list[Any] = [None] * len(targets)
    if not len(targets):
        return out
    tolerance, k, previous, last, ended = TIMESTAMP_TOLERANCE_S, 0, None, None, True
    with _open_video(video.path) as container:
        stream = container.streams.video[0]
        height, width = stream.codec_context.height, stream.codec_context.width
        if (height, width) != tuple(size):
            raise DatasetError(f"{video.path} has {height}x{width} frames; expected {size[0]}x{size[1]} (the shape "
                               f"meta/info.json gives {where}).")
        first = float(targets[order[0]])
        if first > tolerance:
            container.seek(max(int((first - tolerance) / stream.time_base), 0), stream=stream, backward=True)
        try:
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                previous, last = last, float(frame.pts * stream.time_base)
                if targets[order[k]] < last - tolerance:
                    ended = False  # the timestamp falls between two frames
                    break
                encoded = None
                while k < len(order) and abs(targets[order[k]] - last) <= tolerance:
                    if encoded is None:
                        encoded = encode(frame.to_ndarray(format="rgb24"))
                    out[order[k]] = encoded
                    k += 1
                if k == len(order):
                    return out
        except av.error.FFmpegError as e:
            raise DatasetError(f"{video.path} could not be decoded ({type(e).__name__}); expected an MP4 file "
                               "(AV1 or H.264).") from None
    missing = float(targets[order[k]])
    if last is None:
        seen = "it has no frame at all"
    elif ended:
        seen = f"its last frame is at {last:.4f} s"
    else:
        seen = f"the frames nearest to it are at {previous if previous is not None else last:.4f} s and {last:.4f} s"
    raise DatasetError(f"{video.path} has no frame within {tolerance} s of {missing:.4f} s, the timestamp of frame "
                       f"{int(order[k])} of {where} ({seen}); expected a frame at every recorded timestamp.")


def camera_frames(dataset: Dataset, episode: Episode, camera: str, timestamps: np.ndarray,
                  encode: Callable[[np.ndarray], Any] = encode_jpeg) -> list[Any]:
    """One camera's frames of one episode: decoded from its video, or an image feature's encoded bytes (PNG, as
    LeRobot stores them) passed through when `encode` is the JPEG encoder."""
    key = camera_key(dataset.standardization, camera)
    feature = dataset.features[key]
    where = f"{key} in episode {episode.index}"
    if feature["dtype"] == "video":
        return video_frames(episode.videos[key], timestamps, frame_size(feature), where, encode)
    table = _table(dataset, episode, [key, "frame_index"])
    order = np.argsort(np.asarray(table.column("frame_index").to_numpy(zero_copy_only=False)).reshape(-1),
                       kind="stable")
    column = table.column(key).combine_chunks()
    data = column.field("bytes").to_pylist() if hasattr(column, "field") else column.to_pylist()
    data = [data[i] for i in order]
    if any(d is None for d in data):
        raise DatasetError(f"{episode.data}: column {key!r} has frames without embedded bytes; expected the image "
                           "bytes in the Parquet file (as LeRobot writes them).")
    if encode is encode_jpeg:
        return data
    import cv2

    return [encode(cv2.cvtColor(cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
            for d in data]


def read_trajectory(dataset: Dataset, episode: Episode,
                    encode: Callable[[np.ndarray], Any] = encode_jpeg) -> dict[str, Any]:
    """One episode as the RLDS reader's trajectory: {"fields": {path: (T, D) float32}, "images": {camera: (T,)
    encoded frames}, "instruction": (T,) bytes}."""
    fields, instructions, timestamps = read_numeric(dataset, episode)
    images = {camera: camera_frames(dataset, episode, camera, timestamps, encode) for camera in dataset.cameras}
    return {"fields": fields, "images": images, "instruction": instructions}


# ----------------------------------------------------------------------------------------------------
# Statistics (as rlds.py computes and caches them)


def dataset_identity(dataset: Dataset) -> dict[str, Any]:
    """What identifies the data on disk: version, fps, features, and every data file with its size."""
    files = sorted({e.data for e in dataset.episodes})
    return {"format": "lerobot", "version": dataset.version, "fps": dataset.fps,
            "features": {k: [f.get("dtype"), list(f.get("shape", []))] for k, f in sorted(dataset.features.items())},
            "episodes": len(dataset.episodes), "frames": int(sum(e.length for e in dataset.episodes)),
            "data": [[str(p.relative_to(dataset.root)), p.stat().st_size] for p in files]}


def statistics_key(dataset: Dataset, split: str = "train", skip_unlabeled: bool = True) -> str:
    return stats.cache_key(dataset_identity(dataset), dataset.standardization.fingerprint(),
                           {"split": split, "skip_unlabeled": skip_unlabeled})


def standardized_numeric(dataset: Dataset, split: str = "train", skip_unlabeled: bool = True
                         ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(action, proprio) of every kept episode of `split`, standardised, in episode order (no frame decoded)."""
    for episode in split_episodes(dataset, split):
        fields, instructions, _ = read_numeric(dataset, episode)
        if skip_unlabeled and not (len(instructions) and instructions[0]):
            continue
        action, proprio = dataset.standardization.transform(fields)
        if len(action):
            yield action, proprio


def compute_statistics(dataset: Dataset, split: str = "train", skip_unlabeled: bool = True) -> dict[str, Any]:
    pairs = list(standardized_numeric(dataset, split, skip_unlabeled))
    if not pairs:
        raise DatasetError(f"LeRobot dataset {dataset.root} split {split!r} has no labelled episode with at least "
                           "one transition; expected some (unlabelled ones are skipped unless skip_unlabeled is off).")
    actions, proprios = zip(*pairs)
    out = stats.dataset_statistics(actions, proprios, dataset.standardization.normalization_mask)
    out["cache_key"] = statistics_key(dataset, split, skip_unlabeled)
    return out


def load_statistics(dataset: Dataset, cache_dir: str | Path, split: str = "train",
                    skip_unlabeled: bool = True) -> dict[str, Any]:
    """The dataset's statistics, computed once: `dataset_statistics.json` in its root when it was made for these
    exact data and transforms (the writer's), else the hash-keyed cache in `cache_dir`, else computed."""
    key = statistics_key(dataset, split, skip_unlabeled)
    beside = dataset.root / STATISTICS_FILE
    if beside.is_file():
        found = json.loads(beside.read_text())
        if found.get("cache_key") == key:
            return found
    return stats.cached_statistics(cache_dir, key, lambda: compute_statistics(dataset, split, skip_unlabeled))
