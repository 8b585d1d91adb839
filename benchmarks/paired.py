"""One learner variant against the stored sweep, paired by seed on the same evaluation episodes.

    uav-marl experiment users --config variant.yaml --out /tmp/variant --jobs 2   # e.g. train: {initial_power: max}
    python benchmarks/paired.py results/users /tmp/variant/users --method hybrid

An experiment's job for (method, setting, seed) evaluates on the episodes that the seed fixes
(``trainers.experiments.jobs``), whatever the training options, so a variant run into another
folder (its TrainConfig differs, hence its job hashes) meets the stored rows seed by seed. Printed
per setting: the stored and the variant mean mission time over the common seeds, the paired
difference variant - stored (mean and Student-t 95% CI over seeds), each one's mean per-seed ratio to
the stored planner, and the seeds that fail (success below 1).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from trainers.experiments.store import read_runs, to_float
from uav_marl.stats import mean_ci95


def by_setting_and_seed(folder: Path, method: str) -> dict[tuple[float | None, int], dict[str, float]]:
    """{(x, seed): {'mission_time_s', 'success_rate'}} of ``method`` in ``folder/runs.csv`` (x None
    for an experiment with one setting, as the training curves')."""
    rows = {}
    for row in read_runs(folder / "runs.csv"):
        if row["method"] == method:
            x = to_float(row["x"]) if row["x"] else None
            rows[(x, int(row["seed"]))] = {key: to_float(row[key]) for key in ("mission_time_s", "success_rate")}
    return rows


def compare(stored: Path, variant: Path, method: str) -> list[dict[str, Any]]:
    """One dict per setting that both folders hold for ``method`` (see the module docstring)."""
    base, other = by_setting_and_seed(stored, method), by_setting_and_seed(variant, method)
    planner = by_setting_and_seed(stored, "planner")
    results = []
    for x in sorted({x for x, _ in other}):
        seeds = sorted(seed for (vx, seed) in other if vx == x and (x, seed) in base and (x, seed) in planner)
        if not seeds:
            continue
        old = np.array([base[x, s]["mission_time_s"] for s in seeds])
        new = np.array([other[x, s]["mission_time_s"] for s in seeds])
        plan = np.array([planner[x, s]["mission_time_s"] for s in seeds])
        diff, diff_ci = mean_ci95(new - old)
        results.append({"x": x, "seeds": len(seeds), "stored_s": float(old.mean()), "variant_s": float(new.mean()),
                        "paired_diff_s": diff, "paired_diff_ci95": diff_ci,
                        "stored_ratio": float(np.mean(old / plan)), "variant_ratio": float(np.mean(new / plan)),
                        "stored_failed": sum(base[x, s]["success_rate"] < 1.0 for s in seeds),
                        "variant_failed": sum(other[x, s]["success_rate"] < 1.0 for s in seeds)})
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stored", type=Path, help="the stored experiment folder, e.g. results/users")
    parser.add_argument("variant", type=Path, help="the variant's experiment folder, e.g. /tmp/variant/users")
    parser.add_argument("--method", default="hybrid", help="learner method compared (default: hybrid)")
    args = parser.parse_args(argv)
    results = compare(args.stored, args.variant, args.method)
    if not results:
        print(f"no setting of {args.method!r} is in both {args.stored} and {args.variant} (with the planner)")
        return 1
    print("| x | seeds | stored s | variant s | variant - stored s | / planner (stored, variant) | failed seeds |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        x = "-" if r["x"] is None else f"{r['x']:g}"
        print(f"| {x} | {r['seeds']} | {r['stored_s']:.2f} | {r['variant_s']:.2f} | "
              f"{r['paired_diff_s']:+.2f} ± {r['paired_diff_ci95']:.2f} | {r['stored_ratio']:.3f}, "
              f"{r['variant_ratio']:.3f} | {r['stored_failed']}, {r['variant_failed']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
