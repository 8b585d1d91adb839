"""``uav-marl experiment NAME``: run, dry-run or re-plot an experiment, or ``report`` the claims."""

from __future__ import annotations

import argparse
import importlib.util
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from trainers.checkpoint import WriteError
from trainers.experiments.claims import claims_markdown, evaluate_claims, figure_tables
from trainers.experiments.jobs import make_jobs
from trainers.experiments.ray_pool import RayClusterError, require_ray
from trainers.experiments.runner import run_experiment, write_outputs
from trainers.experiments.spec import EXPERIMENTS, RL_METHODS, Experiment, load_experiment
from trainers.experiments.store import HistoryFileError, RunsFileError, read_runs
from trainers.rundir import DirectoryInUse, directory_problem, hold_directory
from uav_marl.cli import CommandError, CommandParser
from uav_marl.config import ConfigError


def build_parser() -> argparse.ArgumentParser:
    parser = CommandParser(prog="uav-marl experiment",
                           description="Regenerate a figure of the paper (Sec. V) from seeded runs.")
    parser.add_argument("name", choices=(*EXPERIMENTS, "all", "report", "generalisation"),
                        help="users (Fig. 4), datasize (Fig. 5b), lambda (Fig. 5a), training (Fig. 6), all; "
                        "or report: the paper's claims checked against the runs under --out (OUT/claims.md); "
                        "or generalisation: learned policies on held-out placements and N (not in 'all')")
    parser.add_argument("--seeds", type=int, help="seeds per point (default: the spec's, 5 in the packaged specs)")
    parser.add_argument("--episodes", type=int, help="training episodes per learner (overrides the spec)")
    parser.add_argument("--eval-episodes", type=int, help="evaluation episodes per job (spec default: 100)")
    parser.add_argument("--jobs", type=int, help="jobs run in parallel local processes (default 1)")
    parser.add_argument("--quick", action="store_true", help="the spec's quick profile: tiny budgets, seconds")
    parser.add_argument("--out", default="results", help="results root; files go to OUT/NAME/ (default results)")
    parser.add_argument("--config", help="an experiment YAML to use instead of the packaged experiments/NAME.yaml")
    parser.add_argument("--max-runs", type=int, default=None, metavar="K",
                        help="generalisation: train at most K missing runs this call (one at a time on a shared "
                        "machine), then write the outputs; a later call goes on")
    parser.add_argument("--plot-only", action="store_true", help="rebuild summary.csv and figure.png only")
    parser.add_argument("--dry-run", action="store_true", help="list the jobs and how many are pending")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--address", default=None,
                        help="run the jobs as tasks of one CPU on this Ray cluster ('auto', 'HOST:6379'; needs the "
                        "rllib extra); default: RAY_ADDRESS if set, else local processes (--jobs)")
    parser.add_argument("--no-ship-package", action="store_true",
                        help="with --address: do not ship uav_marl/trainers through runtime_env (workers have them)")
    return parser


def _terminate_as_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: Sequence[str] | None = None) -> int:
    """``uav-marl experiment ...``; SIGTERM (``kill PID``) stops the sweep like Ctrl-C, workers included."""
    if threading.current_thread() is not threading.main_thread():
        return _main(argv)
    previous = signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("interrupted: finished jobs are in runs.csv; run the same command again to resume", file=sys.stderr)
        return 130
    except (RunsFileError, HistoryFileError, DirectoryInUse, CommandError, RayClusterError) as err:
        print(f"uav-marl experiment: {err}", file=sys.stderr)
        return 2
    except WriteError as err:
        print(f"uav-marl experiment: {err}; run the same command again to resume", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    for option in ("seeds", "episodes", "eval_episodes", "jobs"):
        value = getattr(args, option)
        if value is not None and value < 1:
            parser.error(f"--{option.replace('_', '-')}: {value} is out of range; allowed [1, inf)")
    if args.config and args.name == "all":
        parser.error("--config names one experiment; it cannot be used with 'all'")
    address = _ray_address(parser, args)
    problem = None if args.dry_run else directory_problem(Path(args.out))
    if problem:
        raise CommandError(f"--out: {args.out} {problem}")
    if args.name == "generalisation":
        return _generalisation(args)
    if args.name == "report":
        return _report(args)
    names = EXPERIMENTS if args.name == "all" else (args.name,)
    status = 0
    for name in names:
        try:
            experiment = load_experiment(args.config or name, quick=args.quick, seeds=args.seeds,
                                         train_episodes=args.episodes, eval_episodes=args.eval_episodes)
        except ConfigError as err:
            print(f"config error: {err}", file=sys.stderr)
            return 2
        out_dir = Path(args.out) / experiment.spec.name
        if args.dry_run:
            done = {r["config_hash"] for r in read_runs(out_dir / "runs.csv")}
            jobs = make_jobs(experiment)
            for job in jobs:
                print(f"{'done   ' if job.config_hash in done else 'pending'} {job.label} {job.config_hash}")
            print(f"{name}: {len(jobs)} jobs, {sum(j.config_hash not in done for j in jobs)} pending")
            continue
        if args.plot_only:
            with hold_directory(out_dir, "results folder"):  # a sweep there would rewrite both files meanwhile
                write_outputs(experiment, out_dir)
            print(f"{name}: wrote {out_dir / 'summary.csv'} and {out_dir / 'figure.png'}")
            continue
        missing = missing_extra(experiment)
        if missing:
            print(missing, file=sys.stderr)
            return 2
        if address is not None:
            require_ray(address)
        status = max(status, _sweep(args, name, experiment, out_dir, address))
    return status


def _sweep(args: argparse.Namespace, name: str, experiment: Experiment, out_dir: Path, address: str | None) -> int:
    """Run the experiment's pending jobs (on the Ray cluster at ``address`` if not None) and say what
    was done; 1 if a job failed."""
    report = run_experiment(experiment, args.out, jobs=args.jobs or 1, progress=not args.no_progress,
                            address=address, ship_package=not args.no_ship_package)
    wrote = (f"wrote {out_dir / 'summary.csv'} and {out_dir / 'figure.png'}" if report["summary_written"]
             else "every learner job failed: no summary.csv or figure.png written")
    print(f"{name}: {report['ran']} jobs ran, {report['skipped']} already done, "
          f"{report['reused']} copied from sibling experiments, "
          f"{len(report['failures'])} failed, {report['elapsed_s']:.1f} s; {wrote}")
    return 1 if report["failures"] else 0


def _report(args: argparse.Namespace) -> int:
    """``uav-marl experiment report``: claims.md from the results in --out, also printed."""
    overrides = {"quick": args.quick, "seeds": args.seeds, "train_episodes": args.episodes,
                 "eval_episodes": args.eval_episodes}
    try:
        text = (claims_markdown(evaluate_claims(args.out, **overrides)) + "\n## Measured points\n\n"
                + figure_tables(args.out, **overrides))
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "claims.md").write_text(text)
    print(text, end="")
    return 0


def missing_extra(experiment: Experiment) -> str | None:
    """The one line that refuses a sweep with learner jobs where torch is not installed, or None."""
    learners = [method for method in experiment.spec.methods if method in RL_METHODS]
    if not learners or importlib.util.find_spec("torch") is not None:
        return None
    return (f"uav-marl experiment {experiment.spec.name}: its learners ({', '.join(learners)}) need the training "
            f"extra (torch): pip install 'uav-marl[train]'")


def _ray_address(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str | None:
    """The Ray cluster to run the jobs on (--address, else RAY_ADDRESS), or None for local processes."""
    address = args.address or os.environ.get("RAY_ADDRESS") or None
    if address is None:
        if args.no_ship_package:
            parser.error("--no-ship-package: only with --address (or RAY_ADDRESS)")
        return None
    if args.jobs is not None:
        parser.error(f"--jobs runs local processes; with a Ray cluster ({address}) its CPUs set how many jobs "
                     "run at once: give one of the two")
    if args.name in ("generalisation", "report") and args.address:
        parser.error(f"--address: only for the figure sweeps ({', '.join(EXPERIMENTS)}, all), not {args.name}")
    return address


def _generalisation(args: argparse.Namespace) -> int:
    """``uav-marl experiment generalisation``: trains what is missing, evaluates, writes its files."""
    from trainers.experiments.generalisation import load_generalisation, run_generalisation

    try:
        experiment = load_generalisation(args.config, quick=args.quick, seeds=args.seeds,
                                         train_episodes=args.episodes, eval_episodes=args.eval_episodes)
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) / "generalisation"
    with hold_directory(out, "results folder"):
        report = run_generalisation(experiment, args.out, log=print if not args.no_progress else lambda *_: None,
                                    max_runs=args.max_runs)
    print(f"generalisation: {report['trained']} runs trained, {report['ran']} rows evaluated in "
          f"{report['elapsed_s']:.1f} s; {report['pending']} runs pending; wrote "
          f"{out / 'runs.csv'}, {out / 'summary.csv'}, {out / 'figure.png'} and {out / 'claims.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
