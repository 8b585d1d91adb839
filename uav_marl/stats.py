"""Summary statistics of repeated measurements: mean, sample standard deviation and the Student-t
95% confidence interval of the mean. One definition for the evaluation of a policy over episodes
(:mod:`uav_marl.evaluation`) and for the experiments' summaries over seeds (``trainers.experiments``)."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

# Two-sided 95% Student-t quantiles for 1..30 degrees of freedom; 1.96 beyond.
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)


def t95(n: int) -> float:
    """Two-sided 95% Student-t quantile for n samples (n - 1 degrees of freedom)."""
    return _T95[n - 2] if 2 <= n <= len(_T95) + 1 else 1.96


def sample_stats(values: Iterable[float]) -> dict[str, float]:
    """n, mean, sample std and the half-width of the Student-t 95% CI of the mean over the values
    that are not NaN (half-width 0 for n = 1; all NaN for n = 0)."""
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "mean": math.nan, "std": math.nan, "ci95": math.nan}
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return {"n": int(v.size), "mean": float(v.mean()), "std": std,
            "ci95": t95(v.size) * std / math.sqrt(v.size) if v.size > 1 else 0.0}


def mean_ci95(values: Iterable[float]) -> tuple[float, float]:
    """(mean, half-width of its Student-t 95% CI); see :func:`sample_stats`."""
    summary = sample_stats(np.asarray(values, dtype=np.float64).ravel())
    return summary["mean"], summary["ci95"]
