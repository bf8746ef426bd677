"""The closed-loop experiment: demonstrations -> stage 1 -> multi-frame and single-frame post-training -> both
policies evaluated on the same trials, clean and under SimplerEnv-OR disturbances -> one report.

    python -m cronus_jax.experiments.closed_loop --suite widowx_bridge --out runs/closed_loop   # small, on a GPU
    python -m cronus_jax.experiments.closed_loop --out runs/cl_cpu --variant tiny --demos 12 \\
        --pretrain_steps 20 --post_train_steps 20 --trials_per_task 1 --max_steps 6              # a CPU smoke run

Stages, in order (`--stages` picks some; each resumes from what it left in --out):
  demos        N scripted demonstrations on random trials (never the evaluation grid), with demonstrator styles
               and DART-style pushes under --diverse, kept as arrays (`data.sim_reader=arrays`: no TensorFlow);
  pretrain     stage 1, discrete action tokens on one frame;
  multi_frame  stage 2 with M frames (default 4) from stage 1's backbone;
  single_frame the same recipe with M = 1, on the same data for the same steps: the baseline;
  evaluate     each policy on the suite's evaluation trials, clean and under every --settings disturbance,
               identical trials and disturbances for both;
  report       report.md (the paper's table form, with 95% intervals), summary.json, plots, videos.

A training stage resumes from its own checkpoints; an evaluated policy's results are kept in
eval/<policy>/trials.json and not run again. `--time_limit_s` stops a run after that many seconds: a training
stage saves its step and the run exits, so one long experiment can be split across invocations of the same
command. A trial's outcome depends on (seed, trial id, checkpoint, settings) alone, never on the batch.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cronus_jax.evaluation.intervals import paired_difference, r_score_interval, wilson_interval

STAGES = ("demos", "pretrain", "multi_frame", "single_frame", "evaluate", "report")
POLICIES = ("multi_frame", "single_frame")
CHECKPOINT_EVERY = 500
DEFAULT_SETTINGS = "clean,full_occlusion:1:1,frame_dropping:1:1,partial_occlusion:1:1"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m cronus_jax.experiments.closed_loop", description=__doc__.split("\n")[0])
    p.add_argument("--suite", default="widowx_bridge")
    p.add_argument("--out", required=True, help="the experiment's directory: data, checkpoints, results, report")
    p.add_argument("--variant", default="small", help="model size (configs' variants: tiny, small, ...)")
    p.add_argument("--stages", default=",".join(STAGES), help=f"comma list of {', '.join(STAGES)}")
    p.add_argument("--demos", type=int, default=1000, help="demonstration episodes")
    p.add_argument("--tasks", default="", help="only these tasks of the suite (comma list; default all)")
    p.add_argument("--diverse", action="store_true",
                   help="demonstrator styles and DART-style pushes (the bridge layout relabels actions from reached "
                        "states, so pushes are learnt as actions there)")
    p.add_argument("--frames", type=int, default=4, help="M of the multi-frame policy")
    p.add_argument("--pretrain_steps", type=int, default=2000)
    p.add_argument("--post_train_steps", type=int, default=3000)
    p.add_argument("--batch_size", type=int, default=0, help="training batch (0: the variant's)")
    p.add_argument("--lr", type=float, default=0.0, help="learning rate (0: the variant's)")
    p.add_argument("--backbone_lr_scale", type=float, default=0.1,
                   help="stage 2's backbone lr relative to the decoder's, so stage 1's features are kept")
    p.add_argument("--settings", default=DEFAULT_SETTINGS, help="evaluation settings (eval.py --settings syntax)")
    p.add_argument("--trials_per_task", type=int, default=0, help="first N evaluation trials per task (0: all)")
    p.add_argument("--max_steps", type=int, default=0, help="cut episodes to this many steps (0: the suite's)")
    p.add_argument("--eval_batch", type=int, default=0, help="trials per compiled batch (0: 1 on CPU, all elsewhere)")
    p.add_argument("--image_size", type=int, default=0,
                   help="frame size of the renderer and the model, a multiple of 14 (0: the variant's)")
    p.add_argument("--eval_crop", type=float, default=0.0,
                   help="centre crop kept at evaluation (0: the training augmentation's crop area, so that "
                        "evaluation frames have the scale the policy was trained on)")
    p.add_argument("--snapshots", default="",
                   help="comma list of stage-2 steps whose multi-frame checkpoints are kept and evaluated on the "
                        "clean trials: the report's success against training steps")
    p.add_argument("--clip_denoised", action="store_true", help="clip DDIM's predicted clean chunk to [-1, 1]")
    p.add_argument("--videos", type=int, default=4, help="trials of the multi-frame policy filmed into videos/")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time_limit_s", type=float, default=0.0, help="stop after this many seconds (0: no limit)")
    args = p.parse_args(argv)
    check_args(args)
    return args


def check_args(args: argparse.Namespace) -> None:
    from cronus_jax.model.config import ConfigError

    unknown = [s for s in args.stages.split(",") if s and s not in STAGES]
    if unknown:
        raise ConfigError(f"--stages has {', '.join(unknown)}; expected some of {', '.join(STAGES)}.")
    for name in ("demos", "frames", "pretrain_steps", "post_train_steps"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name}={getattr(args, name)} must be >= 1.")
    if args.frames < 2:
        raise ConfigError(f"--frames={args.frames} must be >= 2: the single-frame baseline is the M = 1 policy.")
    for name in ("batch_size", "trials_per_task", "max_steps", "eval_batch", "videos"):
        if getattr(args, name) < 0:
            raise ConfigError(f"--{name}={getattr(args, name)} must be >= 0.")
    if args.backbone_lr_scale < 0:
        raise ConfigError(f"--backbone_lr_scale={args.backbone_lr_scale} must be >= 0.")
    if args.image_size < 0 or args.image_size % 14:
        raise ConfigError(f"--image_size={args.image_size} must be 0 (the variant's) or a positive multiple of 14, "
                          "the patch size.")
    if not 0.0 <= args.eval_crop <= 1.0:
        raise ConfigError(f"--eval_crop={args.eval_crop} must be in (0, 1], or 0 for the training crop's area.")
    snapshot_steps(args)


def snapshot_steps(args: argparse.Namespace) -> tuple[int, ...]:
    """--snapshots as sorted steps, each below --post_train_steps."""
    from cronus_jax.model.config import ConfigError

    try:
        steps = sorted({int(s) for s in args.snapshots.split(",") if s.strip()})
    except ValueError:
        raise ConfigError(f"--snapshots={args.snapshots!r}; expected a comma list of step numbers.") from None
    bad = [s for s in steps if s <= 0 or s >= args.post_train_steps]
    if bad:
        raise ConfigError(f"--snapshots has {bad}; expected steps between 1 and --post_train_steps="
                          f"{args.post_train_steps} (excluded).")
    return tuple(steps)


# ----------------------------------------------------------------------------------------------------
# Training stages


def data_config(config: Any, args: argparse.Namespace) -> Any:
    """The demonstrations every stage reads: random trials (diverse demonstrators under --diverse), as arrays."""
    d = config.data
    d.source, d.sim_reader, d.sim_trials, d.sim_diverse = "sim", "arrays", "demonstration", args.diverse
    d.episodes, d.sim_suite, d.sim_tasks, d.seed = args.demos, args.suite, args.tasks, args.seed
    d.dir = str(Path(args.out) / "demos")
    d.sim_max_steps = 0  # the whole episode: a push can leave the demonstrator far from done at step 40
    if args.batch_size:
        d.batch_size = args.batch_size
    return config


def stage_config(stage: str, args: argparse.Namespace, frames: int = 1) -> Any:
    from cronus_jax.train.config import base_config

    config = data_config(base_config("pretrain" if stage == "pretrain" else "post_train", args.variant), args)
    config.seed = args.seed
    if args.lr:
        config.optim.lr = args.lr
    if args.image_size:
        config.model.siglip.image_size = config.model.dino.image_size = args.image_size
        config.data.sim_image_size = args.image_size
    config.train.log_every = 50
    config.train.checkpoint_every = math.gcd(CHECKPOINT_EVERY, *snapshot_steps(args))  # saves at every snapshot
    config.train.keep_last = 1
    if stage == "pretrain":
        config.model.num_past_frames = 0
        config.train.steps = args.pretrain_steps
    else:
        config.model.num_past_frames = frames - 1
        config.train.steps = args.post_train_steps
        config.init.checkpoint = str(Path(args.out) / "pretrain")
        config.init.parts = ("backbone",)  # the decoder starts fresh, as in the paper's post-training
        config.optim.lr_scales = f"backbone={args.backbone_lr_scale:g}"
        snapshots = snapshot_steps(args)
        if snapshots and stage == "multi_frame":
            config.train.keep_every = math.gcd(*snapshots)  # orbax keeps every step divisible by it
    config.optim.warmup_steps = min(int(config.optim.warmup_steps), config.train.steps // 10)
    return config


def last_logged(workdir: Path) -> dict[str, Any]:
    """The last line of a workdir's metrics.jsonl ({} if it has none)."""
    path = workdir / "metrics.jsonl"
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()] if path.is_file() else []
    return json.loads(lines[-1]) if lines else {}


def trained_steps(workdir: Path) -> int:
    return int(last_logged(workdir).get("step", 0))


def train_stage(stage: str, args: argparse.Namespace, deadline: "Deadline") -> bool:
    """Train (or resume) one stage; True when it reached its last step."""
    from cronus_jax.train.loop import train

    frames = {"pretrain": 1, "multi_frame": args.frames, "single_frame": 1}[stage]
    config = stage_config(stage, args, frames)
    workdir = Path(args.out) / stage
    if trained_steps(workdir) >= config.train.steps:
        log(f"{stage}: already trained ({trained_steps(workdir)} steps in {workdir})")
        return True
    log(f"{stage}: {config.train.steps} steps of {args.variant}, M={frames}, batch {config.data.batch_size}")
    with deadline.armed():
        train(config, workdir, progress=sys.stderr.isatty())
    return trained_steps(workdir) >= config.train.steps


def make_demos(args: argparse.Namespace) -> Path:
    """Generate (once) the demonstrations the training stages read."""
    from cronus_jax.data import resident
    from cronus_jax.model.config import CronusConfig

    config = stage_config("pretrain", args)
    d = config.data
    tasks = tuple(t for t in str(d.sim_tasks).split(",") if t)
    arrays, _, path = resident.ensure_demo_arrays(
        d.dir, d.sim_suite, tasks, int(d.episodes), int(d.sim_image_size),
        CronusConfig.from_dict(config.model).image_size,
        int(d.seed), int(d.sim_max_steps), d.sim_trials, bool(d.sim_diverse))
    log(f"demos: {len(arrays.episode_lengths)} episodes, {len(arrays.step_episode)} steps")
    return path


# ----------------------------------------------------------------------------------------------------
# Evaluation


def eval_crop_area(args: argparse.Namespace) -> float:
    """The centre crop evaluation keeps: --eval_crop, or the area of the training augmentation's random crop (the
    scale the policy saw; OpenVLA's and Octo's rule), or the whole frame where training did not augment."""
    from cronus_jax.data.resident import CROP_SCALE

    if args.eval_crop:
        return args.eval_crop
    return CROP_SCALE if stage_config("multi_frame", args, args.frames).data.augment else 1.0


def evaluate_policy(name: str, args: argparse.Namespace, step: int | None = None, settings_text: str | None = None
                    ) -> Path:
    """Run one trained policy (its latest checkpoint, or `step`'s) over the sweep of `settings_text` (default
    --settings); kept if already there -> its trials.json."""
    from cronus_jax import robustness
    from cronus_jax.evaluation import policy_loop
    from cronus_jax.evaluation.provenance import provenance_record
    from cronus_jax.evaluation.report import write_report
    from cronus_jax.evaluation.sweep import actions_digests, pick_video_runs, plan_runs, trial_records, write_videos
    from cronus_jax.inference.settings import InferenceSettings
    from cronus_jax.sim import rollout
    from cronus_jax.sim.env import ManipulationEnv
    from cronus_jax.sim.tasks import make_task

    out = Path(args.out) / "eval" / (name if step is None else f"{name}@{step}")
    if (out / "trials.json").is_file():
        return out / "trials.json"
    inference = InferenceSettings(clip_denoised=args.clip_denoised, crop_area=eval_crop_area(args))
    at_step = {} if step is None else {"step": step}
    policy = policy_loop.load_policy(str(Path(args.out) / name), settings=inference, **at_step)
    env = ManipulationEnv(make_task(args.suite), render_images=True, image_size=policy.config.image_size)
    settings = robustness.parse_settings(settings_text or args.settings)
    tasks = [t for t in args.tasks.split(",") if t] or None
    runs = plan_runs(env, settings, args.trials_per_task, tasks)
    trials = [robustness.Trial(r["task"], r["setting"], r["episode"]) for r in runs]
    # A snapshot films what the final evaluation films but keeps no video: the same program, so it is not compiled again.
    filmed = pick_video_runs(runs, args.videos) if name == "multi_frame" and args.videos else []
    provenance = provenance_record(suite=args.suite, trial_ids=[t.id for t in trials], seed=args.seed,
                                   flags={**experiment_flags(args), "policy": name, "step": step},
                                   policy=policy, checkpoint=str(Path(args.out) / name),
                                   unnorm_key_chosen_by="only dataset" if policy.unnorm_key else None)
    start = time.time()
    result = rollout.run_suite(
        env, policy_loop.learned_policy(policy, env), seed=args.seed,
        batch_size=args.eval_batch or rollout.default_batch_size(len(runs)),
        trial_ids=np.asarray([r["env_trial"] for r in runs]),
        extra={"disturbance": robustness.trial_configs(trials, args.seed)}, max_steps=args.max_steps or None,
        record=("delivered",) if filmed else (), record_runs=np.asarray(filmed) if filmed else None,
        keep_actions=True)
    log(f"evaluate {name}: {len(runs)} trials in {time.time() - start:.0f} s (compilation included)")
    write_report(trial_records(runs, result, args.seed), out, title=f"{name} on SimplerEnv-OR ({args.suite})",
                 model_name=name, provenance=provenance, actions_digests=actions_digests(result))
    if filmed and step is None:
        write_videos(env, runs, filmed, result["delivered"], str(Path(args.out) / "videos"), f"{name}_")
    return out / "trials.json"


HELD_OUT_SEED_OFFSET = 1000  # held-out demonstrations: other random trials than the training set's


def held_out_demos(args: argparse.Namespace) -> Any:
    """A tenth as many demonstrations as the training set (at least 2), on other random trials, as arrays."""
    from cronus_jax.data import resident
    from cronus_jax.model.config import CronusConfig

    d = stage_config("pretrain", args).data
    tasks = tuple(t for t in str(d.sim_tasks).split(",") if t)
    arrays, name, _ = resident.ensure_demo_arrays(
        d.dir, d.sim_suite, tasks, max(2, args.demos // 10), int(d.sim_image_size),
        CronusConfig.from_dict(stage_config("pretrain", args).model).image_size,
        args.seed + HELD_OUT_SEED_OFFSET, int(d.sim_max_steps), d.sim_trials, bool(d.sim_diverse))
    return arrays, name


def open_loop_error(name: str, args: argparse.Namespace, sets: dict[str, Any], dataset: str, rows: int = 256
                    ) -> dict[str, dict[str, float]]:
    """A trained policy's sampled chunks against the demonstrations' on `rows` steps of each of `sets` ({name:
    arrays}), in the actions normalised by the policy's own statistics, with evaluation's crop and sampler -> per set:
    the mean absolute error of the first action's motion dims and of the whole chunk's, and how often the first
    gripper command agrees."""
    import jax
    import jax.numpy as jnp

    from cronus_jax.data import oxe, resident
    from cronus_jax.evaluation import policy_loop
    from cronus_jax.inference.frames import model_frames
    from cronus_jax.inference.settings import InferenceSettings
    from cronus_jax.model import cronus

    policy = policy_loop.load_policy(str(Path(args.out) / name), settings=InferenceSettings(
        clip_denoised=args.clip_denoised, crop_area=eval_crop_area(args)))
    config = policy.config
    normalizer = resident.window_normalizer(policy.unnorm_statistics, oxe.standardization(dataset))
    sample_kwargs = policy.settings.sample_kwargs(config)

    @jax.jit  # one program for every set, where op-by-op dispatch compiles each operation on its own
    def sample(params, frames, ids, mask, keys):
        chunk = cronus.frame_features(policy.model, params, frames, ids, mask)
        return cronus.sample_actions(policy.model, params, chunk, keys, **sample_kwargs)

    def errors(arrays: Any) -> dict[str, float]:
        steps = np.random.default_rng(args.seed).choice(arrays.num_steps, min(rows, arrays.num_steps), replace=False)
        w = resident.sample_windows(arrays, jnp.asarray(steps), config.num_frames, config.decoder.chunk_length,
                                    normalizer)
        ids, mask = policy.prompt([arrays.instructions[int(i)] for i in np.asarray(w.instruction)])
        b, m = w.images.shape[:2]
        frames = model_frames(w.images.reshape((b * m,) + w.images.shape[2:]), config.image_size,
                              policy.settings.crop_area).reshape((b, m, config.image_size, config.image_size, 3))
        keys = jax.random.split(jax.random.key(args.seed), b)
        sampled = np.asarray(sample(policy.params, frames, jnp.asarray(ids), jnp.asarray(mask, bool), keys),
                             np.float32)
        error = np.abs(sampled - np.asarray(w.actions))
        real = np.asarray(w.action_pad_mask)
        opened = lambda g: g > 0.5  # noqa: E731 - the gripper's open state, as the WidowX command reads it
        return {"first_action_mae": float(error[:, 0, :-1].mean()),
                "chunk_mae": float(error[..., :-1][real].mean()),
                "first_gripper_agreement": float(np.mean(opened(sampled[:, 0, -1])
                                                         == opened(np.asarray(w.actions)[:, 0, -1])))}

    return {which: errors(arrays) for which, arrays in sets.items()}


def open_loop_errors(args: argparse.Namespace) -> Path:
    """Each policy's open-loop error on its training demonstrations and on held-out ones -> eval/open_loop.json
    (kept if there): a small error on both and a low success points to covariate shift in closed loop, a small
    training and a large held-out error to overfitting, large errors on both to underfitting."""
    from cronus_jax.data import resident

    path = Path(args.out) / "eval" / "open_loop.json"
    if path.is_file():
        return path
    train_arrays = resident.load_arrays(make_demos(args))
    held_out, dataset = held_out_demos(args)
    rows = min(256, train_arrays.num_steps, held_out.num_steps)  # one shape for both sets: one program a policy
    sets = {"training": train_arrays, "held_out": held_out}
    errors = {name: open_loop_error(name, args, sets, dataset, rows) for name in POLICIES}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(errors, indent=1))
    return path


# ----------------------------------------------------------------------------------------------------
# Statistics and the report


def experiment_flags(args: argparse.Namespace) -> dict[str, Any]:
    """The arguments that decide the experiment's results (not where it writes, which stages, or its time limit)."""
    return {k: v for k, v in vars(args).items() if k not in ("out", "stages", "time_limit_s")}


def policy_summary(records: list) -> dict[str, Any]:
    """{clean_success, ci95, trials, per_task, success: {setting: rate}, r_score: {setting: value},
    r_score_ci95: {setting: [low, high]}} of one policy's trial results."""
    by_setting: dict[str, list] = {}
    for r in records:
        by_setting.setdefault(r.setting.name, []).append(r)
    clean = np.asarray([r.success for r in by_setting.get("clean", [])], bool)
    k, n = int(clean.sum()), len(clean)
    out: dict[str, Any] = {"clean_success": k / n if n else None, "ci95": list(wilson_interval(k, n)), "trials": n,
                           "per_task": {}, "success": {}, "success_ci95": {}, "r_score": {}, "r_score_ci95": {}}
    for r in by_setting.get("clean", []):
        out["per_task"].setdefault(r.task, []).append(r.success)
    out["per_task"] = {t: float(np.mean(v)) for t, v in out["per_task"].items()}
    for name, rows in by_setting.items():
        s = np.asarray([r.success for r in rows], bool)
        out["success"][name] = float(s.mean())
        out["success_ci95"][name] = list(wilson_interval(int(s.sum()), len(s)))
        if name != "clean":
            out["r_score"][name] = 100 * float(s.mean()) / (k / n) if k else None
            out["r_score_ci95"][name] = r_score_interval(clean, s)
    return out


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _interval(ci: Sequence[float] | None, scale: float = 100) -> str:
    return "-" if ci is None else f"[{scale * ci[0]:.1f}, {scale * ci[1]:.1f}]"


def success_by_step(args: argparse.Namespace, final: dict[str, Any]) -> list[dict[str, Any]]:
    """The multi-frame policy's clean success at each --snapshots step and at the last step, with Wilson intervals."""
    from cronus_jax.evaluation.report import read_trials

    rows = []
    for step in snapshot_steps(args):
        clean = [r.success for r in read_trials(Path(args.out) / "eval" / f"multi_frame@{step}" / "trials.json")
                 if r.setting.name == "clean"]
        rows.append({"step": step, "clean_success": float(np.mean(clean)), "trials": len(clean),
                     "ci95": list(wilson_interval(int(np.sum(clean)), len(clean)))})
    rows.append({"step": args.post_train_steps, "clean_success": final["clean_success"], "trials": final["trials"],
                 "ci95": final["ci95"]})
    return rows


def steps_table(rows: list[dict[str, Any]]) -> list[str]:
    if len(rows) < 2:
        return []
    lines = ["", "## Success against training steps (multi-frame, clean)", "",
             "| stage-2 step | clean success | trials |", "|---|---|---|"]
    return lines + [f"| {r['step']} | {_pct(r['clean_success'])} {_interval(r['ci95'])} | {r['trials']} |" for r in rows]


def open_loop_table(errors: dict[str, Any] | None) -> list[str]:
    if not errors:
        return []
    lines = ["", "## Open-loop error on demonstrations (normalised actions)", "",
             "| policy | demonstrations | first-action MAE | chunk MAE | first gripper agrees |", "|---|---|---|---|---|"]
    for name, by_set in errors.items():
        for which, e in by_set.items():
            lines.append(f"| {name} | {which.replace('_', '-')} | {e['first_action_mae']:.3f} | {e['chunk_mae']:.3f} | "
                         f"{_pct(e['first_gripper_agreement'])}% |")
    return lines


def report_markdown(summary: dict[str, Any], args: dict[str, Any]) -> str:
    m, s = summary["multi_frame"], summary["single_frame"]
    lines = [f"# Closed loop on {args['suite']}: multi-frame (M = {args['frames']}) against single-frame",
             "",
             f"`{args['variant']}` trained from scratch on {args['demos']} demonstrations (random trials, never the "
             f"evaluation grid): stage 1 for {args['pretrain_steps']} steps, then stage 2 for "
             f"{args['post_train_steps']} steps each. Every rate is over the same trials and disturbances for both "
             "policies, with its 95% interval (Wilson for rates, bootstrap over trials for R-Scores).", "",
             "## Clean success by task", "", "| task | multi-frame | single-frame |", "|---|---|---|"]
    for task in m["per_task"]:
        lines.append(f"| {task} | {_pct(m['per_task'][task])} | {_pct(s['per_task'].get(task))} |")
    lines.append(f"| **mean** ({m['trials']} trials) | **{_pct(m['clean_success'])}** {_interval(m['ci95'])} | "
                 f"**{_pct(s['clean_success'])}** {_interval(s['ci95'])} |")
    lines += ["", "## SimplerEnv-OR: success rate and R-Score per disturbance", "",
              "| setting | SR multi | SR single | R-Score multi | R-Score single | R-Score difference |",
              "|---|---|---|---|---|---|"]
    for name in m["success"]:
        if name == "clean":
            continue
        rm, rs = m["r_score"].get(name), s["r_score"].get(name)
        diff = "-" if rm is None or rs is None else f"{rm - rs:+.1f}"
        lines.append(f"| {name} | {_pct(m['success'][name])} {_interval(m['success_ci95'][name])} | "
                     f"{_pct(s['success'].get(name))} {_interval(s['success_ci95'].get(name))} | "
                     f"{'-' if rm is None else f'{rm:.1f}'} {_interval(m['r_score_ci95'].get(name), 1)} | "
                     f"{'-' if rs is None else f'{rs:.1f}'} {_interval(s['r_score_ci95'].get(name), 1)} | {diff} |")
    p = summary["paired_clean_difference"]
    lines += ["", f"Paired clean difference (multi - single): {100 * p['difference']:+.1f} points, 95% interval "
              f"{_interval(p['ci95'])}."]
    lines += steps_table(m.get("by_step", []))
    lines += open_loop_table(summary.get("open_loop"))
    lines += ["", "## Training", "",
              "| stage | steps | final loss |", "|---|---|---|"]
    for stage, row in summary["training"].items():
        lines.append(f"| {stage} | {row['step']} | {row['loss']:.4f} |")
    lines += ["", f"Command: `python -m cronus_jax.experiments.closed_loop {args['command']}`", ""]
    return "\n".join(lines)


def plot_summary(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary["multi_frame"]["success"])
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 2, 3.2))
    for offset, key in ((-0.2, "multi_frame"), (0.2, "single_frame")):
        rates = [summary[key]["success"].get(n, 0.0) for n in names]
        ci = [summary[key]["success_ci95"].get(n, [r, r]) for n, r in zip(names, rates)]
        err = np.abs(np.asarray(ci).T - np.asarray(rates)) * 100
        ax.bar(x + offset, 100 * np.asarray(rates), 0.4, yerr=err, capsize=3, label=key.replace("_", "-"))
    ax.set_xticks(x, names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_summary(args: argparse.Namespace) -> Path:
    from cronus_jax.evaluation.report import read_trials

    out = Path(args.out)
    records = {name: read_trials(out / "eval" / name / "trials.json") for name in POLICIES}
    summary: dict[str, Any] = {name: policy_summary(records[name]) for name in POLICIES}
    key = lambda r: (r.setting.name, r.trial_id)  # noqa: E731 - the same trial under the same setting
    single = {key(r): r.success for r in records["single_frame"]}
    pairs = [(r.success, single[key(r)]) for r in records["multi_frame"]
             if r.setting.name == "clean" and key(r) in single]
    a, b = (np.asarray(v, bool) for v in zip(*pairs)) if pairs else (np.zeros(0, bool), np.zeros(0, bool))
    summary["paired_clean_difference"] = paired_difference(a, b) if pairs else {"difference": 0.0, "ci95": [0.0, 0.0]}
    summary["training"] = {stage: {"step": int(last["step"]), "loss": float(last["loss"])}
                           for stage, last in ((s, last_logged(out / s)) for s in ("pretrain",) + POLICIES)}
    meta = experiment_flags(args)
    meta["command"] = " ".join(sys.argv[1:]) if sys.argv[1:] else f"--out {args.out}"
    summary["experiment"] = meta
    summary["provenance"] = {name: json.loads((out / "eval" / name / "summary.json").read_text()).get("provenance")
                             for name in POLICIES}  # each policy's record, as its evaluation wrote it
    summary["multi_frame"]["by_step"] = success_by_step(args, summary["multi_frame"])
    open_loop = out / "eval" / "open_loop.json"
    summary["open_loop"] = json.loads(open_loop.read_text()) if open_loop.is_file() else None
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "report.md").write_text(report_markdown(summary, meta))
    plot_summary(summary, out / "success_by_setting.png")
    return out / "report.md"


# ----------------------------------------------------------------------------------------------------
# Running it


class Deadline:
    """`--time_limit_s`: past it, SIGTERM to this process, which the training loop turns into save-and-return."""

    def __init__(self, seconds: float):
        self.end = time.time() + seconds if seconds > 0 else None

    def passed(self) -> bool:
        return self.end is not None and time.time() >= self.end

    @contextlib.contextmanager
    def armed(self):
        timer = None
        if self.end is not None:
            timer = threading.Timer(max(self.end - time.time(), 0.0), lambda: os.kill(os.getpid(), signal.SIGTERM))
            timer.daemon = True
            timer.start()
        try:
            yield
        finally:
            if timer is not None:
                timer.cancel()


def log(message: str) -> None:
    print(f"[closed_loop] {message}", file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = [s for s in STAGES if s in args.stages.split(",")]
    deadline = Deadline(args.time_limit_s)
    for stage in chosen:
        if deadline.passed():
            log(f"time limit reached before {stage}; run the same command again to go on")
            return 0
        start = time.time()
        if stage == "demos":
            log(f"demos: {make_demos(args)}")
        elif stage in ("pretrain",) + POLICIES:
            if not train_stage(stage, args, deadline):
                log(f"{stage} stopped at step {trained_steps(out / stage)} (time limit); run the same command again")
                return 0
        elif stage == "evaluate":
            ready = [name for name in POLICIES if trained_steps(out / name) >= args.post_train_steps]
            for name in ready:  # a policy trained in full, so that one can be evaluated before the other is trained
                evaluate_policy(name, args)
            if "multi_frame" in ready:
                for step in snapshot_steps(args):
                    evaluate_policy("multi_frame", args, step, "clean")
            if len(ready) < len(POLICIES):
                log(f"evaluate: only {', '.join(ready) or 'none'} trained so far; run the same command again")
                return 0
            log(f"open-loop errors: {open_loop_errors(args)}")
        else:
            log(f"report: {write_summary(args)}")
        log(f"{stage} done in {time.time() - start:.0f} s")
    return 0


if __name__ == "__main__":
    from cronus_jax.cli import run_plain

    run_plain(main)
