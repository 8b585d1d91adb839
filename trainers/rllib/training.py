"""Training with RLlib: a plain ``algo.train()`` loop to the budget, or the same through
``ray.tune.Tuner``; both leave the run folder's checkpoint where ``uav-marl evaluate`` finds it."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from trainers.config import TrainConfig
from trainers.rllib.algorithm import budget_env_steps, build_algo_config
from trainers.rllib.checkpoints import CHECKPOINT_DIR, META_FILE, checkpoint_dir, save_checkpoint
from trainers.rllib.metrics import iteration_metrics
from uav_marl.config import EnvConfig, as_dict
from uav_marl.vector import LAYOUTS


def _budget_reached(metrics: dict, train: TrainConfig) -> bool:
    if train.steps is not None:
        return metrics["env_steps"] >= train.steps
    return metrics["episodes"] >= (train.episodes or 0)


def _format_line(m: dict, rate: float) -> str:
    parts = [f"iter {m['iteration']:4d}", f"steps {m['env_steps']:8d}", f"episodes {m['episodes']:6d}"]
    if "mission_time_s" in m:
        parts.append(f"mission time {m['mission_time_s']:6.2f} s")
    if "success_rate" in m:
        parts.append(f"success {m['success_rate']:4.0%}")
    parts.append(f"{rate:7.0f} env-steps/s")
    return " | ".join(parts)


def train(train_config: TrainConfig, env_config: EnvConfig, out: str | Path, *, num_env_runners: int = 0,
          envs_per_env_runner: int | None = None, restore: str | None = None, verbose: bool = True,
          max_iterations: int | None = None, module: str = "rllib") -> dict[str, Any]:
    """Train with a plain ``algo.train()`` loop until the budget is reached; returns the summary.

    Ray must be initialised (see :func:`init_ray`). ``max_iterations`` caps the loop (tests);
    ``module`` picks the RLModule (:data:`~trainers.rllib.algorithm.MODULES`).
    The driver's torch uses ``train_config.torch_threads`` threads (remote env runners get one
    thread each from Ray); small MLPs are several times slower with more threads on two cores.
    """
    import torch

    torch.set_num_threads(train_config.torch_threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    total = budget_env_steps(train_config, env_config)
    config = build_algo_config(train_config, env_config, num_env_runners=num_env_runners,
                               envs_per_env_runner=envs_per_env_runner, total_env_steps=total, module=module)
    started = time.perf_counter()
    algo = config.build_algo()
    build_s = time.perf_counter() - started
    if restore:
        ckpt = checkpoint_dir(restore)
        algo.restore_from_path(str((ckpt if ckpt is not None else Path(restore)).resolve()))
    metrics_path = out / "metrics.jsonl"
    history: list[dict] = []
    iteration = 0
    train_started = time.perf_counter()
    start_steps = None
    try:
        with metrics_path.open("a") as log:
            while True:
                result = algo.train()
                iteration += 1
                m = iteration_metrics(result)
                if start_steps is None:
                    start_steps = m["env_steps"] - int(result.get("env_runners", {}).get("num_env_steps_sampled", 0))
                elapsed = time.perf_counter() - train_started
                m["wall_s"] = elapsed
                m["env_steps_per_s"] = (m["env_steps"] - start_steps) / max(elapsed, 1e-9)
                history.append(m)
                log.write(json.dumps(m) + "\n")
                log.flush()
                if verbose:
                    print(_format_line(m, m["env_steps_per_s"]), flush=True)
                if iteration % train_config.checkpoint_every == 0:
                    save_checkpoint(algo, out / CHECKPOINT_DIR, train_config, env_config)
                if _budget_reached(m, train_config) or (max_iterations is not None and iteration >= max_iterations):
                    break
        ckpt = save_checkpoint(algo, out / CHECKPOINT_DIR, train_config, env_config)
    finally:
        algo.stop()
    summary = {"backend": "rllib", "layout": train_config.layout, "checkpoint": str(ckpt),
               "iterations": iteration, "build_s": build_s, "train_wall_s": time.perf_counter() - train_started,
               "final": history[-1] if history else {},
               "num_env_runners": num_env_runners, "envs_per_env_runner": config.num_envs_per_env_runner,
               "module": module}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def tune_train(train_config: TrainConfig, env_config: EnvConfig, out: str | Path, *, num_env_runners: int = 0,
               envs_per_env_runner: int | None = None, max_iterations: int | None = None) -> dict[str, Any]:
    """The same training through ``ray.tune.Tuner``. The Tuner gets the config's algorithm class,
    never its registered name (a name makes Tune import every RLlib algorithm)."""
    from ray import tune

    out = Path(out).resolve()
    total = budget_env_steps(train_config, env_config)
    config = build_algo_config(train_config, env_config, num_env_runners=num_env_runners,
                               envs_per_env_runner=envs_per_env_runner, total_env_steps=total)
    stop: dict[str, Any] = ({"env_runners/num_env_steps_sampled_lifetime": train_config.steps}
                            if train_config.steps is not None
                            else {"env_runners/num_episodes_lifetime": train_config.episodes})
    if max_iterations is not None:
        stop["training_iteration"] = max_iterations
    tuner = tune.Tuner(
        config.algo_class,
        param_space=config,
        run_config=tune.RunConfig(
            name="tune", storage_path=str(out), stop=stop, verbose=0,
            checkpoint_config=tune.CheckpointConfig(checkpoint_at_end=True, num_to_keep=1),
        ),
    )
    started = time.perf_counter()
    result = tuner.fit().get_best_result()
    wall = time.perf_counter() - started
    if result.error:
        raise RuntimeError(f"tune trial failed: {result.error}")
    # The trial's checkpoint becomes the run folder's, so `uav-marl evaluate OUT` finds it.
    ckpt = out / CHECKPOINT_DIR
    if ckpt.exists():
        shutil.rmtree(ckpt)
    shutil.copytree(result.checkpoint.path, ckpt)
    meta = {"backend": "rllib", "layout": train_config.layout, "agents": list(LAYOUTS[train_config.layout]),
            "env_config": as_dict(env_config), "train_config": as_dict(train_config),
            "tune_checkpoint": str(result.checkpoint.path)}
    (ckpt / META_FILE).write_text(json.dumps(meta, indent=2))
    summary = {"backend": "rllib", "layout": train_config.layout, "checkpoint": str(ckpt), "tune": True,
               "train_wall_s": wall, "final": iteration_metrics(result.metrics)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
