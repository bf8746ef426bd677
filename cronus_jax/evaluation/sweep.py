"""Planning an evaluation sweep: which env trial each run replays under which setting, and which runs to film.
Shared by eval.py and the closed-loop experiment, so both run a suite the same way."""

from __future__ import annotations

from typing import Any

import numpy as np

from cronus_jax.model.config import ConfigError


def select_trials(task_ids: np.ndarray, per_task: int) -> np.ndarray:
    """The first `per_task` trials of every task (all when 0), in suite order."""
    if per_task < 0:
        raise ConfigError(f"--trials_per_task={per_task} must be >= 0.")
    ids = np.arange(len(task_ids))
    if per_task == 0:
        return ids
    return np.concatenate([ids[task_ids == t][:per_task] for t in np.unique(task_ids)])


def plan_runs(env: Any, settings: list, per_task: int, tasks: list[str] | None = None) -> list[dict]:
    """One run per (setting, task, episode): the env trial it replays and its benchmark identity. The
    episode index counts a task's trials in suite order, so a trial id names the same scene everywhere."""
    names = env.task.task_names
    unknown = sorted(set(tasks or ()) - set(names))
    if unknown:
        raise ConfigError(f"--tasks: {', '.join(unknown)} not in the suite; expected some of {', '.join(names)}.")
    task_ids = np.asarray(env.task.trials["task"])
    env_ids = select_trials(task_ids, per_task)
    runs = []
    for setting in settings:
        for t, name in enumerate(names):
            if tasks and name not in tasks:
                continue
            of_task = [i for i in env_ids if task_ids[i] == t]
            first = int(np.flatnonzero(task_ids == t)[0])
            runs += [{"env_trial": int(i), "task": name, "setting": setting, "episode": int(i) - first} for i in of_task]
    return runs


def pick_video_runs(runs: list[dict], count: int) -> list[int]:
    """Runs to film, most varied first: the first run of each disturbance type (clean included), then of
    each remaining setting, then the rest in order."""
    def firsts(key) -> list[int]:
        seen: dict = {}
        for i, r in enumerate(runs):
            seen.setdefault(key(r), i)
        return list(seen.values())

    order = firsts(lambda r: r["setting"].disturbance) + firsts(lambda r: r["setting"]) + list(range(len(runs)))
    return list(dict.fromkeys(order))[:count]


def trial_records(runs: list[dict], result: dict, seed: int, benchmark: bool = True) -> list:
    """One `robustness.TrialResult` per run of a `run_suite` result; `benchmark` records each run's disturbance
    parameters (its seed and sampled draws)."""
    from cronus_jax import robustness

    def parameters(r: dict) -> dict:
        trial = robustness.Trial(r["task"], r["setting"], r["episode"])
        return robustness.trial_parameters(trial, seed) if benchmark else {}

    return [robustness.TrialResult(
        task=r["task"], trial_id=robustness.trial_id(r["task"], r["setting"], r["episode"]), setting=r["setting"],
        success=bool(s), grasp=bool(g), episode=r["episode"], parameters=parameters(r))
        for r, s, g in zip(runs, result["success"], result["grasp"])]


def actions_digests(result: dict) -> list[str]:
    """Per run of a `run_suite(..., keep_actions=True)` result, the `provenance.actions_digest` of the actions it
    executed up to its end (its ``episode_steps``), the key to comparing two runs trial by trial."""
    from cronus_jax.evaluation.provenance import actions_digest
    from cronus_jax.sim.rollout import EXECUTED_ACTIONS

    executed = zip(result[EXECUTED_ACTIONS], result["episode_steps"])
    return [actions_digest(actions[:steps]) for actions, steps in executed]


def write_videos(env: Any, runs: list[dict], filmed: list[int], frames: np.ndarray, out_dir: str, prefix: str = "",
                 video_format: str = "mp4") -> list[str]:
    """One video per filmed run in `out_dir`, from the frames its rollout recorded (filmed[i] -> frames[i]), named
    `<prefix><task>_<setting>_<episode>`."""
    from cronus_jax.evaluation.report import write_video

    paths = []
    for row, i in enumerate(filmed):
        r = runs[i]
        name = f"{prefix}{r['task']}_{r['setting'].name}_{r['episode']}".replace("@", "_").replace(":", "-")
        steps = min(int(env.task.trials["episode_steps"][r["env_trial"]]), frames.shape[1])
        paths.append(str(write_video(frames[row, :steps], f"{out_dir}/{name}.{video_format}",
                                     fps=env.task.robot.control_hz)))
    return paths
