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

import dataclasses
import json
import sys
import time
from typing import Any

import numpy as np
from absl import flags

from cronus_jax.cli import run
from cronus_jax.evaluation import rerun
from cronus_jax.evaluation.sweep import actions_digests, pick_video_runs, plan_runs, trial_records, write_videos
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


def build_policy(env_task: Any, checkpoint: str | None) -> tuple[Any, Any, Any, str | None]:
    """-> (ManipulationEnv, BatchPolicy, the loaded Policy or None for a baseline, how its unnorm_key was chosen)
    for `checkpoint`, or the flags' baseline policy where it is None."""
    from cronus_jax.sim import rollout
    from cronus_jax.sim.env import ManipulationEnv

    if not checkpoint:
        env = ManipulationEnv(env_task, render_images=bool(FLAGS.videos))  # rendered only to be filmed
        policy = rollout.expert_policy(env) if FLAGS.policy == "expert" else rollout.random_policy()
        return env, policy, None, None
    from cronus_jax.evaluation import policy_loop

    options = inference_options(FLAGS)
    unnorm_key, chosen_by = policy_loop.choose_unnorm_key(policy_loop.stored_statistics(checkpoint),
                                                          FLAGS.suite, options.unnorm_key)
    loaded = policy_loop.load_policy(checkpoint, **dataclasses.replace(options, unnorm_key=unnorm_key).policy_kwargs())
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


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One policy over the runs of every delay of its latency plan, the delays in turn."""

    name: str  # the checkpoint, or the baseline policy
    env: Any
    runs: list[dict]
    plan: Any  # latency.LatencyPlan
    latency_requested: bool  # --latency_steps or --latency_ms was given: the report shows success against latency
    provenance: dict
    records: list  # robustness.TrialResult of each delay's runs, one delay after the other
    latency_steps: list[int]  # the delay of each record
    digests: list[str]  # the actions_digest of each record
    filmed: list[int]  # the runs filmed
    films: dict  # delay -> the filmed runs' frames
    elapsed: float  # seconds of rollouts, compilation included

    def rows(self) -> list[dict]:
        """trials.json's rows."""
        from cronus_jax.evaluation.report import trial_rows

        return trial_rows(self.records, self.digests, self.latency_steps)


def latency_plan(env: Any, policy: Any, runs: list[dict], request: Any, record: dict | None) -> Any:
    """The delays to run: a rerun's recorded ones (an `auto` delay as it was measured), else those of `request`,
    measuring the policy's step on this machine for `auto`."""
    from cronus_jax.evaluation import latency

    if record and record.get("latency"):
        return latency.LatencyPlan.from_dict(record["latency"])

    def measure() -> float:
        trial = {k: np.asarray(v)[[runs[0]["env_trial"]]] for k, v in env.task.trials.items()}
        ms = latency.measure_step_ms(policy, latency.zero_state(env, trial))
        print(f"policy step: {ms:.1f} ms here (median of {latency.TIMED_CALLS} compiled calls, batch 1)")
        return ms

    return latency.plan_latency(request, env.task.robot.control_hz, measure)


def evaluate(env_task: Any, checkpoint: str | None, settings: list, request: Any, record: dict | None) -> Evaluation:
    """`checkpoint` (or the flags' baseline) over the flags' runs, once per delay of the latency plan, every delay
    meeting the same trials, disturbances and draws."""
    from cronus_jax import robustness
    from cronus_jax.evaluation import latency
    from cronus_jax.evaluation.provenance import provenance_record
    from cronus_jax.sim import rollout

    env, policy, loaded, chosen_by = build_policy(env_task, checkpoint)
    name = checkpoint or FLAGS.policy
    runs = plan_runs(env, settings, FLAGS.trials_per_task, FLAGS.tasks)
    plan = latency_plan(env, policy, runs, request, record)
    trial_ids = [robustness.trial_id(r["task"], r["setting"], r["episode"]) for r in runs]
    flags_used = {**result_flags(), "checkpoint": checkpoint,
                  "unnorm_key": loaded.unnorm_key if loaded else FLAGS.unnorm_key}
    provenance = provenance_record(suite=FLAGS.suite, trial_ids=trial_ids, seed=FLAGS.seed, flags=flags_used,
                                   policy=loaded, checkpoint=checkpoint, unnorm_key_chosen_by=chosen_by,
                                   latency=plan.to_dict())
    if record:
        rerun.check_params(record, provenance, FLAGS.rerun, FLAGS.checkpoint)
    extra = None
    if FLAGS.benchmark:
        trials = [robustness.Trial(r["task"], r["setting"], r["episode"]) for r in runs]
        extra = {"disturbance": robustness.trial_configs(trials, FLAGS.seed)}
    bar = None
    if FLAGS.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(runs) * len(plan.steps), desc=f"{name} on {FLAGS.benchmark or FLAGS.suite}",
                   unit="trial", file=sys.stderr)
    filmed = pick_video_runs(runs, FLAGS.videos) if FLAGS.videos else []
    key = video_key(env, policy)
    hold = latency.hold_action(env.controller.gripper_mode, env.action_size)
    records, delays, digests, films = [], [], [], {}
    start = time.time()
    for d in plan.steps:
        result = rollout.run_suite(env, latency.delayed(policy, d, hold), seed=FLAGS.seed, batch_size=batch_size(),
                                   trial_ids=np.asarray([r["env_trial"] for r in runs]), extra=extra,
                                   progress=bar.update if bar else None, max_steps=FLAGS.max_steps or None,
                                   record=(key,) if filmed else (),
                                   record_runs=np.asarray(filmed) if filmed else None, keep_actions=True)
        records += trial_records(runs, result, FLAGS.seed, benchmark=bool(FLAGS.benchmark))
        delays += [d] * len(runs)
        digests += actions_digests(result)
        if filmed:
            films[d] = result[key]
    if bar:
        bar.close()
    return Evaluation(name=name, env=env, runs=runs, plan=plan, latency_requested=request is not None,
                      provenance=provenance, records=records, latency_steps=delays, digests=digests, filmed=filmed,
                      films=films, elapsed=time.time() - start)


def print_evaluation(evaluation: Evaluation) -> None:
    """The per-task table (one per delay where there are several) and the time the rollouts took."""
    from cronus_jax.evaluation.report import by_latency, summary

    groups = by_latency(evaluation.records, evaluation.latency_steps)
    for d, records in groups.items():
        if evaluation.latency_requested:
            print(f"delay {d} control steps:")
        print_table(summary(records))
    n = len(evaluation.records)
    print(f"{n} trials in {evaluation.elapsed:.1f} s (including compilation), {60 * n / evaluation.elapsed:.1f} "
          "trials/min")


def write_evaluation(evaluation: Evaluation, out: str) -> None:
    """trials.json, summary.json, report.md, plots and the videos of `evaluation` in `out`."""
    from cronus_jax.evaluation.report import write_report

    suite = f"SimplerEnv-OR ({FLAGS.suite})" if FLAGS.benchmark else FLAGS.suite
    paths = write_report(evaluation.records, out, title=f"{evaluation.name} on {suite}", model_name=evaluation.name,
                         provenance=evaluation.provenance, actions_digests=evaluation.digests,
                         latency_steps=evaluation.latency_steps,
                         latency=evaluation.plan.to_dict() if evaluation.latency_requested else None)
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    for d, frames in evaluation.films.items():
        prefix = f"delay{d}_" if len(evaluation.films) > 1 else ""
        videos = write_videos(evaluation.env, evaluation.runs, evaluation.filmed, frames, out + "/videos",
                              prefix=prefix, video_format=FLAGS.video_format)
        print(f"wrote {', '.join(videos)}")


def print_comparison(groups: list[dict]) -> None:
    """The comparison table: success of a and b, their difference with its paired interval, McNemar's p."""
    print(f"{'delay':>6} {'setting':<24}{'trials':>7}{'a':>8}{'b':>8}{'a - b':>8}  {'95% (paired)':<16}"
          f"{'McNemar p':>10}")
    for g in groups:
        ci = f"[{100 * g['ci95'][0]:+.1f}, {100 * g['ci95'][1]:+.1f}]"
        print(f"{g['latency_steps']:>6} {g['setting']:<24}{g['trials']:>7}{100 * g['a_success']:>7.1f}%"
              f"{100 * g['b_success']:>7.1f}%{100 * g['difference']:>+8.1f}  {ci:<16}{g['mcnemar_p']:>10.3g}")


def compare_checkpoints(env_task: Any, settings: list, request: Any) -> None:
    """--compare A B: both evaluated on the same runs, delays, seed and disturbances; each one's report in
    --out/a and --out/b, the paired comparison in --out."""
    from cronus_jax.evaluation.compare import comparison_groups
    from cronus_jax.evaluation.report import write_comparison

    evaluations = []
    for side, checkpoint in zip("ab", FLAGS.compare):
        evaluation = evaluate(env_task, checkpoint, settings, request, None)
        print(f"{side}: {checkpoint}")
        print_evaluation(evaluation)
        if FLAGS.out:
            write_evaluation(evaluation, f"{FLAGS.out}/{side}")
        evaluations.append(evaluation)
    groups = comparison_groups(*(e.rows() for e in evaluations))
    print_comparison(groups)
    if FLAGS.out:
        paths = write_comparison(groups, FLAGS.out, [e.name for e in evaluations],
                                 [e.provenance for e in evaluations])
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
    print(json.dumps({"comparison": groups}, separators=(", ", ": ")))


def main(argv: list[str]) -> None:
    from cronus_jax import robustness
    from cronus_jax.evaluation import latency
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
    request = latency.parse_latency(FLAGS.latency_steps, FLAGS.latency_ms)
    if FLAGS.compare and request is not None and latency.AUTO in (request.ms or ()):
        raise ConfigError(f"--latency_ms={','.join(FLAGS.latency_ms)} with --compare: both checkpoints run at the "
                          "same delays; expected milliseconds or --latency_steps, not auto.")
    if FLAGS.compare:
        compare_checkpoints(make_task(FLAGS.suite), settings, request)
        return
    evaluation = evaluate(make_task(FLAGS.suite), FLAGS.checkpoint, settings, request, record)
    print_evaluation(evaluation)
    if FLAGS.out:
        write_evaluation(evaluation, FLAGS.out)
    if record:
        rerun.check_rerun(record, recorded_rows, evaluation.rows(), evaluation.provenance["device"], FLAGS.rerun)
    print(summary_line(evaluation.records, evaluation.latency_steps))


if __name__ == "__main__":
    sys.argv = compare_argv(sys.argv)
    run(main)
