"""Write episodes as a LeRobot dataset (the format cronus_jax/data/lerobot.py reads), codebase version v3.0 (many
episodes per data file and per video file) or v2.1 (one of each per episode), with the files, columns and
metadata that LeRobot's own writer (`LeRobotDataset.create` / `add_frame` / `save_episode`) produces:

- `meta/info.json` (features with the video info, fps, splits, path templates, totals), `meta/stats.json`
  (min, max, mean, std, count of every numeric feature), and the tasks (v3.0: `meta/tasks.parquet` indexed by the
  task text, as pandas writes it; v2.1: `meta/tasks.jsonl`);
- the episodes (v3.0: `meta/episodes/chunk-000/file-000.parquet` with each episode's files, frame range, video
  spans and statistics; v2.1: `meta/episodes.jsonl` and `meta/episodes_stats.jsonl`);
- the frames as Parquet (one row group per episode; vectors as fixed-size lists, with the Hugging Face `datasets`
  schema metadata) and the cameras as MP4 video, yuv420p with a keyframe every 2 frames and CRF 30 (LeRobot's
  recording settings), H.264 (libx264) or AV1 (SVT-AV1).

The input is a LeRobot episode, {"vectors": {key: (T, D) float}, "frames": {key: (T, H, W, 3) uint8}, "task": str};
`write_layout` takes the canonical episodes of cronus_jax/data/writer.py (a registry layout) and stores them as
`observation.state`, `action` and `observation.images.<camera>` (lerobot.LAYOUT_COLUMNS reads them back), with
`dataset_statistics.json` beside, as the RLDS writer does. Everything is written into a temporary sibling
directory renamed into place at the end, and an existing dataset is replaced only with `force`.
"""

from __future__ import annotations

import dataclasses
import fractions
import itertools
import json
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from cronus_jax.data import DatasetError, lerobot, oxe, publish

VERSIONS = ("v3.0", "v2.1")
CODECS = {"h264": "libx264", "av1": "libsvtav1"}  # info.json's video.codec -> the PyAV encoder
GOP, CRF = 2, 30  # LeRobot's recording defaults (lerobot.datasets.video_utils.encode_video_frames)
CHUNK_SIZE = 1000  # files per chunk directory (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILE_MB, VIDEO_FILE_MB = 100, 200  # v3.0: a new file past these sizes (LeRobot's defaults)
# The registry layouts' control rates (the Open X-Embodiment datasets'), the default fps of their LeRobot form.
LAYOUT_FPS = {"bridge": 5, "fractal": 3, "libero": 20}
V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V2_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"

Episode = Mapping[str, Any]


# ----------------------------------------------------------------------------------------------------
# Features and episodes, checked


@dataclasses.dataclass(frozen=True)
class Schema:
    """The features every episode of one dataset has: vector widths and frame sizes."""

    vectors: Mapping[str, int]
    frames: Mapping[str, tuple[int, int]]  # (height, width)


def check_episode(episode: Episode, index: int, schema: Schema | None) -> tuple[dict, Schema]:
    """A LeRobot episode with float32 vectors and uint8 frames of one length, and the schema it has; it must
    have `schema` when given (every episode of a dataset has the same features)."""
    where = f"episode {index}"
    if not isinstance(episode, Mapping) or not {"vectors", "frames", "task"} <= set(episode):
        raise DatasetError(f"{where} is not a dict with vectors, frames and task; expected a LeRobot episode.")
    vectors = {k: np.asarray(v) for k, v in episode["vectors"].items()}
    frames = {k: np.asarray(v) for k, v in episode["frames"].items()}
    lengths = {len(v) for v in [*vectors.values(), *frames.values()]}
    if len(lengths) != 1 or 0 in lengths:
        raise DatasetError(f"{where} has features of lengths {sorted(lengths)}; expected one length T >= 1.")
    for key, v in vectors.items():
        if v.ndim != 2 or not np.issubdtype(v.dtype, np.floating):
            raise DatasetError(f"{where}: {key} has shape {v.shape} {v.dtype}; expected (T, D) float32.")
    for key, v in frames.items():
        if v.ndim != 4 or v.shape[3] != 3 or v.dtype != np.uint8 or v.shape[1] % 2 or v.shape[2] % 2:
            raise DatasetError(f"{where}: {key} has shape {v.shape} {v.dtype}; expected (T, H, W, 3) uint8 with even "
                               "H and W (yuv420p video).")
    if not isinstance(episode["task"], str):
        raise DatasetError(f"{where}: task is a {type(episode['task']).__name__}; expected a str.")
    found = Schema({k: v.shape[1] for k, v in vectors.items()}, {k: v.shape[1:3] for k, v in frames.items()})
    if schema is not None and found != schema:
        raise DatasetError(f"{where} has features {found}; expected those of episode 0, {schema}.")
    return {"vectors": {k: v.astype(np.float32) for k, v in vectors.items()}, "frames": frames,
            "task": episode["task"]}, found


def info_features(schema: Schema, fps: int, codec: str) -> dict[str, Any]:
    """meta/info.json's features, in LeRobot's order: the data, the cameras, then its default features."""
    features: dict[str, Any] = {k: {"dtype": "float32", "shape": [w], "names": None} for k, w in schema.vectors.items()}
    for key, (h, w) in schema.frames.items():
        features[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                         "info": {"video.height": h, "video.width": w, "video.codec": codec,
                                  "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                  "video.channels": 3, "has_audio": False}}
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        features[key] = {"dtype": "int64", "shape": [1], "names": None}
    return features


# ----------------------------------------------------------------------------------------------------
# Tables


def frame_table(episode: dict, episode_index: int, first_index: int, task_index: int, fps: int) -> Any:
    """One episode's rows, with the Hugging Face `datasets` features in the schema metadata as LeRobot has them."""
    import pyarrow as pa

    t_len = len(next(iter(episode["vectors"].values())))
    columns, hf = {}, {}
    for key, values in episode["vectors"].items():
        columns[key] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float32()),
                                                         values.shape[1])
        hf[key] = {"feature": {"dtype": "float32", "_type": "Value"}, "length": int(values.shape[1]),
                   "_type": "List"}
    frame_index = np.arange(t_len, dtype=np.int64)
    columns["timestamp"] = pa.array((frame_index / fps).astype(np.float32))
    columns["frame_index"] = pa.array(frame_index)
    columns["episode_index"] = pa.array(np.full(t_len, episode_index, np.int64))
    columns["index"] = pa.array(first_index + frame_index)
    columns["task_index"] = pa.array(np.full(t_len, task_index, np.int64))
    hf["timestamp"] = {"dtype": "float32", "_type": "Value"}
    hf.update({k: {"dtype": "int64", "_type": "Value"} for k in ("frame_index", "episode_index", "index",
                                                                  "task_index")})
    table = pa.table(columns)
    return table.replace_schema_metadata({"huggingface": json.dumps({"info": {"features": hf}})})


def tasks_table(tasks: Mapping[str, int]) -> Any:
    """v3.0's meta/tasks.parquet: task_index, indexed by the task text (pandas' index metadata, as LeRobot writes
    it with DataFrame.to_parquet)."""
    import pyarrow as pa

    table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()),
                      "__index_level_0__": pa.array(list(tasks), pa.string())})
    pandas = {"index_columns": ["__index_level_0__"],
              "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                                  "metadata": {"encoding": "UTF-8"}}],
              "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                           "numpy_type": "int64", "metadata": None},
                          {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                           "numpy_type": "object", "metadata": None}],
              "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}}
    return table.replace_schema_metadata({"pandas": json.dumps(pandas)})


def describe(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-episode statistics of (T, D) values: min, max, mean, std, count."""
    v = np.asarray(values, np.float64)
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
            "std": v.std(0).tolist(), "count": [int(len(v))]}


def aggregate(parts: list[dict[str, list]]) -> dict[str, list]:
    """Per-episode statistics -> the dataset's (count-weighted mean and pooled variance), as meta/stats.json."""
    counts = np.asarray([p["count"][0] for p in parts], np.float64)[:, None]
    means = np.asarray([p["mean"] for p in parts], np.float64)
    mean = (counts * means).sum(0) / counts.sum()
    var = (counts * (np.asarray([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(0) / counts.sum()
    return {"min": np.min([p["min"] for p in parts], 0).tolist(), "max": np.max([p["max"] for p in parts], 0).tolist(),
            "mean": mean.tolist(), "std": np.sqrt(var).tolist(), "count": [int(counts.sum())]}


def numeric_stats(episode: dict, episode_index: int, first_index: int, task_index: int, fps: int) -> dict:
    t_len = len(next(iter(episode["vectors"].values())))
    frame_index = np.arange(t_len, dtype=np.float64)[:, None]
    columns = {**episode["vectors"], "timestamp": frame_index / fps, "frame_index": frame_index,
               "episode_index": np.full((t_len, 1), episode_index), "index": first_index + frame_index,
               "task_index": np.full((t_len, 1), task_index)}
    return {key: describe(values) for key, values in columns.items()}


# ----------------------------------------------------------------------------------------------------
# Video


class VideoFile:
    """One MP4 file being written; episodes are appended one after the other on one time line."""

    def __init__(self, path: Path, fps: int, codec: str, size: tuple[int, int]):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        options = {"g": str(GOP), "crf": str(CRF)}
        if codec == "av1":
            options["preset"] = "12"  # LeRobot's SVT-AV1 preset
        self.path, self.fps, self.frames, self.bytes = path, fps, 0, 0
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(CODECS[codec], rate=fps, options=options)
        self.stream.pix_fmt = "yuv420p"
        self.stream.height, self.stream.width = size
        self.stream.time_base = fractions.Fraction(1, fps)

    def _mux(self, packets) -> None:
        for packet in packets:
            self.bytes += packet.size
            self.container.mux(packet)

    def append(self, frames: np.ndarray) -> tuple[float, float]:
        """Encode an episode's frames after those already written; returns its (from, to) timestamps."""
        import av

        start = self.frames
        for rgb in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            frame.pts = self.frames
            self.frames += 1
            self._mux(self.stream.encode(frame))
        return start / self.fps, self.frames / self.fps

    def close(self) -> None:
        self._mux(self.stream.encode())
        self.container.close()


# ----------------------------------------------------------------------------------------------------
# Writing


@dataclasses.dataclass
class _Files:
    """v3.0's current data file or video file: its (chunk, file) index and what it has taken so far."""

    chunk: int = 0
    file: int = 0

    def next(self) -> None:
        self.file += 1
        if self.file == CHUNK_SIZE:
            self.chunk, self.file = self.chunk + 1, 0


def dataset_root(out_dir: str | Path, name: str) -> Path:
    return Path(out_dir).absolute() / name


def check_output_free(out_dir: str | Path, name: str, force: bool = False) -> Path:
    """The dataset directory a write would fill; refuses (FileExistsError) a non-empty one without `force`."""
    target = dataset_root(out_dir, name)
    if target.exists() and (not target.is_dir() or any(target.iterdir())) and not force:
        raise FileExistsError(f"{target} already holds a dataset; choose another output directory or pass "
                              "force=True (--force) to replace it.")
    return target


def _write_v3(root: Path, episodes: Iterable[dict], schema: Schema, fps: int, codec: str) -> tuple[dict, int, int, int]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    tasks: dict[str, int] = {}
    rows, all_stats = [], []
    data_at, data_writer, data_bytes = _Files(), None, 0
    video_at = {key: _Files() for key in schema.frames}
    videos: dict[str, VideoFile] = {}
    total = 0
    for index, episode in enumerate(episodes):
        task = tasks.setdefault(episode["task"], len(tasks))
        table = frame_table(episode, index, total, task, fps)
        if data_writer is not None and data_bytes + table.nbytes > DATA_FILE_MB * 2**20:
            data_writer.close()
            data_writer, data_bytes = None, 0
            data_at.next()
        if data_writer is None:
            path = root / V3_DATA_PATH.format(chunk_index=data_at.chunk, file_index=data_at.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            data_writer = pq.ParquetWriter(path, table.schema, compression="snappy")
        data_writer.write_table(table)  # one row group per episode: the reader takes an episode's alone
        data_bytes += table.nbytes
        row = {"episode_index": index, "tasks": [episode["task"]], "length": table.num_rows,
               "data/chunk_index": data_at.chunk, "data/file_index": data_at.file,
               "dataset_from_index": total, "dataset_to_index": total + table.num_rows}
        for key, frames in episode["frames"].items():
            video = videos.get(key)
            if video is not None and video.bytes >= VIDEO_FILE_MB * 2**20:
                video.close()
                video_at[key].next()
                video = None
            if video is None:
                path = root / V3_VIDEO_PATH.format(video_key=key, chunk_index=video_at[key].chunk,
                                                   file_index=video_at[key].file)
                video = videos[key] = VideoFile(path, fps, codec, schema.frames[key])
            start, end = video.append(frames)
            row.update({f"videos/{key}/chunk_index": video_at[key].chunk,
                        f"videos/{key}/file_index": video_at[key].file,
                        f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": end})
        stats = numeric_stats(episode, index, total, task, fps)
        all_stats.append(stats)
        row.update({f"stats/{k}/{s}": v for k, st in stats.items() for s, v in st.items()})
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        rows.append(row)
        total += table.num_rows
    data_writer.close()
    for video in videos.values():
        video.close()
    path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path)
    pq.write_table(tasks_table(tasks), root / "meta" / "tasks.parquet")
    return {k: aggregate([s[k] for s in all_stats]) for k in all_stats[0]}, len(rows), total, len(tasks)


def _write_v2(root: Path, episodes: Iterable[dict], schema: Schema, fps: int, codec: str) -> tuple[dict, int, int, int]:
    import pyarrow.parquet as pq

    tasks: dict[str, int] = {}
    lines, stat_lines, all_stats = [], [], []
    total = 0
    for index, episode in enumerate(episodes):
        task = tasks.setdefault(episode["task"], len(tasks))
        chunk = index // CHUNK_SIZE
        table = frame_table(episode, index, total, task, fps)
        path = root / V2_DATA_PATH.format(episode_chunk=chunk, episode_index=index)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, compression="snappy")
        for key, frames in episode["frames"].items():
            video = VideoFile(root / V2_VIDEO_PATH.format(episode_chunk=chunk, video_key=key, episode_index=index),
                              fps, codec, schema.frames[key])
            video.append(frames)
            video.close()
        stats = numeric_stats(episode, index, total, task, fps)
        all_stats.append(stats)
        lines.append({"episode_index": index, "tasks": [episode["task"]], "length": table.num_rows})
        stat_lines.append({"episode_index": index, "stats": stats})
        total += table.num_rows
    meta = root / "meta"
    (meta / "episodes.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(line) + "\n" for line in stat_lines))
    (meta / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                              for t, i in tasks.items()))
    return {k: aggregate([s[k] for s in all_stats]) for k in all_stats[0]}, len(lines), total, len(tasks)


def write_episodes(episodes: Iterable[Episode], out_dir: str | Path, name: str, *, fps: int,
                   version: str = "v3.0", codec: str = "h264", force: bool = False, robot_type: str | None = None,
                   finish: Callable[[Path], Any] | None = None) -> Path:
    """Write LeRobot episodes into `<out_dir>/<name>/`; returns that path. `finish(root)` runs on the complete
    dataset before it is renamed into place."""
    if version not in VERSIONS:
        raise DatasetError(f"LeRobot codebase version {version!r}; expected one of {list(VERSIONS)}.")
    if codec not in CODECS:
        raise DatasetError(f"video codec {codec!r}; expected one of {list(CODECS)}.")
    if isinstance(fps, bool) or not isinstance(fps, int) or fps < 1:
        raise DatasetError(f"fps={fps!r}; expected a whole number of frames per second >= 1.")
    target = check_output_free(out_dir, name, force)
    stream = iter(episodes)
    first = next(stream, None)
    if first is None:
        raise DatasetError(f"no episodes to write to {target}; expected at least one.")
    first, schema = check_episode(first, 0, None)

    def checked():
        yield first
        for index, episode in enumerate(stream, 1):
            yield check_episode(episode, index, schema)[0]

    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=target.parent))
    try:
        root = staging / name
        (root / "meta").mkdir(parents=True)
        write = _write_v3 if version == "v3.0" else _write_v2
        stats, n_episodes, n_frames, n_tasks = write(root, checked(), schema, fps, codec)
        info = {"codebase_version": version, "robot_type": robot_type, "total_episodes": n_episodes,
                "total_frames": n_frames, "total_tasks": n_tasks}
        if version == "v3.0":
            info.update(chunks_size=CHUNK_SIZE, data_files_size_in_mb=DATA_FILE_MB,
                        video_files_size_in_mb=VIDEO_FILE_MB, fps=fps, splits={"train": f"0:{n_episodes}"},
                        data_path=V3_DATA_PATH, video_path=V3_VIDEO_PATH if schema.frames else None)
        else:
            info.update(total_videos=n_episodes * len(schema.frames), total_chunks=(n_episodes - 1) // CHUNK_SIZE + 1,
                        chunks_size=CHUNK_SIZE, fps=fps, splits={"train": f"0:{n_episodes}"}, data_path=V2_DATA_PATH,
                        video_path=V2_VIDEO_PATH if schema.frames else None)
        info["features"] = info_features(schema, fps, codec)
        (root / lerobot.INFO_FILE).write_text(json.dumps(info, indent=4))
        (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
        publish(root, target, staging, finish)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def layout_episode(episode: Episode, layout_name: str, index: int, image_shape: tuple[int, ...] | None) -> dict:
    """A canonical episode (cronus_jax/data/writer.py) -> the LeRobot episode of its layout's LeRobot form."""
    from cronus_jax.data import writer

    checked = writer.check_episode(episode, layout_name, index, image_shape)
    return {"vectors": {"observation.state": checked["state"], "action": checked["action"]},
            "frames": {lerobot.CAMERA_PREFIX + cam: frames for cam, frames in checked["images"].items()},
            "task": checked["instruction"]}


def write_statistics(root: Path, standardization: oxe.Standardization) -> dict[str, Any]:
    """`dataset_statistics.json` of the LeRobot dataset at `root`, computed by the reader's own code (so the
    pipeline's cache key matches and it reuses the file instead of reading the dataset again)."""
    stats = lerobot.compute_statistics(lerobot.open_dataset(root, standardization, cameras=()))
    (root / lerobot.STATISTICS_FILE).write_text(json.dumps(stats, indent=1))
    return stats


def write_layout(episodes: Iterable[Episode], layout_name: str, out_dir: str | Path, *, name: str | None = None,
                 fps: int | None = None, version: str = "v3.0", codec: str = "h264", force: bool = False) -> Path:
    """Write canonical episodes of a registry layout (bridge, fractal, libero) as a LeRobot dataset in
    `<out_dir>/<name>/` (name: the layout's real dataset's), with `dataset_statistics.json`; returns the path."""
    from cronus_jax.data import writer

    spec = writer.layout(layout_name)
    stream = iter(episodes)
    first = next(stream, None)
    if first is None:
        raise DatasetError(f"no episodes to write to {dataset_root(out_dir, name or spec.name)}; expected at least "
                           "one.")
    first = writer.check_episode(first, layout_name, 0)
    shape = next(iter(first["images"].values())).shape[1:]
    converted = (layout_episode(e, layout_name, i, shape) for i, e in enumerate(itertools.chain([first], stream)))
    std = oxe.BY_LAYOUT[layout_name]
    return write_episodes(converted, out_dir, name or spec.name, fps=fps or LAYOUT_FPS[layout_name], version=version,
                          codec=codec, force=force, finish=lambda root: write_statistics(root, std))
