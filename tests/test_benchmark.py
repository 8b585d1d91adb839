"""benchmarks/env_speed.py runs and reports positive rates for both engines (a tiny budget: this
checks it works, not how fast the env is)."""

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
                        "--no-first-step", "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    assert (results["num_users"], results["num_channels"]) == (5, 3) and "first_step_s" not in results
    assert set(results["batched"]) == {"1", "8"}
    for row in [results["single"], *results["batched"].values()]:
        for engine in ("kernel", "reference"):
            assert row[engine]["median"] > 0 and len(row[engine]["all"]) == 2
        assert row["speedup"] > 0
    assert module.main(["--duration", "0.05", "--repeats", "1", "--warmup", "0", "--batch-sizes", "2",
                        "--num-users", "3", "--num-channels", "2"]) == 0
    out = capsys.readouterr().out
    assert "single ParallelEnv" in out and "N = 3, M = 2" in out and "first step of a fresh process" in out
    assert module.main(["--scaling", "--scaling-batch", "2", "--duration", "0.02", "--repeats", "1", "--warmup", "0",
                        "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["scaling"]
    assert len(rows) == len(module.SCALING_USERS) * len(module.SCALING_CHANNELS)
    assert all(row["kernel_us"] > 0 and row["reference_us"] > 0 for row in rows)
