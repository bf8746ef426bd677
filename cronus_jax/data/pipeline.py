"""The RLDS training pipeline: trajectories on disk -> numpy batches in the layout of the model's
`PostTrainBatch` / `PretrainBatch`, in two stages (the shape of Octo's dataset.py / traj_transforms.py).

Trajectory stage, per dataset of the mixture (one trajectory at a time):
    read (images stay encoded) -> skip unlabelled -> standardise (oxe registry) -> normalise actions with the
    dataset's q01/q99 (BOUNDS_Q99, gripper left as is) -> window every step t:
      observations t-M+1 .. t, indices floored at 0 (an episode's start repeats frame 0);
      actions t .. t+K-1, indices clamped at the end; past the end the relative dims take the normalised value
      of raw zero (no motion) and the absolute gripper repeats its last value;
      `observation_pad_mask` (M,) / `action_pad_mask` (K,) are True where the frame / action is real
    -> one element per step.
Frame stage, on the mixed stream:
    sample the datasets by weight -> shuffle (buffer) -> number the elements -> decode the M frames, resize to
    the model's size, augment (random resized crop scale 0.9 ratio 1, brightness 0.2, contrast [0.8, 1.2],
    saturation [0.8, 1.2], hue 0.05, in that order; the resize and the crop are one resampling) -> batch.

Randomness and resume: every random choice is seeded. File order, mixture sampling and shuffling use seeds
derived from (seed, process index); the augmentation of element i uses the stateless seed (seed, i), shared by
its M frames and all its cameras, so a sample's frames stay consistent with each other (padding frames stay
identical to frame 0). The stream is therefore a fixed sequence for a given seed, dataset and process count,
and the batch of step s is elements [s*B, (s+1)*B). A resumed run does not save tf.data's iterator (its
shuffle buffer would be gigabytes); it rebuilds the stream and skips s*B elements *before* the frame stage,
so skipped samples are read and windowed but never decoded or augmented. Skipping costs roughly one read of
the data per epoch already trained; the batches are exactly the uninterrupted run's.

Threads and memory: tf.data runs in a private thread pool of `threads` threads, with autotuning capped at that
many cores and `ram_budget_gb` of buffers; the shuffle buffer holds encoded frames (M per camera per element).

LeRobot datasets (mixture entries `lerobot:<dir>`, cronus_jax/data/lerobot.py) enter at the trajectory stage: their
episodes, in a seeded order reshuffled every epoch, are read `threads` at a time into trajectories of the RLDS
reader's form (frames decoded from the video and kept as JPEG), and from there on everything above is shared.
Datasets outside the registry take their standardisation from declaration files (`declarations`,
cronus_jax/data/declared.py).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from cronus_jax.data import DatasetError, declared, lerobot, oxe, rlds
from cronus_jax.data.tf_runtime import tf, tfds
from cronus_jax.model.config import NON_NEGATIVE_INT, POSITIVE, POSITIVE_INT, check_fields
# The TF-free half of the contract lives in windowing.py (shared with the resident source); these names stay
# importable from here.
from cronus_jax.data.windowing import (  # noqa: F401
    PROMPT_FORMAT_OF_FAMILY, Normalizer, PromptEncoder, action_chunks, model_batch, normalize, numeric_windows,
    post_train_batch, pretrain_batch, prompt_encoder, window_indices)

WEIGHTINGS = ("transitions", "explicit")
DEFAULT_STATISTICS_DIR = "~/.cache/cronus_jax/statistics"


@dataclasses.dataclass(frozen=True)
class PipelineSpec:
    data_dir: str
    mixture: tuple[tuple[str, float], ...]  # (dataset name, weight)
    num_frames: int = 4  # M
    chunk_length: int = 16  # K
    image_size: int = 224
    cameras: tuple[str, ...] = ("primary",)  # canonical camera names; the model takes "primary"
    split: str = "train"
    weighting: str = "transitions"  # weight x the dataset's transitions, or the weights as given
    shuffle_buffer: int = 10_000
    augment: bool = True
    seed: int = 0
    threads: int = 2
    ram_budget_gb: float = 4.0
    prefetch: int = 4  # batches made ahead of the training loop
    skip_unlabeled: bool = True  # trajectories with an empty instruction teach nothing to a language policy
    statistics_dir: str = ""  # cache of computed statistics; "" = ~/.cache/cronus_jax/statistics
    process_index: int = 0
    process_count: int = 1
    declarations: tuple[str, ...] = ()  # declaration files (YAML or JSON) of datasets outside the registry

    def validate(self) -> None:
        if not self.mixture:
            raise DatasetError("data.datasets is empty; expected at least one 'name:weight' entry.")
        for name, weight in self.mixture:
            if not POSITIVE.holds(weight):
                raise DatasetError(f"data.datasets gives {name!r} the weight {weight}; expected a weight "
                                   f"{POSITIVE.describe()}.")
        if self.weighting not in WEIGHTINGS:
            raise DatasetError(f"data.weighting={self.weighting!r}; expected one of {WEIGHTINGS}.")
        check_fields("", self, {"num_frames": POSITIVE_INT, "chunk_length": POSITIVE_INT, "image_size": POSITIVE_INT})
        check_fields("data", self, {"shuffle_buffer": NON_NEGATIVE_INT, "threads": POSITIVE_INT,
                                    "ram_budget_gb": POSITIVE, "prefetch": POSITIVE_INT, "seed": NON_NEGATIVE_INT})
        if "primary" not in self.cameras:
            raise DatasetError(f"cameras={self.cameras}; expected 'primary' among them (the model's view).")


def parse_mixture(text: str | Mapping[str, float] | Sequence[tuple[str, float]]) -> tuple[tuple[str, float], ...]:
    """'bridge_dataset:1.0,fractal20220817_data:0.5,lerobot:my_robot:2' (a missing weight is 1.0) ->
    ((name, weight), ...); a LeRobot entry keeps its prefix in its name ('lerobot:my_robot')."""
    if isinstance(text, Mapping):
        return tuple((str(k), float(v)) for k, v in text.items())
    if not isinstance(text, str):
        return tuple((str(k), float(v)) for k, v in text)
    out = []
    for entry in filter(None, (e.strip() for e in text.split(","))):
        prefix = lerobot.PREFIX if lerobot.is_entry(entry) else ""
        name, _, weight = entry[len(prefix):].partition(":")
        name = prefix + name.strip()
        try:
            out.append((name, float(weight) if weight else 1.0))
        except ValueError:
            raise DatasetError(f"data.datasets entry {entry!r} has a weight that is not a number; expected "
                               "'name:weight', e.g. 'bridge_dataset:1.0'.") from None
    return tuple(out)


# ----------------------------------------------------------------------------------------------------
# Frame stage: tf ops on one element


def decode(encoded: Any) -> Any:
    """(N,) encoded images of one element (all of one size) -> (N, H, W, 3) uint8."""
    return tf.map_fn(lambda data: tf.io.decode_image(data, channels=3, expand_animations=False), encoded,
                     fn_output_signature=tf.TensorSpec((None, None, 3), tf.uint8))


def resize(images: Any, size: int) -> Any:
    """(N, H, W, 3) -> (N, size, size, 3) float32 in [0, 1]: lanczos3 with antialiasing, rounded to whole grey
    levels (OpenVLA's resize, which its evaluation also applies to camera frames)."""
    resized = tf.image.resize(tf.cast(images, tf.float32), (size, size), method="lanczos3", antialias=True)
    return tf.clip_by_value(tf.round(resized), 0.0, 255.0) / 255.0


def crop_box(seed: Any, scale: float = 0.9, ratio: float = 1.0) -> Any:
    """A random box [y0, x0, y1, x1] (normalised coordinates) of `scale` of the area with aspect `ratio`."""
    crop_h, crop_w = float(np.sqrt(scale / ratio)), float(np.sqrt(scale * ratio))
    offset = tf.random.stateless_uniform([2], seed, 0.0, 1.0) * tf.constant([1.0 - crop_h, 1.0 - crop_w])
    return tf.concat([offset, offset + tf.constant([crop_h, crop_w])], 0)


def random_resized_crop(images: Any, seed: Any, size: int) -> Any:
    """Resize to `size`, then crop 0.9 of the area (ratio 1) at a random place and resize back, the same box for
    the whole stack. Both resamplings are done as one (the box in normalised coordinates is the same either
    way), which costs a third as much; only a source over twice `size` is resized (with antialiasing) first, so
    the bilinear crop never aliases."""
    box = crop_box(seed)
    n, h, w = tf.shape(images)[0], tf.shape(images)[1], tf.shape(images)[2]
    boxes, rows = tf.tile(box[None], [n, 1]), tf.range(n)
    small = tf.logical_and(h <= 2 * size, w <= 2 * size)
    source = tf.cond(small, lambda: tf.cast(images, tf.float32) / 255.0, lambda: resize(images, size))
    return tf.clip_by_value(tf.image.crop_and_resize(source, boxes, rows, (size, size)), 0.0, 1.0)


def saturation_and_hue(images: np.ndarray, factor: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """tf.image.adjust_saturation(factor) then adjust_hue(delta) on (N, H, W, 3) float32 in [0, 1], in one HSV
    round trip with OpenCV's float conversion (the same HSV): equal to TF's two ops within 1e-5 (tested) at a
    quarter of the cost, which is most of what augmentation costs on a CPU."""
    import cv2

    out = np.empty_like(images)
    for i, image in enumerate(images):
        hsv = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2HSV)  # H in degrees, S and V in [0, 1]
        hsv[..., 1] = np.clip(hsv[..., 1] * factor, 0.0, 1.0)
        hsv[..., 0] = np.mod(hsv[..., 0] + np.float32(360.0) * delta, np.float32(360.0))
        out[i] = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    return np.clip(out, 0.0, 1.0)


def augment(images: Any, seed: Any, size: int) -> Any:
    """The release's training augmentation, in its order, one draw for the whole stack: (N, H, W, 3) uint8 ->
    (N, size, size, 3) float32 in [0, 1]. The saturation and hue draws are exactly those of
    tf.image.stateless_random_saturation / _hue with the same seeds."""
    seeds = tf.random.experimental.stateless_split(seed, 5)
    images = random_resized_crop(images, seeds[0], size)
    images = tf.clip_by_value(tf.image.stateless_random_brightness(images, 0.2, seeds[1]), 0.0, 1.0)
    images = tf.clip_by_value(tf.image.stateless_random_contrast(images, 0.8, 1.2, seeds[2]), 0.0, 1.0)
    factor = tf.random.stateless_uniform([], seeds[3], minval=0.8, maxval=1.2)
    delta = tf.random.stateless_uniform([], seeds[4], minval=-0.05, maxval=0.05)
    jittered = tf.numpy_function(saturation_and_hue, [images, factor, delta], tf.float32, stateful=False)
    jittered.set_shape(images.shape)
    return jittered


def frame_transform(index: Any, element: dict, *, size: int, train: bool, seed: int) -> dict:
    """Decode, resize and (when training) augment one element's M frames of every camera with one seed."""
    cameras = sorted(element["images"])
    images = decode(tf.concat([element["images"][c] for c in cameras], 0))  # (C*M, H, W, 3)
    if train:
        pixels = augment(images, tf.stack([tf.constant(seed, tf.int64), index]), size)
    else:
        pixels = resize(images, size)
    pixels = tf.cast(tf.round(pixels * 255.0), tf.uint8)
    out = dict(element)
    out["images"] = dict(zip(cameras, tf.split(pixels, len(cameras), axis=0)))
    return out


# ----------------------------------------------------------------------------------------------------
# Datasets of the mixture


@dataclasses.dataclass(frozen=True)
class Member:
    """One dataset of the mixture, opened and checked, with its statistics."""

    name: str  # the dataset's name: its statistics' key in checkpoints (a LeRobot entry's directory name)
    path: Path
    standardization: oxe.Standardization
    dataset: Any  # RLDS: the tfds builder; LeRobot: the opened lerobot.Dataset
    statistics: dict
    weight: float  # as given
    format: str = "rlds"  # "rlds" or "lerobot"
    episodes: tuple = ()  # LeRobot: this process's episodes of the split

    @property
    def normalizer(self) -> Normalizer:
        return Normalizer.from_statistics(self.statistics)


def open_declared_rlds(path: str | Path, standardization: oxe.Standardization, cameras: Sequence[str]) -> Any:
    """rlds.open_dataset for a declared standardisation: the tfds builder at `path`, its `steps` checked for the
    fields, cameras and instruction the declaration names (rlds.REQUIRED holds the registry's layouts only)."""
    builder = rlds.open_builder(path)
    features = builder.info.features
    if "steps" not in features or not isinstance(features["steps"], tfds.features.Dataset):
        raise DatasetError(f"dataset {path} has no 'steps' sequence; expected an RLDS dataset (episodes with a "
                           "'steps' Dataset feature).")
    steps, declaration = features["steps"].feature, f"the declaration of {standardization.name}"
    wanted = {p: f"a float32 vector of at least {standardization.widths.get(p, 1)} values"
              for p in standardization.fields}
    wanted[standardization.instruction] = rlds.TEXT.describe()
    for camera in cameras:
        key = standardization.cameras.get(camera)
        if key is None:
            raise DatasetError(f"camera {camera!r} is not part of {declaration}; expected one of "
                               f"{[c for c, k in standardization.cameras.items() if k]}.")
        wanted[f"observation/{key}"] = rlds.IMAGE.describe()
    for field, want in wanted.items():
        feature = rlds._lookup(steps, field)
        if feature is None:
            raise DatasetError(f"dataset {path} has no steps/{field}; expected {want} ({declaration}).")
        got = rlds._form(feature)
        if field in standardization.fields:
            ok = got.kind == "tensor" and got.dtype == "float32" and len(got.shape) == 1 and \
                got.shape[0] is not None and got.shape[0] >= standardization.widths.get(field, 1)
        else:
            ok = rlds._matches(got, rlds.TEXT if field == standardization.instruction else rlds.IMAGE)
        if not ok:
            raise DatasetError(f"dataset {path}: steps/{field} is {got.describe()}; expected {want} ({declaration}).")
    return builder


def open_member(name: str, weight: float, spec: PipelineSpec, cache: Path,
                declarations: Mapping[str, oxe.Standardization]) -> Member:
    """One mixture entry: an RLDS dataset under data_dir, or a LeRobot dataset (`lerobot:<dir>`)."""
    if lerobot.is_entry(name):
        path = lerobot.entry_path(name, spec.data_dir).absolute()
        std = oxe.standardization(path.name, declarations)
        dataset = lerobot.open_dataset(path, std, spec.cameras)
        statistics = lerobot.load_statistics(dataset, cache, spec.split, spec.skip_unlabeled)
        episodes = lerobot.process_episodes(lerobot.split_episodes(dataset, spec.split), spec.process_index,
                                            spec.process_count)
        if not episodes:
            raise DatasetError(f"{path}: process {spec.process_index} of {spec.process_count} gets no episodes of "
                               f"split {spec.split!r}; expected at least one episode per process.")
        return Member(path.name, path, std, dataset, statistics, float(weight), "lerobot", episodes)
    std = oxe.standardization(name, declarations)
    path = rlds.resolve_dataset_dir(spec.data_dir, name)
    if std.layout == oxe.DECLARED_LAYOUT:
        builder = open_declared_rlds(path, std, spec.cameras)
    else:
        builder = rlds.open_dataset(path, std, spec.cameras)
    statistics = rlds.load_statistics(builder, path, std, cache, spec.split, spec.skip_unlabeled)
    part = rlds.process_split(spec.split, spec.process_index, spec.process_count)
    if builder.info.splits[part].num_examples == 0:
        raise DatasetError(f"{path}: process {spec.process_index} of {spec.process_count} gets no episodes of "
                           f"split {spec.split!r}; expected at least one episode per process.")
    return Member(name, path, std, builder, statistics, float(weight))


def open_members(spec: PipelineSpec) -> list[Member]:
    """Resolve, open and schema-check every dataset, and load (or compute once) its statistics."""
    spec.validate()
    cache = Path(os.path.expanduser(spec.statistics_dir or DEFAULT_STATISTICS_DIR))
    declarations = declared.load(spec.declarations)
    members = [open_member(name, weight, spec, cache, declarations) for name, weight in spec.mixture]
    names = [m.name for m in members]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise DatasetError(f"data.datasets names {repeated[0]!r} twice; expected each dataset once (their "
                           "statistics are stored by name).")
    return members


def sampling_weights(members: Sequence[Member], weighting: str) -> np.ndarray:
    """The probability of drawing each dataset: weight x transitions (the release's mixture) or the weights."""
    w = np.asarray([m.weight * (m.statistics["num_transitions"] if weighting == "transitions" else 1.0)
                    for m in members], np.float64)
    return w / w.sum()


def _process_seed(spec: PipelineSpec, salt: int) -> int:
    return int(np.random.SeedSequence([spec.seed, spec.process_index, salt]).generate_state(1)[0])


def _window_trajectory(traj: dict, *, member: Member, index: int, spec: PipelineSpec) -> dict:
    std, normalizer = member.standardization, member.normalizer
    fields = [traj["fields"][p] for p in std.fields]

    def numeric(*arrays):
        return numeric_windows(dict(zip(std.fields, arrays)), std, normalizer, spec.num_frames, spec.chunk_length)

    obs_index, obs_real, chunks, action_real = tf.numpy_function(
        numeric, fields, [tf.int32, tf.bool, tf.float32, tf.bool], stateful=False)
    m, k = spec.num_frames, spec.chunk_length
    obs_index.set_shape([None, m])
    obs_real.set_shape([None, m])
    chunks.set_shape([None, k, len(std.absolute_action_mask)])
    action_real.set_shape([None, k])
    length = tf.shape(obs_index)[0]
    return {"images": {cam: tf.gather(frames, obs_index) for cam, frames in traj["images"].items()},
            "observation_pad_mask": obs_real, "actions": chunks, "action_pad_mask": action_real,
            "instruction": tf.repeat(traj["instruction"][:1], length),
            "dataset_index": tf.fill([length], tf.constant(index, tf.int32))}


def lerobot_trajectories(dataset: lerobot.Dataset, episodes: Sequence[lerobot.Episode], *, shuffle: bool = False,
                         seed: int = 0, parallel: int | None = None) -> Any:
    """tf.data of LeRobot episodes as rlds.read_trajectories' trajectories; the episode order is reshuffled with
    `seed` every epoch when asked (deterministic), and `parallel` episodes are read at once."""
    std = dataset.standardization
    cameras, fields = dataset.cameras, std.fields
    widths = {path: (stop if stop is not None else dataset.features[column]["shape"][0]) - (start or 0)
              for path, (column, start, stop) in lerobot.column_map(std).items()}
    episodes = tuple(episodes)

    def read(position):
        traj = lerobot.read_trajectory(dataset, episodes[int(position)])
        return ([traj["fields"][p] for p in fields] + [np.asarray(traj["images"][c], object) for c in cameras]
                + [traj["instruction"]])

    def tensors(position):
        out = tf.numpy_function(read, [position], [tf.float32] * len(fields) + [tf.string] * (len(cameras) + 1),
                                stateful=False)
        for value, path in zip(out, fields):
            value.set_shape([None, widths[path]])
        for value in out[len(fields):]:
            value.set_shape([None])
        return {"fields": dict(zip(fields, out[:len(fields)])),
                "images": dict(zip(cameras, out[len(fields):-1])), "instruction": out[-1]}

    positions = tf.data.Dataset.range(len(episodes))
    if shuffle and len(episodes) > 1:
        positions = positions.shuffle(len(episodes), seed=seed, reshuffle_each_iteration=True)
    return positions.map(tensors, num_parallel_calls=parallel or 1, deterministic=True)


def member_frames(member: Member, index: int, spec: PipelineSpec) -> Any:
    """This process's part of one dataset as an endless stream of windowed steps (images still encoded)."""
    if member.format == "lerobot":
        trajectories = lerobot_trajectories(member.dataset, member.episodes, shuffle=True,
                                            seed=_process_seed(spec, 100 + index), parallel=spec.threads)
    else:
        trajectories = rlds.read_trajectories(
            member.dataset, member.standardization, cameras=spec.cameras, shuffle_files=True,
            split=rlds.process_split(spec.split, spec.process_index, spec.process_count),
            seed=_process_seed(spec, 100 + index), parallel_reads=spec.threads)
    if spec.skip_unlabeled:
        trajectories = trajectories.filter(lambda t: rlds.is_labelled(t["instruction"]))
    windowed = trajectories.repeat().map(
        functools.partial(_window_trajectory, member=member, index=index, spec=spec), num_parallel_calls=spec.threads)
    return windowed.unbatch()


def data_options(spec: PipelineSpec) -> Any:
    options = tf.data.Options()
    options.deterministic = True
    options.threading.private_threadpool_size = int(spec.threads)
    options.threading.max_intra_op_parallelism = 1
    options.autotune.enabled = True
    options.autotune.cpu_budget = int(spec.threads)
    options.autotune.ram_budget = int(spec.ram_budget_gb * 2**30)
    return options


def element_stream(members: Sequence[Member], spec: PipelineSpec, start: int = 0) -> Any:
    """The mixed, shuffled, numbered stream from element `start` on, frames decoded and augmented."""
    streams = [member_frames(m, i, spec) for i, m in enumerate(members)]
    if len(streams) == 1:
        mixed = streams[0]
    else:
        weights = sampling_weights(members, spec.weighting).tolist()
        mixed = tf.data.Dataset.sample_from_datasets(streams, weights, seed=_process_seed(spec, 1))
    if spec.shuffle_buffer > 1:
        mixed = mixed.shuffle(int(spec.shuffle_buffer), seed=_process_seed(spec, 2))
    numbered = mixed.enumerate().skip(start)
    transform = functools.partial(frame_transform, size=spec.image_size, train=spec.augment,
                                  seed=_process_seed(spec, 3))
    return numbered.map(transform, num_parallel_calls=spec.threads).with_options(data_options(spec))


class Pipeline:
    """Opens the mixture once (schema, statistics); `batches(start_step, batch_size)` streams numpy batches:
    {"images": {camera: (B, M, S, S, 3) uint8}, "observation_pad_mask": (B, M), "actions": (B, K, A) float32,
     "action_pad_mask": (B, K), "instruction": (B,) bytes, "dataset_index": (B,)}."""

    def __init__(self, spec: PipelineSpec):
        self.spec = spec
        self.members = open_members(spec)

    @property
    def statistics(self) -> dict[str, dict]:
        return {m.name: m.statistics for m in self.members}

    def dataset(self, start_step: int, batch_size: int) -> Any:
        if batch_size < 1:
            raise DatasetError(f"batch size {batch_size} must be >= 1.")
        stream = element_stream(self.members, self.spec, start=start_step * batch_size)
        return stream.batch(batch_size, drop_remainder=True).prefetch(self.spec.prefetch)

    def batches(self, start_step: int, batch_size: int) -> Iterator[dict]:
        return reported(self.dataset(start_step, batch_size).as_numpy_iterator())


_DATASET_ERROR = re.compile(r"DatasetError: (.+?)(?:\n|$)")


def reported(iterator: Iterator[dict]) -> Iterator[dict]:
    """`iterator`, with a DatasetError raised while tf.data read a file (bad data found only when an episode is
    read, such as a timestamp outside its video) raised again as itself: one sentence, not TF's error chain."""
    while True:
        try:
            item = next(iterator)
        except StopIteration:
            return
        except tf.errors.OpError as e:
            found = _DATASET_ERROR.search(str(e.message))
            if found is None:
                raise
            raise DatasetError(found.group(1)) from None
        yield item


# ----------------------------------------------------------------------------------------------------
# Model batches (the prompt encoder and batch builders are windowing.py's)


class RLDSSource:
    """The training loop's batch source over an RLDS mixture. `batch(step, size)` returns the batch of `step`;
    consecutive steps read on from one stream, any other step rebuilds the stream and skips ahead to it (exact,
    see the module docstring), so a resumed run sees the batches an uninterrupted one would."""

    def __init__(self, spec: PipelineSpec, prompts: PromptEncoder, stage: str = "post_train",
                 action_tokenizer: Any = None, tokenizer_spec: Mapping[str, Any] | None = None,
                 prompt_format: str = "bytes"):
        self.pipeline = Pipeline(spec)
        self.prompts, self.stage, self.action_tokenizer = prompts, stage, action_tokenizer
        self._tokenizer_spec = dict(tokenizer_spec or {"kind": "bytes"})
        self._prompt_format = prompt_format
        self._iterator: Iterator[dict] | None = None
        self._next: tuple[int, int] | None = None

    def raw_batch(self, step: int, size: int) -> dict:
        if self._iterator is None or self._next != (step, size):
            self._iterator = self.pipeline.batches(step, size)
        self._next = (step + 1, size)
        return next(self._iterator)

    def batch(self, step: int, size: int) -> Any:
        return model_batch(self.raw_batch(step, size), self.stage, self.prompts, self.action_tokenizer)

    @property
    def assets(self) -> dict[str, Any]:
        """What a checkpoint must carry to use the model: the first dataset's statistics at the top (what
        `Policy` unnormalises with), every dataset's under `datasets`, and the tokenizer and prompt format."""
        stats = {name: {k: v for k, v in s.items() if k != "cache_key"}
                 for name, s in self.pipeline.statistics.items()}
        first = stats[self.pipeline.members[0].name]
        return {"statistics": {**first, "dataset": self.pipeline.members[0].name, "datasets": stats},
                "tokenizer": self._tokenizer_spec, "prompt_format": self._prompt_format}


def config_mixture(data: Any) -> tuple[str, tuple[tuple[str, float], ...]]:
    """(data_dir, mixture) of the config's `data` block: data.source='lerobot' with no data.datasets is the one
    LeRobot dataset in data.dir; otherwise data.datasets' entries, RLDS or `lerobot:`, under data.dir."""
    source = str(data.get("source", "rlds"))
    if not data.dir:
        if source == "lerobot":
            raise DatasetError("data.source='lerobot' needs data.dir, the LeRobot dataset's directory (meta/info.json, "
                               "data/, videos/).")
        raise DatasetError(f"data.source={source!r} needs data.dir, the directory that holds <name>/<version>/ of "
                           "every dataset in data.datasets.")
    if source == "lerobot" and not str(data.datasets).strip():
        path = Path(str(data.dir)).expanduser().absolute()
        return str(path.parent), ((lerobot.PREFIX + str(path), 1.0),)
    return str(data.dir), parse_mixture(data.datasets)


def source_from_config(data: Any, stage: str, model_config: Any, process_index: int = 0, process_count: int = 1
                       ) -> RLDSSource:
    """The training config's `data` block (cronus_jax/train/config.py) -> an RLDSSource for this process."""
    data_dir, mixture = config_mixture(data)
    single_frame = stage == "pretrain"
    spec = PipelineSpec(
        data_dir=data_dir, mixture=mixture,
        num_frames=1 if single_frame else model_config.num_frames,
        chunk_length=1 if single_frame else model_config.decoder.chunk_length,
        image_size=model_config.image_size, split=str(data.split), weighting=str(data.weighting),
        shuffle_buffer=int(data.shuffle_buffer), augment=bool(data.augment), seed=int(data.seed),
        threads=int(data.threads), ram_budget_gb=float(data.ram_budget_gb), prefetch=int(data.prefetch),
        skip_unlabeled=bool(data.skip_unlabeled),
        statistics_dir=str(data.statistics_dir), process_index=process_index, process_count=process_count,
        declarations=tuple(p.strip() for p in str(data.get("declarations", "")).split(",") if p.strip()))
    prompts, tok_spec, fmt = prompt_encoder(str(data.tokenizer), str(data.prompt_format), model_config,
                                            int(data.prompt_length))
    action_tokenizer = None
    if single_frame:
        from cronus_jax.model import cronus

        action_tokenizer = cronus.action_tokenizer(model_config)
    return RLDSSource(spec, prompts, stage, action_tokenizer, tok_spec, fmt)
