"""The paper's Sec. V claims, checked against the experiments' runs: ``uav-marl experiment report``.

Each claim gets a verdict ("holds", "partly", "does not hold", or "not run") and the numbers it
rests on. The criteria are fixed here, before looking at results:

* "least mission time": Hybrid's mean (over seeds) is below EP's and Triple PPO's at every N.
* "matches" / "falls behind": the Student-t 95% CI of the per-seed paired difference EP - Hybrid
  (both evaluated on the same episodes) contains 0 / lies above 0.
* "reaches T_max": mean mission time >= 95% of T_max.
* "linear in data size": a least-squares line through the means has R^2 >= 0.98.
* "rises with lambda": Spearman rank correlation between lambda and the mean >= 0.9.
* "converged within the budget": the mean of the last 10% of training episodes differs from the
  mean of the 10% before by less than 5% (and the curve is reported, so a flat failing curve at
  T_max is visible as such).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainers.experiments.spec import EXPERIMENTS, LABELS, RL_METHODS, Experiment, load_experiment
from trainers.experiments.store import history_mission_times, read_summary, to_float
from trainers.experiments.summary import matching_runs
from uav_marl.stats import sample_stats


@dataclass
class Claim:
    figure: str
    text: str
    verdict: str
    evidence: str


def _values(runs: dict, method: str, x: float | None, metric: str = "mission_time_s") -> dict[int, float]:
    return {int(r["seed"]): to_float(r[metric]) for r in runs.get((method, x), [])}


def _mean(runs: dict, method: str, x: float | None, metric: str = "mission_time_s") -> float:
    v = list(_values(runs, method, x, metric).values())
    return float(np.mean(v)) if v else math.nan


def _ci(values: list[float]) -> tuple[float, float]:
    s = sample_stats(values)
    return s["mean"], s["ci95"]


def _fmt(mean: float, half: float) -> str:
    return f"{mean:.1f} ± {half:.1f}"


def _seeds(runs: dict) -> str:
    counts = sorted({len(v) for (m, _), v in runs.items() if m in RL_METHODS})
    return "/".join(map(str, counts)) or "0"


def _verdict(flags: list[bool]) -> str:
    if flags and all(flags):
        return "holds"
    return "partly" if any(flags) else "does not hold"


def _missing(runs: dict, experiment: Experiment, methods: tuple[str, ...]) -> list[str]:
    return [m for m in methods if not any((m, x) in runs for x in experiment.settings())]


def users_claims(experiment: Experiment, runs: dict) -> list[Claim]:
    fig = experiment.spec.figure
    xs = experiment.settings()
    t_max = experiment.env.max_time_s
    claims = []
    missing = _missing(runs, experiment, RL_METHODS)
    texts = ("Hybrid Action needs the least mission time at every N",
             "EP matches Hybrid at N = 4-5 and falls behind from N = 6",
             "Triple PPO is worse than Hybrid and reaches T_max at N = 8")
    if missing:
        return [Claim(fig, t, "not run", f"no runs of {', '.join(missing)}") for t in texts]
    least, parts = [], []
    for x in xs:
        means = {m: _ci(list(_values(runs, m, x).values())) for m in ("hybrid", "ep", "triple", "greedy")
                 if (m, x) in runs}
        least.append(_mean(runs, "hybrid", x) < min(_mean(runs, "ep", x), _mean(runs, "triple", x)))
        parts.append(f"N={x:g}: " + ", ".join(f"{LABELS[m].split(' (')[0]} {_fmt(*v)}" for m, v in means.items()))
    claims.append(Claim(fig, texts[0], _verdict(least),
                        "; ".join(parts) + f" s (mean ± 95% CI over {_seeds(runs)} seeds)"))
    flags, parts = [], []
    for x in xs:
        h, e = _values(runs, "hybrid", x), _values(runs, "ep", x)
        diff = [e[s] - h[s] for s in sorted(set(h) & set(e))]
        mean, half = _ci(diff)
        matches = abs(mean) <= half if len(diff) > 1 else False
        behind = mean - half > 0 if len(diff) > 1 else False
        flags.append(matches if x <= 5 else behind)
        word = "match" if matches else "behind" if behind else "ahead" if mean + half < 0 else "?"
        parts.append(f"N={x:g}: {mean:+.1f} ± {half:.1f} ({word})")
    claims.append(Claim(fig, texts[1], _verdict(flags), "paired EP - Hybrid: " + "; ".join(parts) + " s"))
    worse = [_mean(runs, "triple", x) > _mean(runs, "hybrid", x) for x in xs]
    last = max(xs)
    at_tmax = _mean(runs, "triple", last) >= 0.95 * t_max
    success = _mean(runs, "triple", last, "success_rate")
    claims.append(Claim(fig, texts[2], _verdict([all(worse), at_tmax]),
                        f"Triple worse than Hybrid at {sum(worse)}/{len(xs)} N; at N={last:g} Triple "
                        f"{_mean(runs, 'triple', last):.1f} s (T_max {t_max:g} s), success {success:.0%}"))
    return claims


def datasize_claims(experiment: Experiment, runs: dict) -> list[Claim]:
    fig = experiment.spec.figure
    text = "Mission time grows linearly with data size (Hybrid, EP); Triple PPO stays at T_max (N = 8)"
    missing = _missing(runs, experiment, RL_METHODS)
    if missing:
        return [Claim(fig, text, "not run", f"no runs of {', '.join(missing)}")]
    xs = np.array(experiment.settings(), dtype=float)
    flags, parts = [], []
    for method in ("hybrid", "ep", "greedy"):
        if not any((method, x) in runs for x in xs):
            continue
        y = np.array([_mean(runs, method, x) for x in xs])
        slope, intercept = np.polyfit(xs, y, 1)
        r2 = 1.0 - np.sum((y - (slope * xs + intercept)) ** 2) / max(np.sum((y - y.mean()) ** 2), 1e-12)
        if method != "greedy":
            flags.append(r2 >= 0.98)
        parts.append(f"{LABELS[method].split(' (')[0]}: {slope:.3f} s/Mb, intercept {intercept:.1f} s, R² {r2:.3f}")
    t_max = experiment.env.max_time_s
    triple = [_mean(runs, "triple", x) for x in xs]
    flags.append(all(t >= 0.95 * t_max for t in triple))
    parts.append("Triple: " + ", ".join(f"{t:.0f}" for t in triple) + " s")
    return [Claim(fig, text, _verdict(flags), "; ".join(parts))]


def lambda_claims(experiment: Experiment, runs: dict) -> list[Claim]:
    fig = experiment.spec.figure
    text = "eta, Q(eta) and energy rise with lambda (Hybrid); eta approaches eta*(lambda)"
    if _missing(runs, experiment, ("hybrid",)):
        return [Claim(fig, text, "not run", "no runs of hybrid")]
    xs = experiment.settings()
    flags, parts = [], []
    for metric, name in (("eta", "eta"), ("quality", "Q"), ("energy_j", "E")):
        y = [_mean(runs, "hybrid", x, metric) for x in xs]
        rho = _spearman(np.asarray(xs, float), np.asarray(y))
        flags.append(rho >= 0.9)
        digits = 3 if metric != "energy_j" else 4
        parts.append(f"{name}: " + ", ".join(f"{v:.{digits}f}" for v in y) + f" (Spearman {rho:.2f})")
    star = [_mean(runs, "analytic", x, "eta") for x in xs]
    learned = [_mean(runs, "hybrid", x, "eta") for x in xs]
    if not any(math.isnan(s) for s in star):
        gap = np.abs(np.array(learned) - np.array(star))
        parts.append("eta*: " + ", ".join(f"{v:.3f}" for v in star) + f"; |eta - eta*| mean {gap.mean():.3f}, "
                     f"max {gap.max():.3f}")
    parts.append("lambda = " + ", ".join(f"{x:g}" for x in xs))
    return [Claim(fig, text, _verdict(flags), "; ".join(parts))]


def training_claims(experiment: Experiment, runs: dict, out_root: Path) -> list[Claim]:
    fig = experiment.spec.figure
    budget = experiment.spec.train_episodes
    text = f"All three methods converge within {budget} episodes (N = 5, 100 Mb)"
    missing = _missing(runs, experiment, RL_METHODS)
    if missing:
        return [Claim(fig, text, "not run", f"no runs of {', '.join(missing)}")]
    flags, parts = [], []
    for method in RL_METHODS:
        curves = [history_mission_times(out_root / experiment.spec.name / r["history"])
                  for r in runs[(method, None)] if r.get("history")]
        tail = max(1, budget // 10)
        last = [float(np.mean(c[-tail:])) for c in curves]
        before = [float(np.mean(c[-2 * tail:-tail])) for c in curves]
        change = [abs(a - b) / max(b, 1e-9) for a, b in zip(last, before, strict=True)]
        flags.append(all(c < 0.05 for c in change))
        first = [float(np.mean(c[:tail])) for c in curves]
        evaluation = _mean(runs, method, None)
        parts.append(f"{LABELS[method]}: first {tail} eps {np.mean(first):.1f} s, last {tail} "
                     f"{np.mean(last):.1f} s (change vs the {tail} before: max {100 * max(change):.1f}%), "
                     f"evaluation {evaluation:.1f} s")
    return [Claim(fig, text, _verdict(flags), "; ".join(parts) + f" ({_seeds(runs)} seeds)")]


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    if x.size < 3:
        return math.nan
    if np.ptp(y) <= 1e-9 * max(1.0, float(np.max(np.abs(y)))):
        return 0.0  # constant up to rounding: no trend
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def evaluate_claims(out_root: str | Path = "results", **overrides: Any) -> list[Claim]:
    """All claims, from the runs under ``out_root`` that match the specs (with ``overrides``)."""
    out_root = Path(out_root)
    claims: list[Claim] = []
    for name in EXPERIMENTS:
        experiment = load_experiment(name, **overrides)
        runs = matching_runs(experiment, out_root / experiment.spec.name)
        if name == "users":
            claims += users_claims(experiment, runs)
        elif name == "datasize":
            claims += datasize_claims(experiment, runs)
        elif name == "lambda":
            claims += lambda_claims(experiment, runs)
        else:
            claims += training_claims(experiment, runs, out_root)
    return claims


def figure_tables(out_root: str | Path = "results", **overrides: Any) -> str:
    """Markdown tables of each figure's points: mean ± 95% CI over seeds, from the summaries."""
    out_root = Path(out_root)
    parts = []
    for name in EXPERIMENTS:
        experiment = load_experiment(name, **overrides)
        path = out_root / name / "summary.csv"
        if not path.exists():
            parts.append(f"### {experiment.spec.figure} ({name})\n\nnot run\n")
            continue
        rows = [r for r in read_summary(path) if r["x"] is not None or experiment.spec.kind == "training"]
        metrics = {"sweep": ("mission_time_s",), "lambda": ("eta", "quality", "energy_j"),
                   "training": ("mission_time_s",)}[experiment.spec.kind]
        xs = experiment.settings()
        head = "x" if experiment.spec.kind != "training" else "setting"
        label = experiment.spec.sweep_label or "N = 5, 100 Mb"
        parts.append(f"### {experiment.spec.figure} ({name})\n")
        for metric in metrics:
            lines = [f"{metric} by method (rows) and {label} (columns), mean ± 95% CI over seeds "
                     f"(n = seeds):\n", "| method | " + " | ".join(f"{x:g}" if x is not None else head for x in xs)
                     + " |", "|---|" + "---|" * len(xs)]
            for method in experiment.spec.methods:
                cells = []
                for x in xs:
                    r = next((r for r in rows if r["method"] == method and r["metric"] == metric
                              and (r["x"] == x or (x is None and r["x"] is None))), None)
                    digits = 4 if metric == "energy_j" else 3 if metric in ("eta", "quality") else 1
                    cells.append("" if r is None else f"{r['mean']:.{digits}f} ± {r['ci95']:.{digits}f} "
                                 f"(n={int(r['n'])})")
                if any(cells):
                    lines.append(f"| {LABELS.get(method, method)} | " + " | ".join(cells) + " |")
            parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


def claims_markdown(claims: list[Claim]) -> str:
    lines = ["| Figure | Claim | Verdict | Measured |", "|---|---|---|---|"]
    for c in claims:
        lines.append(f"| {c.figure} | {c.text} | **{c.verdict}** | {c.evidence} |")
    return "\n".join(lines) + "\n"
