"""Every library's recipe (trainers/recipes) and the native trainer on one env-step budget, judged
against the planner on the same evaluation episodes.

    python benchmarks/libraries.py train native skrl torchrl rllib sb3 --seeds 0 1 2 --steps 2000000 \\
        --out results/libraries/runs.jsonl
    python benchmarks/libraries.py speed skrl torchrl --steps 8192 --out results/libraries/speed.jsonl
    python benchmarks/libraries.py table results/libraries/runs.jsonl results/libraries/speed.jsonl

``train`` runs each (library, seed) in its own child process, one after the other (Ray, torch
threads and memory stay the child's), at N = 5 with the default EnvConfig and each recipe's documented
settings, and appends one JSON line per run to ``--out``: env steps, training wall time and env-steps/s,
and :func:`uav_marl.evaluation.evaluate`'s report of the deterministic policy on the 100 episodes
seeded ``trainers.recipes.common.EVAL_SEED + i``, with greedy and the planner on the same episodes
(paired). Run a long sweep in pieces (one library or seed per call): the lines accumulate.

``speed`` trains each library through its batched adapter and through the per-copy PettingZoo path
for the same env steps, one after the other in this call, and appends their env-steps/s (training
throughput: sampling and updates, 2048 env steps per update on both paths).

``table`` prints the Markdown tables of docs/interop.md: per library (and RLlib module, the record's
``settings.module``) and budget the median over seeds of env-steps/s, mission time, ratio to the
planner (with the Student-t 95% CI of the mean over seeds) and the success rate of the worst seed;
per speed pair the two rates and their ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from uav_marl.config import EnvConfig
from uav_marl.stats import mean_ci95

ROOT = Path(__file__).resolve().parents[1]
RECIPES = {"skrl": "trainers.recipes.skrl_ippo", "torchrl": "trainers.recipes.torchrl_ppo",
           "rllib": "trainers.recipes.rllib_ppo", "sb3": "trainers.recipes.sb3_ppo"}
LIBRARIES = ("native", *RECIPES)
#: The libraries whose recipe has a per-copy PettingZoo path beside the batched adapter.
PER_COPY = ("skrl", "torchrl")


def train_native(env_config: EnvConfig, steps: int, seed: int = 0) -> Any:
    """The native trainer at configs/train/hybrid.yaml's values with a step budget."""
    from trainers.loop import make_policy, train
    from trainers.recipes.common import RecipeResult, recipe_train_config

    result = train(recipe_train_config(seed, steps), env_config)
    return RecipeResult("native PPO", make_policy(result.learners, deterministic=True), result.global_step,
                        result.wall_time_s, {"learner_workers": result.train_config.learner_workers})


def run_one(library: str, steps: int, seed: int, env: str, evaluate: bool) -> dict[str, Any]:
    """Train one library (in this process) and evaluate it (unless ``evaluate`` is False)."""
    import importlib

    from trainers.recipes.common import evaluate_result

    env_config = EnvConfig()
    options = {} if env == "batched" else {"env": env}
    train = train_native if library == "native" else importlib.import_module(RECIPES[library]).train
    result = train(env_config=env_config, steps=steps, seed=seed, **options)
    if evaluate:
        record = evaluate_result(result, env_config)
    else:
        record = {"library": result.library, "env_steps": result.env_steps, "train_wall_s": result.train_wall_s,
                  "env_steps_per_s": result.env_steps_per_s, "settings": result.settings}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    return {**record, "key": library, "seed": seed, "budget_steps": steps, "env": env, "commit": commit.strip(),
            "date": time.strftime("%Y-%m-%d %H:%M")}


def run_child(library: str, steps: int, seed: int, env: str, evaluate: bool, out: Path,
              **extra: Any) -> dict[str, Any]:
    """:func:`run_one` in a child process; appends its record (with ``extra``) to ``out`` and returns it."""
    with tempfile.TemporaryDirectory() as tmp:
        result_path = Path(tmp) / "result.json"
        command = [sys.executable, str(Path(__file__).resolve()), "one", library, "--steps", str(steps),
                   "--seed", str(seed), "--env", env, "--json", str(result_path)]
        if not evaluate:
            command.append("--no-eval")
        subprocess.run(command, check=True, cwd=ROOT)
        record = {**json.loads(result_path.read_text()), **extra}
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("a") as f:
        f.write(json.dumps(record) + "\n")
    return record


def describe(record: dict[str, Any]) -> str:
    line = f"{record['key']} seed {record['seed']} ({record['env']}): {record['env_steps']} env steps, " \
           f"{record['env_steps_per_s']:.0f} env-steps/s"
    report = record.get("evaluation")
    if report:
        line += (f"; mission time {report['policy']['mission_time_s']['mean']:.2f} s, "
                 f"{report['ratio_to_planner']:.3f}x the planner, success {report['policy']['success_rate']:.0%}")
    return line


def read_records(paths: list[Path]) -> list[dict[str, Any]]:
    return [json.loads(line) for path in paths for line in path.read_text().splitlines() if line.strip()]


def _median_ci(values: list[float], digits: int) -> str:
    mean, half = mean_ci95(values)
    return f"{np.median(values):.{digits}f} ({mean:.{digits}f} ± {half:.{digits}f})"


def learning_table(records: list[dict[str, Any]]) -> list[str]:
    """One row per (library, budget) of the evaluated batched runs (see the module docstring)."""
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for r in records:
        if r.get("evaluation") and r["env"] == "batched":
            module = (r.get("settings") or {}).get("module", "")
            groups.setdefault((r["key"], module, r["budget_steps"]), []).append(r)
    lines = ["| library | seeds | env steps | env-steps/s | mission time s | / planner | success (worst seed) "
             "| planner s |", "|---|---|---|---|---|---|---|---|"]
    for (_key, module, budget), runs in sorted(groups.items(),
                                               key=lambda item: (LIBRARIES.index(item[0][0]), *item[0][1:])):
        reports = [r["evaluation"] for r in runs]
        times = [rep["policy"]["mission_time_s"]["mean"] for rep in reports]
        ratios = [rep["ratio_to_planner"] for rep in reports]
        planner = [rep["references"]["planner"]["mission_time_s"]["mean"] for rep in reports]
        label = f"{runs[0]['library']} ({module} module)" if module else runs[0]["library"]
        lines.append(f"| {label} | {len(runs)} | {budget} | "
                     f"{np.median([r['env_steps_per_s'] for r in runs]):.0f} | {_median_ci(times, 2)} | "
                     f"{_median_ci(ratios, 3)} | {min(rep['policy']['success_rate'] for rep in reports):.0%} | "
                     f"{np.mean(planner):.2f} |")
    return lines


def speed_table(records: list[dict[str, Any]]) -> list[str]:
    """Batched and per-copy env-steps/s of the ``speed`` runs, paired in the order they ran."""
    lines = ["| library | env steps | batched env-steps/s | per-copy env-steps/s | batched / per-copy |",
             "|---|---|---|---|---|"]
    speed = [r for r in records if r.get("speed_pair") is not None]
    for pair in sorted({r["speed_pair"] for r in speed}):
        runs = {r["env"]: r for r in speed if r["speed_pair"] == pair}
        if {"batched", "per-copy"} <= set(runs):
            fast, slow = runs["batched"]["env_steps_per_s"], runs["per-copy"]["env_steps_per_s"]
            lines.append(f"| {runs['batched']['library']} | {runs['batched']['env_steps']} | {fast:.0f} | "
                         f"{slow:.0f} | {fast / slow:.1f}x |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    train = commands.add_parser("train", help="train and evaluate libraries x seeds, one child process each")
    train.add_argument("libraries", nargs="+", choices=LIBRARIES)
    train.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    speed = commands.add_parser("speed", help="batched vs per-copy training throughput, in this call")
    speed.add_argument("libraries", nargs="+", choices=PER_COPY)
    for sub, steps in ((train, 2_000_000), (speed, 8192)):
        sub.add_argument("--steps", type=int, default=steps, help=f"env-step budget of each run (default {steps})")
        sub.add_argument("--out", type=Path, required=True, help="JSON-lines file the records are appended to")
    one = commands.add_parser("one", help="(internal) one run in this process")
    one.add_argument("library", choices=LIBRARIES)
    one.add_argument("--steps", type=int, required=True)
    one.add_argument("--seed", type=int, default=0)
    one.add_argument("--env", choices=("batched", "per-copy"), default="batched")
    one.add_argument("--no-eval", action="store_true")
    one.add_argument("--json", type=Path, required=True)
    table = commands.add_parser("table", help="print the Markdown tables of JSON-lines files")
    table.add_argument("files", type=Path, nargs="+")
    args = parser.parse_args(argv)
    if args.command == "one":
        record = run_one(args.library, args.steps, args.seed, args.env, not args.no_eval)
        args.json.write_text(json.dumps(record, default=float))
    elif args.command == "train":
        for library in args.libraries:
            for seed in args.seeds:
                print(describe(run_child(library, args.steps, seed, "batched", True, args.out)), flush=True)
    elif args.command == "speed":
        started = time.strftime("%Y%m%d-%H%M%S")
        for library in args.libraries:
            for env in ("batched", "per-copy"):
                record = run_child(library, args.steps, 0, env, False, args.out, speed_pair=f"{started}-{library}")
                print(describe(record), flush=True)
    else:
        records = read_records(args.files)
        print("\n".join(learning_table(records) + [""] + speed_table(records)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
