"""Environment throughput: single-env ParallelEnv steps/s and batched env-steps/s.

    python benchmarks/env_speed.py                       # N = 5, B = 1, 64, 1024
    python benchmarks/env_speed.py --duration 2 --repeats 7 --batch-sizes 1 64 1024 4096

Each figure is the median over ``--repeats`` timed runs of about ``--duration`` seconds each, after a
short warm-up. Actions are drawn beforehand from the action spaces (a pool cycled through), so the
timings are of the env only; episode ends are included (the single env is reset when its episode
ends, the batched simulator autoresets). Aims from the issue: >= 20k steps/s single, >= 1M
env-steps/s batched at N = 5.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

import uav_marl
from uav_marl import UAVSemComVector
from uav_marl.baselines import make_random

POOL = 64  # distinct pre-drawn actions cycled through


def time_single(layout: str, num_users: int, duration: float, seed: int = 0) -> float:
    """Steps per second of one ``uav_marl.parallel_env`` (reset included when episodes end)."""
    env = uav_marl.parallel_env(layout, num_users=num_users)
    env.reset(seed=seed)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(seed + i)
    pool = [{a: env.action_space(a).sample() for a in env.possible_agents} for _ in range(POOL)]
    steps = 0
    start = time.perf_counter()
    deadline = start + duration
    while True:
        for _ in range(100):
            env.step(pool[steps % POOL])
            steps += 1
            if not env.agents:
                env.reset()
        now = time.perf_counter()
        if now >= deadline:
            return steps / (now - start)


def time_batched(layout: str, num_users: int, num_envs: int, duration: float, seed: int = 0) -> float:
    """Env-steps per second (copies x steps) of ``UAVSemComVector(num_envs)`` with autoreset."""
    sim = UAVSemComVector(num_envs, layout, uav_marl.EnvConfig(num_users=num_users), autoreset=True)
    obs, _ = sim.reset(seed=seed)
    policy = make_random(seed)
    pool = [policy(obs, sim) for _ in range(min(POOL, max(4, 4096 // num_envs)))]
    steps = 0
    start = time.perf_counter()
    deadline = start + duration
    while True:
        for _ in range(10):
            sim.step(pool[steps % len(pool)])
            steps += 1
        now = time.perf_counter()
        if now >= deadline:
            return steps * num_envs / (now - start)


def median_rate(fn, repeats: int, duration: float, warmup: float) -> tuple[float, list[float]]:
    fn(warmup)
    rates = [fn(duration) for _ in range(repeats)]
    return statistics.median(rates), rates


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=1.0, help="seconds per timed repeat (default 1)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per figure; the median is shown")
    parser.add_argument("--warmup", type=float, default=0.3, help="untimed seconds before the repeats")
    parser.add_argument("--num-users", type=int, default=5, help="N (default 5)")
    parser.add_argument("--layout", choices=sorted(uav_marl.LAYOUTS), default="hybrid")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024], metavar="B")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.duration <= 0 or args.warmup < 0 or any(b < 1 for b in args.batch_sizes):
        parser.error("--repeats and --batch-sizes must be >= 1, --duration > 0, --warmup >= 0")

    results: dict[str, object] = {
        "layout": args.layout, "num_users": args.num_users, "duration_s": args.duration, "repeats": args.repeats,
        "python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine(),
    }
    single, single_all = median_rate(lambda d: time_single(args.layout, args.num_users, d),
                                     args.repeats, args.duration, args.warmup)
    results["single_steps_per_s"] = single
    results["single_all"] = single_all
    batched = {}
    for b in args.batch_sizes:
        rate, rates = median_rate(lambda d, b=b: time_batched(args.layout, args.num_users, b, d),
                                  args.repeats, args.duration, args.warmup)
        batched[b] = {"env_steps_per_s": rate, "all": rates}
    results["batched"] = batched

    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"uav_semcom_v0 {args.layout}, N = {args.num_users}: median of {args.repeats} x {args.duration:g} s "
          f"(python {results['python']}, numpy {results['numpy']})")
    print(f"  single ParallelEnv : {single:12,.0f} steps/s      (aim >= 20,000)")
    for b, row in batched.items():
        print(f"  batched B = {b:<6d} : {row['env_steps_per_s']:12,.0f} env-steps/s  "
              f"({row['env_steps_per_s'] / b:,.0f} batch steps/s)")
    print("  (aim for batched: >= 1,000,000 env-steps/s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
