"""Run a policy for a number of episodes and summarise mission time, success, eta, Q and energy.

Episode i is copy i of a batch seeded with ``seed``, so episode i sees the same user placement and the
same fading in every slot whatever the policy: comparisons between policies are paired.
:func:`evaluate` plays the episodes in chunks of at most :data:`CHUNK_EPISODES` (episode i still
seeded with ``seed + i``) and keeps running sums, so its memory does not grow with the episodes.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from typing import Any

import numpy as np

from uav_marl.actions import Policy
from uav_marl.baselines import greedy
from uav_marl.config import EnvConfig
from uav_marl.planning import Planner, episode_lower_bounds_for
from uav_marl.stats import mean_ci95, t95  # noqa: F401  (mean_ci95: the benchmarks import it from here)
from uav_marl.vector import UAVSemComVector

REFERENCES: dict[str, Policy] = {"greedy": greedy, "planner": Planner()}
# Episodes simulated at once by evaluate: a batch of 1024 copies takes a few MiB at N = 64, M = 16.
CHUNK_EPISODES = 1024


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


class RunningMoments:
    """Count, mean and sum of squared deviations of values added in batches (Chan et al.'s merge).
    One batch gives exactly numpy's mean and ``std(ddof=1)``; the CI is :mod:`uav_marl.stats`' Student-t one."""

    def __init__(self) -> None:
        self.count, self.total, self.squared_deviations = 0, 0.0, 0.0

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def add(self, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=np.float64).ravel()
        if values.size == 0:
            return
        batch_mean = float(np.mean(values))
        deviations = values - batch_mean
        batch_m2 = float(np.add.reduce(deviations * deviations))
        if self.count:
            delta = batch_mean - self.mean
            batch_m2 += delta * delta * self.count * values.size / (self.count + values.size)
        self.count += values.size
        self.total += float(np.add.reduce(values))
        self.squared_deviations += batch_m2

    def ci95(self) -> tuple[float, float]:
        """(mean, half-width of its 95% CI); half-width 0 for one value."""
        if self.count < 2:
            return self.mean, 0.0
        std = math.sqrt(self.squared_deviations / (self.count - 1))
        return self.mean, t95(self.count) * std / math.sqrt(self.count)


class EpisodeStats:
    """The :func:`summarise` report of episodes added in batches, in memory bounded by the number of
    distinct mission times (whole slots, at most ``max_steps``), not by the number of episodes."""

    def __init__(self) -> None:
        self.mission_time = RunningMoments()
        self.time_counts: Counter[float] = Counter()
        self.successes = 0
        self.sums = {key: 0.0 for key in ("eta", "quality", "energy_j")}

    def add(self, results: Mapping[str, np.ndarray]) -> None:
        """Add :func:`run_episodes`' per-episode arrays."""
        times = np.asarray(results["mission_time_s"], dtype=np.float64)
        self.mission_time.add(times)
        values, counts = np.unique(times, return_counts=True)
        self.time_counts.update(dict(zip(values.tolist(), counts.tolist(), strict=True)))
        self.successes += int(np.count_nonzero(results["success"]))
        for key in self.sums:
            self.sums[key] += float(np.add.reduce(np.asarray(results[key], dtype=np.float64)))

    def median_time(self) -> float:
        """numpy's median (the mean of the two middle values for an even count) from the counts."""
        middle = [(self.mission_time.count - 1) // 2, self.mission_time.count // 2]
        picked, seen = [], 0
        for value in sorted(self.time_counts):
            seen += self.time_counts[value]
            while middle and middle[0] < seen:
                picked.append(value)
                middle.pop(0)
        return (picked[0] + picked[1]) / 2.0

    def summary(self) -> dict[str, Any]:
        """Mean, median and 95% CI of mission time; success rate; mean eta, Q and energy per user."""
        count = self.mission_time.count
        mean, half = self.mission_time.ci95()
        return {
            "episodes": count,
            "mission_time_s": {"mean": mean, "median": self.median_time(), "ci95": [mean - half, mean + half]},
            "success_rate": self.successes / count,
            **{key: total / count for key, total in self.sums.items()},
        }


def summarise(results: dict[str, np.ndarray]) -> dict[str, Any]:
    """Mean, median and 95% CI of mission time; success rate; mean eta, Q and energy per user."""
    stats = EpisodeStats()
    stats.add(results)
    return stats.summary()


def format_summary(name: str, summary: dict[str, Any]) -> str:
    t = summary["mission_time_s"]
    return (f"{name}: mission time {t['mean']:.2f} s (median {t['median']:.1f}, 95% CI "
            f"[{t['ci95'][0]:.2f}, {t['ci95'][1]:.2f}]), success {summary['success_rate']:.0%}, "
            f"eta {summary['eta']:.3f}, Q {summary['quality']:.4f}, energy {summary['energy_j']:.4f} J "
            f"over {summary['episodes']} episodes")


def evaluate(policy: Policy, config: EnvConfig, layout: str = "hybrid", episodes: int = 100, seed: int = 0,
             references: Mapping[str, Policy] = REFERENCES, chunk_episodes: int = CHUNK_EPISODES) -> dict[str, Any]:
    """``policy`` and each reference on the same episodes, chunk by chunk, with paired differences.

    Returns ``{"policy": summary, "references": {name: summary}, "paired_difference_s": {name: {"mean",
    "ci95"}}, "lower_bound_s": mean per-episode bound}`` and, with a planner reference,
    ``"ratio_to_planner"`` (mean time / planner's) and ``"reference_minus_planner_s"`` ({name: {"mean",
    "ci95"}} for every other reference, e.g. greedy - planner). A difference is ``policy - reference``
    per episode, so a negative one means ``policy`` is faster. Up to ``chunk_episodes`` episodes the numbers are
    those of one :func:`run_episodes` batch; beyond, a policy that samples from its own generator
    draws in another order, and sums are added per chunk (the same to rounding).
    """
    policy_stats = EpisodeStats()
    reference_stats = {name: EpisodeStats() for name in references}
    differences = {name: RunningMoments() for name in references}
    against_planner = ({name: RunningMoments() for name in references if name != "planner"}
                       if "planner" in references else {})
    bounds = RunningMoments()
    for start in range(0, episodes, chunk_episodes):
        size, chunk_seed = min(chunk_episodes, episodes - start), seed + start
        results = run_episodes(policy, config, layout, size, chunk_seed)
        policy_stats.add(results)
        reference_times = {}
        for name, reference in references.items():
            reference_results = run_episodes(reference, config, layout, size, chunk_seed)
            reference_stats[name].add(reference_results)
            reference_times[name] = reference_results["mission_time_s"]
            differences[name].add(results["mission_time_s"] - reference_times[name])
        for name, moments in against_planner.items():
            moments.add(reference_times[name] - reference_times["planner"])
        bounds.add(episode_lower_bounds_for(config, size, chunk_seed))
    report: dict[str, Any] = {
        "policy": policy_stats.summary(),
        "references": {name: stats.summary() for name, stats in reference_stats.items()},
        "paired_difference_s": {name: mean_and_ci(moments) for name, moments in differences.items()},
        "lower_bound_s": bounds.mean,
    }
    if "planner" in references:
        report["ratio_to_planner"] = policy_stats.mission_time.mean / reference_stats["planner"].mission_time.mean
        report["reference_minus_planner_s"] = {name: mean_and_ci(moments) for name, moments in against_planner.items()}
    return report


def mean_and_ci(moments: RunningMoments) -> dict[str, Any]:
    """``{"mean", "ci95": [low, high]}`` of a paired difference."""
    mean, half = moments.ci95()
    return {"mean": mean, "ci95": [mean - half, mean + half]}


def format_references(name: str, report: dict[str, Any]) -> list[str]:
    """Lines that print :func:`evaluate`'s references and paired differences beside a method called ``name``."""
    lines = [format_summary(ref, summary) for ref, summary in report["references"].items()]
    pairs = [(name, ref, diff) for ref, diff in report["paired_difference_s"].items()]
    pairs += [(ref, "planner", diff) for ref, diff in report.get("reference_minus_planner_s", {}).items()]
    for first, second, diff in pairs:
        lines.append(f"paired difference ({first} - {second}): {diff['mean']:+.2f} s "
                     f"(95% CI [{diff['ci95'][0]:+.2f}, {diff['ci95'][1]:+.2f}])")
    lines.append(f"{name} / planner: {report['ratio_to_planner']:.3f}; lower bound on these episodes: "
                 f"{report['lower_bound_s']:.2f} s (no policy's mean is below it)")
    return lines
