"""The learners' ablation: one TrainConfig change at a time, several seeds, judged against the planner.

    python benchmarks/ablation.py                                   # docs/training.md's table
    python benchmarks/ablation.py --episodes 5000 --seeds 0 1 2 --jobs 2 --out ablation.json
    python benchmarks/ablation.py --variants defaults mlp_channel_head --settings n5 --seeds 0

Each (variant, setting, seed) trains once (``benchmarks/learning.py``'s ``run_seed``) and is
evaluated on episodes 0..99 beside the planner and greedy on the same episodes. Settings: ``n5`` and
``n8`` (mission time, lambda = 0.5), ``n8_150mb`` (N = 8 with 150 Mb per user, Fig. 5b's hardest
point of the paper), ``lam0.2`` and ``lam0.8`` (eta error at N = 5). Results are
appended to ``--out`` as they finish, so an interrupted run keeps what it has and resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from learning import run_seed  # noqa: E402

from trainers.config import build_configs  # noqa: E402
from uav_marl.baselines import greedy  # noqa: E402
from uav_marl.evaluation import mean_ci95, run_episodes  # noqa: E402
from uav_marl.planning import Planner  # noqa: E402

# One change at a time from the TrainConfig defaults.
VARIANTS: dict[str, dict] = {
    "defaults": {},
    "mlp_channel_head": {"channel_head": "mlp"},
    "no_utility_advantage": {"utility_advantage": False},
    "normalize_obs": {"normalize_obs": True},
    "squash_actions": {"squash_actions": True},
    "potential_shaping_30": {"potential_shaping": 30.0},
    "initial_power_mid": {"initial_power": "mid"},
    "update_epochs_2": {"update_epochs": 2},
    "squash_model_scales": {"squash_model_scales": True},
    "model_scale_log_std_init_null": {"model_scale_log_std_init": None},
    "curriculum_off": {"curriculum_data_fraction": 1.0},
}
SETTINGS: dict[str, dict] = {
    "n5": {"num_users": 5},
    "n8": {"num_users": 8},
    "lam0.2": {"num_users": 5, "quality_weight": 0.2},
    "lam0.8": {"num_users": 5, "quality_weight": 0.8},
    "n8_150mb": {"num_users": 8, "data_bits": 150e6},
}
EVAL_EPISODES = 100


def references(setting: str) -> dict[str, np.ndarray]:
    _, env_config = build_configs({}, SETTINGS[setting])
    return {name: run_episodes(policy, env_config, "hybrid", EVAL_EPISODES, seed=0)["mission_time_s"]
            for name, policy in (("planner", Planner()), ("greedy", greedy))}


def job(variant: str, setting: str, seed: int, base: dict, refs: dict[str, np.ndarray]) -> dict:
    row = run_seed({**base, **VARIANTS[variant]}, SETTINGS[setting], seed, EVAL_EPISODES, False, refs)
    return {"variant": variant, "setting": setting, **row}


def table(rows: list[dict], variants: list[str], settings: list[str]) -> str:
    lines = ["| variant | " + " | ".join(f"{s}: time s / planner, eta err" for s in settings) + " |",
             "|---|" + "---|" * len(settings)]
    for variant in variants:
        cells = []
        for setting in settings:
            mine = [r for r in rows if r["variant"] == variant and r["setting"] == setting]
            if not mine:
                cells.append("")
                continue
            time_m, time_h = mean_ci95(np.array([r["mission_time_s"] for r in mine]))
            ratio_m, ratio_h = mean_ci95(np.array([r["ratio_to_planner"] for r in mine]))
            eta_m, eta_h = mean_ci95(np.array([r["eta_error"] for r in mine]))
            failed = sum(r["success"] < 1.0 for r in mine)
            cells.append(f"{time_m:.1f} ± {time_h:.1f} / {ratio_m:.3f} ± {ratio_h:.3f}, {eta_m:.3f} ± {eta_h:.3f}"
                         + (f" ({failed} of {len(mine)} seeds fail)" if failed else f" ({len(mine)} seeds)"))
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--settings", nargs="+", choices=sorted(SETTINGS), default=list(SETTINGS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=5000, help="training budget per run")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--out", type=Path, help="JSON-lines file the rows are appended to (and resumed from)")
    args = parser.parse_args(argv)
    rows = [json.loads(line) for line in args.out.read_text().splitlines() if line] if args.out and \
        args.out.exists() else []
    done = {(r["variant"], r["setting"], r["seed"]) for r in rows if r.get("episodes") == args.episodes}
    rows = [r for r in rows if r.get("episodes") == args.episodes]
    base = {"episodes": args.episodes}
    refs = {setting: references(setting) for setting in args.settings}
    todo = [(v, s, seed) for s in args.settings for v in args.variants for seed in args.seeds
            if (v, s, seed) not in done]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(job, v, s, seed, base, refs[s]) for v, s, seed in todo]
        for future in futures:
            row = {**future.result(), "episodes": args.episodes}
            rows.append(row)
            print(f"{row['variant']} {row['setting']} seed {row['seed']}: {row['mission_time_s']:.2f} s "
                  f"(/ planner {row['ratio_to_planner']:.3f}), success {row['success']:.0%}, "
                  f"eta error {row['eta_error']:.3f}, {row['train_wall_s']:.0f} s", flush=True)
            if args.out:
                with open(args.out, "a") as fh:
                    fh.write(json.dumps(row) + "\n")
    print(table(rows, args.variants, args.settings))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
