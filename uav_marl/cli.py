"""``uav-marl baseline``: run a non-learning policy and report its mission time. The ``uav-marl``
front end (every command) is :mod:`trainers.cli`; nothing in ``uav_marl`` imports ``trainers``."""

from __future__ import annotations

import argparse
import difflib
import json
import re
from collections.abc import Sequence
from typing import Any

from uav_marl.baselines import BASELINES
from uav_marl.config import EnvConfig, from_mapping, load_yaml, parse_set_option
from uav_marl.evaluation import evaluate, format_summary
from uav_marl.planning import OBJECTIVES, SIC_ORDERS, TRAJECTORIES, make_planner
from uav_marl.vector import LAYOUTS


class CommandError(Exception):
    """A command line that parsed but cannot be carried out (a file in the way, an earlier result):
    ``uav-marl`` prints the message alone, without the usage text, and exits with status 2."""


class CommandParser(argparse.ArgumentParser):
    """The parser of every ``uav-marl`` command: an abbreviated option is refused (argparse would take
    ``--agent 2`` for ``--agents 2``, or any prefix for the one option it starts), and an unknown option
    is answered with the closest known one ("did you mean --agents?")."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, allow_abbrev=False, **kwargs)

    def parse_args(self, args: Sequence[str] | None = None, namespace: Any = None) -> Any:  # type: ignore[override]
        parsed, extras = self.parse_known_args(args, namespace)
        if extras:
            unknown = next((extra.split("=", 1)[0] for extra in extras if extra.startswith("-")), None)
            # Every option the help names (the help is argparse's public view of them).
            known = sorted(set(re.findall(r"(?<![\w-])--?[A-Za-z][\w-]*", self.format_help())))
            close = difflib.get_close_matches(unknown, known, n=1) if unknown else []
            self.error(f"unrecognized arguments: {' '.join(extras)}"
                       + (f" (did you mean {close[0]}?)" if close else ""))
        return parsed


def env_config_from_args(config_path: str | None, assignments: Sequence[str]) -> EnvConfig:
    """EnvConfig from an optional YAML file plus ``--set field=value`` overrides, validated."""
    values = load_yaml(config_path) if config_path else {}
    values.update(parse_set_option(item) for item in assignments)
    return from_mapping(EnvConfig, values)


def baseline_main(argv: Sequence[str]) -> int:
    parser = CommandParser(prog="uav-marl baseline",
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
        policy = make_planner(args.seed, **options) if options else BASELINES[args.name](args.seed)
    except ValueError as err:
        parser.error(str(err))
    report = evaluate(policy, config, args.layout, args.episodes, args.seed, references={})
    summary = {**report["policy"], "lower_bound_s": report["lower_bound_s"]}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(args.name, summary))
        ratio = summary["mission_time_s"]["mean"] / summary["lower_bound_s"]
        print(f"lower bound on these episodes: {summary['lower_bound_s']:.2f} s ({args.name} / bound = {ratio:.3f})")
    return 0
