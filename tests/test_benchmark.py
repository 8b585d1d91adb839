"""benchmarks/env_speed.py runs and reports positive rates (a tiny budget: this checks it works,
not how fast the env is)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_env_speed_benchmark_runs(capsys):
    spec = importlib.util.spec_from_file_location("env_speed", ROOT / "benchmarks" / "env_speed.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--duration", "0.05", "--repeats", "2", "--warmup", "0", "--batch-sizes", "1", "8",
                        "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert results["num_users"] == 5 and results["single_steps_per_s"] > 0
    assert set(results["batched"]) == {"1", "8"}
    assert all(row["env_steps_per_s"] > 0 and len(row["all"]) == 2 for row in results["batched"].values())
    assert module.main(["--duration", "0.05", "--repeats", "1", "--warmup", "0", "--batch-sizes", "2"]) == 0
    assert "single ParallelEnv" in capsys.readouterr().out
