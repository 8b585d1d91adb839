"""Per-setting statistics of an experiment: the runs.csv rows of its current jobs, their mean,
std and Student-t 95% CI over seeds per method, setting and metric, and binned training curves."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from trainers.config import TrainConfig
from trainers.experiments.jobs import make_jobs
from trainers.experiments.spec import Experiment
from trainers.experiments.store import fmt_x, history_columns, read_runs, to_float
from uav_marl.config import from_mapping
from uav_marl.stats import sample_stats

METRICS = ("mission_time_s", "success_rate", "eta", "quality", "energy_j")


def matching_runs(experiment: Experiment, out_dir: Path) -> dict[tuple[str, float | None], list[dict[str, str]]]:
    """runs.csv rows of the experiment's current jobs (stale rows of other settings left out), by
    (method, x), in seed order."""
    jobs = {job.config_hash: job for job in make_jobs(experiment)}
    grouped: dict[tuple[str, float | None], list[dict[str, str]]] = defaultdict(list)
    for row in read_runs(out_dir / "runs.csv"):
        job = jobs.get(row["config_hash"])
        if job is not None:
            grouped[(job.method, job.x)].append(row)
    for rows in grouped.values():
        rows.sort(key=lambda r: int(r["seed"]))
    return dict(grouped)


def summary_row(rows: list[dict[str, Any]], method: str, metric: str) -> dict[str, Any] | None:
    """The first summary row of ``method`` and ``metric`` (any setting), or None."""
    return next((r for r in rows if r["method"] == method and r["metric"] == metric), None)


def time_to_planner_rows(rows: list[dict[str, Any]],
                         method: str) -> list[tuple[int, dict, dict | None, dict | None]]:
    """Per gap p of PLANNER_GAPS_PCT that ``method``'s summary has: (p, its 'reached_planner_{p}pct'
    row, its 'global_step_to_planner_{p}pct' and 'wall_time_s_to_planner_{p}pct' rows or None)."""
    found = []
    for gap in PLANNER_GAPS_PCT:
        reached = summary_row(rows, method, f"reached_planner_{gap}pct")
        if reached is not None:
            found.append((gap, reached, summary_row(rows, method, f"global_step_to_planner_{gap}pct"),
                          summary_row(rows, method, f"wall_time_s_to_planner_{gap}pct")))
    return found


def summarise_experiment(experiment: Experiment, out_dir: Path) -> list[dict[str, Any]]:
    """Summary rows (one per method, setting and metric) from the runs that match the spec."""
    grouped = matching_runs(experiment, out_dir)
    out = []
    for method in experiment.spec.methods:
        for x in experiment.settings():
            rows = grouped.get((method, x), [])
            if not rows:
                continue
            for metric in METRICS:
                s = sample_stats(to_float(r[metric]) for r in rows)
                if s["n"]:
                    out.append(_summary_row(experiment.spec.name, method, x, metric, s))
    if experiment.spec.kind == "training":
        out.extend(_curve_rows(experiment, grouped, out_dir))
    return out


def _summary_row(name: str, method: str, x: float | None, metric: str, s: dict[str, float]) -> dict[str, Any]:
    return {"experiment": name, "method": method, "x": fmt_x(x), "metric": metric, **s,
            "ci_low": s["mean"] - s["ci95"], "ci_high": s["mean"] + s["ci95"]}


#: Training curves: a learner is "within p% of the planner" once a bin's mean training mission
#: time (sampled actions) is at most (1 + p/100) times the planner's evaluation mean at the same
#: setting. 5% is the learners' aim; the exploring policy's curve rarely gets there, so 10% and 25%
#: are reported too.
PLANNER_GAPS_PCT = (5, 10, 25)
CURVE_COLUMNS = ("mission_time_s", "global_step", "wall_time_s")


def full_data_episode(experiment: Experiment, method: str) -> float:
    """The training episode from which ``method`` trains on the env's data size: 0, or the end of
    the data curriculum's ramp (its earlier episodes carry less data, so their mission times cannot
    say how close a learner is to the planner)."""
    cfg = from_mapping(TrainConfig, experiment.train_values(method))
    if not cfg.has_data_curriculum:
        return 0.0
    return cfg.curriculum_budget_fraction * experiment.train_episodes(method)


def _curve_rows(experiment: Experiment, grouped: dict, out_dir: Path) -> list[dict[str, Any]]:
    """Training curves: per bin of episodes (x = its last episode) the mean and CI over seeds of the
    mission time, the env steps and the training wall-clock seconds at the bin's end; and per
    learner and gap p of PLANNER_GAPS_PCT the env steps and wall seconds at which a seed's curve
    first comes within p% of the planner (x empty, metrics 'global_step_to_planner_{p}pct' and
    'wall_time_s_to_planner_{p}pct'; seeds that never do are left out, the fraction that does is
    'reached_planner_{p}pct'). Only bins at the env's data size count (:func:`full_data_episode`)."""
    width = experiment.spec.curve_bin_episodes
    planner = [to_float(r["mission_time_s"]) for r in grouped.get(("planner", None), [])]
    out = []
    for method in experiment.spec.methods:
        histories = [history_columns(out_dir / r["history"], CURVE_COLUMNS)
                     for r in grouped.get((method, None), []) if r.get("history")]
        if not histories:
            continue
        length = min(h["mission_time_s"].size for h in histories)
        bins = max(1, length // width)
        used = bins * width if length >= width else length
        binned = {c: np.stack([h[c][:used].reshape(bins, -1).mean(axis=1) if c == "mission_time_s"
                               else h[c][:used].reshape(bins, -1)[:, -1] for h in histories])
                  for c in CURVE_COLUMNS}
        for b in range(bins):
            episode = float(min((b + 1) * width, length))
            for column in CURVE_COLUMNS:
                out.append(_summary_row(experiment.spec.name, method, episode, f"train_{column}",
                                        sample_stats(binned[column][:, b])))
        first_bin = int(np.ceil(full_data_episode(experiment, method) / width))
        for gap in PLANNER_GAPS_PCT if planner else ():
            target = (1 + gap / 100) * float(np.mean(planner))
            reached = [first_bin + np.flatnonzero(curve[first_bin:] <= target) for curve in binned["mission_time_s"]]
            firsts = [(seed, hits[0]) for seed, hits in enumerate(reached) if hits.size]
            out.append(_summary_row(experiment.spec.name, method, None, f"reached_planner_{gap}pct",
                                    sample_stats([float(hits.size > 0) for hits in reached])))
            for column in ("global_step", "wall_time_s"):
                values = [binned[column][seed, first] for seed, first in firsts]
                if values:
                    out.append(_summary_row(experiment.spec.name, method, None, f"{column}_to_planner_{gap}pct",
                                            sample_stats(values)))
    return out
