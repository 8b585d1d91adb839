"""Training throughput and memory of the native trainer at the default configuration.

Prints env steps per second of the whole loop (acting, simulator, updates, logging and
checkpoints, as ``uav-marl train`` runs it), the same for acting + simulator alone (every learner
in the main process, whatever ``learner_workers``), and the peak resident memory of the process
(``resource.getrusage``; ``--tracemalloc`` adds the peak of Python allocations, which slows the run
down). Aims: >= 5,000 env steps/s and < 1.5 GB (the main process and a learner worker together).

    python benchmarks/train_speed.py                      # hybrid, default TrainConfig, 60 updates
    python benchmarks/train_speed.py --layout triple --updates 30 --json
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
import tracemalloc

import numpy as np
import torch

from trainers.config import TrainConfig, apply_set_options, build_configs
from trainers.loop import build_learners, derived_seeds, train
from uav_marl.config import EnvConfig
from uav_marl.vector import LAYOUTS, UAVSemComVector


def rollout_only(train_config: TrainConfig, env_config: EnvConfig, slots: int) -> float:
    """Env steps/s of acting + stepping the simulator (no updates): the collection part alone, every
    learner in this process."""
    learners = build_learners(train_config, env_config)
    sim = UAVSemComVector(train_config.num_envs, train_config.layout, env_config)
    obs, _ = sim.reset(seed=derived_seeds(train_config.seed, len(learners))[0])
    start = time.perf_counter()
    for step in range(slots):
        actions = {a: learner.act(obs[a]) for a, learner in learners.items()}
        obs, rewards, terminated, truncated, info = sim.step(actions)
        final = info.get("final_obs")
        for a, learner in learners.items():
            learner.observe(rewards[a], terminated, truncated, None if final is None else final[a])
        if (step + 1) % train_config.rollout_steps == 0:
            for learner in learners.values():
                learner._reset_buffer()  # drop the rollout: this measures collection only
    return slots * train_config.num_envs / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layout", choices=tuple(LAYOUTS), default="hybrid")
    parser.add_argument("--updates", type=int, default=60, help="PPO updates to time (default 60)")
    parser.add_argument("--tracemalloc", action="store_true", help="also report the peak of Python allocations")
    parser.add_argument("--set", action="append", default=[], metavar="train.FIELD=VALUE",
                        help="a TrainConfig field (train.FIELD) or EnvConfig field (FIELD) to change (repeatable)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    train_values: dict = {"layout": args.layout}
    env_values: dict = {}
    apply_set_options(args.set, train_values, env_values)
    base, env_config = build_configs(train_values, env_values)
    train_config = base.replace(episodes=None, steps=args.updates * base.batch_size)
    torch.set_num_threads(train_config.torch_threads)
    collect = rollout_only(train_config, env_config, slots=10 * train_config.rollout_steps)
    if args.tracemalloc:
        tracemalloc.start()
    with tempfile.TemporaryDirectory() as out:  # with logs and checkpoints, as the CLI runs it
        start = time.perf_counter()
        result = train(train_config, env_config, out_dir=out)
        wall = time.perf_counter() - start
    traced_peak = tracemalloc.get_traced_memory()[1] if args.tracemalloc else None
    rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    # The learner workers have ended with train(): the largest of their peaks (a fork shares the pages
    # it has not written, so the two peaks overlap and their sum overstates the memory in use).
    worker_rss_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    report = {
        "layout": args.layout, "num_envs": train_config.num_envs, "rollout_steps": train_config.rollout_steps,
        "updates": len(result.updates), "env_steps": result.global_step, "wall_s": round(wall, 2),
        "train_env_steps_per_s": round(result.global_step / wall),
        "collect_env_steps_per_s": round(collect),
        "episodes": int(result.history["episode"].size),
        "mean_mission_time_s_last_100": float(np.mean(result.history["mission_time_s"][-100:]))
        if result.history["mission_time_s"].size else None,
        "peak_rss_mb": round(rss_kib / 1024, 1),
        "peak_rss_worker_mb": round(worker_rss_kib / 1024, 1),
        "peak_python_alloc_mb": round(traced_peak / 2**20, 1) if traced_peak is not None else None,
        "torch_threads": train_config.torch_threads,
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{args.layout}: {report['train_env_steps_per_s']} env steps/s training (updates included; "
              f"{report['updates']} updates of {train_config.batch_size} steps in {report['wall_s']} s), "
              f"{report['collect_env_steps_per_s']} env steps/s acting + simulator alone; "
              f"peak RSS {report['peak_rss_mb']} MB (a learner worker's {report['peak_rss_worker_mb']} MB)"
              + (f", peak Python allocations {report['peak_python_alloc_mb']} MB" if traced_peak is not None else ""))
        ok_speed = report["train_env_steps_per_s"] >= 5000
        ok_mem = report["peak_rss_mb"] + report["peak_rss_worker_mb"] < 1536
        print(f"aims: >= 5000 env steps/s {'met' if ok_speed else 'NOT met'}; "
              f"< 1.5 GB {'met' if ok_mem else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
