"""benchmarks/vs_rllib.py's helpers (no trainer runs: the full comparison takes minutes and needs
the rllib extra; its figures are in docs/performance.md)."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("vs_rllib", ROOT / "benchmarks" / "vs_rllib.py")
vs_rllib = importlib.util.module_from_spec(spec)
spec.loader.exec_module(vs_rllib)


def test_curve_points_are_spread_and_keep_the_last():
    steps = list(range(2048, 2048 * 51, 2048))
    points = vs_rllib.curve_points(steps, [float(s) for s in steps])
    assert len(points) == vs_rllib.CURVE_POINTS and points[0][0] == 2048 and points[-1][0] == steps[-1]
    assert vs_rllib.curve_points([], []) == [] and len(vs_rllib.curve_points([1, 2], [3.0, 4.0])) == 2


def test_native_curve_is_the_mean_of_the_last_100_episodes():
    ends = np.arange(1, 301) * 10  # one episode every 10 env steps
    history = {"global_step": ends, "mission_time_s": np.arange(300, dtype=float)}
    (_, at_1000), (_, at_3000) = vs_rllib.native_curve(history, [1000, 3000])
    assert at_1000 == np.mean(np.arange(100)) and at_3000 == np.mean(np.arange(200, 300))


def test_memory_of_this_process_tree():
    pss = vs_rllib.tree_pss_mib(os.getpid())
    assert 1.0 < pss < 8192.0
    with vs_rllib.PeakMemory(interval_s=0.01) as mem:
        block = np.ones(16 * 2**20 // 8)  # 16 MiB touched
    assert mem.peak_mib >= pss and block.sum() > 0
