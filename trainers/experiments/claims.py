"""The paper's Sec. V claims, checked against the experiments' runs: ``uav-marl experiment report``.

Each claim gets a verdict ("holds", "partly", "does not hold", or "not run") and the numbers it
rests on. The criteria are fixed here, before looking at results:

* "least mission time": Hybrid's mean (over seeds) is below EP's and Triple PPO's at every N.
* "matches" / "falls behind": the Student-t 95% CI of the per-seed paired difference EP - Hybrid
  (both evaluated on the same episodes) contains 0 / lies above 0.
* "Hybrid beats EP" (the paper's case for power control): that paired CI of EP - Hybrid lies above 0
  at every N of the paper (partly: at some).
* "within 5% of the planner" (not a claim of the paper; the yardstick of the learners): the mean
  over seeds of the per-seed ratio learner / planner (both on the same episodes) is <= 1.05 at
  every N of the paper, for the paper's budget and for the default budget (``hybrid_long``).
* "reaches T_max": mean mission time >= 95% of T_max.
* "linear in data size": a least-squares line through the means has R^2 >= 0.98.
* "rises with lambda": Spearman rank correlation between lambda and the mean >= 0.9.
* "converged within the budget": the mean of the last 10% of training episodes differs from the
  mean of the 10% before by less than 5% (and the curve is reported, so a flat failing curve at
  T_max is visible as such).
* "eta approaches eta*(lambda)": |mean learned eta - eta*(lambda)| <= 0.05 at every lambda.

The users claims are judged at the paper's N (4..PAPER_MAX_USERS); the figure's larger N are
reported beside them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trainers.experiments.spec import EXPERIMENTS, LABELS, PAPER_BUDGET_METHODS, RL_METHODS, Experiment, load_experiment
from trainers.experiments.store import history_columns, read_summary, to_float
from trainers.experiments.summary import PLANNER_GAPS_PCT, matching_runs, time_to_planner_rows
from uav_marl.stats import sample_stats

#: Fig. 4 of the paper stops at N = 8; the sweep's N = 12, 16 go beyond it.
PAPER_MAX_USERS = 8
#: "Within 5% of the planner": the learner / planner mission-time ratio at most this.
PLANNER_TOLERANCE = 1.05
#: "eta approaches eta*": the largest |eta - eta*| allowed.
ETA_TOLERANCE = 0.05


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


def _paired(runs: dict, minuend: str, subtrahend: str, x: float | None) -> list[float]:
    """Per-seed differences minuend - subtrahend (seeds that both ran; same evaluation episodes)."""
    a, b = _values(runs, minuend, x), _values(runs, subtrahend, x)
    return [a[s] - b[s] for s in sorted(set(a) & set(b))]


def _ratios(runs: dict, method: str, reference: str, x: float | None) -> list[float]:
    a, b = _values(runs, method, x), _values(runs, reference, x)
    return [a[s] / b[s] for s in sorted(set(a) & set(b))]


def users_claims(experiment: Experiment, runs: dict) -> list[Claim]:
    fig = experiment.spec.figure
    xs = [x for x in experiment.settings() if x <= PAPER_MAX_USERS]
    t_max = experiment.env.max_time_s
    claims = []
    missing = _missing(runs, experiment, PAPER_BUDGET_METHODS)
    texts = ("Hybrid Action needs the least mission time at every N",
             "EP matches Hybrid at N = 4-5 and falls behind from N = 6",
             "Hybrid beats EP (power control pays): paired EP - Hybrid above 0 at every N",
             "Triple PPO is worse than Hybrid and reaches T_max at N = 8")
    if missing:
        claims += [Claim(fig, t, "not run", f"no runs of {', '.join(missing)}") for t in texts]
        return claims + planner_claims(experiment, runs, xs)
    least, parts = [], []
    for x in experiment.settings():
        means = {m: _ci(list(_values(runs, m, x).values())) for m in ("hybrid", "ep", "triple", "planner", "greedy")
                 if (m, x) in runs}
        if not means:
            continue
        if x in xs:
            least.append(_mean(runs, "hybrid", x) < min(_mean(runs, "ep", x), _mean(runs, "triple", x)))
        parts.append(f"N={x:g}: " + ", ".join(f"{LABELS[m].split(' (')[0]} {_fmt(*v)}" for m, v in means.items()))
    claims.append(Claim(fig, texts[0], _verdict(least),
                        "; ".join(parts) + f" s (mean ± 95% CI over {_seeds(runs)} seeds; judged at N <= "
                        f"{PAPER_MAX_USERS})"))
    flags, beats, parts = [], [], []
    for x in xs:
        mean, half = _ci(_paired(runs, "ep", "hybrid", x))
        paired = half > 0
        matches, behind = paired and abs(mean) <= half, paired and mean - half > 0
        flags.append(matches if x <= 5 else behind)
        beats.append(behind)
        word = "match" if matches else "behind" if behind else "ahead" if paired and mean + half < 0 else "?"
        parts.append(f"N={x:g}: {mean:+.2f} ± {half:.2f} ({word})")
    evidence = "paired EP - Hybrid: " + "; ".join(parts) + " s"
    claims.append(Claim(fig, texts[1], _verdict(flags), evidence))
    claims.append(Claim(fig, texts[2], _verdict(beats), evidence))
    worse = [_mean(runs, "triple", x) > _mean(runs, "hybrid", x) for x in xs]
    last = max(xs)
    at_tmax = _mean(runs, "triple", last) >= 0.95 * t_max
    success = _mean(runs, "triple", last, "success_rate")
    claims.append(Claim(fig, texts[3], _verdict([all(worse), at_tmax]),
                        f"Triple worse than Hybrid at {sum(worse)}/{len(xs)} N; at N={last:g} Triple "
                        f"{_mean(runs, 'triple', last):.1f} s (T_max {t_max:g} s), success {success:.0%}"))
    return claims + planner_claims(experiment, runs, xs)


def planner_claims(experiment: Experiment, runs: dict, xs: list[float]) -> list[Claim]:
    """The learners against the planner (the package's yardstick, not a claim of the paper)."""
    fig = experiment.spec.figure
    claims = []
    for method in ("hybrid", "ep", "triple", "hybrid_long"):
        if method not in experiment.spec.methods:
            continue
        text = f"{LABELS[method]} is within 5% of the planner at every N"
        if _missing(runs, experiment, (method, "planner")):
            claims.append(Claim(fig, text, "not run", f"no runs of {method} or planner"))
            continue
        flags, parts, seeds = [], [], set()
        for x in experiment.settings():
            ratios = _ratios(runs, method, "planner", x)
            if not ratios:
                continue
            seeds.add(len(ratios))
            mean, half = _ci(ratios)
            if x in xs:
                flags.append(mean <= PLANNER_TOLERANCE)
            diff_mean, diff_half = _ci(_paired(runs, method, "planner", x))
            success = _mean(runs, method, x, "success_rate")
            parts.append(f"N={x:g}: ratio {mean:.3f} ± {half:.3f}, paired diff {diff_mean:+.2f} ± {diff_half:.2f} s, "
                         f"success {success:.0%}")
        claims.append(Claim(fig, text, _verdict(flags) if flags else "not run",
                            "; ".join(parts) + f" (n = {'/'.join(map(str, sorted(seeds)))} seeds; judged at N <= "
                            f"{PAPER_MAX_USERS})"))
    return claims


def datasize_claims(experiment: Experiment, runs: dict) -> list[Claim]:
    fig = experiment.spec.figure
    text = "Mission time grows linearly with data size (Hybrid, EP); Triple PPO stays at T_max (N = 8)"
    complete = [x for x in experiment.settings() if all((m, x) in runs for m in PAPER_BUDGET_METHODS)]
    if len(complete) < 3:  # a line through fewer points says nothing
        return [Claim(fig, text, "not run", f"every learner has run at {len(complete)} of "
                      f"{len(experiment.settings())} data sizes ({', '.join(f'{x:g}' for x in complete) or 'none'})")]
    xs = np.array(complete, dtype=float)
    flags, parts = [], []
    for method in ("hybrid", "ep", "planner", "greedy"):
        if not any((method, x) in runs for x in xs):
            continue
        y = np.array([_mean(runs, method, x) for x in xs])
        slope, intercept = np.polyfit(xs, y, 1)
        r2 = 1.0 - np.sum((y - (slope * xs + intercept)) ** 2) / max(np.sum((y - y.mean()) ** 2), 1e-12)
        if method in PAPER_BUDGET_METHODS:
            flags.append(r2 >= 0.98)
        parts.append(f"{LABELS[method].split(' (')[0]}: {slope:.3f} s/Mb, intercept {intercept:.1f} s, R² {r2:.3f}")
    t_max = experiment.env.max_time_s
    triple = [_mean(runs, "triple", x) for x in xs]
    flags.append(all(t >= 0.95 * t_max for t in triple))
    parts.append("Triple: " + ", ".join(f"{t:.0f}" for t in triple) + " s")
    parts.append(f"over {', '.join(f'{x:g}' for x in complete)} Mb")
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
    parts.append("lambda = " + ", ".join(f"{x:g}" for x in xs))
    claims = [Claim(fig, text, _verdict(flags), "; ".join(parts))]
    if any(math.isnan(v) for v in star):
        return claims
    for method in ("hybrid", "hybrid_long"):
        if method not in experiment.spec.methods:
            continue
        claim = f"{LABELS[method]}'s eta is within {ETA_TOLERANCE} of eta*(lambda) at every lambda"
        learned = [_mean(runs, method, x, "eta") for x in xs]
        if all(math.isnan(v) for v in learned):
            claims.append(Claim(fig, claim, "not run", f"no runs of {method}"))
            continue
        gaps = [abs(a - b) for a, b in zip(learned, star, strict=True) if not math.isnan(a)]
        cells = [f"{x:g}: {a:.3f} vs {b:.3f}" for x, a, b in zip(xs, learned, star, strict=True) if not math.isnan(a)]
        claims.append(Claim(fig, claim, _verdict([g <= ETA_TOLERANCE for g in gaps]),
                            "eta (mean over seeds) vs eta* at lambda " + "; ".join(cells)
                            + f"; max |eta - eta*| {max(gaps):.3f} ({len(gaps)}/{len(xs)} lambdas run)"))
    return claims


def training_claims(experiment: Experiment, runs: dict, out_root: Path) -> list[Claim]:
    fig = experiment.spec.figure
    budget = experiment.spec.train_episodes
    text = f"All three methods converge within {budget} episodes (N = 5, 100 Mb)"
    missing = _missing(runs, experiment, PAPER_BUDGET_METHODS)
    if missing:
        return [Claim(fig, text, "not run", f"no runs of {', '.join(missing)}")]
    flags, parts = [], []
    for method in PAPER_BUDGET_METHODS:
        curves = [history_columns(out_root / experiment.spec.name / r["history"])["mission_time_s"]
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
    claims = [Claim(fig, text, _verdict(flags), "; ".join(parts) + f" ({_seeds(runs)} seeds)")]
    return claims + [time_to_planner_claim(experiment, out_root)]


def time_to_planner_claim(experiment: Experiment, out_root: Path) -> Claim:
    """How many env steps and wall-clock seconds each learner's training curve needs to come within
    5% (and 10%, 25%) of the planner, from the training summary; not a claim of the paper. The
    verdict is on 5%: every seed of every learner gets there."""
    text = ("Every learner's training curve comes within 5% of the planner (with the env steps and wall "
            "time to 5 / 10 / 25%)")
    path = out_root / experiment.spec.name / "summary.csv"
    rows = read_summary(path) if path.exists() else []

    parts, flags = [], []
    for method in experiment.spec.methods:
        gaps = time_to_planner_rows(rows, method) if method in RL_METHODS else []
        if not gaps or gaps[0][0] != PLANNER_GAPS_PCT[0]:
            continue
        cells = []
        for gap, reached, steps, wall in gaps:
            if gap == PLANNER_GAPS_PCT[0]:
                flags.append(reached["mean"] == 1.0)
            where = "" if steps is None else (f" at {_fmt(steps['mean'] / 1e3, steps['ci95'] / 1e3)} k steps, "
                                              f"{_fmt(wall['mean'], wall['ci95'])} s")
            cells.append(f"{gap}%: {reached['mean']:.0%} of {int(reached['n'])} seeds{where}")
        parts.append(f"{LABELS[method]}: " + ", ".join(cells))
    if not parts:
        return Claim(experiment.spec.figure, text, "not run", "no training curves with a planner reference")
    return Claim(experiment.spec.figure, text, _verdict(flags),
                 "; ".join(parts) + " (training curves: sampled actions, bins of "
                 f"{experiment.spec.curve_bin_episodes} episodes; mean ± 95% CI over the seeds that get there)")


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
