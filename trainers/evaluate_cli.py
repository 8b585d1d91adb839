"""``uav-marl evaluate``: a trained run (native or RLlib) against greedy and the planner on the same
episodes, on the run's EnvConfig or another (``--config``/``--set``); prints a summary and writes JSON."""

from __future__ import annotations

import argparse
import io
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trainers.checkpoint import CHECKPOINT_NAME, EVALUATION_NAME, CheckpointError, find_checkpoint, write_atomically
from trainers.config import apply_set_options, config_file_values
from trainers.policy_scope import check_scope, policy_scope
from trainers.rllib.checkpoints import is_checkpoint, policy_from_checkpoint
from trainers.rundir import folder_problem
from uav_marl.cli import CommandError, CommandParser
from uav_marl.config import ConfigError, EnvConfig, as_dict, from_mapping
from uav_marl.evaluation import evaluate, format_references, format_summary


def evaluate_parser() -> argparse.ArgumentParser:
    p = CommandParser(prog="uav-marl evaluate",
                      description="Evaluate a trained run (or checkpoint), the greedy baseline and the "
                                  "planner on the same episodes; prints a summary and writes JSON.")
    p.add_argument("path", metavar="RUN_DIR_OR_CHECKPOINT")
    p.add_argument("--episodes", type=int, default=100,
                   help="evaluation episodes, the same seeded ones for the policy and the baselines (default 100)")
    p.add_argument("--seed", type=int, default=0, help="episode i is seeded with seed + i (every policy)")
    p.add_argument("--config", metavar="FILE",
                   help="evaluate on another EnvConfig: a YAML file of EnvConfig fields (or a train YAML's env "
                        "part) whose keys replace the run's own values")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="change one EnvConfig field of the evaluation (after --config; repeatable), e.g. "
                        "--set placement_seed=3 or --set num_users=8")
    p.add_argument("--deterministic", action="store_true",
                   help="act with the mode of each policy (default: sample from it)")
    p.add_argument("--render", metavar="OUT.png", help="draw the first episode's trajectory into a PNG file")
    p.add_argument("--output", metavar="FILE.json",
                   help="where to write the JSON (default: evaluation.json in the run directory)")
    p.add_argument("--overwrite", action="store_true", help="replace the JSON file if it exists")
    p.add_argument("--json", action="store_true", help="print the JSON instead of the summary lines")
    return p


def load_policy(path: str, deterministic: bool, seed: int) -> tuple[Any, EnvConfig, str, str, dict[str, Any]]:
    """(policy, env config, layout, kind, scope) for a native run/checkpoint or, failing that, an RLlib
    one; the scope is what the policy can act on (:mod:`trainers.policy_scope`)."""
    from trainers.loop import load_learners, make_policy, scope_of

    target = Path(path)
    native_error: CheckpointError | None = None
    if find_checkpoint(target) is not None:
        try:
            learners, train_config, env_config = load_learners(target)
            return (make_policy(learners, deterministic, seed), env_config, train_config.layout, "native",
                    scope_of(train_config, env_config))
        except CheckpointError as err:
            if target.is_dir() or target.suffix == ".pt":
                raise
            native_error = err
    if not target.exists():
        raise CheckpointError(f"{path}: no such file or directory")
    if is_checkpoint(path):
        policy, env_config, layout = policy_from_checkpoint(path, deterministic=deterministic, seed=seed)
        return policy, env_config, layout, "rllib", policy_scope(env_config, layout)
    if native_error is not None:
        raise native_error
    raise CheckpointError(f"{path} is not a run directory ({CHECKPOINT_NAME} missing) nor a checkpoint")


def evaluation_env_config(run_config: EnvConfig, config_file: str | None, assignments: list[str]) -> EnvConfig:
    """The run's EnvConfig, with the keys of ``config_file`` (EnvConfig fields, or a train YAML's env
    part) and then the ``--set`` assignments (``KEY`` or ``env.KEY``) in its place."""
    values = as_dict(run_config)
    if config_file:
        file_train, file_env = config_file_values(config_file)
        if file_train and not file_env:
            raise ConfigError(f"--config: {config_file} holds no EnvConfig fields (evaluate changes the system, not "
                              f"the training: give EnvConfig keys or a train YAML with an 'env' entry)")
        values.update(file_env)
    train_values: dict[str, Any] = {}
    apply_set_options(assignments, train_values, values)
    if train_values:
        raise ConfigError(f"--set: {', '.join('train.' + k for k in train_values)}: evaluate changes EnvConfig "
                          f"fields only (the policy's training is fixed)")
    return from_mapping(EnvConfig, values)


def render_episode(policy: Any, env_config: EnvConfig, layout: str, seed: int, path: str) -> None:
    """Run episode 0 (seed ``seed``, as in the evaluation) and draw its trajectory into ``path``."""
    import matplotlib.image

    from uav_marl.render import Snapshot, rgb_array
    from uav_marl.vector import UAVSemComVector

    sim = UAVSemComVector(1, layout, env_config, autoreset=False)
    obs, _ = sim.reset(seed=seed)
    trail = [sim.uav_xy_m[0].copy()]
    info: dict[str, Any] = {}
    while True:
        obs, _, terminated, truncated, info = sim.step(policy(obs, sim))
        trail.append(sim.uav_xy_m[0].copy())
        if terminated[0] or truncated[0]:
            break
    single = {k: np.asarray(v)[0] for k, v in info.items() if k in ("channel", "power_w", "eta", "rate_bps")}
    image = io.BytesIO()
    matplotlib.image.imsave(image, rgb_array(Snapshot.from_core(sim, 0, trail, single)),
                            format=Path(path).suffix.lstrip(".").lower())
    write_atomically(Path(path), image.getvalue())


def unwritable_file_reason(path: Path) -> str | None:
    """Why ``path`` cannot be written as a new or replaced file (its missing folders made), or None."""
    if path.is_dir():
        return "is a directory"
    problem = folder_problem(path.parent)
    if problem is None and path.exists() and not os.access(path, os.W_OK):
        return "is not writable"
    return problem


def image_format_problem(path: str) -> str | None:
    """Why matplotlib cannot write an image named ``path`` (by its suffix), or None."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    formats = FigureCanvasAgg.get_supported_filetypes()
    if Path(path).suffix.lstrip(".").lower() not in formats:
        return f"--render: {path} needs one of the suffixes {', '.join('.' + f for f in sorted(formats))}"
    return None


def output_problem(args: argparse.Namespace, output: Path) -> str | None:
    """Why the JSON file ``output`` or the ``--render`` image cannot be written, or None: checked
    before the evaluation, which can take long, rather than when its results are written."""
    for flag, path in (("--output", output), ("--render", Path(args.render) if args.render else None)):
        problem = path is not None and unwritable_file_reason(path)
        if problem:
            return f"{flag}: {path} {problem}"
    if output.exists() and not args.overwrite:
        return f"{output} exists (an earlier evaluation); pass --overwrite to replace it or --output FILE.json"
    if args.render and Path(args.render).resolve() == output.resolve():
        return f"--render: {args.render} is also the --output JSON file"
    return image_format_problem(args.render) if args.render else None


def evaluate_main(argv: Sequence[str]) -> int:
    parser = evaluate_parser()
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes: {args.episodes} is out of range; allowed [1, inf)")
    target = Path(args.path)
    output = Path(args.output) if args.output else (target if target.is_dir() else target.parent) / EVALUATION_NAME
    problem = output_problem(args, output)
    if problem:  # the command line parsed: the message alone, no usage text
        raise CommandError(problem)
    policy, run_env_config, layout, kind, scope = load_policy(args.path, args.deterministic, args.seed)
    env_config = evaluation_env_config(run_env_config, args.config, args.set)
    check_scope(scope, env_config, f"the policy of {args.path}")
    references = evaluate(policy, env_config, layout, args.episodes, args.seed)
    report = {
        "path": str(args.path), "backend": kind, "layout": layout, "episodes": args.episodes, "seed": args.seed,
        "deterministic": bool(args.deterministic), "policy": references["policy"], **references["references"],
        **{key: value for key, value in references.items() if key not in ("policy", "references")},
        "env_config": as_dict(env_config),
        "changed_from_run": {k: v for k, v in as_dict(env_config).items() if as_dict(run_env_config)[k] != v},
    }
    write_atomically(output, (json.dumps(report, indent=2) + "\n").encode())
    if args.render:
        render_episode(policy, env_config, layout, args.seed, args.render)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        mode = "deterministic" if args.deterministic else "stochastic"
        print(format_summary(f"trained ({layout}, {mode})", report["policy"]))
        print("\n".join(format_references("trained", references)))
        print(f"wrote {output}" + (f" and {args.render}" if args.render else ""))
    return 0
