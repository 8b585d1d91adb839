"""``uav-marl train --backend rllib``: flags, configuration precedence and resume rules."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from trainers.config import (
    TrainConfig,
    apply_set_options,
    build_configs,
    layout_from_flags,
    load_train_yaml,
)
from trainers.rllib.algorithm import check_supported, envs_per_runner
from trainers.rllib.checkpoints import is_checkpoint, read_checkpoint_meta
from trainers.rllib.ray_setup import init_ray, loopback_environment, node_addresses
from trainers.rllib.training import train, tune_train
from uav_marl.config import ConfigError, EnvConfig, from_mapping, load_yaml
from uav_marl.vector import LAYOUTS

_ENV_FIELDS = {name for name in EnvConfig.__dataclass_fields__}


def configs_from_args(config_path: str | None, assignments: Sequence[str], *, env_config_path: str | None = None,
                      layout: str | None = None, seed: int | None = None, steps: int | None = None,
                      episodes: int | None = None, num_envs: int | None = None) -> tuple[TrainConfig, EnvConfig]:
    """(TrainConfig, EnvConfig) exactly as ``uav-marl train`` builds them: defaults < ``--config``
    (train YAML with an optional ``env`` entry; a file of EnvConfig fields only is read as the env
    part) < ``--env-config`` < ``--set`` (``KEY`` or ``env.KEY``: EnvConfig; ``train.KEY``:
    TrainConfig) < explicit flags."""
    train_values: dict[str, Any] = {}
    env_values: dict[str, Any] = {}
    if config_path:
        raw = load_yaml(config_path)
        if raw and set(raw) <= _ENV_FIELDS:
            env_values.update(raw)
        else:
            train_part, env_part = load_train_yaml(config_path)
            train_values.update(train_part)
            env_values.update(env_part)
    if env_config_path:
        env_values.update(load_yaml(env_config_path))
    apply_set_options(assignments, train_values, env_values)
    if layout is not None:
        train_values["layout"] = layout
    if seed is not None:
        train_values["seed"] = seed
    if episodes is not None:
        train_values.update(episodes=episodes, steps=None)
    if steps is not None:
        train_values.update(steps=steps, episodes=None)
    if num_envs is not None:
        train_values["num_envs"] = num_envs
    return build_configs(train_values, env_values)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uav-marl train --backend rllib",
        description="Train one PPO policy per agent with Ray RLlib (new API stack, PettingZoo wrapper). "
                    "Hyperparameters: TrainConfig (uav_marl/configs/train/*.yaml); the system: EnvConfig.")
    parser.add_argument("--agents", type=int, choices=(2, 3), default=None,
                        help="2: channel + continuous agents (Hybrid Action, default); 3: adds power_agent "
                             "(Triple PPO)")
    parser.add_argument("--power", choices=("learned", "equal"), default=None,
                        help="'equal': every user at P_max (Equal Power benchmark, layout 'ep')")
    parser.add_argument("--layout", choices=tuple(LAYOUTS), default=None, help="the layout directly")
    parser.add_argument("--num-env-runners", type=int, default=0,
                        help="remote sampling actors (0: sample in the driver process)")
    parser.add_argument("--envs-per-env-runner", type=int, default=None,
                        help="env copies stepped by each env runner (default: TrainConfig.num_envs split over the "
                             "runners)")
    parser.add_argument("--address", default=None,
                        help="join a running Ray cluster ('auto', 'HOST:6379'); default: RAY_ADDRESS if set, else "
                             "a private local Ray on 127.0.0.1")
    parser.add_argument("--no-ship-package", action="store_true",
                        help="with --address: do not ship uav_marl/trainers through runtime_env (workers have them)")
    budget = parser.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, help="budget in env steps (whole training iterations)")
    budget.add_argument("--episodes", type=int, help="budget in finished episodes")
    parser.add_argument("--seed", type=int, default=None, help="RLlib seed (modules, env runners' env seeds)")
    parser.add_argument("--config", help="train YAML: TrainConfig keys and an optional 'env' mapping or file")
    parser.add_argument("--env-config", help="YAML file of EnvConfig fields (e.g. uav_marl/configs/easy.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one EnvConfig field, or a TrainConfig field as train.KEY=VALUE (repeatable)")
    parser.add_argument("--num-envs", type=int, default=None,
                        help="TrainConfig.num_envs: with rollout_steps it sets the train batch (env steps per update)")
    parser.add_argument("--out", default=None, help="run folder (default runs/rllib-<layout>-s<seed>)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint (its own configuration is used)")
    parser.add_argument("--tune", action="store_true", help="run through ray.tune.Tuner instead of a plain loop")
    parser.add_argument("--quiet", action="store_true", help="no per-iteration lines")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.num_env_runners < 0:
        parser.error(f"--num-env-runners: {args.num_env_runners} is out of range; allowed [0, inf)")
    for name in ("envs_per_env_runner", "episodes", "steps", "num_envs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')}: {value} is out of range; allowed [1, inf)")
    restore = None
    try:
        if args.resume:
            if args.out is None or not is_checkpoint(args.out):
                parser.error("--resume needs --out RUN_DIR holding an RLlib checkpoint")
            meta = read_checkpoint_meta(args.out)
            train_config = from_mapping(TrainConfig, meta["train_config"])
            env_config = from_mapping(EnvConfig, meta["env_config"])
            if args.steps is not None:
                train_config = train_config.replace(steps=args.steps, episodes=None)
            if args.episodes is not None:
                train_config = train_config.replace(episodes=args.episodes, steps=None)
            restore = args.out
        else:
            layout = layout_from_flags(args.agents, args.power, args.layout)
            train_config, env_config = configs_from_args(
                args.config, args.set, env_config_path=args.env_config, layout=layout, seed=args.seed,
                steps=args.steps, episodes=args.episodes, num_envs=args.num_envs)
        check_supported(train_config)
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/rllib-{train_config.layout}-s{train_config.seed}")
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        print("the rllib backend needs the rllib extra: pip install 'uav-marl[rllib]'", file=sys.stderr)
        return 2
    loopback_environment(args.address)
    import ray

    owns_ray = not ray.is_initialized()
    init_ray(args.address, num_cpus=max(os.cpu_count() or 1, args.num_env_runners + 1),
             ship_package=not args.no_ship_package)
    print(f"ray {ray.__version__}: node(s) at {', '.join(node_addresses())}; layout {train_config.layout} "
          f"({', '.join(LAYOUTS[train_config.layout])}); {args.num_env_runners} env runner(s) x "
          f"{args.envs_per_env_runner or envs_per_runner(train_config, args.num_env_runners)} env(s)", flush=True)
    try:
        if args.tune:
            summary = tune_train(train_config, env_config, out, num_env_runners=args.num_env_runners,
                                 envs_per_env_runner=args.envs_per_env_runner)
        else:
            summary = train(train_config, env_config, out, num_env_runners=args.num_env_runners,
                            envs_per_env_runner=args.envs_per_env_runner, restore=restore,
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


if __name__ == "__main__":
    sys.exit(main())
