"""Evaluation reports: every trial as JSON, Markdown tables, plots, a one-line summary, and videos.

``write_report(results, out_dir)`` writes

* ``trials.json``: every :class:`TrialResult` (task, trial id, episode, setting, success, grasp and the
  trial's seed and sampled disturbance parameters), with its ``actions_digest`` when given;
* ``summary.json``: :func:`summary`, every (setting, task) success rate with its 95% Wilson interval
  (``task_success``), for SimplerEnv-OR every score of ``benchmark_scores`` with ``sr_ci95`` (Wilson) and
  ``r_score_ci95`` (bootstrap over trials) beside each SR and R-Score, and the run's ``provenance`` when given;
* ``report.md``: for SimplerEnv-OR the paper's tables: temporal (Constant, Cyclic, Sparse R-Score and
  SR, clean SR), spatial (Global, Local, Discrete, total average), success rate and R-Score by ratio
  and spatial category, the per-setting detail (SR by task, average, R-Score) and every one of those SRs and
  R-Scores with its 95% interval; then, for any suite, success (with its Wilson interval) and grasp by task
  (by setting and task when there are several settings); then the provenance when given;
* ``success_by_task.png`` (clean trials when there are any) and, for SimplerEnv-OR,
  ``sr_by_setting.png`` and ``r_score_by_setting.png``.

Results of several latencies (``latency_steps``: each result's delay in control steps, ``latency``: the evaluation's
``LatencyPlan.to_dict()``) add ``latency_steps`` to every trial row and ``latency`` (with ``success_by_latency``, the
success of every delay and setting with its Wilson interval) to summary.json, and a "Success against latency" table to
report.md; where the delays are several, summary.json holds each delay's summary under ``by_latency``, report.md each
delay's tables, and ``success_by_latency.png`` replaces the other plots. ``write_comparison`` writes the report of two
policies on the same trials (``compare.comparison_groups``).

A result set counts as SimplerEnv-OR as soon as one trial is disturbed. Rates in Markdown and plots are
percentages; :func:`summary` gives per-task rates as fractions in [0, 1] and the robustness block in
percent (the R-Score's own scale).
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cronus_jax.evaluation.intervals import BOOTSTRAP_DRAWS, r_score_interval, trial_count, wilson_interval
from cronus_jax.robustness.schedules import CATEGORIES, DISTURBANCE_TYPES, RATIO_LABEL, RATIOS
from cronus_jax.robustness.scores import TrialResult, benchmark_scores, task_rates

__all__ = ["TrialResult", "is_benchmark", "headline_trials", "summary", "summary_line", "task_success",
           "scores_with_intervals", "markdown_report", "write_report", "plot_task_rates", "plot_benchmark",
           "write_video", "read_trials", "by_latency", "success_by_latency", "write_comparison"]

DASH = "–"


def _check_results(results: Sequence[TrialResult]) -> list[TrialResult]:
    results = [TrialResult.from_dict(r) if isinstance(r, dict) else r for r in results]
    if not results or not all(isinstance(r, TrialResult) for r in results):
        raise ValueError("results must be a non-empty list of TrialResult records (or their dicts).")
    return results


def is_benchmark(results: Sequence[TrialResult]) -> bool:
    """True when any trial ran under a disturbance."""
    return any(not r.setting.is_clean for r in results)


def headline_trials(results: Sequence[TrialResult]) -> list[TrialResult]:
    """The trials behind per-task rates: the clean ones when there are any, else all."""
    clean = [r for r in results if r.setting.is_clean]
    return clean if clean else list(results)


def _sr_and_r_score(group: dict[str, Any]) -> dict[str, Any]:
    return {"sr": group["sr"], "r_score": group["r_score"]}


def summary(results: Sequence[TrialResult]) -> dict[str, Any]:
    """``{"<task>": {"success", "grasp", "trials"}, ...}``, plus ``"simplerenv_or"`` for a disturbed set.

    Task rates are fractions over the clean trials when there are clean and disturbed ones (the plain
    SimplerEnv numbers), else over all trials. The ``simplerenv_or`` block (percent) holds the clean SR,
    the total SR and R-Score, and SR and R-Score by ratio and by spatial category."""
    results = _check_results(results)
    out: dict[str, Any] = task_rates(headline_trials(results))
    if is_benchmark(results):
        scores = benchmark_scores(results)
        out["simplerenv_or"] = {
            "clean_sr": scores["clean"]["sr"] if scores["clean"] else None,
            "sr": scores["total"]["sr"], "r_score": scores["total"]["r_score"],
            "temporal": {label: _sr_and_r_score(v) for label, v in scores["temporal"].items()},
            "spatial": {c: _sr_and_r_score(v) for c, v in scores["spatial"].items()},
        }
    return out


def by_latency(results: Sequence[TrialResult], latency_steps: Sequence[int] | None) -> dict[int, list[TrialResult]]:
    """{delay: its results} in order of first appearance; every result at delay 0 where `latency_steps` is None."""
    if latency_steps is None:
        return {0: list(results)}
    if len(latency_steps) != len(results):
        raise ValueError(f"{len(latency_steps)} latencies for {len(results)} trials; expected one per trial.")
    groups: dict[int, list[TrialResult]] = {}
    for r, d in zip(results, latency_steps):
        groups.setdefault(int(d), []).append(r)
    return groups


def summary_line(results: Sequence[TrialResult], latency_steps: Sequence[int] | None = None) -> str:
    """:func:`summary` as one line of JSON; for several delays ``{"by_latency": {"<delay>": summary}}``."""
    groups = by_latency(results, latency_steps)
    line = summary(results) if len(groups) == 1 else {"by_latency": {str(d): summary(rs) for d, rs in groups.items()}}
    return json.dumps(line, separators=(", ", ": "))


# ----------------------------------------------------------------------------------------------------
# 95% intervals.

def outcomes_by_setting(results: Sequence[TrialResult]) -> dict[Any, dict[str, np.ndarray]]:
    """{setting: {task: bool successes in trial order}}, settings and tasks in order of appearance."""
    cells: dict[Any, dict[str, list[bool]]] = {}
    for r in results:
        cells.setdefault(r.setting, {}).setdefault(r.task, []).append(bool(r.success))
    return {s: {t: np.asarray(v, bool) for t, v in tasks.items()} for s, tasks in cells.items()}


def _wilson_percent(rate_percent: float, trials: int) -> list[float]:
    return [100 * bound for bound in wilson_interval(rate_percent / 100 * trials, trials)]


def task_success(results: Sequence[TrialResult]) -> dict[str, dict[str, dict[str, Any]]]:
    """{setting name: {task: {"success": rate (0-1), "ci95": its Wilson interval (0-1), "trials": n}}}."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for setting, tasks in outcomes_by_setting(_check_results(results)).items():
        out[setting.name] = {task: {"success": float(s.mean()), "ci95": list(wilson_interval(int(s.sum()), len(s))),
                                    "trials": len(s)} for task, s in tasks.items()}
    return out


def scores_with_intervals(results: Sequence[TrialResult]) -> dict[str, Any]:
    """:func:`benchmark_scores` with ``sr_ci95`` (Wilson, over the group's trials) beside every SR and
    ``r_score_ci95`` (percentile bootstrap, trials resampled within each setting's task) beside every R-Score,
    in percent; a setting also gets ``per_task_ci95``. The Wilson interval of a mean over tasks (and settings)
    is that rate's over all its trials: the pooled rate's interval when every task has as many trials."""
    results = _check_results(results)
    scores = benchmark_scores(results)
    cells = outcomes_by_setting(results)
    clean = next((tasks for s, tasks in cells.items() if s.is_clean), None)
    clean_outcomes = list(clean.values()) if clean else None

    def annotate(entry: dict[str, Any], select) -> None:
        group = [list(tasks.values()) for s, tasks in cells.items() if not s.is_clean and select(s)]
        entry["sr_ci95"] = _wilson_percent(entry["sr"], trial_count(group))
        entry["r_score_ci95"] = (None if clean_outcomes is None or entry["r_score"] is None
                                 else r_score_interval(clean_outcomes, group))

    if clean:
        scores["clean"]["sr_ci95"] = _wilson_percent(scores["clean"]["sr"], trial_count(clean_outcomes))
        scores["clean"]["per_task_ci95"] = {t: _wilson_percent(100 * s.mean(), len(s)) for t, s in clean.items()}
    for setting, tasks in cells.items():
        if not setting.is_clean:
            entry = scores["settings"][setting.name]
            annotate(entry, lambda s, setting=setting: s == setting)
            entry["per_task_ci95"] = {t: _wilson_percent(100 * s.mean(), len(s)) for t, s in tasks.items()}
    for ratio, by_ratio in scores["by_ratio"].items():
        for category, entry in by_ratio["categories"].items():
            annotate(entry, lambda s, ratio=ratio, category=category: s.ratio == ratio and s.category == category)
        annotate(by_ratio["avg"], lambda s, ratio=ratio: s.ratio == ratio)  # also the temporal entry: the same dict
    for category, entry in scores["spatial"].items():
        annotate(entry, lambda s, category=category: s.category == category)
    annotate(scores["total"], lambda s: True)
    return scores


# ----------------------------------------------------------------------------------------------------
# Markdown.

def _pct(value: float | None) -> str:
    return DASH if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.1f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _interval(ci: Sequence[float] | None, scale: float = 1.0) -> str:
    return DASH if ci is None else f"[{scale * ci[0]:.1f}, {scale * ci[1]:.1f}]"


def task_table(results: Sequence[TrialResult]) -> str:
    """Success and grasp (%) by task, or by setting and task when several settings were run, and the success
    rate's 95% Wilson interval."""
    settings = list(dict.fromkeys(r.setting for r in results))
    by_setting = len(settings) > 1
    rows = []
    for setting in settings:
        for task, v in task_rates([r for r in results if r.setting == setting]).items():
            grasp = None if v["grasp"] is None else 100 * v["grasp"]
            ci = wilson_interval(v["success"] * v["trials"], v["trials"])
            cells = [task, str(v["trials"]), _pct(100 * v["success"]), _pct(grasp), _interval(ci, 100)]
            rows.append(([setting.name] if by_setting else []) + cells)
    header = ["task", "trials", "success (%)", "grasp (%)", "success 95% (Wilson)"]
    return _table((["setting"] if by_setting else []) + header, rows)


def _pair(group: dict[str, Any] | None) -> list[str]:
    return [DASH, DASH] if group is None else [_pct(group["r_score"]), _pct(group["sr"])]


def temporal_table(scores: dict[str, Any], model_name: str) -> str:
    """The paper's temporal table: R-Score and SR per ratio, and the clean SR."""
    header, row = ["method"], [model_name]
    for ratio in RATIOS:
        header += [f"{RATIO_LABEL[ratio]} R-Score", "SR"]
        row += _pair(scores["temporal"].get(RATIO_LABEL[ratio]))
    header.append("clean SR")
    row.append(_pct(scores["clean"]["sr"]) if scores["clean"] else DASH)
    return _table(header, [row])


def spatial_table(scores: dict[str, Any], model_name: str) -> str:
    """The paper's spatial table: R-Score and SR per category and in total."""
    header, row = ["method"], [model_name]
    for category in CATEGORIES:
        header += [f"{category} R-Score", "SR"]
        row += _pair(scores["spatial"].get(category))
    header += ["Total Avg. R-Score", "SR"]
    row += _pair(scores["total"])
    return _table(header, [row])


def by_ratio_table(scores: dict[str, Any], model_name: str, metric: str) -> str:
    """The paper's per-ratio detail table of ``metric`` ("sr" or "r_score"): categories, then Avg."""
    header, row = ["method"], [model_name]
    for ratio, entry in scores["by_ratio"].items():
        for category, v in entry["categories"].items():
            header.append(f"{RATIO_LABEL[ratio]} {category}{'-p' if v['partial'] else ''}")
            row.append(_pct(v[metric]))
        header.append(f"{RATIO_LABEL[ratio]} Avg.")
        row.append(_pct(entry["avg"][metric]))
    return _table(header, [row])


def settings_table(scores: dict[str, Any]) -> str:
    """Each setting: category, SR per task, the task average and the R-Score (the paper's per-type tables)."""
    tasks = list(dict.fromkeys(t for v in scores["settings"].values() for t in v["per_task"]))
    rows = []
    if scores["clean"]:
        rows.append(["clean", DASH, "0:1"] + [_pct(scores["clean"]["per_task"].get(t)) for t in tasks]
                    + [_pct(scores["clean"]["sr"]), DASH, str(scores["clean"]["trials"])])
    for v in scores["settings"].values():
        rows.append([v["disturbance"], v["category"], v["ratio"]] + [_pct(v["per_task"].get(t)) for t in tasks]
                    + [_pct(v["sr"]), _pct(v["r_score"]), str(v["trials"])])
    return _table(["disturbance", "category", "ratio"] + tasks + ["Avg.", "R-Score", "trials"], rows)


def intervals_table(scores: dict[str, Any]) -> str:
    """Every SR and R-Score of the SimplerEnv-OR tables (``scores_with_intervals``) with its 95% interval."""
    def row(name: str, v: dict[str, Any], trials: str) -> list[str]:
        r_score = v.get("r_score")
        return [name, trials, _pct(v["sr"]), _interval(v["sr_ci95"]), _pct(r_score),
                DASH if r_score is None else _interval(v["r_score_ci95"])]

    def group(name: str, v: dict[str, Any]) -> list[str]:
        return row(name, v, f"{v['settings']} setting{'' if v['settings'] == 1 else 's'}")

    rows = [row("clean", scores["clean"], str(scores["clean"]["trials"]))] if scores["clean"] else []
    rows += [row(name, v, str(v["trials"])) for name, v in scores["settings"].items()]
    for ratio, entry in scores["by_ratio"].items():
        rows += [group(f"{RATIO_LABEL[ratio]} {category}", v) for category, v in entry["categories"].items()]
        rows.append(group(f"{RATIO_LABEL[ratio]} Avg.", entry["avg"]))
    rows += [group(category, v) for category, v in scores["spatial"].items()]
    rows.append(group("Total Avg.", scores["total"]))
    return _table(["group", "trials", "SR", "SR 95% (Wilson)", "R-Score", "R-Score 95% (bootstrap)"], rows)


def benchmark_sections(scores: dict[str, Any], model_name: str) -> list[str]:
    """The SimplerEnv-OR part of the report, as Markdown lines (``scores`` from ``scores_with_intervals``)."""
    return ["", "## SimplerEnv-OR: temporal dimension", "", temporal_table(scores, model_name),
            "", "## SimplerEnv-OR: spatial dimension", "", spatial_table(scores, model_name),
            "", "## Success rate by ratio and spatial category", "", by_ratio_table(scores, model_name, "sr"),
            "", "## R-Score by ratio and spatial category", "", by_ratio_table(scores, model_name, "r_score"),
            "", "## Every setting (SR % by task)", "", settings_table(scores),
            "", "SR is the mean over tasks; R-Score = 100 x SR / clean SR; groups average their settings. "
            "\"-p\": only some of the category's types are run at that ratio, as the paper's Global-p.",
            "", "## 95% intervals of every SR and R-Score", "", intervals_table(scores),
            "", "SR: the Wilson score interval of the rate over all the group's trials. R-Score: the percentile "
            "bootstrap (2000 draws) with trials resampled within each setting's task, clean and disturbed alike. "
            "A setting's per-task SRs and their intervals are in the table below."]


def success_by_latency(results: Sequence[TrialResult], latency_steps: Sequence[int] | None) -> list[dict[str, Any]]:
    """Per delay, then per setting: the trials, their successes, the success rate over them (0-1) and its 95%
    Wilson interval. Every delay ran the same trials, so the rows of one setting differ by the delay alone."""
    rows = []
    for d, rs in by_latency(_check_results(results), latency_steps).items():
        for setting, tasks in outcomes_by_setting(rs).items():
            s = np.concatenate(list(tasks.values()))
            rows.append({"latency_steps": d, "setting": setting.name, "trials": len(s), "successes": int(s.sum()),
                         "success": float(s.mean()), "ci95": list(wilson_interval(int(s.sum()), len(s)))})
    return rows


def _asked_latency(latency: dict[str, Any], d: int) -> str:
    """How delay d was asked for: in milliseconds, as `auto` (with the measured time), or in steps."""
    asked = dict(zip(latency["latency_steps"], latency["latency_ms"] or []))
    if d not in asked:
        return DASH
    return f"auto ({latency['measured_step_ms']:.3g})" if asked[d] == "auto" else f"{asked[d]:g}"


def latency_table(rows: Sequence[dict[str, Any]], latency: dict[str, Any]) -> str:
    """`success_by_latency` rows as Markdown: delay (steps, and ms where asked in ms), setting where several."""
    several = len({r["setting"] for r in rows}) > 1
    ms = latency["latency_ms"] is not None
    lines = [[str(r["latency_steps"])] + ([_asked_latency(latency, r["latency_steps"])] if ms else [])
             + ([r["setting"]] if several else [])
             + [str(r["trials"]), _pct(100 * r["success"]), _interval(r["ci95"], 100)] for r in rows]
    header = (["delay (steps)"] + (["latency (ms)"] if ms else []) + (["setting"] if several else [])
              + ["trials", "success (%)", "success 95% (Wilson)"])
    return _table(header, lines)


def latency_section(rows: Sequence[dict[str, Any]], latency: dict[str, Any]) -> list[str]:
    """The "Success against latency" part of the report, as Markdown lines."""
    measured = latency.get("measured_step_ms")
    note = (f" The policy's compiled step took {measured:.3g} ms here (median of timed calls at batch 1), "
            "which `auto` turned into its delay." if measured is not None else "")
    return ["", "## Success against latency", "", latency_table(rows, latency), "",
            "The action computed from the frame of step t takes effect at step t + delay, delay = ceil(latency / "
            f"control period), the control period being {latency['control_period_ms']:.1f} ms; until the first "
            "action of an episode arrives the robot holds still with its gripper as it starts. Ensemble execution "
            "executes each step's action that much later; chunk execution executes a chunk's action i at its "
            "frame's step + delay + i, continuing the previous chunk meanwhile. Every delay runs the same trials; "
            "success is over each row's trials, with its 95% Wilson interval." + note]


def _inline(value: Any) -> str:
    return f"`{json.dumps(value, default=_json_default)}`" if isinstance(value, (dict, list)) else f"`{value}`"


def provenance_section(record: dict[str, Any], heading: str = "Provenance") -> list[str]:
    """The provenance record (``provenance.provenance_record``) as Markdown lines under `heading`: one item per
    entry, the trial ids folded away."""
    lines = ["", f"## {heading}", ""]
    lines += [f"- {key}: {_inline(value)}" for key, value in record.items() if key != "trial_ids"]
    ids = record.get("trial_ids") or []
    if ids:
        lines += ["", f"<details><summary>{len(ids)} trial ids</summary>", "", ", ".join(f"`{i}`" for i in ids),
                  "", "</details>"]
    return lines


def markdown_report(results: Sequence[TrialResult], title: str = "Evaluation", model_name: str = "this model",
                    provenance: dict[str, Any] | None = None, latency_steps: Sequence[int] | None = None,
                    latency: dict[str, Any] | None = None) -> str:
    """The whole report: success against latency when `latency` is given, the SimplerEnv-OR tables and intervals
    (if any trial is disturbed), then success by task, then the provenance when given. For several delays, each
    delay's success by task (and, for SimplerEnv-OR, its table of intervals) replaces the single tables."""
    results = _check_results(results)
    groups = by_latency(results, latency_steps)
    parts = [f"# {title}", ""]
    if len(groups) == 1:
        parts.append(f"{len(results)} trials.")
    else:
        parts.append(f"{len(results)} trials: {len(results) // len(groups)} at each of {len(groups)} delays.")
    if latency:
        parts += latency_section(success_by_latency(results, latency_steps), latency)
    if len(groups) == 1:
        if is_benchmark(results):
            parts += benchmark_sections(scores_with_intervals(results), model_name)
        parts += ["", "## Success by task", "", task_table(results)]
    for d, rs in groups.items() if len(groups) > 1 else ():
        parts += ["", f"## Delay {d}: success by task", "", task_table(rs)]
        if is_benchmark(rs):
            parts += ["", f"## Delay {d}: 95% intervals of every SR and R-Score", "",
                      intervals_table(scores_with_intervals(rs))]
    if provenance:
        parts += provenance_section(provenance)
    return "\n".join(parts) + "\n"


# ----------------------------------------------------------------------------------------------------
# Plots (matplotlib's object API with the Agg canvas: no pyplot, no global backend change).

def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def plot_task_rates(results: Sequence[TrialResult], path: str | Path) -> Path:
    """Bars of success and grasp (%) per task, over the clean trials when there are any."""
    rates = task_rates(headline_trials(_check_results(results)))
    tasks = list(rates)
    x = np.arange(len(tasks))
    fig = _figure(max(4.0, 1.2 * len(tasks) + 1.5), 3.5)
    ax = fig.add_subplot()
    ax.bar(x - 0.2, [100 * rates[t]["success"] for t in tasks], 0.4, label="success")
    ax.bar(x + 0.2, [100 * (rates[t]["grasp"] or 0.0) for t in tasks], 0.4, label="grasp")
    ax.set_xticks(x, tasks, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("%")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_benchmark(scores: dict[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """SR and R-Score by disturbance type, one bar per ratio (clean SR and 100 drawn as references)."""
    out_dir = Path(out_dir)
    types = [t for t in DISTURBANCE_TYPES if any(v["disturbance"] == t for v in scores["settings"].values())]
    ratios = [r for r in RATIOS if any(v["ratio"] == r for v in scores["settings"].values())]
    lookup = {(v["disturbance"], v["ratio"]): v for v in scores["settings"].values()}
    paths = {}
    clean_sr = scores["clean"]["sr"] if scores["clean"] else None
    for metric, label, reference, name in (("sr", "success rate (%)", clean_sr, "sr_by_setting.png"),
                                           ("r_score", "R-Score", 100.0, "r_score_by_setting.png")):
        fig = _figure(max(6.0, 1.1 * len(types) + 2), 3.8)
        ax = fig.add_subplot()
        width = 0.8 / max(1, len(ratios))
        for i, ratio in enumerate(ratios):
            values = [lookup.get((t, ratio), {}).get(metric) for t in types]
            xs = np.arange(len(types)) + (i - (len(ratios) - 1) / 2) * width
            ax.bar(xs, [np.nan if v is None else v for v in values], width, label=RATIO_LABEL[ratio])
        if reference is not None:
            ax.axhline(reference, color="k", ls="--", lw=1, label="clean" if metric == "sr" else "100")
        tallest = max([v[metric] for v in scores["settings"].values() if v[metric] is not None] + [reference or 0, 1])
        ax.set_ylim(0, 1.3 * tallest)  # headroom for the legend above the bars
        ax.set_xticks(np.arange(len(types)), [t.replace("_", " ") for t in types], rotation=20, ha="right", fontsize=8)
        ax.set_ylabel(label)
        ax.legend(fontsize=7, ncol=3)
        ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        paths[metric] = _save(fig, out_dir / name)
    return paths


def plot_success_by_latency(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Success (%) against the delay in control steps, one line per setting, with 95% Wilson intervals."""
    fig = _figure(5.0, 3.5)
    ax = fig.add_subplot()
    for setting in dict.fromkeys(r["setting"] for r in rows):
        mine = [r for r in rows if r["setting"] == setting]
        delays = [r["latency_steps"] for r in mine]
        rates = np.asarray([100 * r["success"] for r in mine])
        bounds = np.asarray([[100 * b for b in r["ci95"]] for r in mine]).T
        ax.errorbar(delays, rates, yerr=np.abs(bounds - rates), marker="o", capsize=3, label=setting)
    ax.set_xlabel("delay (control steps)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


# ----------------------------------------------------------------------------------------------------
# Files.

def _write_json(path: Path, payload: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1, default=_json_default))
    tmp.replace(path)


def _json_default(value):
    if isinstance(value, np.generic):  # numpy scalars in sampled parameters
        return value.item()
    if isinstance(value, (tuple, set)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _jsonable_scores(scores: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(scores, default=_json_default))


def trial_rows(results: Sequence[TrialResult], actions_digests: Sequence[str] | None = None,
               latency_steps: Sequence[int] | None = None) -> list[dict[str, Any]]:
    """trials.json's rows: each result's dict, with its ``actions_digest`` where digests are given and its
    ``latency_steps`` where delays are given (one per result)."""
    rows = [r.to_dict() for r in results]
    for name, values in (("actions_digest", actions_digests), ("latency_steps", latency_steps)):
        if values is None:
            continue
        if len(values) != len(rows):
            raise ValueError(f"{len(values)} values of {name} for {len(rows)} trials; expected one per trial.")
        rows = [{**row, name: value} for row, value in zip(rows, values)]
    return rows


def _results_payload(results: list[TrialResult]) -> dict[str, Any]:
    """summary.json's numbers of one set of results: summary, task_success and, for SimplerEnv-OR, its scores."""
    payload: dict[str, Any] = {"summary": summary(results), "task_success": task_success(results)}
    if is_benchmark(results):
        payload["simplerenv_or"] = _jsonable_scores(scores_with_intervals(results))
    return payload


def write_report(results: Sequence[TrialResult], out_dir: str | Path, title: str = "Evaluation",
                 model_name: str = "this model", plots: bool = True, provenance: dict[str, Any] | None = None,
                 actions_digests: Sequence[str] | None = None, latency_steps: Sequence[int] | None = None,
                 latency: dict[str, Any] | None = None) -> dict[str, Path]:
    """Write trials.json, summary.json, report.md and the plots into ``out_dir``; returns their paths.
    ``provenance`` (``provenance.provenance_record``) goes into summary.json and report.md, ``actions_digests``
    (one per result) into trials.json; ``latency_steps`` and ``latency`` as the module says."""
    results = _check_results(results)
    groups = by_latency(results, latency_steps)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"trials": out_dir / "trials.json", "summary": out_dir / "summary.json", "markdown": out_dir / "report.md"}
    _write_json(paths["trials"], trial_rows(results, actions_digests, latency_steps))
    if len(groups) == 1:
        payload = _results_payload(results)
    else:
        payload = {"by_latency": {str(d): _results_payload(rs) for d, rs in groups.items()}}
    if latency:
        payload["latency"] = {**latency, "success_by_latency": success_by_latency(results, latency_steps)}
    if provenance:
        payload["provenance"] = provenance
    _write_json(paths["summary"], payload)
    paths["markdown"].write_text(markdown_report(results, title, model_name, provenance, latency_steps, latency))
    if plots and len(groups) > 1:
        paths["success_by_latency"] = plot_success_by_latency(success_by_latency(results, latency_steps),
                                                              out_dir / "success_by_latency.png")
    elif plots:
        paths["success_by_task"] = plot_task_rates(results, out_dir / "success_by_task.png")
        if is_benchmark(results):
            for metric, path in plot_benchmark(payload["simplerenv_or"], out_dir).items():
                paths[f"{metric}_by_setting"] = path
    return paths


def comparison_table(groups: Sequence[dict[str, Any]]) -> str:
    """`compare.comparison_groups` as Markdown: both success rates with their Wilson intervals, the paired
    difference a - b with its bootstrap interval, the discordant pairs and McNemar's exact p-value."""
    delays = len({g["latency_steps"] for g in groups}) > 1
    rows = [([str(g["latency_steps"])] if delays else []) + [
        g["setting"], str(g["trials"]), f"{_pct(100 * g['a_success'])} {_interval(g['a_ci95'], 100)}",
        f"{_pct(100 * g['b_success'])} {_interval(g['b_ci95'], 100)}", f"{100 * g['difference']:+.1f}",
        _interval(g["ci95"], 100), f"{g['a_only']} / {g['b_only']}", f"{g['mcnemar_p']:.3g}"] for g in groups]
    header = (["delay (steps)"] if delays else []) + [
        "setting", "trials", "a success % [95% Wilson]", "b success % [95% Wilson]", "a - b (points)",
        "a - b 95% (paired bootstrap)", "a only / b only", "McNemar p (exact)"]
    return _table(header, rows)


def comparison_markdown(groups: Sequence[dict[str, Any]], names: Sequence[str],
                        provenances: Sequence[dict[str, Any]]) -> str:
    """The report of two policies evaluated on the same trials: the comparison table, then each one's provenance."""
    parts = [f"# {names[0]} (a) against {names[1]} (b)", "",
             f"a: `{names[0]}`, b: `{names[1]}`, each evaluated on the same trials with the same seed, settings, "
             "disturbances and draws; each one's own report is in a/ and b/.", "", "## Paired comparison", "",
             comparison_table(groups), "",
             "A row pairs every trial with itself under the other policy. The difference of success rates a - b has "
             f"the 95% percentile interval of {BOOTSTRAP_DRAWS} paired bootstrap draws over those trials (seed 0); "
             "McNemar's exact test takes the discordant pairs (one policy succeeds, the other fails) as Binomial(n, "
             "1/2) under equal success, two-sided. \"all\" pools every setting of a delay."]
    for side, name, record in zip("ab", names, provenances):
        parts += provenance_section(record, heading=f"Provenance of {side} ({name})")
    return "\n".join(parts) + "\n"


def write_comparison(groups: Sequence[dict[str, Any]], out_dir: str | Path, names: Sequence[str],
                     provenances: Sequence[dict[str, Any]]) -> dict[str, Path]:
    """summary.json (``comparison``: both names and the groups; ``a``, ``b``: each one's name and provenance) and
    report.md in ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"summary": out_dir / "summary.json", "markdown": out_dir / "report.md"}
    payload = {"comparison": {"a": names[0], "b": names[1], "groups": list(groups)},
               **{side: {"name": name, "provenance": record} for side, name, record in zip("ab", names, provenances)}}
    _write_json(paths["summary"], payload)
    paths["markdown"].write_text(comparison_markdown(groups, names, provenances))
    return paths


def read_trials(path: str | Path) -> list[TrialResult]:
    """trials.json back into records (e.g. to merge runs and report them together)."""
    return [TrialResult.from_dict(d) for d in json.loads(Path(path).read_text())]


# ----------------------------------------------------------------------------------------------------
# Videos.

def _check_frames(frames) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be a non-empty uint8 array of shape (T, H, W, 3), "
                         f"got {frames.dtype} {frames.shape}.")
    return frames


def _write_with_imageio(frames: np.ndarray, path: Path, fps: float) -> bool:
    if importlib.util.find_spec("imageio") is None:
        return False
    import imageio.v3 as iio

    try:
        if path.suffix.lower() == ".gif":
            iio.imwrite(path, frames, duration=1000.0 / fps, loop=0)
        else:
            iio.imwrite(path, frames, fps=fps)
    except Exception:  # noqa: BLE001 - e.g. no ffmpeg/pyav plugin for MP4: fall back below
        return False
    return True


def _write_gif_with_pil(frames: np.ndarray, path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000.0 / fps), loop=0)


def _write_mp4_with_cv2(frames: np.ndarray, path: Path, fps: float) -> None:
    import cv2

    height, width = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open an MP4 writer for {path}; install imageio[ffmpeg] or write a .gif.")
    try:
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[..., ::-1]))  # OpenCV wants BGR
    finally:
        writer.release()


def write_video(frames, path: str | Path, fps: float = 5.0) -> Path:
    """A trial's frames (T, H, W, 3) uint8 as .mp4 or .gif: imageio if installed, else PIL (GIF) or
    OpenCV (MP4). 5 fps is WidowX's control rate."""
    frames = _check_frames(frames)
    path = Path(path)
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"video path {str(path)!r} must end in .mp4 or .gif.")
    if not fps > 0:
        raise ValueError(f"fps={fps} must be positive.")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not _write_with_imageio(frames, path, fps):
        if path.suffix.lower() == ".gif":
            _write_gif_with_pil(frames, path, fps)
        else:
            _write_mp4_with_cv2(frames, path, fps)
    return path
