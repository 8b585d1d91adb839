"""How far each reference is from the achievable: greedy, the planner, its parts, and the lower bound.

    python benchmarks/planner.py                        # README table: N = 4..8, 100 paired episodes
    python benchmarks/planner.py --ablation --users 5 8 # what channels, powers and flight each gain
    python benchmarks/planner.py --speed                # episodes/s of the planner at N = 16, M = 8

Every method plays the same episodes (episode i seeded with i), so differences are paired; the
per-episode lower bound is computed on those episodes too (uav_marl.planning.episode_lower_bound_s).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from uav_marl.baselines import greedy
from uav_marl.config import EnvConfig
from uav_marl.evaluation import run_episodes
from uav_marl.planning import Planner, PlannerConfig, episode_lower_bounds_for, mission_time_lower_bound_s
from uav_marl.stats import mean_ci95

# One change at a time from greedy (centroid flight, P_max, round-robin channels) to the planner.
ABLATION = {
    "planner, sum of bits": ("hybrid", PlannerConfig(objective="sum_bits")),
    "planner (maxweight)": ("hybrid", PlannerConfig()),
    "  in the ep layout (P_max, no power choice)": ("ep", PlannerConfig()),
    "  + SIC order by data left (power nudges)": ("hybrid", PlannerConfig(sic_order="weight")),
    "  + throughput-target flight": ("hybrid", PlannerConfig(trajectory="throughput")),
    "  local search instead of enumeration": ("hybrid", PlannerConfig(enumeration_limit=1)),
}
ROLLOUT = ("  + rollout flight (10 headings x 2 samples, every 5 slots)",
           ("hybrid", PlannerConfig(trajectory="rollout")))


def paired(times: np.ndarray, reference: np.ndarray) -> str:
    mean, half = mean_ci95(times - reference)
    return f"{mean:+.2f} [{mean - half:+.2f}, {mean + half:+.2f}]"


def table(users: list[int], episodes: int) -> list[dict]:
    rows = []
    for n in users:
        cfg = EnvConfig(num_users=n)
        start = time.perf_counter()
        plan = run_episodes(Planner(), cfg, episodes=episodes)
        plan_s = time.perf_counter() - start
        ref = run_episodes(greedy, cfg, episodes=episodes)
        bound = episode_lower_bounds_for(cfg, episodes)
        rows.append({"num_users": n, "greedy": float(ref["mission_time_s"].mean()),
                     "planner": float(plan["mission_time_s"].mean()),
                     "planner_success": float(plan["success"].mean()),
                     "planner_minus_greedy": paired(plan["mission_time_s"], ref["mission_time_s"]),
                     "bound_these_episodes": float(bound.mean()),
                     "expected_bound": mission_time_lower_bound_s(cfg),
                     "static_bound": static_bound_s(cfg),
                     "planner_episodes_per_s": episodes / plan_s})
    return rows


def static_bound_s(cfg: EnvConfig) -> float:
    """The package's earlier bound (every user at distance H at once, E|g|^2 = 1): not valid for
    fading-adaptive policies, printed only for comparison."""
    a = cfg.max_power_w * cfg.ref_gain * cfg.uav_height_m ** (-cfg.path_loss_exponent) / cfg.noise_power_w
    k = min(cfg.num_users, cfg.num_channels)
    total = k * cfg.bandwidth_hz * math.log2(1.0 + cfg.num_users * a / k)
    return max(cfg.num_users * cfg.data_bits / total, cfg.data_bits / (cfg.bandwidth_hz * math.log2(1.0 + a)))


def ablation(users: list[int], episodes: int, rollout_episodes: int) -> None:
    for n in users:
        cfg = EnvConfig(num_users=n)
        ref = run_episodes(greedy, cfg, episodes=episodes)["mission_time_s"]
        base = run_episodes(Planner(), cfg, episodes=episodes)["mission_time_s"]
        print(f"\nN = {n}, {episodes} paired episodes: greedy {ref.mean():.2f} s")
        print("| variant | mission time s | - greedy (95% CI) | - planner (95% CI) |\n|---|---|---|---|")
        items = list(ABLATION.items()) + ([ROLLOUT] if rollout_episodes else [])
        for name, (layout, options) in items:
            count = rollout_episodes if options.trajectory == "rollout" else episodes
            times = run_episodes(Planner(options), cfg, layout, episodes=count)["mission_time_s"]
            print(f"| {name.strip()} | {times.mean():.2f} | {paired(times, ref[:count])} | "
                  f"{paired(times, base[:count])} |" + (f" ({count} episodes)" if count != episodes else ""))


def speed(episodes: int) -> None:
    cfg = EnvConfig(num_users=16, num_channels=8)
    start = time.perf_counter()
    result = run_episodes(Planner(), cfg, episodes=episodes)
    elapsed = time.perf_counter() - start
    ref = run_episodes(greedy, cfg, episodes=episodes)["mission_time_s"]
    print(f"N = 16, M = 8 (local search): {episodes / elapsed:.2f} episodes/s, planner "
          f"{result['mission_time_s'].mean():.2f} s (success {result['success'].mean():.0%}), "
          f"greedy {ref.mean():.2f} s, "
          f"bound {episode_lower_bounds_for(cfg, episodes).mean():.2f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, nargs="+", default=[4, 5, 6, 7, 8])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--ablation", action="store_true", help="one planner change at a time")
    parser.add_argument("--rollout-episodes", type=int, default=20,
                        help="episodes for the (slow) rollout flight in --ablation; 0 skips it")
    parser.add_argument("--speed", action="store_true", help="planner episodes/s at N = 16, M = 8")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.ablation:
        ablation(args.users, args.episodes, args.rollout_episodes)
        return 0
    if args.speed:
        speed(args.episodes)
        return 0
    rows = table(args.users, args.episodes)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print("| N | greedy s | planner s | planner - greedy s (95% CI) | greedy / planner | lower bound s "
          "(these episodes) | planner / bound | expected bound s | static bound s (invalid) | planner episodes/s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['num_users']} | {r['greedy']:.2f} | {r['planner']:.2f} | {r['planner_minus_greedy']} | "
              f"{r['greedy'] / r['planner']:.3f} | {r['bound_these_episodes']:.2f} | "
              f"{r['planner'] / r['bound_these_episodes']:.3f} | {r['expected_bound']:.2f} | {r['static_bound']:.2f} | "
              f"{r['planner_episodes_per_s']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
