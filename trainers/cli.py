"""``uav-marl train``, ``uav-marl evaluate`` and the dispatch of ``uav-marl experiment``.

:func:`main` receives the full argv with the command name first (``uav_marl.cli`` hands it over).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trainers.checkpoint import CHECKPOINT_NAME, CheckpointError, find_checkpoint, load_checkpoint
from trainers.config import TrainConfig, apply_set_options, build_configs, layout_from_flags, load_train_yaml
from trainers.rllib.checkpoints import is_checkpoint, policy_from_checkpoint
from uav_marl.config import ConfigError, EnvConfig, as_dict, load_yaml
from uav_marl.evaluation import format_references, format_summary, paired_references, run_episodes, summarise


# ---------------------------------------------------------------------------------------------
# train
# ---------------------------------------------------------------------------------------------
def train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uav-marl train",
        description="Train one PPO learner per agent in a shared rollout loop (Sec. IV of the paper). "
                    "Hyperparameters: TrainConfig (uav_marl/configs/train/*.yaml); the system: EnvConfig.")
    p.add_argument("--agents", type=int, choices=(2, 3), default=None,
                   help="2: Hybrid Action (channel + continuous agent, default); 3: Triple PPO (adds power_agent)")
    p.add_argument("--power", choices=("learned", "equal"), default=None,
                   help="'equal': the Equal Power benchmark (every user at P_max; layout 'ep')")
    p.add_argument("--layout", choices=("hybrid", "ep", "triple"), default=None,
                   help="the layout directly (instead of --agents/--power)")
    p.add_argument("--config", help="train YAML: TrainConfig keys and an optional 'env' mapping or file")
    p.add_argument("--env-config", help="YAML file of EnvConfig fields (e.g. uav_marl/configs/easy.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one EnvConfig field, or a TrainConfig field as train.KEY=VALUE (repeatable)")
    p.add_argument("--seed", type=int, default=None, help="one seed for torch, numpy and the env (default 0)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--episodes", type=int, default=None, help="budget in finished episodes")
    budget.add_argument("--steps", type=int, default=None, help="budget in env steps (slots summed over copies)")
    p.add_argument("--num-envs", type=int, default=None, help="B, copies stepped together")
    p.add_argument("--out", help="run directory (default runs/<layout>_s<seed>_<time>)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint (its own config is used)")
    p.add_argument("--backend", choices=("native", "rllib"), default="native",
                   help="'rllib' hands the remaining arguments to trainers.rllib")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _layout_from_flags(args: argparse.Namespace, parser: argparse.ArgumentParser) -> str | None:
    try:
        return layout_from_flags(args.agents, args.power, args.layout)
    except ConfigError as err:
        parser.error(str(err))


def configs_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[TrainConfig, EnvConfig]:
    """Defaults < --config file < --env-config file < --set < explicit flags."""
    train_values, env_values = load_train_yaml(args.config) if args.config else ({}, {})
    if args.env_config:
        env_values.update(load_yaml(args.env_config))
    apply_set_options(args.set, train_values, env_values)
    layout = _layout_from_flags(args, parser)
    if layout is not None:
        train_values["layout"] = layout
    if args.seed is not None:
        train_values["seed"] = args.seed
    if args.episodes is not None:
        train_values.update(episodes=args.episodes, steps=None)
    if args.steps is not None:
        train_values.update(steps=args.steps, episodes=None)
    if args.num_envs is not None:
        train_values["num_envs"] = args.num_envs
    return build_configs(train_values, env_values)


def _explicit_config_flags(args: argparse.Namespace) -> list[str]:
    flags = []
    for name, flag in (("agents", "--agents"), ("power", "--power"), ("layout", "--layout"), ("config", "--config"),
                       ("env_config", "--env-config"), ("seed", "--seed"), ("num_envs", "--num-envs")):
        if getattr(args, name) is not None:
            flags.append(flag)
    if args.set:
        flags.append("--set")
    return flags


def train_main(argv: Sequence[str]) -> int:
    argv = list(argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--backend", choices=("native", "rllib"), default="native")
    known, remaining = pre.parse_known_args(argv)
    if known.backend == "rllib":
        from trainers.rllib.cli import main as rllib_main

        return int(rllib_main(remaining) or 0)

    parser = train_parser()
    args = parser.parse_args(argv)
    for name in ("episodes", "steps", "num_envs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')}: {value} is out of range; allowed [1, inf)")
    from trainers import loop

    out = Path(args.out) if args.out else None
    if args.resume:
        if out is None:
            parser.error("--resume needs --out RUN_DIR (the run to continue)")
        # A mistyped RUN_DIR must not quietly start a fresh full-budget run.
        if not (out / CHECKPOINT_NAME).exists():
            parser.error(f"--resume: no {CHECKPOINT_NAME} in {out}; check the path, or drop --resume to start anew")
        checkpoint = load_checkpoint(out)
        explicit = _explicit_config_flags(args)
        if explicit:
            parser.error(f"--resume continues the run with its own configuration; drop {', '.join(explicit)} "
                         f"(only --episodes/--steps may extend the budget)")
        train_config, env_config = loop.configs_from_checkpoint(checkpoint)
        if args.episodes is not None:
            train_config = train_config.replace(episodes=args.episodes, steps=None)
        if args.steps is not None:
            train_config = train_config.replace(steps=args.steps, episodes=None)
        print(f"resuming {out} from update {int(checkpoint['loop']['update'])} "
              f"({int(checkpoint['loop']['episodes'])} episodes)", file=sys.stderr)
    else:
        train_config, env_config = configs_from_args(args, parser)
        if out is None:
            out = Path("runs") / f"{train_config.layout}_s{train_config.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
        elif (out / CHECKPOINT_NAME).exists():
            parser.error(f"{out} already holds a run; pass --resume to continue it or choose another --out")

    start = time.perf_counter()
    result = loop.train(train_config, env_config, out_dir=out, resume=args.resume,
                        progress=not args.quiet)
    wall = time.perf_counter() - start
    times = result.history["mission_time_s"][-100:]
    success = result.history["success"][-100:]
    recent = (f"last {times.size} episodes: mission time {times.mean():.2f} s, success {success.mean():.0%}"
              if times.size else "no episode finished")
    print(f"trained {train_config.layout}: {len(result.history['mission_time_s'])} episodes, "
          f"{result.global_step} env steps in {wall:.1f} s ({result.global_step / max(wall, 1e-9):.0f} steps/s); "
          f"{recent}\nrun directory: {out}  (uav-marl evaluate {out})")
    return 0


# ---------------------------------------------------------------------------------------------
# evaluate
# ---------------------------------------------------------------------------------------------
def evaluate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uav-marl evaluate",
                                description="Evaluate a trained run (or checkpoint), the greedy baseline and the "
                                            "planner on the same episodes; prints a summary and writes JSON.")
    p.add_argument("path", metavar="RUN_DIR_OR_CHECKPOINT")
    p.add_argument("--episodes", type=int, default=100,
                   help="evaluation episodes, the same seeded ones for the policy and the baselines (default 100)")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded with seed + i (every policy)")
    p.add_argument("--deterministic", action="store_true",
                   help="act with the mode of each policy (default: sample from it)")
    p.add_argument("--render", metavar="OUT.png", help="draw the first episode's trajectory into a PNG file")
    p.add_argument("--output", metavar="FILE.json",
                   help="where to write the JSON (default: evaluation.json in the run directory)")
    p.add_argument("--overwrite", action="store_true", help="replace the JSON file if it exists")
    p.add_argument("--json", action="store_true", help="print the JSON instead of the summary lines")
    return p


def load_policy(path: str, deterministic: bool, seed: int) -> tuple[Any, EnvConfig, str, str]:
    """(policy, env config, layout, kind) for a native run/checkpoint or, failing that, an RLlib one."""
    target = Path(path)
    native_error: CheckpointError | None = None
    if find_checkpoint(target) is not None:
        from trainers.loop import load_learners, make_policy
        try:
            learners, train_config, env_config = load_learners(target)
            return make_policy(learners, deterministic, seed), env_config, train_config.layout, "native"
        except CheckpointError as err:
            if target.is_dir() or target.suffix == ".pt":
                raise
            native_error = err
    if not target.exists():
        raise CheckpointError(f"{path}: no such file or directory")
    if is_checkpoint(path):
        policy, env_config, layout = policy_from_checkpoint(path, deterministic=deterministic, seed=seed)
        return policy, env_config, layout, "rllib"
    if native_error is not None:
        raise native_error
    raise CheckpointError(f"{path} is not a run directory ({CHECKPOINT_NAME} missing) nor a checkpoint")


def render_episode(policy: Any, env_config: EnvConfig, layout: str, seed: int, path: str) -> None:
    """Run episode 0 (seed ``seed``, as in the evaluation) and draw its trajectory into ``path``."""
    import matplotlib.image

    from uav_marl.render import Snapshot, rgb_array
    from uav_marl.vector import UAVSemComVector

    sim = UAVSemComVector(1, layout, env_config, autoreset=False)
    obs, _ = sim.reset(seed=seed)
    trail = [sim.uav_xy_m[0].copy()]
    info: dict[str, Any] = {}
    while True:
        obs, _, terminated, truncated, info = sim.step(policy(obs, sim))
        trail.append(sim.uav_xy_m[0].copy())
        if terminated[0] or truncated[0]:
            break
    single = {k: np.asarray(v)[0] for k, v in info.items() if k in ("channel", "power_w", "eta", "rate_bps")}
    image = rgb_array(Snapshot.from_core(sim, 0, trail, single))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, image)


def evaluate_main(argv: Sequence[str]) -> int:
    parser = evaluate_parser()
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes: {args.episodes} is out of range; allowed [1, inf)")
    target = Path(args.path)
    output = Path(args.output) if args.output else (target if target.is_dir() else target.parent) / "evaluation.json"
    if output.exists() and not args.overwrite:
        parser.error(f"{output} exists (an earlier evaluation); pass --overwrite to replace it or --output FILE.json")
    policy, env_config, layout, kind = load_policy(args.path, args.deterministic, args.seed)
    trained = run_episodes(policy, env_config, layout, args.episodes, args.seed)
    references = paired_references(trained, env_config, layout, args.episodes, args.seed)
    report = {
        "path": str(args.path), "backend": kind, "layout": layout, "episodes": args.episodes, "seed": args.seed,
        "deterministic": bool(args.deterministic), "policy": summarise(trained), **references["references"],
        **{key: value for key, value in references.items() if key != "references"},
        "env_config": as_dict(env_config),
    }
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2) + "\n")
    if args.render:
        render_episode(policy, env_config, layout, args.seed, args.render)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        mode = "deterministic" if args.deterministic else "stochastic"
        print(format_summary(f"trained ({layout}, {mode})", report["policy"]))
        print("\n".join(format_references("trained", references)))
        print(f"wrote {output}" + (f" and {args.render}" if args.render else ""))
    return 0


# ---------------------------------------------------------------------------------------------
# dispatch
# ---------------------------------------------------------------------------------------------
def main(argv: Sequence[str]) -> int:
    """Entry point for ``uav-marl {train,evaluate,experiment} ...`` (``argv[0]`` is the command)."""
    argv = list(argv)
    if not argv:
        print("usage: uav-marl {train,evaluate,experiment} ...", file=sys.stderr)
        return 2
    command, rest = argv[0], argv[1:]
    try:
        if command == "train":
            return train_main(rest)
        if command == "evaluate":
            return evaluate_main(rest)
        if command == "experiment":
            from trainers.experiments.cli import main as experiment_main

            return int(experiment_main(rest) or 0)
    except CheckpointError as err:
        print(f"checkpoint error: {err}", file=sys.stderr)
        return 2
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    print(f"uav-marl: unknown trainer command {command!r}", file=sys.stderr)
    return 2
