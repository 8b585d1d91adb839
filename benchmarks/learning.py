"""Train at a given N and budget, then judge the learners against the planner and greedy.

    python benchmarks/learning.py --users 5 --seeds 0 1 2 3 4               # Hybrid, default budget
    python benchmarks/learning.py --users 8 --episodes 5000 --layout ep      # the paper's budget
    python benchmarks/learning.py --users 5 --episodes 5000 --set quality_weight=0.2 \\
        --set train.utility_advantage=true                                  # eta against eta*(lambda)

Each seed trains in this process (``trainers.loop.train``, no run directory) and is evaluated on
episodes 0..E-1 with the planner and greedy on the same episodes, so every difference is paired.
Printed per seed and as mean +- 95% CI over seeds: mission time, success, the data-weighted eta and
its error against eta*(lambda), the paired difference to the planner and to greedy, and the ratio to
the planner. Evaluation acts with each policy's mode (``--stochastic`` samples instead).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from trainers.config import apply_set_options, build_configs
from trainers.loop import train
from uav_marl.actions import best_model_scale
from uav_marl.baselines import greedy
from uav_marl.evaluation import mean_ci95, run_episodes
from uav_marl.planning import Planner
from uav_marl.vector import LAYOUTS


def run_seed(train_values: dict, env_values: dict, seed: int, eval_episodes: int, stochastic: bool,
             references: dict[str, np.ndarray]) -> dict:
    train_config, env_config = build_configs({**train_values, "seed": seed}, env_values)
    start = time.perf_counter()
    result = train(train_config, env_config)
    wall = time.perf_counter() - start
    evaluated = run_episodes(result.policy(deterministic=not stochastic, seed=seed), env_config,
                             train_config.layout, eval_episodes, seed=0)
    times = evaluated["mission_time_s"]
    eta_star = best_model_scale(env_config)
    row = {"seed": seed, "train_wall_s": wall, "train_episodes": int(result.history["episode"].size),
           "mission_time_s": float(times.mean()), "success": float(evaluated["success"].mean()),
           "eta": float(evaluated["eta"].mean()), "eta_star": eta_star,
           "eta_error": float(abs(evaluated["eta"].mean() - eta_star))}
    for name, reference in references.items():
        row[f"minus_{name}_s"] = float((times - reference).mean())
    row["ratio_to_planner"] = float(times.mean() / references["planner"].mean())
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=5, help="N (num_users)")
    parser.add_argument("--layout", choices=tuple(LAYOUTS), default="hybrid")
    budget = parser.add_mutually_exclusive_group()
    budget.add_argument("--episodes", type=int, help="training budget in episodes (default: TrainConfig's)")
    budget.add_argument("--steps", type=int, help="training budget in env steps")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--stochastic", action="store_true", help="evaluate sampled actions, not the modes")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="an EnvConfig field, or train.FIELD for a TrainConfig field (repeatable)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    train_values: dict = {"layout": args.layout}
    env_values: dict = {"num_users": args.users}
    apply_set_options(args.set, train_values, env_values)
    if args.episodes is not None:
        train_values["episodes"] = args.episodes
    if args.steps is not None:
        train_values.update(steps=args.steps, episodes=None)
    _, env_config = build_configs(train_values, env_values)
    references = {name: run_episodes(policy, env_config, args.layout, args.eval_episodes, seed=0)["mission_time_s"]
                  for name, policy in (("planner", Planner()), ("greedy", greedy))}
    rows = []
    for seed in args.seeds:
        rows.append(run_seed(train_values, env_values, seed, args.eval_episodes, args.stochastic, references))
        if not args.json:
            r = rows[-1]
            print(f"seed {seed}: {r['mission_time_s']:.2f} s, success {r['success']:.0%}, eta {r['eta']:.3f} "
                  f"(eta* {r['eta_star']:.3f}, error {r['eta_error']:.3f}), - planner {r['minus_planner_s']:+.2f} s, "
                  f"- greedy {r['minus_greedy_s']:+.2f} s, / planner {r['ratio_to_planner']:.3f}, "
                  f"trained {r['train_episodes']} episodes in {r['train_wall_s']:.0f} s", flush=True)
    summary = {key: mean_ci95(np.array([r[key] for r in rows]))
               for key in ("mission_time_s", "success", "eta_error", "minus_planner_s", "minus_greedy_s",
                           "ratio_to_planner", "train_wall_s")}
    report = {"num_users": args.users, "layout": args.layout, "train": train_values, "env": env_values,
              "planner_s": float(references["planner"].mean()), "greedy_s": float(references["greedy"].mean()),
              "seeds": rows, "summary": {k: {"mean": m, "ci95_half": h} for k, (m, h) in summary.items()},
              "all_seeds_succeed": all(r["success"] == 1.0 for r in rows)}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"N = {args.users}, {args.layout}, planner {report['planner_s']:.2f} s, "
              f"greedy {report['greedy_s']:.2f} s; over {len(rows)} seeds (mean +- 95% CI half-width):")
        for key, (mean, half) in summary.items():
            print(f"  {key}: {mean:.3f} +- {half:.3f}")
        print(f"  every seed succeeds on every episode: {report['all_seeds_succeed']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
