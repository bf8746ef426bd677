"""One evaluation as eval.py runs it, from an `EvalRequest` (the flags as values): the policy built, its runs
planned, every delay of the latency plan rolled out over the same trials, the tables printed, the records written;
and two checkpoints compared on identical trials."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from typing import Any, Sequence

import numpy as np

from cronus_jax.evaluation import rerun
from cronus_jax.evaluation.sweep import actions_digests, pick_video_runs, plan_runs, trial_records, write_videos
from cronus_jax.inference.settings import PolicyOptions


@dataclasses.dataclass(frozen=True)
class EvalRequest:
    """What an evaluation is asked to run, beside its checkpoint: eval.py's flags as values."""

    suite: str
    policy: str  # the baseline ("expert" or "random") where no checkpoint is given
    benchmark: str | None
    trials_per_task: int
    tasks: Sequence[str]
    seed: int
    batch_size: int  # trials per compiled batch, resolved
    camera: str | None
    max_steps: int
    videos: int
    video_format: str
    progress: bool
    options: PolicyOptions  # how a loaded policy acts and compiles
    result_flags: dict  # the flags that decide the results, recorded in the provenance
    checkpoint: str | None = None
    rerun: str | None = None  # the record a rerun reproduces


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


def build_policy(env_task: Any, checkpoint: str | None, request: EvalRequest) -> tuple[Any, Any, Any, str | None]:
    """-> (ManipulationEnv, BatchPolicy, the loaded Policy or None for a baseline, how its unnorm_key was chosen)
    for `checkpoint`, or the request's baseline policy where it is None."""
    from cronus_jax.sim import rollout
    from cronus_jax.sim.env import ManipulationEnv

    if not checkpoint:
        env = ManipulationEnv(env_task, render_images=bool(request.videos))  # rendered only to be filmed
        policy = rollout.expert_policy(env) if request.policy == "expert" else rollout.random_policy()
        return env, policy, None, None
    from cronus_jax.evaluation import policy_loop

    options = request.options
    unnorm_key, chosen_by = policy_loop.choose_unnorm_key(policy_loop.stored_statistics(checkpoint),
                                                          request.suite, options.unnorm_key)
    loaded = policy_loop.load_policy(checkpoint, **dataclasses.replace(options, unnorm_key=unnorm_key).policy_kwargs())
    env = ManipulationEnv(env_task, render_images=True, image_size=loaded.config.image_size)
    return env, policy_loop.learned_policy(loaded, env, request.camera), loaded, chosen_by


def video_key(env: Any, policy: Any) -> str:
    """What a video shows: the frames the policy received (disturbed ones included), or the camera for
    baselines, which see no images."""
    return "delivered" if policy.record is not None else env.task.cameras[0]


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


def latency_plan(env: Any, policy: Any, runs: list[dict], latency_request: Any, record: dict | None) -> Any:
    """The delays to run: a rerun's recorded ones (an `auto` delay as it was measured), else those of
    `latency_request`, measuring the policy's step on this machine for `auto`."""
    from cronus_jax.evaluation import latency

    if record and record.get("latency"):
        return latency.LatencyPlan.from_dict(record["latency"])

    def measure() -> float:
        trial = {k: np.asarray(v)[[runs[0]["env_trial"]]] for k, v in env.task.trials.items()}
        ms = latency.measure_step_ms(policy, latency.zero_state(env, trial))
        print(f"policy step: {ms:.1f} ms here (median of {latency.TIMED_CALLS} compiled calls, batch 1)")
        return ms

    return latency.plan_latency(latency_request, env.task.robot.control_hz, measure)


def evaluate(env_task: Any, checkpoint: str | None, settings: list, latency_request: Any, record: dict | None,
             request: EvalRequest) -> Evaluation:
    """`checkpoint` (or the request's baseline) over the request's runs, once per delay of the latency plan, every delay
    meeting the same trials, disturbances and draws."""
    from cronus_jax import robustness
    from cronus_jax.evaluation import latency
    from cronus_jax.evaluation.provenance import provenance_record
    from cronus_jax.sim import rollout

    env, policy, loaded, chosen_by = build_policy(env_task, checkpoint, request)
    name = checkpoint or request.policy
    runs = plan_runs(env, settings, request.trials_per_task, request.tasks)
    plan = latency_plan(env, policy, runs, latency_request, record)
    trial_ids = [robustness.trial_id(r["task"], r["setting"], r["episode"]) for r in runs]
    flags_used = {**request.result_flags, "checkpoint": checkpoint,
                  "unnorm_key": loaded.unnorm_key if loaded else request.options.unnorm_key}
    provenance = provenance_record(suite=request.suite, trial_ids=trial_ids, seed=request.seed, flags=flags_used,
                                   policy=loaded, checkpoint=checkpoint, unnorm_key_chosen_by=chosen_by,
                                   latency=plan.to_dict())
    if record:
        rerun.check_params(record, provenance, request.rerun, request.checkpoint)
    extra = None
    if request.benchmark:
        trials = [robustness.Trial(r["task"], r["setting"], r["episode"]) for r in runs]
        extra = {"disturbance": robustness.trial_configs(trials, request.seed)}
    bar = None
    if request.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(runs) * len(plan.steps), desc=f"{name} on {request.benchmark or request.suite}",
                   unit="trial", file=sys.stderr)
    filmed = pick_video_runs(runs, request.videos) if request.videos else []
    key = video_key(env, policy)
    hold = latency.hold_action(env.controller.gripper_mode, env.action_size)
    records, delays, digests, films = [], [], [], {}
    start = time.time()
    for d in plan.steps:
        result = rollout.run_suite(env, latency.delayed(policy, d, hold), seed=request.seed, batch_size=request.batch_size,
                                   trial_ids=np.asarray([r["env_trial"] for r in runs]), extra=extra,
                                   progress=bar.update if bar else None, max_steps=request.max_steps or None,
                                   record=(key,) if filmed else (),
                                   record_runs=np.asarray(filmed) if filmed else None, keep_actions=True)
        records += trial_records(runs, result, request.seed, benchmark=bool(request.benchmark))
        delays += [d] * len(runs)
        digests += actions_digests(result)
        if filmed:
            films[d] = result[key]
    if bar:
        bar.close()
    return Evaluation(name=name, env=env, runs=runs, plan=plan, latency_requested=latency_request is not None,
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


def write_evaluation(evaluation: Evaluation, out: str, request: EvalRequest) -> None:
    """trials.json, summary.json, report.md, plots and the videos of `evaluation` in `out`."""
    from cronus_jax.evaluation.report import write_report

    suite = f"SimplerEnv-OR ({request.suite})" if request.benchmark else request.suite
    paths = write_report(evaluation.records, out, title=f"{evaluation.name} on {suite}", model_name=evaluation.name,
                         provenance=evaluation.provenance, actions_digests=evaluation.digests,
                         latency_steps=evaluation.latency_steps,
                         latency=evaluation.plan.to_dict() if evaluation.latency_requested else None)
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    for d, frames in evaluation.films.items():
        prefix = f"delay{d}_" if len(evaluation.films) > 1 else ""
        videos = write_videos(evaluation.env, evaluation.runs, evaluation.filmed, frames, out + "/videos",
                              prefix=prefix, video_format=request.video_format)
        print(f"wrote {', '.join(videos)}")


def print_comparison(groups: list[dict]) -> None:
    """The comparison table: success of a and b, their difference with its paired interval, McNemar's p."""
    print(f"{'delay':>6} {'setting':<24}{'trials':>7}{'a':>8}{'b':>8}{'a - b':>8}  {'95% (paired)':<16}"
          f"{'McNemar p':>10}")
    for g in groups:
        ci = f"[{100 * g['ci95'][0]:+.1f}, {100 * g['ci95'][1]:+.1f}]"
        print(f"{g['latency_steps']:>6} {g['setting']:<24}{g['trials']:>7}{100 * g['a_success']:>7.1f}%"
              f"{100 * g['b_success']:>7.1f}%{100 * g['difference']:>+8.1f}  {ci:<16}{g['mcnemar_p']:>10.3g}")


def compare_checkpoints(env_task: Any, settings: list, latency_request: Any, checkpoints: Sequence[str],
                        out: str | None, request: EvalRequest) -> None:
    """--compare A B: both evaluated on the same runs, delays, seed and disturbances; each one's report in
    out/a and out/b, the paired comparison in out."""
    from cronus_jax.evaluation.compare import comparison_groups
    from cronus_jax.evaluation.report import write_comparison

    evaluations = []
    for side, checkpoint in zip("ab", checkpoints):
        evaluation = evaluate(env_task, checkpoint, settings, latency_request, None, request)
        print(f"{side}: {checkpoint}")
        print_evaluation(evaluation)
        if out:
            write_evaluation(evaluation, f"{out}/{side}", request)
        evaluations.append(evaluation)
    groups = comparison_groups(*(e.rows() for e in evaluations))
    print_comparison(groups)
    if out:
        paths = write_comparison(groups, out, [e.name for e in evaluations],
                                 [e.provenance for e in evaluations])
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
    print(json.dumps({"comparison": groups}, separators=(", ", ": ")))
