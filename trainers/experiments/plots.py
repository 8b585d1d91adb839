"""The experiments' figures (matplotlib, Agg backend): mission time against a swept field, eta, Q
and energy against lambda, and training curves."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from trainers.checkpoint import write_atomically
from trainers.experiments.spec import BASELINE_METHODS, LABELS, REFERENCE_METHODS, RL_METHODS, Experiment
from trainers.experiments.store import to_float
from trainers.experiments.summary import summary_row, time_to_planner_rows
from uav_marl import physics
from uav_marl.actions import best_model_scale
from uav_marl.config import EnvConfig

STYLES = {
    "hybrid": {"color": "tab:red", "marker": "o"},
    "ep": {"color": "tab:blue", "marker": "s"},
    "triple": {"color": "tab:green", "marker": "^"},
    "greedy": {"color": "tab:gray", "marker": "D", "linestyle": "--"},
    "planner": {"color": "tab:purple", "marker": "P", "linestyle": "-."},
    "hover": {"color": "tab:brown", "marker": "x", "linestyle": ":"},
    "random": {"color": "tab:purple", "marker": "v", "linestyle": ":"},
    "lower_bound": {"color": "black", "marker": "", "linestyle": "--"},
    "analytic": {"color": "black", "marker": "", "linestyle": "--"},
    "hybrid_long": {"color": "darkred", "marker": "o", "markerfacecolor": "white", "linestyle": "-"},
    "ep_long": {"color": "navy", "marker": "s", "markerfacecolor": "white", "linestyle": "-"},
    "triple_long": {"color": "darkgreen", "marker": "^", "markerfacecolor": "white", "linestyle": "-"},
}


def _series(rows: list[dict[str, Any]], method: str, metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    picked = sorted((r for r in rows if r["method"] == method and r["metric"] == metric and r["x"] is not None
                     and r["x"] != ""), key=lambda r: float(r["x"]))
    x = np.array([float(r["x"]) for r in picked])
    return x, np.array([r["mean"] for r in picked]), np.array([r["ci95"] for r in picked])


def _line(ax: Any, x: np.ndarray, mean: np.ndarray, half: np.ndarray, method: str, label: str | None = None,
          clip: tuple[float, float] | None = None, **style: Any) -> None:
    """Mean line and its CI band; ``clip`` bounds the band to the quantity's range (mission time
    lies in [0, T_max], so a band beyond is drawn to the bound)."""
    kwargs = {**STYLES.get(method, {}), **style}
    color = kwargs.get("color")
    ax.plot(x, mean, label=label or LABELS.get(method, method), markersize=5, linewidth=1.6, **kwargs)
    if np.any(half > 0):
        low, high = mean - half, mean + half
        if clip is not None:
            low, high = np.clip(low, *clip), np.clip(high, *clip)
        ax.fill_between(x, low, high, color=color, alpha=0.12, linewidth=0)


def plot_experiment(experiment: Experiment, rows: list[dict[str, Any]], path: Path,
                    runs: dict[tuple[str, float | None], list[dict[str, str]]] | None = None) -> None:
    """The experiment's figure, from its summary rows (matplotlib, Agg backend); with ``runs``
    (see :func:`matching_runs`) each seed's value is drawn as a small dot beside the mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec_ = experiment.spec
    title = f"{spec_.figure}: {spec_.title}" if spec_.figure else spec_.title
    if spec_.kind == "training":
        fig, axes = plt.subplots(1, len(CURVE_AXES), figsize=(15.0, 4.8), dpi=120, sharey=True)
        _plot_training(axes, experiment, rows)
        fig.suptitle(title, fontsize=10)
    else:
        fig, ax = plt.subplots(figsize=(6.4, 5.6 if spec_.kind == "lambda" else 4.6), dpi=120)
        if spec_.kind == "sweep":
            _plot_sweep(ax, experiment, rows, runs or {})
        else:
            _plot_lambda(ax, experiment, rows)
        ax.set_title(title, fontsize=10)
        axes = [ax]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.text(0.99, 0.01, _footnote(experiment, rows), ha="right", va="bottom", fontsize=6.5, color="0.35")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    image = io.BytesIO()
    fig.savefig(image, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    write_atomically(path, image.getvalue())


def _footnote(experiment: Experiment, rows: list[dict[str, Any]]) -> str:
    seeds = sorted({int(r["n"]) for r in rows if r["method"] in RL_METHODS + BASELINE_METHODS
                    and r["metric"] == "mission_time_s"})
    seed_text = "/".join(str(s) for s in seeds) if seeds else "0"
    learners = [m for m in experiment.spec.methods if m in RL_METHODS]
    budgets = sorted({experiment.train_episodes(m) for m in learners})
    budget = f", {'/'.join(map(str, budgets))} training episodes" if learners else ""
    return (f"mean and 95% CI over {seed_text} seeds{budget}, {experiment.spec.eval_episodes} "
            f"evaluation episodes per seed")


def _plot_sweep(ax: Any, experiment: Experiment, rows: list[dict[str, Any]],
                runs: dict[tuple[str, float | None], list[dict[str, str]]]) -> None:
    spec_ = experiment.spec
    values = list(spec_.sweep_values)
    step = (max(values) - min(values)) / max(len(values) - 1, 1) if len(values) > 1 else 1.0
    seeded = [m for m in spec_.methods if m not in REFERENCE_METHODS]
    t_max = experiment.env.max_time_s
    axes = [ax]
    if spec_.zoom_x:
        inset = ax.inset_axes((0.42, 0.56, 0.34, 0.3))
        axes.append(inset)
    for axis in axes:
        for method in spec_.methods:
            x, mean, half = _series(rows, method, "mission_time_s")
            if x.size:
                _line(axis, x, mean, half, method, clip=(0.0, t_max))
            if method in seeded:  # each seed, offset sideways per method so the dots do not overlap
                offset = (seeded.index(method) - (len(seeded) - 1) / 2) * 0.04 * step
                dots = [(v + offset, to_float(r["mission_time_s"])) for v in values
                        for r in runs.get((method, v), [])]
                if dots:
                    axis.scatter(*zip(*dots, strict=True), s=10, color=STYLES[method]["color"], alpha=0.6,
                                 linewidths=0, zorder=3)
    if spec_.zoom_x:
        lo, hi = spec_.zoom_x
        inside = [r["mean"] for r in rows if r["metric"] == "mission_time_s" and r["x"] not in (None, "")
                  and lo <= float(r["x"]) <= hi and r["method"] in RL_METHODS + ("greedy", "planner")]
        if inside:
            inset.set_xlim(lo - 0.1 * step, hi + 0.1 * step)
            inset.set_ylim(min(inside) - 1.5, max(inside) + 1.5)
            inset.set_xticks([v for v in values if lo <= v <= hi])
            inset.tick_params(labelsize=7)
            inset.grid(True, alpha=0.3)
            inset.set_title("zoom (means)", fontsize=7)
            ax.indicate_inset_zoom(inset, edgecolor="0.4")
        else:
            inset.remove()
    ax.axhline(experiment.env.max_time_s, color="0.5", linestyle=":", linewidth=1,
               label=f"$T_{{max}}$ = {experiment.env.max_time_s:g} s")
    ax.set_xlabel(spec_.sweep_label or spec_.sweep_field)
    ax.set_ylabel("Mission time (s); dots: single seeds")
    ax.set_xticks(list(spec_.sweep_values))
    ax.set_ylim(0, experiment.env.max_time_s * 1.12)
    ax.legend(fontsize=7.5, loc="lower right", ncol=2, framealpha=0.9)


def analytic_curve(env: EnvConfig, lambdas: np.ndarray) -> dict[str, np.ndarray]:
    """eta*(lambda) of the per-bit utility and its Q and energy, on a grid of lambda values."""
    eta = np.array([best_model_scale(env.replace(quality_weight=float(lam))) for lam in lambdas])
    energy = physics.computation_energy_j(eta, *env.energy_args)
    return {"eta": eta, "quality": physics.reconstruction_quality(eta, env.quality_weights), "energy_j": energy}


def _plot_lambda(ax: Any, experiment: Experiment, rows: list[dict[str, Any]]) -> None:
    spec_ = experiment.spec
    right = ax.twinx()
    ax.set_zorder(right.get_zorder() + 1)
    ax.patch.set_visible(False)
    panels = (("eta", ax, "tab:blue", "o", r"$\eta$"), ("quality", ax, "tab:green", "s", r"$Q(\eta)$"),
              ("energy_j", right, "tab:red", "^", "Energy"))
    handles = []
    for method in spec_.methods:
        if method == "analytic":
            continue
        name = LABELS.get(method, method)
        # The default-budget series is drawn hollow and larger, so it shows where it lies on the other.
        hollow = "markerfacecolor" in STYLES.get(method, {})
        for metric, axis, color, marker, label in panels:
            x, mean, half = _series(rows, method, metric)
            if not x.size:
                continue
            (line,) = axis.plot(x, mean, color=color, marker=marker, markersize=9 if hollow else 6,
                                markerfacecolor="none" if hollow else color, markeredgewidth=1.4,
                                linestyle="none", label=f"{label}, {name}")
            if np.any(half > 0):
                axis.errorbar(x, mean, yerr=half, color=color, linestyle="none", capsize=3)
            handles.append(line)
    if "analytic" in spec_.methods:
        lo, hi = min(spec_.sweep_values), max(spec_.sweep_values)
        grid = np.linspace(lo, hi, 101)
        curve = analytic_curve(experiment.env, grid)
        names = {"eta": r"$\eta^*(\lambda)$ (analytic)", "quality": r"$Q(\eta^*)$ (analytic)",
                 "energy_j": r"Energy at $\eta^*$ (analytic)"}
        for metric, axis, color, _, _ in panels:
            (line,) = axis.plot(grid, curve[metric], color=color, linestyle="--", linewidth=1.1, alpha=0.8,
                                label=names[metric])
            handles.append(line)
    ax.set_xlabel(spec_.sweep_label or r"$\lambda$")
    ax.set_ylabel(r"Model scale $\eta$, quality $Q(\eta)$")
    right.set_ylabel("Computation energy per user (J)", color="tab:red")
    right.tick_params(axis="y", colors="tab:red")
    ax.set_ylim(0, 1.05)
    right.set_ylim(0, None)
    ax.set_xticks(list(spec_.sweep_values))
    ax.legend(handles=handles, labels=[h.get_label() for h in handles], fontsize=7.5, loc="upper center",
              bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)


#: The training figure's panels: the curve's x axis (a summary metric; '' for the episode) and label.
CURVE_AXES = (("", "Episode"), ("train_global_step", "Env steps (slots summed over copies)"),
              ("train_wall_time_s", "Training wall-clock time (s, one core)"))


def _plot_training(axes: Any, experiment: Experiment, rows: list[dict[str, Any]]) -> None:
    """Mission time during training against episodes, env steps and wall-clock seconds (mean and
    CI over seeds per bin of curve_bin_episodes), with the baselines' evaluations as lines; the
    legend of the last panel gives the steps and seconds each learner needed to come within 5% of
    the planner."""
    spec_ = experiment.spec
    t_max = experiment.env.max_time_s
    for ax, (x_metric, x_label) in zip(axes, CURVE_AXES, strict=True):
        for method in spec_.methods:
            if method in RL_METHODS:
                episodes, mean, half = _series(rows, method, "train_mission_time_s")
                if not episodes.size:
                    continue
                x = episodes if not x_metric else _series(rows, method, x_metric)[1]
                label = LABELS.get(method, method)
                if x_metric == "train_wall_time_s":
                    label += _time_to_planner(rows, method)
                _line(ax, x, mean, half, method, label=label, marker="", clip=(0.0, t_max))
            else:
                value = summary_row(rows, method, "mission_time_s")
                if value is not None:
                    suffix = "" if method in REFERENCE_METHODS else " (evaluation)"
                    ax.axhline(value["mean"], label=f"{LABELS.get(method, method)}{suffix}",
                               color=STYLES[method]["color"], linestyle=STYLES[method].get("linestyle", "--"),
                               linewidth=1.2)
        ax.axhline(t_max, color="0.5", linestyle=":", linewidth=1, label=f"$T_{{max}}$ = {t_max:g} s")
        ax.set_xlabel(f"{x_label} (mean of each {spec_.curve_bin_episodes} episodes)")
        ax.set_xscale("log")
        ax.set_ylim(0, t_max * 1.08)
    axes[0].set_ylabel("Mission time during training (s)")
    axes[0].legend(fontsize=7, loc="lower left")
    axes[-1].legend(fontsize=6.5, loc="upper right", title_fontsize=6.5,
                    title="within p% of the planner: share of seeds, at mean env steps, s")


def _time_to_planner(rows: list[dict[str, Any]], method: str) -> str:
    """Legend text: per gap of PLANNER_GAPS_PCT the share of seeds whose curve gets within it of
    the planner, and their mean env steps and seconds to get there."""
    parts = []
    for gap, reached, steps, wall in time_to_planner_rows(rows, method):
        text = f"{gap}%: {reached['mean']:.0%}"
        if steps is not None and wall is not None:
            text += f" at {steps['mean'] / 1e6:.2f}M, {wall['mean']:.0f} s"
        parts.append(text)
    return ("\n" + "; ".join(parts)) if parts else ""
