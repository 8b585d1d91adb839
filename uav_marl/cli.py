"""``uav-marl`` command line: ``baseline`` lives here; ``train``, ``evaluate`` and ``experiment``
need torch and are delegated to the ``trainers`` package, imported only when asked for."""

from __future__ import annotations

import argparse
import difflib
import json
import sys
from collections.abc import Sequence

from uav_marl import __version__
from uav_marl.baselines import BASELINES
from uav_marl.config import ConfigError, EnvConfig, from_mapping, load_yaml, parse_set_option
from uav_marl.evaluation import format_summary, run_episodes, summarise
from uav_marl.planning import OBJECTIVES, SIC_ORDERS, TRAJECTORIES, Planner, PlannerConfig, episode_lower_bounds_for
from uav_marl.vector import LAYOUTS


def env_config_from_args(config_path: str | None, assignments: Sequence[str]) -> EnvConfig:
    """EnvConfig from an optional YAML file plus ``--set field=value`` overrides, validated."""
    values = load_yaml(config_path) if config_path else {}
    values.update(parse_set_option(item) for item in assignments)
    return from_mapping(EnvConfig, values)


def baseline_main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="uav-marl baseline",
                                     description="Run a non-learning policy and report mission time.")
    parser.add_argument("name", choices=sorted(BASELINES))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--layout", choices=sorted(LAYOUTS), default="hybrid")
    parser.add_argument("--config", help="YAML file of EnvConfig fields")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override one EnvConfig field (repeatable)")
    planner = parser.add_argument_group("planner options (docs/model.md, 'Planner')")
    planner.add_argument("--objective", choices=OBJECTIVES, help="channel objective (default maxweight)")
    planner.add_argument("--sic-order", choices=SIC_ORDERS, help="SIC order via powers (default received)")
    planner.add_argument("--trajectory", choices=TRAJECTORIES, help="UAV flight (default centroid)")
    planner.add_argument("--enumeration-limit", type=int, help="largest M^N_active enumerated (default 8192)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes: {args.episodes} is out of range; allowed [1, inf)")
    options = {key: value for key, value in (("objective", args.objective), ("sic_order", args.sic_order),
                                             ("trajectory", args.trajectory),
                                             ("enumeration_limit", args.enumeration_limit)) if value is not None}
    if options and args.name != "planner":
        parser.error("--objective, --sic-order, --trajectory and --enumeration-limit apply to the planner only")
    config = env_config_from_args(args.config, args.set)
    try:
        policy = Planner(PlannerConfig(**options)) if options else BASELINES[args.name](args.seed)
    except ValueError as err:
        parser.error(str(err))
    summary = summarise(run_episodes(policy, config, args.layout, args.episodes, args.seed))
    summary["lower_bound_s"] = float(episode_lower_bounds_for(config, args.episodes, args.seed).mean())
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(args.name, summary))
        ratio = summary["mission_time_s"]["mean"] / summary["lower_bound_s"]
        print(f"lower bound on these episodes: {summary['lower_bound_s']:.2f} s ({args.name} / bound = {ratio:.3f})")
    return 0


COMMANDS = {
    "baseline": "run a non-learning policy (greedy, hover, planner, random) and report mission time",
    "train": "train independent PPO learners, natively or with --backend rllib (needs torch)",
    "evaluate": "evaluate a trained run or checkpoint against greedy and the planner",
    "experiment": "regenerate a figure of the paper (users, datasize, lambda, training, all, report)",
}


def usage() -> str:
    rows = "\n".join(f"  {name:<11} {text}" for name, text in COMMANDS.items())
    return (f"usage: uav-marl [-h] [--version] {{{','.join(COMMANDS)}}} ...\n\n"
            f"UAV-assisted semantic communication with hybrid-action multi-agent RL.\n\ncommands:\n{rows}\n\n"
            "uav-marl COMMAND --help describes a command's options.")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    if argv and argv[0] in ("-V", "--version"):
        print(f"uav-marl {__version__}")
        return 0
    if not argv or argv[0] not in COMMANDS:
        unknown = f"uav-marl: unknown command {argv[0]!r}" if argv else "uav-marl: a command is required"
        close = difflib.get_close_matches(argv[0], COMMANDS, n=1) if argv else []
        print(unknown + (f" (did you mean {close[0]}?)" if close else "") + "\n\n" + usage(), file=sys.stderr)
        return 2
    try:
        if argv[0] == "baseline":
            return baseline_main(argv[1:])
        try:
            from trainers import cli as trainer_cli
        except ImportError as err:
            print(f"uav-marl {argv[0]} needs the training extra (torch): pip install 'uav-marl[train]' ({err})",
                  file=sys.stderr)
            return 2
        return trainer_cli.main(argv)
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
