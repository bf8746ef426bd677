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

``--latency_steps 0,1,2,4`` (or ``--latency_ms 300`` / ``auto``) evaluates as a real robot runs: the action
computed from the frame of step t takes effect at step t + d (`evaluation/latency.py`), each delay over the same
trials, with a table of success against latency; for several delays the last line is
``{"by_latency": {"<d>": summary, ...}}``. ``--compare A B`` evaluates two checkpoints on identical trials (each
one's report in --out/a and --out/b) and reports the paired difference of success (bootstrap interval) and
McNemar's exact test; its last line is ``{"comparison": [group, ...]}``.
"""

from __future__ import annotations

import sys
from typing import Any

from absl import flags

from cronus_jax.cli import run
from cronus_jax.evaluation import rerun
from cronus_jax.evaluation.run import EvalRequest
from cronus_jax.inference.settings import define_flags as define_inference_flags
from cronus_jax.inference.settings import from_flags as inference_options
from cronus_jax.model.config import ConfigError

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
flags.DEFINE_integer("videos", 0, "film this many trials (one per setting for a benchmark) into --out")
flags.DEFINE_enum("video_format", "mp4", ["mp4", "gif"], "video container")
flags.DEFINE_string("rerun", None, "DIR/summary.json of an earlier --out: run that evaluation again (its flags from\n"
                    "the record) and check each trial's success and actions_digest against DIR/trials.json")
flags.DEFINE_list("latency_steps", [], "delays in control steps (comma list): the action computed from step t's frame\n"
                  "takes effect at step t + d; each delay is evaluated over the same trials (default: none)")
flags.DEFINE_list("latency_ms", [], "latencies in ms (comma list), each the delay ceil(L / the suite's control\n"
                  "period), or 'auto': the policy's compiled step time measured on this machine")
flags.DEFINE_multi_string("compare", [], "two checkpoints, --compare A B: both evaluated on the same trials, the\n"
                          "paired difference of success and McNemar's exact test written to --out")
FLAGS = flags.FLAGS
define_inference_flags(FLAGS)  # the server's too: a served policy acts as it was evaluated

# The flags that decide an evaluation's results: recorded in its provenance, and what --rerun restores.
RESULT_FLAGS = ("policy", "checkpoint", "suite", "benchmark", "settings", "tasks", "max_steps", "trials_per_task",
                "batch_size", "seed", "camera", "sample_steps", "guidance_scale", "release_guidance", "execution",
                "horizon", "chunk_steps", "crop_area", "clip_denoised", "dit_kernels", "attention", "gemms", "graphs",
                "videos", "unnorm_key", "latency_steps", "latency_ms")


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
    if FLAGS.compare:
        check_compare()


def check_compare() -> None:
    """--compare names two checkpoints that exist, and nothing that would pick another policy."""
    from cronus_jax.evaluation.policy_loop import checkpoint_kind

    if len(FLAGS.compare) != 2:
        raise ConfigError(f"--compare got {len(FLAGS.compare)} checkpoint(s); expected two: --compare A B.")
    if FLAGS.checkpoint:
        raise ConfigError("--compare evaluates its own two checkpoints; drop --checkpoint.")
    for path in FLAGS.compare:
        checkpoint_kind(path, flag="--compare")


def compare_argv(argv: list[str]) -> list[str]:
    """`--compare A B` (one flag, two values, which absl does not parse) -> `--compare=A --compare=B`; the other
    arguments as they are."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] in ("--compare", "-compare"):
            values = []
            for value in argv[i + 1:i + 3]:
                if value.startswith("-"):
                    break
                values.append(value)
            if values:
                out += [f"--compare={v}" for v in values]
                i += 1 + len(values)
                continue
        out.append(argv[i])
        i += 1
    return out


def apply_record(record: dict) -> None:
    """Set every result flag to the record's value (its checkpoint by absolute path), refusing any given here."""
    given = [name for name in RESULT_FLAGS if FLAGS[name].present]
    if given:
        raise ConfigError(f"--rerun takes every result flag from the record; drop --{', --'.join(given)}.")
    recorded = {**rerun.LATER_FLAGS, **record["flags"]}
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


def batch_size() -> int:
    """--batch_size, or the backend's default when it is 0."""
    from cronus_jax.sim import rollout

    return FLAGS.batch_size or rollout.default_batch_size(256)


def eval_request() -> EvalRequest:
    """The flags as the values an evaluation runs from."""
    return EvalRequest(
        suite=FLAGS.suite, policy=FLAGS.policy, benchmark=FLAGS.benchmark, trials_per_task=FLAGS.trials_per_task,
        tasks=tuple(FLAGS.tasks), seed=FLAGS.seed, batch_size=batch_size(), camera=FLAGS.camera,
        max_steps=FLAGS.max_steps, videos=FLAGS.videos, video_format=FLAGS.video_format, progress=FLAGS.progress,
        options=inference_options(FLAGS), result_flags=result_flags(), checkpoint=FLAGS.checkpoint,
        rerun=FLAGS.rerun)


def main(argv: list[str]) -> None:
    from cronus_jax import robustness
    from cronus_jax.evaluation import latency
    from cronus_jax.evaluation import run as evaluation_run
    from cronus_jax.evaluation.report import summary_line
    from cronus_jax.sim.tasks import SUITES, make_task

    from absl import logging

    logging.set_verbosity(logging.WARNING)  # orbax logs every restore at INFO
    if FLAGS.rerun and FLAGS.compare:
        raise ConfigError("--rerun replays one recorded evaluation; drop --compare (a comparison's a/summary.json and "
                          "b/summary.json each rerun one side).")
    record, recorded_rows = rerun.read_record(FLAGS.rerun, FLAGS.out) if FLAGS.rerun else (None, None)
    if record:
        apply_record(record)
    check_flags()
    if FLAGS.suite not in SUITES:
        raise ConfigError(f"--suite={FLAGS.suite!r}; expected one of {SUITES}.")
    try:
        settings = robustness.parse_settings(FLAGS.settings) if FLAGS.benchmark else [robustness.CLEAN]
    except ValueError as e:
        raise ConfigError(f"--settings={FLAGS.settings!r}: {e}") from None
    delays = latency.parse_latency(FLAGS.latency_steps, FLAGS.latency_ms)
    if FLAGS.compare and delays is not None and latency.AUTO in (delays.ms or ()):
        raise ConfigError(f"--latency_ms={','.join(FLAGS.latency_ms)} with --compare: both checkpoints run at the "
                          "same delays; expected milliseconds or --latency_steps, not auto.")
    request = eval_request()
    if FLAGS.compare:
        evaluation_run.compare_checkpoints(make_task(FLAGS.suite), settings, delays, FLAGS.compare, FLAGS.out, request)
        return
    evaluation = evaluation_run.evaluate(make_task(FLAGS.suite), FLAGS.checkpoint, settings, delays, record, request)
    evaluation_run.print_evaluation(evaluation)
    if FLAGS.out:
        evaluation_run.write_evaluation(evaluation, FLAGS.out, request)
    if record:
        rerun.check_rerun(record, recorded_rows, evaluation.rows(), evaluation.provenance["device"], FLAGS.rerun)
    print(summary_line(evaluation.records, evaluation.latency_steps))


if __name__ == "__main__":
    sys.argv = compare_argv(sys.argv)
    run(main)
