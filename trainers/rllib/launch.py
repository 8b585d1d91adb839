"""Start an RLlib training run for ``uav-marl train --backend rllib``: the front end
(:mod:`trainers.cli`) has parsed the flags and built the configuration; this starts Ray and trains."""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from pathlib import Path

from trainers.config import TrainConfig
from trainers.rllib.algorithm import check_supported, envs_per_runner
from trainers.rllib.ray_setup import init_ray, loopback_environment, node_addresses
from trainers.rllib.training import train, tune_train
from uav_marl.config import EnvConfig
from uav_marl.vector import LAYOUTS


def launch(args: argparse.Namespace, train_config: TrainConfig, env_config: EnvConfig, out: Path) -> int:
    """Train into ``out`` (resuming from its checkpoint with ``args.resume``); prints a summary."""
    check_supported(train_config)
    if importlib.util.find_spec("ray") is None:
        print("the rllib backend needs the rllib extra: pip install 'uav-marl[rllib]'", file=sys.stderr)
        return 2
    num_env_runners = args.num_env_runners or 0
    loopback_environment(args.address)
    import ray

    owns_ray = not ray.is_initialized()
    init_ray(args.address, num_cpus=max(os.cpu_count() or 1, num_env_runners + 1),
             ship_package=not args.no_ship_package)
    print(f"ray {ray.__version__}: node(s) at {', '.join(node_addresses())}; layout {train_config.layout} "
          f"({', '.join(LAYOUTS[train_config.layout])}); {num_env_runners} env runner(s) x "
          f"{args.envs_per_env_runner or envs_per_runner(train_config, num_env_runners)} env(s)", flush=True)
    try:
        if args.tune:
            summary = tune_train(train_config, env_config, out, num_env_runners=num_env_runners,
                                 envs_per_env_runner=args.envs_per_env_runner)
        else:
            summary = train(train_config, env_config, out, num_env_runners=num_env_runners,
                            envs_per_env_runner=args.envs_per_env_runner, restore=out if args.resume else None,
                            verbose=not args.quiet)
    finally:
        if owns_ray:
            ray.shutdown()
    final = summary.get("final", {})
    print(f"trained {train_config.layout} (rllib): {final.get('episodes', 0)} episodes, "
          f"{final.get('env_steps', 0)} env steps in {summary.get('train_wall_s', float('nan')):.1f} s; "
          f"mission time {final.get('mission_time_s', float('nan')):.2f} s, "
          f"success {final.get('success_rate', float('nan')):.0%} (last 100 episodes)\n"
          f"checkpoint: {summary['checkpoint']}  (uav-marl evaluate {out})")
    return 0
