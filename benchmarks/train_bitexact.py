"""Fingerprints of short seeded training runs, to check that a change to the trainer is bit-exact.

Runs ``uav-marl train`` on a few short seeded scenarios (every layout, the sweeps' rollout shape,
a run resumed from its checkpoint, the learner options off by default) and prints, per scenario,
SHA-256 digests of metrics.csv (without its wall-clock columns), of episodes.csv and of every
tensor of the final checkpoint (without the loop's wall time). Store the fingerprints of the code
before a change and compare those of the code after it::

    python benchmarks/train_bitexact.py --json before.json          # on the old code
    python benchmarks/train_bitexact.py --compare before.json        # on the new code: exit 1 if any differ
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch

from trainers.cli import main as uav_marl

WALL_CLOCK_COLUMNS = ("wall_time_s", "steps_per_s")
STEPS = "20000"
# (name, one or more `uav-marl train` argument lists run in the same --out, in order).
SCENARIOS: list[tuple[str, list[list[str]]]] = [
    ("hybrid", [["--agents", "2", "--steps", STEPS]]),
    ("triple", [["--agents", "3", "--steps", STEPS]]),
    ("ep", [["--agents", "2", "--power", "equal", "--steps", STEPS]]),
    ("hybrid_32x64", [["--agents", "2", "--steps", STEPS, "--set", "train.num_envs=32",
                       "--set", "train.rollout_steps=64"]]),
    ("hybrid_resumed", [["--agents", "2", "--steps", "10000"], ["--resume", "--steps", STEPS]]),
    ("triple_options", [["--agents", "3", "--steps", "8192", "--set", "train.normalize_obs=true",
                         "--set", "train.squash_actions=true", "--set", "train.state_dependent_std=true",
                         "--set", "train.clip_vloss=true", "--set", "train.bootstrap_truncation=true",
                         "--set", "train.target_kl=0.01", "--set", "train.ent_coef=0.01",
                         "--set", "train.potential_shaping=1.0", "--set", "max_time_s=20"]]),
    ("hybrid_mlp_head", [["--agents", "2", "--steps", "8192", "--set", "train.channel_head=mlp",
                          "--set", "train.utility_advantage=false", "--set", "train.norm_adv=false",
                          "--set", "train.anneal_lr=false"]]),
]


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def metrics_digest(path: Path) -> str:
    """metrics.csv without the wall-clock columns, which differ between any two runs."""
    rows = list(csv.reader(path.read_text().splitlines()))
    keep = [i for i, name in enumerate(rows[0]) if name not in WALL_CLOCK_COLUMNS]
    out = io.StringIO()
    csv.writer(out).writerows([[row[i] for i in keep] for row in rows])
    return digest(out.getvalue().encode())


def tensor_digests(value: Any, prefix: str = "") -> dict[str, str]:
    """A digest of every tensor and plain value in a (nested) checkpoint entry, by its key path."""
    if isinstance(value, dict):
        out: dict[str, str] = {}
        for key, item in value.items():
            out.update(tensor_digests(item, f"{prefix}/{key}"))
        return out
    if isinstance(value, (list, tuple)):
        out = {}
        for i, item in enumerate(value):
            out.update(tensor_digests(item, f"{prefix}/{i}"))
        return out
    if isinstance(value, torch.Tensor):
        return {prefix: digest(f"{value.dtype}{tuple(value.shape)}".encode() + value.detach().numpy().tobytes())}
    return {prefix: digest(repr(value).encode())}


def fingerprint(run_dir: Path) -> dict[str, Any]:
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    checkpoint.pop("sha256")  # covers the wall time
    checkpoint["loop"].pop("wall_time_s")
    return {"metrics.csv": metrics_digest(run_dir / "metrics.csv"),
            "episodes.csv": digest((run_dir / "episodes.csv").read_bytes()),
            "checkpoint": tensor_digests(checkpoint)}


def run_scenarios(names: list[str]) -> dict[str, Any]:
    results = {}
    for name, calls in SCENARIOS:
        if names and name not in names:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "run"
            for args in calls:
                code = uav_marl(["train", *args, "--out", str(out), "--quiet"])
                if code:
                    raise SystemExit(f"{name}: uav-marl train {' '.join(args)} exited with {code}")
            results[name] = fingerprint(out)
        print(f"{name}: metrics {results[name]['metrics.csv']}, episodes {results[name]['episodes.csv']}, "
              f"{len(results[name]['checkpoint'])} checkpoint entries", flush=True)
    return results


def differences(before: dict[str, Any], after: dict[str, Any]) -> list[str]:
    found = []
    for name, now in after.items():
        old = before.get(name)
        if old is None:
            found.append(f"{name}: not in the stored fingerprints")
            continue
        for key in ("metrics.csv", "episodes.csv"):
            if old[key] != now[key]:
                found.append(f"{name}: {key} differs")
        old_entries, new_entries = old["checkpoint"], now["checkpoint"]
        found += [f"{name}: checkpoint{k} differs" for k in sorted(set(old_entries) | set(new_entries))
                  if old_entries.get(k) != new_entries.get(k)]
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the fingerprints to this file")
    parser.add_argument("--compare", type=Path, help="fingerprints of the code before the change, to compare with")
    parser.add_argument("--only", nargs="*", default=[], choices=[name for name, _ in SCENARIOS],
                        help="run only these scenarios")
    args = parser.parse_args(argv)
    results = run_scenarios(args.only)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    if args.compare:
        found = differences(json.loads(args.compare.read_text()), results)
        print("\n".join(found) if found else f"bit-exact: {len(results)} scenarios identical to {args.compare}")
        return 1 if found else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
