"""The ``uav-marl`` command line: one front end for every command and both training backends.

``baseline`` runs :mod:`uav_marl.cli`; ``train`` (native or ``--backend rllib``) lives here,
``evaluate`` in :mod:`trainers.evaluate_cli`, ``experiment`` in :mod:`trainers.experiments.cli`.
Importing this module needs neither torch nor Ray (``uav-marl baseline`` works on a core-only
install); ``train`` and ``evaluate`` import torch when they run.
"""

from __future__ import annotations

import argparse
import difflib
import importlib.util
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from trainers.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    WriteError,
    configs_from_checkpoint,
    load_checkpoint,
    resume_settings,
)
from trainers.config import (
    RLLIB_BASE_VALUES,
    TrainConfig,
    apply_set_options,
    build_configs,
    config_file_values,
    layout_from_flags,
)
from trainers.memory_bound import check_rollout_memory
from trainers.rllib.checkpoints import is_checkpoint, read_checkpoint_meta
from trainers.rundir import LOCK_NAME, DirectoryInUse, directory_problem, hold_directory
from uav_marl import __version__
from uav_marl.cli import CommandError, CommandParser, baseline_main
from uav_marl.config import ConfigError, EnvConfig, from_mapping, load_yaml
from uav_marl.jit import say_when_compiling
from uav_marl.vector import LAYOUTS

# ---------------------------------------------------------------------------------------------
# train
# ---------------------------------------------------------------------------------------------
BACKENDS = ("native", "rllib")
RLLIB_FLAGS = (("num_env_runners", "--num-env-runners"), ("envs_per_env_runner", "--envs-per-env-runner"),
               ("address", "--address"), ("no_ship_package", "--no-ship-package"), ("tune", "--tune"))
# What a resumed run takes from its checkpoint, so these flags cannot change it.
CONFIG_FLAGS = (("agents", "--agents"), ("power", "--power"), ("layout", "--layout"), ("config", "--config"),
                ("env_config", "--env-config"), ("seed", "--seed"), ("num_envs", "--num-envs"),
                ("num_users_mix", "--num-users-mix"))


def train_parser() -> argparse.ArgumentParser:
    """The flags of ``uav-marl train``, for both backends (the RLlib-only ones in their own group)."""
    p = CommandParser(
        prog="uav-marl train",
        description="Train one PPO learner per agent in a shared rollout loop (Sec. IV of the paper), natively "
                    "or with Ray RLlib (--backend rllib). Hyperparameters: TrainConfig "
                    "(configs/train/*.yaml); the system: EnvConfig.")
    p.add_argument("--backend", choices=BACKENDS, default="native",
                   help="'native': the rollout loop of trainers/loop.py; 'rllib': RLlib's PPO (the rllib extra)")
    p.add_argument("--agents", type=int, choices=(2, 3), default=None,
                   help="2: Hybrid Action (channel + continuous agent, default); 3: Triple PPO (adds power_agent)")
    p.add_argument("--power", choices=("learned", "equal"), default=None,
                   help="'equal': the Equal Power benchmark (every user at P_max; layout 'ep')")
    p.add_argument("--layout", choices=tuple(LAYOUTS), default=None,
                   help="the layout directly (instead of --agents/--power)")
    p.add_argument("--config", help="train YAML: TrainConfig keys and an optional 'env' mapping or file (a file of "
                                    "EnvConfig fields only is read as the env part)")
    p.add_argument("--env-config", help="YAML file of EnvConfig fields (e.g. configs/easy.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one EnvConfig field, or a TrainConfig field as train.KEY=VALUE (repeatable)")
    p.add_argument("--seed", type=int, default=None,
                   help="one seed for torch, numpy and the env (RLlib: its modules and env runners) (default 0)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--episodes", type=int, default=None, help="budget in finished episodes")
    budget.add_argument("--steps", type=int, default=None, help="budget in env steps (slots summed over copies)")
    p.add_argument("--num-envs", type=int, default=None,
                   help="B, copies stepped together (RLlib: split over the env runners)")
    p.add_argument("--num-users-mix", type=users_mix, default=None, metavar="N,N,... or LOW-HIGH",
                   help="train one policy on several N, one rollout per N in turn (e.g. 4-8); needs "
                        "--set train.network=deepsets, a per-user network that acts at any N")
    p.add_argument("--out", help="run directory (default runs/<layout>_s<seed>_<time>; RLlib: "
                                 "runs/rllib-<layout>-s<seed>)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint (its own config is used)")
    p.add_argument("--force", action="store_true",
                   help="start a new run in an --out that is not empty (its checkpoint and evaluation are removed "
                        "first, its logs replaced)")
    p.add_argument("--quiet", action="store_true", help="no progress bar (RLlib: no per-iteration lines)")
    rllib = p.add_argument_group("RLlib backend (only with --backend rllib)")
    rllib.add_argument("--num-env-runners", type=int, default=None,
                       help="remote sampling actors (default 0: sample in the driver process)")
    rllib.add_argument("--envs-per-env-runner", type=int, default=None,
                       help="env copies stepped by each env runner (default: num_envs split over the runners)")
    rllib.add_argument("--address", default=None,
                       help="join a running Ray cluster ('auto', 'HOST:6379'); default: RAY_ADDRESS if set, else "
                            "a private local Ray on 127.0.0.1")
    rllib.add_argument("--no-ship-package", action="store_true",
                       help="with --address: do not ship uav_marl/trainers through runtime_env (workers have them)")
    rllib.add_argument("--tune", action="store_true", help="run through ray.tune.Tuner instead of a plain loop")
    return p


def users_mix(text: str) -> list[int]:
    """``--num-users-mix``: ``4-8`` (every N from 4 to 8) or ``4,6,8``."""
    try:
        if "-" in text:
            low, high = (int(part) for part in text.split("-"))
            return list(range(low, high + 1))
        return [int(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected N,N,... or LOW-HIGH, e.g. 4-8") from None


def _given(args: argparse.Namespace, flags: tuple[tuple[str, str], ...]) -> list[str]:
    return [flag for name, flag in flags if getattr(args, name) not in (None, False)]


def configs_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> tuple[TrainConfig, EnvConfig]:
    """Defaults < --config file < --env-config file < --set < explicit flags (both backends)."""
    train_values, env_values = config_file_values(args.config) if args.config else ({}, {})
    if args.backend == "rllib":
        train_values = {**RLLIB_BASE_VALUES, **train_values}
    if args.env_config:
        env_values.update(load_yaml(args.env_config))
    apply_set_options(args.set, train_values, env_values)
    try:
        layout = layout_from_flags(args.agents, args.power, args.layout)
    except ConfigError as err:
        parser.error(str(err))
    if layout is not None:
        train_values["layout"] = layout
    if args.seed is not None:
        train_values["seed"] = args.seed
    if args.num_envs is not None:
        train_values["num_envs"] = args.num_envs
    if args.num_users_mix is not None:
        train_values["num_users_mix"] = args.num_users_mix
    train_config, env_config = build_configs(train_values, env_values)
    return _with_budget(args, train_config), env_config


def _with_budget(args: argparse.Namespace, train_config: TrainConfig) -> TrainConfig:
    if args.episodes is not None:
        return train_config.replace(episodes=args.episodes, steps=None)
    if args.steps is not None:
        return train_config.replace(steps=args.steps, episodes=None)
    return train_config


def _holds_run(out: Path, backend: str) -> bool:
    """Whether ``out`` already holds a checkpoint of this backend."""
    return is_checkpoint(out) if backend == "rllib" else (out / CHECKPOINT_NAME).exists()


def resume_dir(args: argparse.Namespace, parser: argparse.ArgumentParser) -> Path:
    """The run directory of ``--resume`` (--out): it needs --out, and only --episodes / --steps (and,
    natively, checkpoint.RESUME_SET_FIELDS) may change (:func:`check_resumable` checks, with it held, that it
    holds a checkpoint)."""
    if not args.out:
        parser.error("--resume needs --out RUN_DIR (the run to continue)")
    explicit = _given(args, CONFIG_FLAGS) + (["--set"] if args.set and args.backend == "rllib" else [])
    if explicit:
        parser.error(f"--resume continues the run with its own configuration; drop {', '.join(explicit)} "
                     f"(only --episodes/--steps may extend the budget)")
    resume_settings(args.set)  # refused before the directory is held
    return Path(args.out)


def check_resumable(args: argparse.Namespace, parser: argparse.ArgumentParser, out: Path) -> None:
    """``--resume`` needs a checkpoint of its backend in ``out``: a mistyped RUN_DIR must not quietly
    start a fresh full-budget run."""
    if not _holds_run(out, args.backend):
        what = "RLlib checkpoint" if args.backend == "rllib" else CHECKPOINT_NAME
        parser.error(f"--resume: no {what} in {out}; check the path, or drop --resume to start anew")


def resumed_run(args: argparse.Namespace, out: Path) -> tuple[TrainConfig, EnvConfig, dict[str, Any] | None]:
    """The configuration of the run to resume in ``out``, with the budget flags applied, and (native)
    its checkpoint, read once here (with ``out`` held: no other run can replace it meanwhile)."""
    checkpoint = None
    if args.backend == "rllib":
        meta = read_checkpoint_meta(out)
        train_config, env_config = from_mapping(TrainConfig, meta["train_config"]), from_mapping(EnvConfig,
                                                                                                 meta["env_config"])
    else:
        checkpoint = load_checkpoint(out)
        train_config, env_config = configs_from_checkpoint(checkpoint)
        print(f"resuming {out} from update {int(checkpoint['loop']['update'])} "
              f"({int(checkpoint['loop']['episodes'])} episodes)", file=sys.stderr)
        train_config = train_config.replace(**resume_settings(args.set))
    return _with_budget(args, train_config), env_config, checkpoint


def check_new_run_dir(args: argparse.Namespace, parser: argparse.ArgumentParser, out: Path) -> None:
    """Without --force, a new run needs an empty or new ``out``."""
    if args.force:
        return
    if _holds_run(out, args.backend):
        parser.error(f"{out} already holds a run; pass --resume to continue it, --force to start anew there, "
                     f"or choose another --out")
    if _entries(out):
        parser.error(f"--out: {out} is not empty ({', '.join(_entries(out)[:5])}); choose an empty or new "
                     f"directory, or pass --force to train there anyway")


def train_main(argv: Sequence[str]) -> int:
    parser = train_parser()
    args = parser.parse_args(list(argv))
    for name in ("episodes", "steps", "num_envs", "envs_per_env_runner"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')}: {value} is out of range; allowed [1, inf)")
    if args.num_env_runners is not None and args.num_env_runners < 0:
        parser.error(f"--num-env-runners: {args.num_env_runners} is out of range; allowed [0, inf)")
    if args.backend == "native" and _given(args, RLLIB_FLAGS):
        parser.error(f"{', '.join(_given(args, RLLIB_FLAGS))}: only with --backend rllib")
    if args.resume and args.force:
        parser.error("--force starts anew and --resume continues: give one")
    if args.resume:
        out = resume_dir(args, parser)
    else:
        train_config, env_config = configs_from_args(args, parser)
        if args.backend == "native":
            check_rollout_memory(train_config, env_config)  # before the run directory is made
        out = Path(args.out) if args.out else default_run_dir(args.backend, train_config)
    problem = directory_problem(out)
    if problem:
        raise CommandError(f"--out: {out} {problem}")
    # What the directory holds is checked once, with it held (DirectoryInUse first if another run holds
    # it): a run that starts there meanwhile is seen, none can replace the checkpoint while it is read,
    # and a refused directory is left as it was (no lock file, its *.tmp files kept).
    rule = check_resumable if args.resume else check_new_run_dir
    with hold_directory(out, check=lambda held: rule(args, parser, held)):
        announce_start(out, args.backend, args.quiet)
        checkpoint = None
        if args.resume:
            train_config, env_config, checkpoint = resumed_run(args, out)
        if args.backend == "rllib":
            from trainers.rllib.launch import launch

            return launch(args, train_config, env_config, out)
        return train_native(train_config, env_config, out, checkpoint=checkpoint, progress=not args.quiet)


def _entries(directory: Path) -> list[str]:
    """The names in ``directory`` (none if it does not exist), its lock file aside."""
    return sorted(p.name for p in directory.iterdir() if p.name != LOCK_NAME) if directory.is_dir() else []


def default_run_dir(backend: str, train_config: TrainConfig) -> Path:
    if backend == "rllib":
        return Path("runs") / f"rllib-{train_config.layout}-s{train_config.seed}"
    return Path("runs") / f"{train_config.layout}_s{train_config.seed}_{time.strftime('%Y%m%d-%H%M%S')}"


def train_native(train_config: TrainConfig, env_config: EnvConfig, out: Path, *,
                 checkpoint: dict[str, Any] | None, progress: bool) -> int:
    """Train with the native loop in ``out``, which the caller holds (resuming from ``checkpoint``, read
    from ``out``, if given), and print what it did."""
    start = time.perf_counter()
    try:
        from trainers import loop

        result = loop.train_held(train_config, env_config, out, checkpoint, progress=progress)
    except KeyboardInterrupt:
        print(interrupted_message(out), file=sys.stderr)
        return 130
    wall = time.perf_counter() - start
    times = result.history["mission_time_s"][-100:]
    success = result.history["success"][-100:]
    recent = (f"last {times.size} episodes: mission time {times.mean():.2f} s, success {success.mean():.0%}"
              if times.size else "no episode finished")
    steps = result.global_step - result.start_step  # this call's steps over this call's time, also after --resume
    resumed = f" (from step {result.start_step} to {result.global_step})" if result.start_step else ""
    print(f"trained {train_config.layout}: {len(result.history['mission_time_s'])} episodes, "
          f"{steps} env steps{resumed} in {wall:.1f} s ({steps / max(wall, 1e-9):.0f} steps/s); "
          f"{recent}\nrun directory: {out}  (uav-marl evaluate {out})")
    return 0


def announce_start(out: Path, backend: str, quiet: bool) -> None:
    """Where the run goes and how to watch it, before the seconds of silence that loading takes."""
    native_tb = backend == "native" and importlib.util.find_spec("tensorboard") is not None
    watch = f"  (watch it: tensorboard --logdir {out / 'tb'})" if native_tb else ""
    print(f"run directory: {out}{watch}", file=sys.stderr)
    if backend == "native" and not quiet:
        print("loading torch, the learners and the simulator ...", file=sys.stderr)


def interrupted_message(out: Path) -> str:
    """The one line for Ctrl-C during native training: what the run directory keeps and how to go on."""
    resume = f"uav-marl train --resume --out {shlex.quote(str(out))}"
    if not (out / CHECKPOINT_NAME).exists():
        return (f"interrupted before the first checkpoint: nothing to resume in {out}; the same command with "
                f"--force starts anew there")
    try:
        loop_counters = load_checkpoint(out)["loop"]
    except CheckpointError as err:
        return f"interrupted; the checkpoint in {out} cannot be resumed: {err}"
    return (f"interrupted: kept {out / CHECKPOINT_NAME} (update {int(loop_counters['update'])}, "
            f"{int(loop_counters['episodes'])} episodes); continue with: {resume}")


# ---------------------------------------------------------------------------------------------
# dispatch
# ---------------------------------------------------------------------------------------------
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


def _experiment_main(argv: Sequence[str]) -> int:
    from trainers.experiments.cli import main as experiment_main

    return int(experiment_main(argv) or 0)


def _evaluate_main(argv: Sequence[str]) -> int:
    from trainers.evaluate_cli import evaluate_main

    return evaluate_main(argv)


def _with_torch(command: str, handler: Callable[[Sequence[str]], int], argv: Sequence[str]) -> int:
    """``handler(argv)``, with a one-line answer where torch is missing or a checkpoint is bad."""
    if importlib.util.find_spec("torch") is None:
        print(f"uav-marl {command} needs the training extra (torch): pip install 'uav-marl[train]'", file=sys.stderr)
        return 2
    try:
        return handler(argv)
    except CheckpointError as err:
        print(f"checkpoint error: {err}", file=sys.stderr)
        return 2


def main(argv: Sequence[str] | None = None) -> int:
    """The ``uav-marl`` console script (``argv`` None: from ``sys.argv``). As such, it says when it
    compiles the simulator's kernels (:func:`uav_marl.jit.say_when_compiling`); a call with ``argv``
    from Python leaves numba's events, and the caller's stderr, alone."""
    console = argv is None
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
    command, rest = argv[0], argv[1:]
    if console:
        say_when_compiling()
    try:
        if command == "baseline":
            return baseline_main(rest)
        if command == "experiment":
            return _experiment_main(rest)
        return _with_torch(command, train_main if command == "train" else _evaluate_main, rest)
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before a run starts (train_native reports one interrupted while it runs)
        print(f"uav-marl {command}: interrupted", file=sys.stderr)
        return 130
    except (DirectoryInUse, CommandError) as err:
        print(f"uav-marl {command}: {err}", file=sys.stderr)
        return 2
    except WriteError as err:
        print(f"uav-marl {command}: {err}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        if not console:
            raise
        return stop_writing_to_closed_stdout()


def stop_writing_to_closed_stdout() -> int:
    """``uav-marl ... | head``: the reader closed stdout. Point stdout at devnull so that the flush at
    exit cannot raise again (the recipe of Python's ``signal`` docs) and exit 1, as Python does on EPIPE."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 1


if __name__ == "__main__":
    sys.exit(main())
