"""One job, a (method, setting, seed) run: its hash, and how it runs (train and evaluate a learner,
evaluate a baseline, or compute a reference value) into its runs.csv row."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from trainers.experiments.spec import REFERENCE_METHODS, RL_METHODS, Experiment, layout_of, train_config_class
from trainers.experiments.store import HISTORIES, fmt_x, history_rows, write_history
from trainers.rundir import wait_until_released
from uav_marl import physics
from uav_marl.actions import best_model_scale
from uav_marl.baselines import BASELINES
from uav_marl.config import ConfigError, EnvConfig, as_dict, from_mapping
from uav_marl.evaluation import run_episodes
from uav_marl.layout import HYBRID, layout_named
from uav_marl.planning import mission_time_lower_bound_s
from uav_marl.stats import mean_ci95

#: The packages whose sources code_version hashes, each found where it is imported from (a Ray
#: worker gets each in a folder of its own), in the order the digest has always taken them.
SOURCE_DIRS = (Path(__file__).resolve().parents[1], Path(physics.__file__).resolve().parent)
#: Bump when the meaning of a job's result changes, so old rows stop matching.
JOB_SCHEMA = 1
EVAL_SEED_STRIDE = 10**6
#: EnvConfig fields renamed since schema 1, hashed under their schema-1 name: a rename changes no
#: result, so it must not make every stored job look new (new name -> name in the hash).
HASHED_UNDER_SCHEMA_1_NAME = {"placement_seed": "layout_seed"}
#: TrainConfig options added since schema 1, left out of the hash while they hold the value that
#: trains as schema 1 did: a new option must not orphan the stored jobs that do not use it.
ADDED_SINCE_SCHEMA_1 = {"initial_power": "mid", "squash_model_scales": False,
                        "model_scale_log_std_init": None, "curriculum_data_fraction": 1.0,
                        "network": "mlp", "num_users_mix": [], "move_head": "auto"}
#: TrainConfig options that act only while the data curriculum is on, left out of the hash when
#: it is off (``curriculum_data_fraction`` 1): they cannot change the result then.
CURRICULUM_OPTIONS = ("curriculum_budget_fraction",)
#: TrainConfig options that act only on a layout's power entries, left out of the hash of a layout
#: without any (EP): they cannot change its result, so EP's stored jobs hold for every value.
POWER_OPTIONS = ("initial_power",)
#: TrainConfig options that change how a run is executed and nothing it computes, never hashed.
EXECUTION_OPTIONS = ("learner_workers",)


@dataclass(frozen=True, eq=False)
class Job:
    """One (method, setting, seed) run; everything a worker process needs, picklable."""

    experiment: str
    method: str
    x: float | None
    seed: int
    env: dict[str, Any]
    train_episodes: int
    eval_episodes: int
    train: dict[str, Any]

    @property
    def eval_seed(self) -> int:
        return EVAL_SEED_STRIDE * (self.seed + 1)

    @property
    def config_hash(self) -> str:
        """Hash of everything that determines the job's result (not of the experiment's name)."""
        env = {HASHED_UNDER_SCHEMA_1_NAME.get(key, key): value for key, value in self.env.items()}
        payload: dict[str, Any] = {"schema": JOB_SCHEMA, "method": self.method, "env": env}
        if self.method not in REFERENCE_METHODS:
            payload.update(seed=self.seed, eval_episodes=self.eval_episodes, eval_seed=self.eval_seed)
        if self.method in RL_METHODS:
            # holds layout, seed and the episode budget
            payload.update(train=self._hashed_train())
        text = json.dumps(payload, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def _hashed_train(self) -> dict[str, Any]:
        has_powers = layout_named(self.train["layout"]).chooses_power
        has_curriculum = self.train.get("curriculum_data_fraction", 1.0) < 1.0
        return {key: value for key, value in self.train.items()
                if not (key in ADDED_SINCE_SCHEMA_1 and value == ADDED_SINCE_SCHEMA_1[key])
                and (has_powers or key not in POWER_OPTIONS)
                and (has_curriculum or key not in CURRICULUM_OPTIONS)
                and key not in EXECUTION_OPTIONS}

    @property
    def label(self) -> str:
        x = "" if self.x is None else f" x={self.x:g}"
        return f"{self.method}{x} seed={self.seed}"

    @property
    def stem(self) -> str:
        """File-name stem of the job's history and trainer directory."""
        x = "" if self.x is None else f"_x{self.x:g}"
        return f"{self.method}{x}_s{self.seed}_{self.config_hash[:8]}"

    @property
    def history(self) -> str:
        """Where the job's training history lies, relative to its results folder (the runs.csv cell)."""
        return f"{HISTORIES}/{self.stem}.csv.gz"


def make_jobs(experiment: Experiment) -> list[Job]:
    """All jobs of an experiment, the expensive ones (learners, larger settings) first."""
    spec_ = experiment.spec
    jobs = []
    for method in spec_.methods:
        seeds = [0] if method in REFERENCE_METHODS else range(spec_.seeds)
        episodes = experiment.train_episodes(method) if method in RL_METHODS else 0
        for x in experiment.method_settings(method):
            env = as_dict(experiment.env_at(x))
            for seed in seeds:
                train = resolved_train_config(experiment.train_values(method, x), layout_of(method), seed,
                                              episodes) if method in RL_METHODS else {}
                jobs.append(Job(spec_.name, method, x, seed, env, episodes, spec_.eval_episodes, train))

    def cost(job: Job) -> tuple:
        learner = job.method in RL_METHODS
        return (not learner, -(job.train_episodes if learner else 0), -(job.x or 0), job.seed)

    return sorted(jobs, key=cost)


def resolved_train_config(values: dict[str, Any], layout: str, seed: int, episodes: int) -> dict[str, Any]:
    """The full TrainConfig of a learner job as a plain dict (so equal settings hash equally,
    whichever file or override they came from); the raw values if the trainer is not installed."""
    values = {**values, "layout": layout, "seed": seed, "episodes": episodes, "steps": None}
    try:
        cls = train_config_class()
    except ConfigError:
        return values
    return as_dict(from_mapping(cls, values))


def _set_single_thread() -> None:
    """One thread per job: jobs run side by side, one per core."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def run_job(job: Job, out_dir: str | Path) -> dict[str, Any]:
    """Run one job and return its runs.csv row (the caller appends it)."""
    out_dir = Path(out_dir)
    started = time.perf_counter()
    env = from_mapping(EnvConfig, job.env)
    row: dict[str, Any] = {"experiment": job.experiment, "method": job.method,
                           "x": fmt_x(job.x), "seed": job.seed,
                           "config_hash": job.config_hash, "eval_episodes": job.eval_episodes,
                           "train_episodes": job.train_episodes if job.method in RL_METHODS else 0,
                           "history": ""}
    if job.method == "lower_bound":
        row.update(mission_time_s=mission_time_lower_bound_s(env), mission_time_std=0.0, mission_time_ci95=0.0)
        row["eval_episodes"] = 0
    elif job.method == "analytic":
        eta = best_model_scale(env)
        row.update(eta=eta, quality=float(physics.reconstruction_quality(eta, env.quality_weights)),
                   energy_j=float(physics.computation_energy_j(eta, *env.energy_args)))
        row["eval_episodes"] = 0
    else:
        if job.method in RL_METHODS:
            _set_single_thread()
            policy, history = _train(job, env, out_dir / "runs" / job.stem)
            if history:
                write_history(out_dir / job.history, history)
                row["history"] = job.history
            layout = layout_of(job.method)
        else:
            policy, layout = BASELINES[job.method](job.seed), HYBRID.name
        result = run_episodes(policy, env, layout, job.eval_episodes, job.eval_seed)
        times = result["mission_time_s"]
        mean, half = mean_ci95(times)
        row.update(mission_time_s=mean, mission_time_std=float(np.std(times, ddof=1)) if times.size > 1 else 0.0,
                   mission_time_ci95=half, success_rate=float(np.mean(result["success"])),
                   eta=float(np.mean(result["eta"])), quality=float(np.mean(result["quality"])),
                   energy_j=float(np.mean(result["energy_j"])))
    row["wall_s"] = round(time.perf_counter() - started, 3)
    row["code_version"] = code_version()
    row["finished_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return row


def code_version() -> str:
    """Hash of the simulator's and trainers' sources: rows from different code can be told apart.

    Not part of a job's config hash (editing a comment must not invalidate a sweep), only recorded.
    """
    digest = hashlib.sha256()
    # The command lines and the RLlib backend do not change what a job computes (nor does this package).
    for path in (path for folder in SOURCE_DIRS for path in sorted(folder.glob("*.py"))):
        if path.name not in ("cli.py", "rllib.py"):
            digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]


def _train(job: Job, env: EnvConfig, run_dir: Path) -> tuple[Any, list[dict[str, Any]]]:
    """Train one learner; returns its deterministic policy and its per-episode history."""
    from trainers.loop import train

    # Jobs run side by side, one per core (_set_single_thread): no learner worker processes beside them.
    config = from_mapping(train_config_class(), job.train).replace(learner_workers=0)
    # The run directory is named by the job's hash: an interrupted job resumes from its checkpoint. A worker
    # of a sweep killed just before may hold it for a moment longer, while it dies with its sweep.
    wait_until_released(run_dir, timeout_s=10.0)
    result = train(config, env, out_dir=run_dir, resume=True, progress=False)
    history = dict(result.history)
    history["wall_time_s"] = episode_wall_times(history["global_step"], result.updates)
    return result.policy(deterministic=True), history_rows(history)


def episode_wall_times(episode_steps: np.ndarray, updates: list[dict[str, Any]]) -> np.ndarray:
    """Training wall-clock seconds at which each episode was counted: the wall_time_s of the first
    update whose global_step reaches the episode's (episodes finish in a rollout and are counted at
    the update that follows it; resumed runs carry their earlier wall time)."""
    update_steps = np.array([u["global_step"] for u in updates], dtype=np.int64)
    update_wall = np.array([u["wall_time_s"] for u in updates], dtype=float)
    index = np.searchsorted(update_steps, np.asarray(episode_steps, dtype=np.int64), side="left")
    return update_wall[np.minimum(index, update_wall.size - 1)] if update_wall.size else np.zeros(len(index))
