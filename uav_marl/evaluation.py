"""Run a policy for a number of episodes and summarise mission time, success, eta, Q and energy.

Episode i is copy i of a batch seeded with ``seed``, so episode i sees the same user layout and the
same fading in every slot whatever the policy: comparisons between policies are paired.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uav_marl.actions import Policy
from uav_marl.baselines import greedy
from uav_marl.config import EnvConfig
from uav_marl.planning import Planner, episode_lower_bounds_for
from uav_marl.stats import mean_ci95
from uav_marl.vector import UAVSemComVector

REFERENCES: dict[str, Policy] = {"greedy": greedy, "planner": Planner()}


def run_episodes(policy: Policy, config: EnvConfig, layout: str = "hybrid", episodes: int = 100,
                 seed: int = 0) -> dict[str, np.ndarray]:
    """One episode per copy; returns per-episode arrays.

    Keys: ``mission_time_s``, ``success``, and the data-weighted mean over users and slots of
    ``eta``, ``quality`` and ``energy_j`` (what U-hat of eq. (11) counts per user).
    """
    sim = UAVSemComVector(episodes, layout, config, autoreset=False)
    obs, _ = sim.reset(seed=seed)
    running = np.ones(episodes, dtype=bool)
    mission_time = np.full(episodes, np.nan)
    success = np.zeros(episodes, dtype=bool)
    weighted = {key: np.zeros(episodes) for key in ("eta", "quality", "energy_j")}
    delivered_total = np.zeros(episodes)
    while running.any():
        obs, _, terminated, truncated, info = sim.step(policy(obs, sim))
        delivered = np.where(running[:, None], info["delivered_bits"], 0.0)
        delivered_total += delivered.sum(axis=-1)
        for key in weighted:
            weighted[key] += np.sum(delivered * info[key], axis=-1)
        ended = running & (terminated | truncated)
        mission_time[ended] = info["mission_time_s"][ended]
        success[ended] = terminated[ended]
        running &= ~ended
    out = {"mission_time_s": mission_time, "success": success}
    for key, total in weighted.items():
        out[key] = total / np.maximum(delivered_total, 1e-12)
    return out


def summarise(results: dict[str, np.ndarray]) -> dict[str, Any]:
    """Mean, median and 95% CI of mission time; success rate; mean eta, Q and energy per user."""
    times = results["mission_time_s"]
    mean, half = mean_ci95(times)
    return {
        "episodes": int(times.size),
        "mission_time_s": {"mean": mean, "median": float(np.median(times)), "ci95": [mean - half, mean + half]},
        "success_rate": float(np.mean(results["success"])),
        "eta": float(np.mean(results["eta"])),
        "quality": float(np.mean(results["quality"])),
        "energy_j": float(np.mean(results["energy_j"])),
    }


def format_summary(name: str, summary: dict[str, Any]) -> str:
    t = summary["mission_time_s"]
    return (f"{name}: mission time {t['mean']:.2f} s (median {t['median']:.1f}, 95% CI "
            f"[{t['ci95'][0]:.2f}, {t['ci95'][1]:.2f}]), success {summary['success_rate']:.0%}, "
            f"eta {summary['eta']:.3f}, Q {summary['quality']:.4f}, energy {summary['energy_j']:.4f} J "
            f"over {summary['episodes']} episodes")


def paired_references(results: dict[str, np.ndarray], config: EnvConfig, layout: str = "hybrid",
                      episodes: int = 100, seed: int = 0) -> dict[str, Any]:
    """Greedy and the planner on the episodes that ``results`` came from, with paired differences.

    Returns ``{"references": {name: summary}, "paired_difference_s": {name: {"mean", "ci95"}},
    "lower_bound_s": mean per-episode bound, "ratio_to_planner": mean time / planner's}``; a
    difference is ``results - reference`` per episode, so a negative one means ``results`` is faster.
    """
    times = results["mission_time_s"]
    out: dict[str, Any] = {"references": {}, "paired_difference_s": {}}
    for name, policy in REFERENCES.items():
        reference = run_episodes(policy, config, layout, episodes, seed)
        out["references"][name] = summarise(reference)
        mean, half = mean_ci95(times - reference["mission_time_s"])
        out["paired_difference_s"][name] = {"mean": mean, "ci95": [mean - half, mean + half]}
    out["lower_bound_s"] = float(episode_lower_bounds_for(config, episodes, seed).mean())
    out["ratio_to_planner"] = float(times.mean() / out["references"]["planner"]["mission_time_s"]["mean"])
    return out


def format_references(name: str, report: dict[str, Any]) -> list[str]:
    """Lines that print :func:`paired_references`' report beside a method called ``name``."""
    lines = [format_summary(ref, summary) for ref, summary in report["references"].items()]
    for ref, diff in report["paired_difference_s"].items():
        lines.append(f"paired difference ({name} - {ref}): {diff['mean']:+.2f} s "
                     f"(95% CI [{diff['ci95'][0]:+.2f}, {diff['ci95'][1]:+.2f}])")
    lines.append(f"{name} / planner: {report['ratio_to_planner']:.3f}; lower bound on these episodes: "
                 f"{report['lower_bound_s']:.2f} s (no policy's mean is below it)")
    return lines
