"""Environment throughput, compiled kernel beside the numpy reference: single-env ParallelEnv steps/s
and batched env-steps/s, and the first step of a fresh process.

    python benchmarks/env_speed.py                                   # N = 5, M = 3, B = 1, 64, 1024
    python benchmarks/env_speed.py --num-users 32 --num-channels 8 --batch-sizes 1 1024
    python benchmarks/env_speed.py --duration 2 --repeats 7 --batch-sizes 1 64 1024 4096
    python benchmarks/env_speed.py --scaling                       # step cost against N x M at B = 64
    python benchmarks/env_speed.py --threads 1                     # the batched kernel on one thread only

Each figure is the median over ``--repeats`` timed runs of about ``--duration`` seconds each, after
a short warm-up; the variants alternate within each repeat, and a speed-up is the median of the
per-repeat ratios to the reference. The batched rows also time the kernel on ``--threads`` of numba's
threads (``UAVSemComVector(num_threads=...)``; by default numba's NUMBA_NUM_THREADS, the number of
cores), which gives the same numbers as one thread. Actions are drawn beforehand from the action
spaces (a pool cycled through), so the timings are of the env only; episode ends are included (the
single env is reset when its episode ends, the batched simulator autoresets). The first step of a
fresh process (import, reset and one step, with the kernels loaded from numba's on-disk cache) is
timed in a child process. ``--scaling`` times the batched step instead over a grid of N and M and
prints the cost per env-step. Aims from issue 11 at N = 5: single >= 25k steps/s, batched B = 1024
>= 3M env-steps/s and >= 4x the reference.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time

import numba
import numpy as np

import uav_marl
from uav_marl import UAVSemComVector, fading_draws
from uav_marl.baselines import make_random
from uav_marl.jit import MAX_THREADS
from uav_marl.vector import ENGINES

THREADED = "kernel_threads"  # the kernel engine on --threads threads (batched rows)

POOL = 64  # distinct pre-drawn actions cycled through
SCALING_USERS = (1, 4, 16, 32, 64)
SCALING_CHANNELS = (1, 4, 16)

FIRST_STEP_SCRIPT = """
import time
start = time.perf_counter()
import uav_marl
env = uav_marl.parallel_env({layout!r}, num_users={num_users}, num_channels={num_channels})
env.reset(seed=0)
env.step({{a: env.action_space(a).sample() for a in env.agents}})
print(time.perf_counter() - start)
"""


def time_single(config: uav_marl.EnvConfig, layout: str, engine: str, duration: float, seed: int = 0) -> float:
    """Steps per second of one ``uav_marl.parallel_env`` (reset included when episodes end)."""
    env = uav_marl.parallel_env(layout, config=config, engine=engine)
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


def time_batched(config: uav_marl.EnvConfig, layout: str, variant: str, num_envs: int, duration: float,
                 num_threads: int = 1, seed: int = 0) -> float:
    """Env-steps per second (copies x steps) of ``UAVSemComVector(num_envs)`` with autoreset; ``variant``
    an engine, or THREADED for the kernel on ``num_threads`` threads."""
    if variant == THREADED:
        sim = UAVSemComVector(num_envs, layout, config, engine="kernel", num_threads=num_threads)
    else:
        sim = UAVSemComVector(num_envs, layout, config, engine=variant)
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


def compare_engines(rate, repeats: int, duration: float, warmup: float,
                    variants: tuple[str, ...] = ENGINES) -> dict[str, object]:
    """rate(variant, seconds) -> per second; the variants alternate in every repeat. ``speedup`` is
    the median per-repeat ratio of the kernel to the reference, ``threads_speedup`` the threaded
    kernel's (when it ran)."""
    for variant in variants:
        rate(variant, warmup)
    runs: dict[str, list[float]] = {variant: [] for variant in variants}
    for _ in range(repeats):
        for variant in variants:
            runs[variant].append(rate(variant, duration))
    result: dict[str, object] = {variant: {"median": statistics.median(r), "all": r} for variant, r in runs.items()}
    for key, variant in (("speedup", "kernel"), ("threads_speedup", THREADED)):
        if variant in runs:
            result[key] = statistics.median(k / r for k, r in zip(runs[variant], runs["reference"], strict=True))
    return result


def first_step_seconds(layout: str, num_users: int, num_channels: int) -> float:
    """Import, reset and first step of a child process, in s (run twice: the first fills the cache)."""
    script = FIRST_STEP_SCRIPT.format(layout=layout, num_users=num_users, num_channels=num_channels)
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    return float(done.stdout.split()[-1])


def scaling(layout: str, num_envs: int, repeats: int, duration: float, warmup: float) -> list[dict[str, object]]:
    """Batched step cost per env-step (microseconds) of both engines over SCALING_USERS x SCALING_CHANNELS."""
    rows = []
    for num_users in SCALING_USERS:
        for num_channels in SCALING_CHANNELS:
            config = uav_marl.EnvConfig(num_users=num_users, num_channels=num_channels)
            row = compare_engines(lambda variant, d, c=config: time_batched(c, layout, variant, num_envs, d),
                                  repeats, duration, warmup)
            rows.append({"num_users": num_users, "num_channels": num_channels, "speedup": row["speedup"],
                         **{f"{engine}_us": 1e6 / row[engine]["median"] for engine in ENGINES}})
    return rows


def print_scaling(rows: list[dict[str, object]], num_envs: int) -> None:
    print(f"  batched step cost at B = {num_envs}, microseconds per env-step (median):")
    header = ("N", 4), ("M", 4), ("N x M", 6), ("kernel", 9), ("reference", 10), ("speed-up", 9), ("kernel / (N M)", 15)
    print("  " + " ".join(f"{name:>{width}s}" for name, width in header))
    for row in rows:
        size = row["num_users"] * row["num_channels"]
        print(f"  {row['num_users']:4d} {row['num_channels']:4d} {size:6d} {row['kernel_us']:9.2f} "
              f"{row['reference_us']:10.2f} {row['speedup']:8.2f}x {row['kernel_us'] / size:15.4f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=1.0, help="seconds per timed repeat (default 1)")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per figure; the median is shown")
    parser.add_argument("--warmup", type=float, default=0.3, help="untimed seconds before the repeats")
    parser.add_argument("--num-users", type=int, default=5, help="N (default 5)")
    parser.add_argument("--num-channels", type=int, default=3, help="M (default 3)")
    parser.add_argument("--layout", choices=sorted(uav_marl.LAYOUTS), default="hybrid")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024], metavar="B")
    parser.add_argument("--no-first-step", action="store_true", help="skip timing a fresh process's first step")
    parser.add_argument("--scaling", action="store_true", help="only the step cost over a grid of N and M")
    parser.add_argument("--scaling-batch", type=int, default=64, metavar="B", help="B of --scaling (default 64)")
    parser.add_argument("--threads", type=int, default=MAX_THREADS, metavar="T",
                        help=f"threads of the batched kernel's extra column, 1 for none (default {MAX_THREADS}, "
                             f"numba's NUMBA_NUM_THREADS)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.duration <= 0 or args.warmup < 0 or any(b < 1 for b in args.batch_sizes):
        parser.error("--repeats and --batch-sizes must be >= 1, --duration > 0, --warmup >= 0")
    if not 1 <= args.threads <= MAX_THREADS:
        parser.error(f"--threads must be in [1, {MAX_THREADS}] (numba's NUMBA_NUM_THREADS)")
    if args.scaling:
        rows = scaling(args.layout, args.scaling_batch, args.repeats, args.duration, args.warmup)
        if args.json:
            print(json.dumps({"layout": args.layout, "num_envs": args.scaling_batch, "scaling": rows}, indent=2))
        else:
            print_scaling(rows, args.scaling_batch)
        return 0
    config = uav_marl.EnvConfig(num_users=args.num_users, num_channels=args.num_channels)

    results: dict[str, object] = {
        "layout": args.layout, "num_users": args.num_users, "num_channels": args.num_channels,
        "duration_s": args.duration, "repeats": args.repeats, "python": platform.python_version(),
        "numpy": np.__version__, "numba": numba.__version__, "machine": platform.machine(),
        "threads": args.threads, "threading_layer": None,
        # Whether the kernel engine draws the fading in numba (numba's normals checked to be numpy's) or with numpy.
        "compiled_draws": fading_draws.compiled_draws_match_numpy(),
    }
    results["single"] = compare_engines(lambda engine, d: time_single(config, args.layout, engine, d),
                                        args.repeats, args.duration, args.warmup)
    variants = ("kernel", THREADED, "reference") if args.threads > 1 else ENGINES
    results["batched"] = {
        b: compare_engines(lambda variant, d, b=b: time_batched(config, args.layout, variant, b, d, args.threads),
                           args.repeats, args.duration, args.warmup, variants)
        for b in args.batch_sizes}
    if args.threads > 1:
        results["threading_layer"] = numba.threading_layer()
    if not args.no_first_step:
        results["first_step_s"] = first_step_seconds(args.layout, args.num_users, args.num_channels)

    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"uav_semcom_v0 {args.layout}, N = {args.num_users}, M = {args.num_channels}: median of {args.repeats} x "
          f"{args.duration:g} s (python {results['python']}, numpy {results['numpy']}, numba {results['numba']})")
    threaded = f"{args.threads} threads"
    print(f"  {'':22s} {'kernel':>14s} {'reference':>14s} {'speed-up':>9s}"
          + (f" {'kernel, ' + threaded:>20s} {'speed-up':>9s}" if args.threads > 1 else ""))
    rows = [("single ParallelEnv", results["single"], "steps/s")]
    rows += [(f"batched B = {b}", row, "env-steps/s") for b, row in results["batched"].items()]
    for name, row, unit in rows:
        line = (f"  {name:22s} {row['kernel']['median']:14,.0f} {row['reference']['median']:14,.0f} "
                f"{row['speedup']:8.2f}x")
        if THREADED in row:
            line += f" {row[THREADED]['median']:20,.0f} {row['threads_speedup']:8.2f}x"
        elif args.threads > 1:
            line += f" {'':20s} {'':9s}"
        print(f"{line}  {unit}")
    if args.threads > 1:
        print(f"  (threads: numba's {results['threading_layer']} layer; the single env runs on one thread)")
    print("  (fading draws: " + ("compiled, numba's normals being numpy's here)" if results["compiled_draws"]
                                 else "numpy in Python: numba's normals differ from numpy's here)"))
    if "first_step_s" in results:
        print(f"  first step of a fresh process (import, reset, step; cached kernels): {results['first_step_s']:.2f} s")
    print("  (aims at N = 5: single >= 25,000 steps/s; batched B = 1024 >= 3,000,000 env-steps/s and >= 4x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
