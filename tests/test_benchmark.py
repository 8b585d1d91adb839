"""benchmarks/env_speed.py runs and reports positive rates for both engines (a tiny budget: this
checks it works, not how fast the env is)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uav_marl import fading_draws

ROOT = Path(__file__).resolve().parents[1]


def test_env_speed_benchmark_runs(capsys):
    """In this process with --threads 1 (numba's thread pool stays out of the test process, whose
    other tests fork); the threaded column in a child process."""
    spec = importlib.util.spec_from_file_location("env_speed", ROOT / "benchmarks" / "env_speed.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--duration", "0.05", "--repeats", "2", "--warmup", "0", "--batch-sizes", "1", "8",
                        "--no-first-step", "--threads", "1", "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert (results["num_users"], results["num_channels"]) == (5, 3) and "first_step_s" not in results
    assert results["compiled_draws"] is fading_draws.compiled_draws_match_numpy() is True
    assert set(results["batched"]) == {"1", "8"}
    for row in [results["single"], *results["batched"].values()]:
        for engine in ("kernel", "reference"):
            assert row[engine]["median"] > 0 and len(row[engine]["all"]) == 2
        assert row["speedup"] > 0 and module.THREADED not in row
    assert module.main(["--duration", "0.05", "--repeats", "1", "--warmup", "0", "--batch-sizes", "2",
                        "--num-users", "3", "--num-channels", "2", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "single ParallelEnv" in out and "N = 3, M = 2" in out and "first step of a fresh process" in out
    assert "fading draws: compiled" in out
    with pytest.raises(SystemExit):
        module.main(["--threads", "0"])
    threaded = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "env_speed.py"), "--duration", "0.05", "--repeats", "2",
         "--warmup", "0", "--batch-sizes", "16", "--no-first-step", "--threads", "2", "--json"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "NUMBA_NUM_THREADS": "2"})
    assert threaded.returncode == 0, threaded.stderr[-2000:]
    results = json.loads(threaded.stdout)
    row = results["batched"]["16"]
    assert results["threads"] == 2 and results["threading_layer"]
    assert row[module.THREADED]["median"] > 0 and len(row[module.THREADED]["all"]) == 2
    assert row["threads_speedup"] > 0 and module.THREADED not in results["single"]
    assert module.main(["--scaling", "--scaling-batch", "2", "--duration", "0.02", "--repeats", "1", "--warmup", "0",
                        "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["scaling"]
    assert len(rows) == len(module.SCALING_USERS) * len(module.SCALING_CHANNELS)
    assert all(row["kernel_us"] > 0 and row["reference_us"] > 0 for row in rows)


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_planner_benchmark_prints_the_paired_table(capsys):
    assert _load("planner").main(["--users", "4", "--episodes", "3", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["num_users"] == 4 and row["planner"] < row["greedy"]
    assert row["bound_these_episodes"] <= row["planner"]


def test_learning_benchmark_reports_against_the_planner(capsys):
    module = _load("learning")
    assert module.main(["--users", "3", "--steps", "512", "--seeds", "0", "--eval-episodes", "3", "--json",
                        "--set", "ref_gain_db=-30", "--set", "train.num_envs=8"]) == 0
    report = json.loads(capsys.readouterr().out)
    (seed,) = report["seeds"]
    assert seed["ratio_to_planner"] == seed["mission_time_s"] / report["planner_s"]
    assert 0.0 <= seed["eta_error"] <= 1.0 and set(report["summary"]) >= {"mission_time_s", "eta_error"}


def test_paired_benchmark_pairs_a_variant_with_the_stored_rows_by_seed(tmp_path, capsys):
    from trainers.experiments.store import append_run

    module = _load("paired")
    stored, variant = tmp_path / "stored", tmp_path / "variant"
    stored.mkdir()
    variant.mkdir()

    def row(method, x, seed, time_s, success=1.0):
        return {"experiment": "users", "method": method, "x": x, "seed": seed, "config_hash": f"{method}{x}{seed}",
                "mission_time_s": time_s, "success_rate": success, "finished_at": "now"}

    for seed, (old, new, plan) in enumerate([(40.0, 38.0, 36.0), (44.0, 39.0, 36.0), (100.0, 40.0, 40.0)]):
        append_run(stored / "runs.csv", row("hybrid", 8, seed, old, 0.0 if old == 100.0 else 1.0))
        append_run(stored / "runs.csv", row("planner", 8, seed, plan))
        append_run(variant / "runs.csv", row("hybrid", 8, seed, new))
    append_run(variant / "runs.csv", row("hybrid", 8, 3, 30.0))  # no stored twin: left out
    (result,) = module.compare(stored, variant, "hybrid")
    diffs = np.array([-2.0, -5.0, -60.0])
    assert result["seeds"] == 3
    assert result["paired_diff_s"] == pytest.approx(diffs.mean())
    assert result["paired_diff_ci95"] == pytest.approx(4.303 * diffs.std(ddof=1) / np.sqrt(3))
    assert result["variant_ratio"] == pytest.approx(np.mean([38 / 36, 39 / 36, 40 / 40]))
    assert (result["stored_failed"], result["variant_failed"]) == (1, 0)
    assert module.main([str(stored), str(variant)]) == 0
    assert "| 8 | 3 | 61.33 | 39.00 | -22.33" in capsys.readouterr().out
    assert module.main([str(stored), str(variant), "--method", "ep"]) == 1
    # One-setting experiments (no x, as the training curves') pair too.
    for folder, time_s in ((stored, 40.0), (variant, 37.0)):
        append_run(folder / "runs.csv", row("ep", None, 0, time_s))
    append_run(stored / "runs.csv", row("planner", None, 0, 36.0))
    (single,) = module.compare(stored, variant, "ep")
    assert single["x"] is None and single["paired_diff_s"] == pytest.approx(-3.0)
    assert module.main([str(stored), str(variant), "--method", "ep"]) == 0
    assert "| - | 1 | 40.00 | 37.00 | -3.00" in capsys.readouterr().out


def test_eta_bias_vanishes_without_noise_and_pushes_to_the_bound_with_it():
    """With almost no noise the noise-optimal mean is eta* (to the grid's step); with a wide clipped
    Gaussian at lambda = 0.8 it is the bound eta = 1 (eta* = 0.937: error eta* - 1 away)."""
    from uav_marl.actions import best_model_scale
    from uav_marl.config import EnvConfig

    module = _load("eta_bias")
    draws = np.random.default_rng(0).standard_normal(2000)
    grid = np.linspace(-1.0, 1.0, 2001)
    for lam in (0.2, 0.5, 0.8):
        config = EnvConfig(num_users=3, quality_weight=lam)
        assert abs(module.noise_optimal_eta_error(config, 1e-6, "clip", draws, grid)) < 1e-3
    config = EnvConfig(num_users=3, quality_weight=0.8)
    wide = module.noise_optimal_eta_error(config, 0.5, "clip", draws, np.linspace(-2.0, 3.0, 501))
    assert wide == pytest.approx(1.0 - best_model_scale(config), abs=1e-9)


def test_attribution_swaps_in_the_planners_channels_and_move():
    """Greedy flies as the planner does and sends at P_max with eta*: with the planner's channels it
    is the planner, episode by episode; with the planner's move alone it is still greedy."""
    from uav_marl.baselines import greedy
    from uav_marl.config import EnvConfig
    from uav_marl.evaluation import run_episodes
    from uav_marl.planning import Planner

    module = _load("attribution")
    env, planner = EnvConfig(num_users=4, randomize_users=True), Planner()
    times = {name: run_episodes(policy, env, "hybrid", 3, 2**31)["mission_time_s"] for name, policy in (
        ("planner", planner), ("greedy", greedy),
        ("channels", module.with_planner_parts(greedy, planner, channels=True, move=False)),
        ("move", module.with_planner_parts(greedy, planner, channels=False, move=True)))}
    np.testing.assert_allclose(times["channels"], times["planner"])
    np.testing.assert_allclose(times["move"], times["greedy"])
    assert times["greedy"].mean() > times["planner"].mean()
