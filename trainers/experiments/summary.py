"""Per-setting statistics of an experiment: the runs.csv rows of its current jobs, their mean,
std and Student-t 95% CI over seeds per method, setting and metric, and binned training curves."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from trainers.experiments.jobs import make_jobs
from trainers.experiments.spec import Experiment
from trainers.experiments.store import fmt_x, history_mission_times, read_runs, to_float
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


def _curve_rows(experiment: Experiment, grouped: dict, out_dir: Path) -> list[dict[str, Any]]:
    """Training curves: mission time per bin of episodes, mean and CI over seeds (x = last episode)."""
    width = experiment.spec.curve_bin_episodes
    out = []
    for method in experiment.spec.methods:
        curves = [history_mission_times(out_dir / r["history"]) for r in grouped.get((method, None), [])
                  if r.get("history")]
        if not curves:
            continue
        length = min(c.size for c in curves)
        bins = max(1, length // width)
        binned = np.stack([c[:bins * width].reshape(bins, -1).mean(axis=1) if length >= width
                           else c[:length].mean(keepdims=True) for c in curves])
        for b in range(binned.shape[1]):
            episode = min((b + 1) * width, length)
            out.append(_summary_row(experiment.spec.name, method, float(episode), "train_mission_time_s",
                                    sample_stats(binned[:, b])))
    return out
