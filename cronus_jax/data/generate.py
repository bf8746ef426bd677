"""Write scripted-expert demonstrations of a simulator suite as an RLDS dataset, or as a LeRobot dataset.

    python -m cronus_jax.data.generate --suite widowx_bridge --episodes 100 --out data/
    python -m cronus_jax.data.generate --suite widowx_bridge --episodes 100 --out data/ --trials demonstration --diverse
    python -m cronus_jax.data.generate --suite widowx_bridge --episodes 100 --out data/ --format lerobot

write `data/sim_widowx_bridge/1.0.0/` (the second from layouts apart from the evaluation trials, in varied
demonstrator styles) in the bridge_dataset layout (google_* suites: fractal layout, libero_*
suites: LIBERO layout), with `dataset_statistics.json`, ready for
`train.py --config.data.source=rlds --config.data.dir=data --config.data.datasets=sim_widowx_bridge:1.0`.
The third writes the LeRobot dataset `data/sim_widowx_bridge/` (codebase v3.0, H.264 video; `--lerobot-version
v2.1`, `--video-codec av1`) of the same layout (cronus_jax/data/lerobot_writer.py), ready for
`train.py --config.data.source=lerobot --config.data.dir=data/sim_widowx_bridge`.

The episodes come from `cronus_jax.sim.rollout.expert_episodes(suite, episodes, seed, image_size)`, which yields
canonical episode dicts (cronus_jax.data.writer): {"images": {camera: (T, H, W, 3) uint8}, "state": (T, P),
"action": (T, 7) in the convention of the dataset the suite mirrors (bridge's gripper in [0, 1], 1 = open),
"instruction": str}. Cameras carry the layout's names
(`image_0` for the WidowX third-person view); a single camera of another name is taken as the primary view.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from typing import Callable, Iterator

ROLLOUT_MODULE = "cronus_jax.sim.rollout"
TRIAL_SETS = ("evaluation", "demonstration")  # cronus_jax.sim.rollout.TRIAL_SETS, without importing MuJoCo
FORMATS = ("rlds", "lerobot")
LEROBOT_VERSIONS = ("v3.0", "v2.1")  # cronus_jax.data.lerobot_writer.VERSIONS
VIDEO_CODECS = ("h264", "av1")  # cronus_jax.data.lerobot_writer.CODECS


class SimulatorUnavailable(RuntimeError):
    """The suite's simulator (cronus_jax.sim.rollout.expert_episodes) is not installed in this checkout."""


def expert_episodes_function(suite: str) -> Callable[..., Iterator[dict]]:
    """`cronus_jax.sim.rollout.expert_episodes`, imported only now (it pulls in MuJoCo/MJX)."""
    try:
        module = importlib.import_module(ROLLOUT_MODULE)
    except ModuleNotFoundError as e:
        if e.name not in (ROLLOUT_MODULE, "cronus_jax.sim"):
            raise  # the simulator exists but one of its own dependencies is missing: that traceback matters
        raise SimulatorUnavailable(f"the simulator for suite {suite!r} is not available ({ROLLOUT_MODULE} does not "
                                   "exist yet); expected it to provide expert_episodes(suite, episodes, seed, "
                                   "image_size).") from None
    function = getattr(module, "expert_episodes", None)
    if function is None:
        raise SimulatorUnavailable(f"the simulator for suite {suite!r} is not available ({ROLLOUT_MODULE} has no "
                                   "expert_episodes(suite, episodes, seed, image_size)).")
    return function


def layout_cameras(episodes: Iterator[dict], primary: str, cameras: tuple[str, ...]) -> Iterator[dict]:
    """The layout's camera names are the contract, but a simulator names its cameras its own way. Names the
    layout has are kept; an episode with a single camera of another name has it as its primary view (the
    WidowX suite's '3rd_view' is bridge's image_0). Anything else reaches the writer, which names the problem."""
    for episode in episodes:
        images = episode.get("images")
        if isinstance(images, dict) and len(images) == 1 and not set(images) <= set(cameras):
            episode = {**episode, "images": {primary: next(iter(images.values()))}}
        yield episode


def generate(suite: str, episodes: int, out: str, *, seed: int = 0, image_size: int = 256,
             force: bool = False, tasks: tuple[str, ...] | None = None, batch_size: int = 16,
             max_steps: int | None = None, trials: str = "evaluation", diverse: bool = False,
             data_format: str = "rlds", lerobot_version: str = "v3.0", video_codec: str = "h264") -> dict:
    """Roll out the suite's experts and write them; returns a summary (path, episodes, transitions).
    `trials` ("evaluation" or "demonstration") and `diverse` choose the layouts and the demonstrator styles
    (``expert_episodes``); demonstration trials keep the evaluation trials out of the training data. `data_format`
    "lerobot" writes a LeRobot dataset (`lerobot_version`, `video_codec`) instead of RLDS."""
    from cronus_jax.data import oxe

    layout = oxe.layout_for_suite(suite)  # checks the suite before anything is imported or simulated
    if episodes < 1:
        raise ValueError(f"--episodes={episodes} must be >= 1.")
    if image_size < 1:
        raise ValueError(f"--image-size={image_size} must be >= 1.")
    if trials not in TRIAL_SETS:
        raise ValueError(f"--trials={trials!r}; expected one of {', '.join(TRIAL_SETS)}.")
    for flag, value, choices in (("format", data_format, FORMATS), ("video-codec", video_codec, VIDEO_CODECS),
                                 ("lerobot-version", lerobot_version, LEROBOT_VERSIONS)):
        if value not in choices:
            raise ValueError(f"--{flag}={value!r}; expected one of {', '.join(choices)}.")
    name = oxe.generated_dataset_name(suite)
    rollouts = expert_episodes_function(suite)
    from cronus_jax.data import lerobot_writer, rlds, writer  # TensorFlow, only once there is something to write

    if data_format == "lerobot":
        lerobot_writer.check_output_free(out, name, force)
    else:
        writer.check_output_free(out, layout, name, force)
    spec = writer.layout(layout)
    options = {"tasks": tuple(tasks)} if tasks else {}
    if max_steps:
        options["max_steps"] = int(max_steps)
    if trials != "evaluation":  # passed only when asked for: the defaults reach simulators that predate them
        options["trials"] = trials
    if diverse:
        options["diverse"] = True
    stream = layout_cameras(rollouts(suite, episodes, seed, image_size, batch_size=batch_size, **options),
                            spec.required_cameras[0], spec.cameras)
    if data_format == "lerobot":
        path = lerobot_writer.write_layout(stream, layout, out, name=name, version=lerobot_version,
                                           codec=video_codec, force=force)
    else:
        path = writer.write_dataset(stream, layout, out, name=name, force=force)
    statistics = json.loads((path / rlds.STATISTICS_FILE).read_text())
    return {"dataset": str(path), "name": name, "layout": layout, "format": data_format,
            "episodes": statistics["num_trajectories"], "transitions": statistics["num_transitions"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cronus_jax.data.generate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", required=True, help="widowx_bridge, google_<task> or libero_<suite>")
    parser.add_argument("--episodes", type=int, required=True)
    parser.add_argument("--out", required=True, help="the data directory; the dataset goes in OUT/sim_<suite>/")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=256, help="rendered frame size (the OXE copies: 256)")
    parser.add_argument("--force", action="store_true", help="replace an existing dataset of the same name")
    parser.add_argument("--tasks", default="", help="comma-separated tasks of the suite (default: all)")
    parser.add_argument("--batch-size", type=int, default=16, help="trials simulated together")
    parser.add_argument("--max-steps", type=int, default=0, help="simulate at most this many steps (0: the episode)")
    parser.add_argument("--trials", default="evaluation", choices=TRIAL_SETS,
                        help="the suite's evaluation trials, or demonstration trials drawn apart from them")
    parser.add_argument("--diverse", action="store_true",
                        help="vary the expert's speed, hover height and hand noise, and push it off course in some "
                             "episodes (it records its clean commands)")
    parser.add_argument("--format", default="rlds", choices=FORMATS,
                        help="rlds: OUT/sim_<suite>/<version>/ (TFDS); lerobot: OUT/sim_<suite>/ (LeRobot dataset)")
    parser.add_argument("--lerobot-version", default="v3.0", choices=LEROBOT_VERSIONS,
                        help="--format lerobot: the codebase version (v3.0 aggregates episodes per file)")
    parser.add_argument("--video-codec", default="h264", choices=VIDEO_CODECS,
                        help="--format lerobot: the cameras' codec")
    args = parser.parse_args(argv)
    from cronus_jax.data import DatasetError

    try:
        summary = generate(args.suite, args.episodes, args.out, seed=args.seed, image_size=args.image_size,
                           force=args.force, tasks=tuple(t for t in args.tasks.split(",") if t),
                           batch_size=args.batch_size, max_steps=args.max_steps or None, trials=args.trials,
                           diverse=args.diverse, data_format=args.format, lerobot_version=args.lerobot_version,
                           video_codec=args.video_codec)
    except (SimulatorUnavailable, DatasetError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
