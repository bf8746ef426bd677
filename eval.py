"""Evaluation entry point: batched MJX rollouts of a policy over a task suite, or the SimplerEnv-OR benchmark.

    python eval.py --policy expert --suite widowx_bridge            # all 96 trials, scripted experts
    python eval.py --policy random --suite widowx_bridge --trials_per_task 4 --out runs/eval_random
    python eval.py --checkpoint bundle/ --suite widowx_bridge --out runs/eval
    python eval.py --checkpoint runs/tiny --benchmark simplerenv_or --out runs/or   # 25 settings x 96 trials

`--checkpoint` takes an exported bundle, a converted official checkpoint or a training workdir. Every
batch of trials runs as one jitted program (vmap over trials, lax.scan over control steps): render,
disturb, policy step (FIFO, DDIM + guidance, ensemble or chunk), unnormalise, gripper post-processing,
controller, physics, success check. It prints a per-task table; its last line is a JSON summary
``{"<task>": {"success": rate, "grasp": rate, "trials": n}, ...}`` (for the benchmark also
``"simplerenv_or"`` with the R-Score totals). ``--out`` writes trials.json (with each trial's actions_digest),
summary.json and report.md (with 95% intervals and the provenance record), plots, and ``--videos`` MP4/GIF files
of the frames the policy saw. ``--rerun DIR/summary.json`` runs that evaluation again from its record and checks
that every trial's success and actions_digest come out the same.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from absl import flags

from cronus_jax.cli import run
from cronus_jax.evaluation.sweep import actions_digests, pick_video_runs, plan_runs, trial_records, write_videos
from cronus_jax.model.config import DIT_KERNELS, ConfigError

POLICIES = ("expert", "random")
BENCHMARKS = ("simplerenv_or",)

flags.DEFINE_string("policy", "expert", f"baseline policy, one of {POLICIES} (ignored with --checkpoint)")
flags.DEFINE_string("checkpoint", None, "a trained policy: exported bundle, converted checkpoint or training workdir")
flags.DEFINE_string("suite", "widowx_bridge", "task suite")
flags.DEFINE_string("benchmark", None, f"one of {BENCHMARKS}: clean + every disturbance setting over the suite")
flags.DEFINE_string("settings", "all", "benchmark settings: 'all', 'clean', '<type>', '<type>:<ratio>', comma list")
flags.DEFINE_list("tasks", [], "only these tasks of the suite (default: all)")
flags.DEFINE_integer("max_steps", 0, "cut every episode to this many control steps (0: the suite's lengths; smoke runs)")
flags.DEFINE_integer("trials_per_task", 0, "run the first N trials of each task (0: all; per setting for a benchmark)")
flags.DEFINE_integer("batch_size", 0, "trials per compiled batch; 0: 1 on CPU (batching slows the MJX step down\n"
                     "there, see BENCHMARKS.md) and 256 on an accelerator")
flags.DEFINE_integer("seed", 0, "seed of every random draw (per trial: folded with the trial id)")
flags.DEFINE_string("out", None, "directory for trials.json, summary.json, report.md, plots and videos")
flags.DEFINE_bool("progress", True, "show a progress bar")
flags.DEFINE_string("camera", None, "camera the policy sees (default: the suite's first)")
flags.DEFINE_integer("sample_steps", 10, "DDIM steps")
flags.DEFINE_float("guidance_scale", 1.5, "classifier-free guidance scale")
flags.DEFINE_bool("release_guidance", False, "guide only the first action_dim chunk steps, as the official release")
flags.DEFINE_enum("execution", "ensemble", ["ensemble", "chunk"], "adaptive ensemble, or execute chunks (LIBERO)")
flags.DEFINE_integer("horizon", 0, "ensemble horizon (0: 7 for WidowX, 2 for the Google robot)")
flags.DEFINE_integer("chunk_steps", 8, "actions executed per chunk with --execution=chunk")
flags.DEFINE_float("crop_area", 1.0, "centre-crop each frame to this fraction of its area first (LIBERO-style: 0.9)")
flags.DEFINE_enum("dit_kernels", "auto", list(DIT_KERNELS),
                  "the DiT attentions as XLA's matmuls, XLA's fused products and sums, Pallas kernels (GPU), "
                  "auto (the Pallas kernels on a GPU; elsewhere the sums up to 8 trials a batch, the matmuls past it), "
                  "or cuDNN's kernel (NVIDIA GPUs)")
flags.DEFINE_enum("attention", "auto", ["auto", "xla", "cudnn"],
                  "the backbone's attention: XLA's, cuDNN's (NVIDIA GPUs), or auto (cuDNN's on an NVIDIA GPU)")
flags.DEFINE_enum("gemms", "cublaslt", ["xla", "cublaslt"], "the matmuls as cuBLASLt calls or XLA's Triton GEMMs (GPU)")
flags.DEFINE_enum("graphs", "serial", ["serial", "concurrent"],
                  "CUDA-graph kernels one after another, or ordered only by the buffers they share (GPU)")
flags.DEFINE_integer("videos", 0, "film this many trials (one per setting for a benchmark) into --out")
flags.DEFINE_enum("video_format", "mp4", ["mp4", "gif"], "video container")
flags.DEFINE_string("unnorm_key", None, "the dataset whose statistics unnormalise the actions; needed where the\n"
                    "checkpoint holds several and not exactly one of them is of the robot the suite mirrors")
flags.DEFINE_string("rerun", None, "DIR/summary.json of an earlier --out: run that evaluation again (its flags from\n"
                    "the record) and check each trial's success and actions_digest against DIR/trials.json")
FLAGS = flags.FLAGS

# The flags that decide an evaluation's results: recorded in its provenance, and what --rerun restores.
RESULT_FLAGS = ("policy", "checkpoint", "suite", "benchmark", "settings", "tasks", "max_steps", "trials_per_task",
                "batch_size", "seed", "camera", "sample_steps", "guidance_scale", "release_guidance", "execution",
                "horizon", "chunk_steps", "crop_area", "dit_kernels", "attention", "gemms", "graphs", "videos",
                "unnorm_key")


def print_table(summary: dict) -> None:
    print(f"{'task':<24}{'trials':>8}{'grasp':>9}{'success':>9}")
    for name, row in summary.items():
        if name == "simplerenv_or":
            continue
        print(f"{name:<24}{row['trials']:>8}{100 * row['grasp']:>8.1f}%{100 * row['success']:>8.1f}%")
    if "simplerenv_or" in summary:
        o = summary["simplerenv_or"]
        fmt = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
        print(f"SimplerEnv-OR: clean SR {fmt(o['clean_sr'])}%, disturbed SR {fmt(o['sr'])}%, "
              f"R-Score {fmt(o['r_score'])}")


def check_flags() -> None:
    if FLAGS.policy not in POLICIES:
        raise ConfigError(f"--policy={FLAGS.policy!r}; expected one of {POLICIES}.")
    if FLAGS.benchmark is not None and FLAGS.benchmark not in BENCHMARKS:
        raise ConfigError(f"--benchmark={FLAGS.benchmark!r}; expected one of {BENCHMARKS}.")
    for name in ("batch_size", "horizon", "videos", "max_steps"):
        if getattr(FLAGS, name) < 0:
            raise ConfigError(f"--{name}={getattr(FLAGS, name)} must be >= 0.")
    if FLAGS.videos and not FLAGS.out and not FLAGS.rerun:  # a rerun films as its record did, to run one program
        raise ConfigError("--videos needs --out, the directory the videos go to.")


def read_record(path: str) -> tuple[dict, list[dict]]:
    """(the provenance record, the trial rows) of an evaluation's summary.json and the trials.json beside it."""
    summary_path = Path(path)
    if not summary_path.is_file():
        raise ConfigError(f"--rerun={path}: no such file; expected the summary.json that eval.py --out wrote.")
    if FLAGS.out and Path(FLAGS.out).resolve() == summary_path.parent.resolve():
        raise ConfigError(f"--out={FLAGS.out} is the record's own directory; expected another one for the rerun.")
    trials_path = summary_path.parent / "trials.json"
    if not trials_path.is_file():
        raise ConfigError(f"--rerun={path}: {trials_path} is missing; expected the trials.json written beside it.")
    try:
        record, rows = json.loads(summary_path.read_text()).get("provenance"), json.loads(trials_path.read_text())
    except (ValueError, AttributeError) as e:
        raise ConfigError(f"--rerun={path}: {type(e).__name__} reading it or {trials_path.name}; expected the JSON "
                          "files that eval.py --out wrote.") from None
    if not isinstance(record, dict) or not isinstance(record.get("flags"), dict):
        raise ConfigError(f"--rerun={path} holds no provenance record; expected the summary.json that eval.py --out "
                          "wrote.")
    return record, rows


def apply_record(record: dict) -> None:
    """Set every result flag to the record's value (its checkpoint by absolute path), refusing any given here."""
    given = [name for name in RESULT_FLAGS if FLAGS[name].present]
    if given:
        raise ConfigError(f"--rerun takes every result flag from the record; drop --{', --'.join(given)}.")
    recorded = record["flags"]
    missing = [name for name in RESULT_FLAGS if name not in recorded]
    if missing or set(recorded) - set(RESULT_FLAGS):
        raise ConfigError(f"--rerun={FLAGS.rerun}: the record's flags are {', '.join(sorted(recorded))}; expected "
                          f"exactly {', '.join(RESULT_FLAGS)}.")
    for name in RESULT_FLAGS:
        setattr(FLAGS, name, recorded[name])
    if record.get("checkpoint"):
        FLAGS.checkpoint = record["checkpoint"]


def result_flags() -> dict[str, Any]:
    """The result flags as this run uses them, the batch size resolved."""
    return {**{name: FLAGS[name].value for name in RESULT_FLAGS}, "batch_size": batch_size()}


def build_policy(env_task: Any) -> tuple[Any, Any, Any, str | None]:
    """-> (ManipulationEnv, BatchPolicy, the loaded Policy or None for a baseline, how its unnorm_key was chosen)
    for the flags' policy."""
    from cronus_jax.sim import rollout
    from cronus_jax.sim.env import ManipulationEnv

    if not FLAGS.checkpoint:
        env = ManipulationEnv(env_task, render_images=bool(FLAGS.videos))  # rendered only to be filmed
        policy = rollout.expert_policy(env) if FLAGS.policy == "expert" else rollout.random_policy()
        return env, policy, None, None
    from cronus_jax.evaluation import policy_loop
    from cronus_jax.policy import InferenceSettings

    settings = InferenceSettings(
        sample_steps=FLAGS.sample_steps, guidance_scale=FLAGS.guidance_scale, release_guidance=FLAGS.release_guidance,
        execution=FLAGS.execution, horizon=FLAGS.horizon or None, chunk_steps=FLAGS.chunk_steps,
        crop_area=FLAGS.crop_area)
    unnorm_key, chosen_by = policy_loop.choose_unnorm_key(policy_loop.stored_statistics(FLAGS.checkpoint),
                                                          FLAGS.suite, FLAGS.unnorm_key)
    loaded = policy_loop.load_policy(FLAGS.checkpoint, settings=settings, dit_kernels=FLAGS.dit_kernels,
                                      attention=FLAGS.attention, gemms=FLAGS.gemms, graphs=FLAGS.graphs,
                                      unnorm_key=unnorm_key)
    env = ManipulationEnv(env_task, render_images=True, image_size=loaded.config.image_size)
    return env, policy_loop.learned_policy(loaded, env, FLAGS.camera), loaded, chosen_by


def video_key(env: Any, policy: Any) -> str:
    """What a video shows: the frames the policy received (disturbed ones included), or the camera for
    baselines, which see no images."""
    return "delivered" if policy.record is not None else env.task.cameras[0]


def batch_size() -> int:
    """--batch_size, or the backend's default when it is 0."""
    from cronus_jax.sim import rollout

    return FLAGS.batch_size or rollout.default_batch_size(256)


def check_params(record: dict, provenance: dict) -> None:
    """Stop a rerun before it evaluates where the checkpoint's parameters are not those of the record."""
    if record.get("params_digest") != provenance["params_digest"]:
        raise ConfigError(f"--rerun={FLAGS.rerun}: the parameters of {FLAGS.checkpoint} have digest "
                          f"{provenance['params_digest']}, the record's {record.get('params_digest')}; expected the "
                          "checkpoint the recorded evaluation ran.")


def check_rerun(record: dict, recorded_rows: list[dict], rows: list[dict], device: dict) -> None:
    """Exit with status 1 and one sentence naming the first trial the rerun does not reproduce."""
    from cronus_jax.evaluation.provenance import first_difference

    difference = first_difference(recorded_rows, rows)
    if difference is None:
        print(f"rerun of {FLAGS.rerun}: all {len(rows)} trials match the record (success and actions_digest)")
        return
    where = "" if record.get("device") == device else f" (the record ran on {record.get('device')}, this on {device})"
    print(f"error: --rerun={FLAGS.rerun}: {difference}{where}.", file=sys.stderr)
    sys.exit(1)


def main(argv: list[str]) -> None:
    from cronus_jax import robustness
    from cronus_jax.evaluation.provenance import provenance_record
    from cronus_jax.evaluation.report import summary_line, trial_rows, write_report
    from cronus_jax.sim import rollout
    from cronus_jax.sim.tasks import SUITES, make_task

    from absl import logging

    logging.set_verbosity(logging.WARNING)  # orbax logs every restore at INFO
    record, recorded_rows = read_record(FLAGS.rerun) if FLAGS.rerun else (None, None)
    if record:
        apply_record(record)
    check_flags()
    if FLAGS.suite not in SUITES:
        raise ConfigError(f"--suite={FLAGS.suite!r}; expected one of {SUITES}.")
    try:
        settings = robustness.parse_settings(FLAGS.settings) if FLAGS.benchmark else [robustness.CLEAN]
    except ValueError as e:
        raise ConfigError(f"--settings={FLAGS.settings!r}: {e}") from None
    env, policy, loaded, chosen_by = build_policy(make_task(FLAGS.suite))
    model_name = FLAGS.checkpoint or FLAGS.policy
    runs = plan_runs(env, settings, FLAGS.trials_per_task, FLAGS.tasks)
    trial_ids = [robustness.trial_id(r["task"], r["setting"], r["episode"]) for r in runs]
    flags_used = {**result_flags(), "unnorm_key": loaded.unnorm_key if loaded else FLAGS.unnorm_key}
    provenance = provenance_record(suite=FLAGS.suite, trial_ids=trial_ids, seed=FLAGS.seed, flags=flags_used,
                                   policy=loaded, checkpoint=FLAGS.checkpoint, unnorm_key_chosen_by=chosen_by)
    if record:
        check_params(record, provenance)
    extra = None
    if FLAGS.benchmark:
        trials = [robustness.Trial(r["task"], r["setting"], r["episode"]) for r in runs]
        extra = {"disturbance": robustness.trial_configs(trials, FLAGS.seed)}
    bar = None
    if FLAGS.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(runs), desc=f"{model_name} on {FLAGS.benchmark or FLAGS.suite}", unit="trial",
                   file=sys.stderr)
    filmed = pick_video_runs(runs, FLAGS.videos) if FLAGS.videos else []
    key = video_key(env, policy)
    start = time.time()
    result = rollout.run_suite(env, policy, seed=FLAGS.seed, batch_size=batch_size(),
                               trial_ids=np.asarray([r["env_trial"] for r in runs]), extra=extra,
                               progress=bar.update if bar else None, max_steps=FLAGS.max_steps or None,
                               record=(key,) if filmed else (), record_runs=np.asarray(filmed) if filmed else None,
                               keep_actions=True)
    if bar:
        bar.close()
    elapsed = time.time() - start
    records = trial_records(runs, result, FLAGS.seed, benchmark=bool(FLAGS.benchmark))
    digests = actions_digests(result)
    line = summary_line(records)
    print_table(json.loads(line))
    print(f"{len(runs)} trials in {elapsed:.1f} s (including compilation), {60 * len(runs) / elapsed:.1f} trials/min")
    if FLAGS.out:
        title = f"{model_name} on {'SimplerEnv-OR (' + FLAGS.suite + ')' if FLAGS.benchmark else FLAGS.suite}"
        paths = write_report(records, FLAGS.out, title=title, model_name=model_name, provenance=provenance,
                             actions_digests=digests)
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
        if filmed:
            videos = write_videos(env, runs, filmed, result[key], FLAGS.out + "/videos",
                                  video_format=FLAGS.video_format)
            print(f"wrote {', '.join(videos)}")
    if record:
        check_rerun(record, recorded_rows, trial_rows(records, digests), provenance["device"])
    print(line)


if __name__ == "__main__":
    run(main)
