"""Convert a dataset between LeRobot and RLDS (TFDS), for users who want the other format.

    python -m cronus_jax.data.convert --from lerobot:DIR --to rlds:OUT [--declarations FILE]
    python -m cronus_jax.data.convert --from rlds:DIR/NAME/VERSION --to lerobot:OUT [--declarations FILE]

The first writes OUT/<name>/1.0.0/ (name: DIR's), the second OUT/<name>/ (name: the RLDS dataset's). What is
converted is what training reads, through the dataset's standardisation (the registry's, or its declaration):
the state and action vectors, the cameras it names, and the instruction, episode by episode.
- A registry layout (bridge, fractal, LIBERO, e.g. the `sim_<suite>` datasets of cronus_jax/data/generate.py) is
  written in that layout on the other side (cronus_jax/data/writer.py, cronus_jax/data/lerobot_writer.py), with
  `dataset_statistics.json`, and reads back with the same standardisation.
- A declared dataset is written with keys renamed to the other format's conventions (LeRobot `observation.state`
  <-> RLDS `observation/state`, LeRobot `observation.images.<camera>` <-> RLDS `observation/<camera>`, the
  LeRobot task <-> RLDS `language_instruction`), and its declaration, rewritten for those keys, is written beside
  the data as `declaration.yaml` (pass it with data.declarations).
Frames are decoded (video or JPEG) and encoded again by the other format's writer, so they take its compression
once more. Nothing is written unless the whole conversion succeeds, and nothing is replaced without `--force`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from cronus_jax.data import DatasetError, declared, lerobot, oxe

FORMATS = ("lerobot", "rlds")
DECLARATION_FILE = "declaration.yaml"
RLDS_VERSION = "1.0.0"
RLDS_INSTRUCTION = "language_instruction"


# ----------------------------------------------------------------------------------------------------
# Keys on either side


def columns_from_fields(std: oxe.Standardization, fields: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The standardisation's fields -> the LeRobot vectors they are parts of (lerobot.column_map, inverted)."""
    parts: dict[str, list[tuple[int, np.ndarray]]] = {}
    for path, (column, start, _) in lerobot.column_map(std).items():
        parts.setdefault(column, []).append((start or 0, np.asarray(fields[path], np.float32)))
    return {column: np.concatenate([v for _, v in sorted(pieces, key=lambda p: p[0])], axis=1)
            for column, pieces in parts.items()}


def cameras_of(std: oxe.Standardization) -> tuple[str, ...]:
    return tuple(camera for camera, key in std.cameras.items() if key)


def rlds_declaration(std: oxe.Standardization, cameras: tuple[str, ...]) -> dict[str, Any]:
    """A LeRobot dataset's declaration rewritten for the RLDS dataset `lerobot_to_rlds` writes (with `cameras`, those
    the dataset has)."""
    out = json.loads(json.dumps(dict(std.declaration)))
    out.update(state=rlds_path(std.declaration["state"]), action=rlds_path(std.declaration["action"]),
               instruction=RLDS_INSTRUCTION,
               cameras={c: rlds_camera(k) for c, k in std.declaration["cameras"].items() if c in cameras})
    return out


def lerobot_declaration(std: oxe.Standardization) -> dict[str, Any]:
    """An RLDS dataset's declaration rewritten for the LeRobot dataset `rlds_to_lerobot` writes."""
    out = json.loads(json.dumps(dict(std.declaration)))
    out.update(state=lerobot_key(std.declaration["state"]), action=lerobot_key(std.declaration["action"]),
               instruction=declared.DEFAULT_INSTRUCTION,
               cameras={c: lerobot.CAMERA_PREFIX + k for c, k in std.declaration["cameras"].items()})
    return out


def rlds_path(key: str) -> str:
    return key.replace(".", "/")


def rlds_camera(key: str) -> str:
    return key.removeprefix(lerobot.CAMERA_PREFIX).replace(".", "_").replace("/", "_")


def lerobot_key(path: str) -> str:
    return path.replace("/", ".")


# ----------------------------------------------------------------------------------------------------
# LeRobot -> RLDS


def lerobot_episodes(dataset: lerobot.Dataset, split: str) -> Iterator[dict[str, Any]]:
    """Every episode of `split` as {"columns": {column: (T, D)}, "frames": {camera: (T, H, W, 3)}, "task": str}."""
    std = dataset.standardization
    for episode in lerobot.split_episodes(dataset, split):
        traj = lerobot.read_trajectory(dataset, episode, encode=lambda rgb: rgb)
        yield {"columns": columns_from_fields(std, traj["fields"]),
               "frames": {camera: np.stack(traj["images"][camera]) for camera in dataset.cameras},
               "task": traj["instruction"][0].decode("utf-8")}


def generic_features(vectors: Mapping[str, int], cameras: Mapping[str, tuple[int, int]]) -> Any:
    """tfds features of an RLDS dataset with these step vectors (paths under steps) and cameras (under
    steps/observation), the instruction and is_first / is_last."""
    from cronus_jax.data.tf_runtime import tfds

    F = tfds.features
    tree: dict[str, Any] = {"observation": {}}
    for path, width in vectors.items():
        node = tree
        *parents, leaf = path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = F.Tensor(shape=(width,), dtype=np.float32)
    for key, (h, w) in cameras.items():
        tree["observation"][key] = F.Image(shape=(h, w, 3), dtype=np.uint8, encoding_format="jpeg")
    tree.update(is_first=F.Scalar(dtype=np.bool_), is_last=F.Scalar(dtype=np.bool_), language_instruction=F.Text())

    def build(node):
        return {k: F.FeaturesDict(build(v)) if isinstance(v, dict) else v for k, v in node.items()}

    return F.FeaturesDict({"steps": F.Dataset(build(tree))})


def generic_example(episode: Mapping[str, Any], vectors: Mapping[str, str], cameras: Mapping[str, str]) -> dict:
    """One episode as the example of `generic_features` (vectors: RLDS path -> LeRobot column; cameras: RLDS key
    -> canonical camera)."""
    t_len = len(next(iter(episode["columns"].values())))
    steps = []
    for t in range(t_len):
        step: dict[str, Any] = {"observation": {key: episode["frames"][camera][t] for key, camera in cameras.items()}}
        for path, column in vectors.items():
            node = step
            *parents, leaf = path.split("/")
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = episode["columns"][column][t]
        step.update(is_first=t == 0, is_last=t == t_len - 1, language_instruction=episode["task"])
        steps.append(step)
    return {"steps": steps}


def lerobot_to_rlds(source: str | Path, out: str | Path, *, declarations: Mapping[str, oxe.Standardization],
                    split: str = "train", force: bool = False) -> Path:
    """The LeRobot dataset at `source` as an RLDS dataset in `<out>/<name>/1.0.0/`; returns that path."""
    from cronus_jax.data import pipeline, rlds, writer

    root = Path(source).expanduser().absolute()
    std = oxe.standardization(root.name, declarations)
    info = lerobot.read_info(root)
    cameras = tuple(c for c in cameras_of(std) if lerobot.camera_key(std, c) in info["features"])
    dataset = lerobot.open_dataset(root, std, cameras)
    episodes = lerobot_episodes(dataset, split)
    if std.layout in writer.LAYOUTS:
        writer.check_output_free(out, std.layout, root.name, force)
        canonical = ({"images": {std.cameras[c]: e["frames"][c] for c in cameras}, "state": e["columns"]
                      ["observation.state"], "action": e["columns"]["action"], "instruction": e["task"]}
                     for e in episodes)
        return writer.write_dataset(canonical, std.layout, out, name=root.name, force=force)
    target = writer.dataset_dir(out, root.name, RLDS_VERSION)
    if target.exists() and any(target.iterdir()) and not force:
        raise FileExistsError(f"{target} already holds a dataset; choose another output directory or pass "
                              "--force to replace it.")
    rewritten = rlds_declaration(std, cameras)
    out_std = declared.standardization(rewritten, DECLARATION_FILE)
    vectors = {rlds_path(c): c for c in std.fields}
    widths = {rlds_path(c): int(dataset.features[c]["shape"][0]) for c in std.fields}
    frames = {rlds_camera(lerobot.camera_key(std, c)): c for c in cameras}
    sizes = {rlds_camera(lerobot.camera_key(std, c)): lerobot.frame_size(
        dataset.features[lerobot.camera_key(std, c)]) for c in cameras}
    examples = ((f"{i:08d}", generic_example(e, vectors, frames)) for i, e in enumerate(episodes))

    def finish(path: Path) -> None:
        builder = pipeline.open_declared_rlds(path, out_std, cameras)
        statistics = rlds.compute_statistics(builder, out_std)
        (path / rlds.STATISTICS_FILE).write_text(json.dumps(statistics, indent=1))
        declared.write(path / DECLARATION_FILE, rewritten)

    return writer.write_examples(examples, generic_features(widths, sizes), out, root.name, RLDS_VERSION, finish)


# ----------------------------------------------------------------------------------------------------
# RLDS -> LeRobot


def rlds_dataset_dir(source: str | Path) -> Path:
    """`<root>/<name>/<version>/` itself, or `<root>/<name>/` (its highest version)."""
    from cronus_jax.data import rlds

    path = Path(source).expanduser().absolute()
    return path if (path / "dataset_info.json").is_file() else rlds.resolve_dataset_dir(path.parent, path.name)


def rlds_episodes(builder: Any, std: oxe.Standardization, cameras: tuple[str, ...], split: str
                  ) -> Iterator[dict[str, Any]]:
    """Every episode of `split` as {"fields": {path: (T, D)}, "frames": {camera: (T, H, W, 3)}, "task": str}."""
    import cv2

    from cronus_jax.data import rlds

    for traj in rlds.read_trajectories(builder, std, split=split, cameras=cameras).as_numpy_iterator():
        frames = {c: np.stack([cv2.cvtColor(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR),
                                            cv2.COLOR_BGR2RGB) for b in traj["images"][c]]) for c in cameras}
        task = traj["instruction"][0].decode("utf-8") if len(traj["instruction"]) else ""
        yield {"fields": traj["fields"], "frames": frames, "task": task}


def rlds_to_lerobot(source: str | Path, out: str | Path, *, declarations: Mapping[str, oxe.Standardization],
                    split: str = "train", version: str = "v3.0", codec: str = "h264", fps: int | None = None,
                    force: bool = False) -> Path:
    """The RLDS dataset at `source` as a LeRobot dataset in `<out>/<name>/`; returns that path."""
    from cronus_jax.data import lerobot_writer, pipeline, rlds, writer

    path = rlds_dataset_dir(source)
    name = path.parent.name
    std = oxe.standardization(name, declarations)
    lerobot_writer.check_output_free(out, name, force)
    if std.layout in writer.LAYOUTS:
        builder = rlds.open_dataset(path, std, ())
        cameras = tuple(c for c in cameras_of(std) if rlds._lookup(
            builder.info.features["steps"].feature, f"observation/{std.cameras[c]}") is not None)
        builder = rlds.open_dataset(path, std, cameras)
        episodes = ({"vectors": columns_from_fields(std, e["fields"]),
                     "frames": {lerobot.CAMERA_PREFIX + std.cameras[c]: e["frames"][c] for c in cameras},
                     "task": e["task"]} for e in rlds_episodes(builder, std, cameras, split))
        return lerobot_writer.write_episodes(
            episodes, out, name, fps=fps or lerobot_writer.LAYOUT_FPS[std.layout], version=version, codec=codec,
            force=force, finish=lambda root: lerobot_writer.write_statistics(root, std))
    cameras = cameras_of(std)
    builder = pipeline.open_declared_rlds(path, std, cameras)
    rewritten = lerobot_declaration(std)
    out_std = declared.standardization(rewritten, DECLARATION_FILE)
    episodes = ({"vectors": {lerobot_key(p): v for p, v in e["fields"].items()},
                 "frames": {lerobot.CAMERA_PREFIX + std.cameras[c]: e["frames"][c] for c in cameras},
                 "task": e["task"]} for e in rlds_episodes(builder, std, cameras, split))

    def finish(root: Path) -> None:
        lerobot_writer.write_statistics(root, out_std)
        declared.write(root / DECLARATION_FILE, rewritten)

    return lerobot_writer.write_episodes(episodes, out, name, fps=fps or 10, version=version, codec=codec,
                                         force=force, finish=finish)


# ----------------------------------------------------------------------------------------------------
# Command line


def parse_location(text: str, flag: str) -> tuple[str, str]:
    """'lerobot:DIR' / 'rlds:DIR' -> (format, DIR)."""
    kind, _, where = text.partition(":")
    if kind not in FORMATS or not where:
        raise ValueError(f"{flag}={text!r}; expected 'lerobot:DIR' or 'rlds:DIR'.")
    return kind, where


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cronus_jax.data.convert", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--from", dest="source", required=True, help="lerobot:DIR or rlds:DIR[/NAME[/VERSION]]")
    parser.add_argument("--to", dest="target", required=True, help="rlds:OUT or lerobot:OUT (the other format)")
    parser.add_argument("--declarations", default="", help="declaration files (comma-separated) of datasets "
                                                           "outside the registry")
    parser.add_argument("--split", default="train")
    parser.add_argument("--lerobot-version", default="v3.0", choices=("v3.0", "v2.1"))
    parser.add_argument("--video-codec", default="h264", choices=("h264", "av1"))
    parser.add_argument("--fps", type=int, default=0, help="to lerobot: frames per second (0: the layout's rate, "
                                                          "or 10 for a declared dataset)")
    parser.add_argument("--force", action="store_true", help="replace an existing dataset of the same name")
    args = parser.parse_args(argv)
    try:
        (src_kind, src), (dst_kind, dst) = parse_location(args.source, "--from"), parse_location(args.target, "--to")
        if src_kind == dst_kind:
            raise ValueError(f"--from and --to are both {src_kind}; expected one lerobot and one rlds.")
        declarations = declared.load(args.declarations)
        if src_kind == "lerobot":
            path = lerobot_to_rlds(src, dst, declarations=declarations, split=args.split, force=args.force)
        else:
            path = rlds_to_lerobot(src, dst, declarations=declarations, split=args.split,
                                   version=args.lerobot_version, codec=args.video_codec, fps=args.fps or None,
                                   force=args.force)
    except (DatasetError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    statistics = json.loads((path / lerobot.STATISTICS_FILE).read_text())
    print(json.dumps({"dataset": str(path), "format": dst_kind, "episodes": statistics["num_trajectories"],
                      "transitions": statistics["num_transitions"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
