"""Which part of a learned policy costs its gap to the planner: the run's policy with its channel
actions, or its UAV move, taken from the planner instead, on the same episodes.

    python benchmarks/attribution.py RUN                        # held-out episodes 2^31 + i, the run's N
    python benchmarks/attribution.py RUN --num-users 8 --episodes 100 --seed 0

Every row plays the same episodes (episode i seeded ``seed + i``: with ``randomize_users`` its
placement too), deterministic actions. "planner's channels": the learned continuous actions (eta,
power, move) with the planner's channel assignment; "planner's move": everything learned but the
UAV move, which is the planner's (toward the data-weighted centroid of the unfinished users).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from trainers.evaluate_cli import load_policy
from trainers.experiments.generalisation import HELD_OUT_SEED
from uav_marl.actions import CHANNEL_AGENT, CONTINUOUS_AGENT, Policy
from uav_marl.evaluation import mean_ci95, run_episodes
from uav_marl.planning import Planner


def with_planner_parts(policy: Policy, planner: Policy, channels: bool, move: bool) -> Policy:
    """``policy`` with the planner's channel actions and/or its UAV move (the last two continuous entries)."""
    def mixed(observations, sim):
        actions = {agent: np.array(action) for agent, action in policy(observations, sim).items()}
        reference = planner(observations, sim)
        if channels:
            actions[CHANNEL_AGENT] = reference[CHANNEL_AGENT]
        if move:
            actions[CONTINUOUS_AGENT][:, -2:] = reference[CONTINUOUS_AGENT][:, -2:]
        return actions
    return mixed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a native run directory or checkpoint")
    parser.add_argument("--num-users", type=int, help="N to play at (default: the run's; any N for deepsets)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=HELD_OUT_SEED, help="episode i is seeded seed + i (default 2^31)")
    args = parser.parse_args(argv)
    policy, env, layout, _, _ = load_policy(args.run, deterministic=True, seed=0)
    if args.num_users is not None:
        env = env.replace(num_users=args.num_users)
    planner = Planner()
    rows = {"planner": planner, "learned": policy,
            "learned, planner's channels": with_planner_parts(policy, planner, channels=True, move=False),
            "learned, planner's move": with_planner_parts(policy, planner, channels=False, move=True)}
    times = {name: run_episodes(p, env, layout, args.episodes, args.seed)["mission_time_s"] for name, p in rows.items()}
    print(f"N = {env.num_users}, {args.episodes} episodes from seed {args.seed}, deterministic")
    print(f"{'policy':30s} {'mission time s':>14s} {'/ planner':>9s}  paired - planner s")
    for name, t in times.items():
        difference, half = mean_ci95(t - times["planner"])
        print(f"{name:30s} {t.mean():14.2f} {t.mean() / times['planner'].mean():9.3f}  {difference:+.2f} +- {half:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
