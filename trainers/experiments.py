"""Regenerate the figures of the paper's Sec. V: ``uav-marl experiment NAME``.

An experiment is a grid of jobs, one per (method, setting, seed). Its schema is
:class:`ExperimentSpec` (here, validated like every config of the project); its values live in
``uav_marl/configs/experiments/NAME.yaml`` (shipped with the package), which may also hold ``env``
(EnvConfig overrides), ``train`` (TrainConfig overrides for the learners) and a ``quick`` profile
(the same keys, tiny budgets).

Methods:

* ``hybrid``, ``ep``, ``triple``: PPO learners (``trainers.loop.train``), then a deterministic
  evaluation of the trained policy on ``eval_episodes`` fresh episodes;
* ``greedy``, ``hover``, ``random``: the non-learning baselines of :mod:`uav_marl.baselines`;
* ``lower_bound``: the lower bound on expected mission time of :mod:`uav_marl.planning` (one value per setting);
* ``analytic``: the per-bit optimum eta*(lambda) and its Q and energy (one value per setting).

Every finished job appends one row, with a hash of everything that determines its result, to
``OUT/NAME/runs.csv``: re-running skips the jobs whose hash is already there, so an interrupted
sweep resumes where it stopped, and a changed setting (budget, env value) re-runs only what it
changes. Training histories go to ``OUT/NAME/histories/``. Then ``summary.csv`` (mean, std and a
Student-t 95% confidence interval over seeds, per method and setting) and ``figure.png`` are
rebuilt from all matching rows.

Seeds: seed ``s`` trains with seed ``s`` and evaluates on episodes seeded from ``10**6 * (s + 1)``,
the same episodes for every method, so comparisons at one seed are paired; the user layout is
fixed by the env's ``layout_seed`` (the paper's single scenario) unless the env says otherwise.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import gzip
import hashlib
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from uav_marl import physics
from uav_marl.actions import best_model_scale
from uav_marl.baselines import BASELINES
from uav_marl.config import ConfigError, EnvConfig, as_dict, from_mapping, load_yaml, spec, validate
from uav_marl.configs import CONFIG_DIR
from uav_marl.evaluation import mean_ci95, run_episodes
from uav_marl.planning import mission_time_lower_bound_s

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT_DIR = CONFIG_DIR / "experiments"
EXPERIMENTS = ("users", "datasize", "lambda", "training")

RL_METHODS = ("hybrid", "ep", "triple")
BASELINE_METHODS = tuple(sorted(BASELINES))
REFERENCE_METHODS = ("lower_bound", "analytic")
METHODS = RL_METHODS + BASELINE_METHODS + REFERENCE_METHODS

#: Bump when the meaning of a job's result changes, so old rows stop matching.
JOB_SCHEMA = 1
EVAL_SEED_STRIDE = 10**6

LABELS = {
    "hybrid": "Hybrid Action", "ep": "EP", "triple": "Triple PPO", "greedy": "Greedy (centroid)", "planner": "Planner",
    "hover": "Hover", "random": "Random", "lower_bound": "Lower bound", "analytic": "Analytic optimum",
}
STYLES = {
    "hybrid": {"color": "tab:red", "marker": "o"},
    "ep": {"color": "tab:blue", "marker": "s"},
    "triple": {"color": "tab:green", "marker": "^"},
    "greedy": {"color": "tab:gray", "marker": "D", "linestyle": "--"},
    "planner": {"color": "tab:purple", "marker": "P", "linestyle": "-."},
    "hover": {"color": "tab:brown", "marker": "x", "linestyle": ":"},
    "random": {"color": "tab:purple", "marker": "v", "linestyle": ":"},
    "lower_bound": {"color": "black", "marker": "", "linestyle": "--"},
    "analytic": {"color": "black", "marker": "", "linestyle": "--"},
}

METRICS = ("mission_time_s", "success_rate", "eta", "quality", "energy_j")
RUN_FIELDS = ("experiment", "method", "x", "seed", "config_hash", "mission_time_s", "mission_time_std",
              "mission_time_ci95", "success_rate", "eta", "quality", "energy_j", "train_episodes",
              "eval_episodes", "wall_s", "history", "code_version", "finished_at")
SUMMARY_FIELDS = ("experiment", "method", "x", "metric", "n", "mean", "std", "ci95", "ci_low", "ci_high")

# Two-sided 95% Student-t quantiles for 1..30 degrees of freedom; 1.96 beyond.
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)


# Specification ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExperimentSpec:
    """What one experiment runs; every key of ``experiments/NAME.yaml`` but env/train/quick."""

    name: str = spec("users", "experiment name (the YAML file's stem)", choices=EXPERIMENTS)
    figure: str = spec("", "the paper's figure this regenerates, e.g. 'Fig. 4'")
    title: str = spec("", "figure title")
    kind: str = spec("sweep", "'sweep': a metric vs one env field; 'lambda': eta, Q and energy vs "
                     "lambda; 'training': training curves at one setting",
                     choices=("sweep", "lambda", "training"))
    sweep_field: str = spec("", "EnvConfig field swept ('' for one setting)")
    sweep_values: tuple[float, ...] = spec((), "values on the x axis, in display units")
    sweep_scale: float = spec(1.0, "field value = display value * sweep_scale (1e6: Mb to bits)",
                              low=0, low_open=True)
    sweep_label: str = spec("", "x axis label")
    methods: tuple[str, ...] = spec(("greedy",), "methods compared", choices=METHODS)
    seeds: int = spec(3, "seeds per (method, setting); reference methods need only one", low=1, high=1000)
    train_episodes: int = spec(1000, "training budget of each learner, in episodes", low=1)
    eval_episodes: int = spec(100, "evaluation episodes per job", low=1)
    env_config: str = spec("default.yaml", "EnvConfig YAML (relative to the packaged uav_marl/configs/, or "
                           "absolute) that the env overrides apply to; '' for the defaults")
    train_config: str = spec("train/{method}.yaml", "TrainConfig YAML of each learner (relative to "
                             "uav_marl/configs/, or absolute; '{method}' replaced by the method; its env entry is "
                             "ignored: the experiment's env rules); a missing file or '' means the "
                             "TrainConfig defaults")
    zoom_x: tuple[float, ...] = spec((), "sweeps: [low, high] x range of a zoomed-in inset (as in the "
                                     "paper's Fig. 4); [] for none", length=None)
    curve_bin_episodes: int = spec(50, "training curves: episodes averaged per plotted point", low=1)

    def __post_init__(self) -> None:
        validate(self)
        if self.kind == "training":
            if self.sweep_field or self.sweep_values:
                raise ConfigError("sweep_field/sweep_values: a 'training' experiment has one setting")
        else:
            if self.sweep_field not in {f.name for f in dataclasses.fields(EnvConfig)}:
                raise ConfigError(f"sweep_field: {self.sweep_field!r} is not an EnvConfig field")
            if not self.sweep_values:
                raise ConfigError("sweep_values: a sweep needs at least one value")
        if self.zoom_x and (len(self.zoom_x) != 2 or self.zoom_x[0] >= self.zoom_x[1]):
            raise ConfigError(f"zoom_x: {self.zoom_x} must be [low, high] with low < high")
        if len(set(self.methods)) != len(self.methods):
            raise ConfigError(f"methods: {self.methods} lists a method twice")


@dataclass(frozen=True)
class Experiment:
    """A loaded experiment: its spec, the base EnvConfig and the TrainConfig overrides."""

    spec: ExperimentSpec
    env: EnvConfig
    train: dict[str, Any]

    def env_at(self, x: float | None) -> EnvConfig:
        """The EnvConfig of one setting (the base env with the swept field set)."""
        if x is None:
            return self.env
        value: Any = x * self.spec.sweep_scale
        if isinstance(getattr(self.env, self.spec.sweep_field), int):
            if abs(value - round(value)) > 1e-9:
                raise ConfigError(f"sweep_values: {x!r} does not give an integer {self.spec.sweep_field}")
            value = int(round(value))
        return self.env.replace(**{self.spec.sweep_field: value})

    def train_values(self, method: str) -> dict[str, Any]:
        """TrainConfig values of one learner: its train_config file, then the spec's train overrides."""
        values: dict[str, Any] = {}
        if self.spec.train_config:
            path = CONFIG_DIR / self.spec.train_config.format(method=method)
            if path.exists():
                from trainers.config import load_train_yaml

                values, _ = load_train_yaml(path)
                values.pop("layout", None)
                values.pop("seed", None)
        values.update(self.train)
        return values

    def settings(self) -> list[float | None]:
        return list(self.spec.sweep_values) if self.spec.kind != "training" else [None]


def _merge(base: dict, profile: dict) -> dict:
    """``base`` with ``profile``'s keys replacing it; nested env/train mappings merge key by key."""
    out = dict(base)
    for key, value in profile.items():
        if key in ("env", "train") and isinstance(value, dict):
            out[key] = {**(out.get(key) or {}), **value}
        else:
            out[key] = value
    return out


def load_experiment(name_or_path: str | Path, *, quick: bool = False, **overrides: Any) -> Experiment:
    """Load the packaged ``experiments/NAME.yaml`` (or a path), apply the quick profile and overrides.

    ``overrides`` are ExperimentSpec fields (``seeds``, ``train_episodes``, ``eval_episodes``, ...);
    ``None`` values are ignored. Unknown keys anywhere are ConfigErrors.
    """
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = EXPERIMENT_DIR / f"{name_or_path}.yaml"
    data = load_yaml(path)
    data.setdefault("name", path.stem)
    profile = data.pop("quick", None) or {}
    if not isinstance(profile, dict):
        raise ConfigError(f"{path}: 'quick' must be a mapping of experiment keys")
    if "quick" in profile:
        raise ConfigError(f"{path}: 'quick' cannot be nested")
    if quick:
        data = _merge(data, profile)
    data = _merge(data, {k: v for k, v in overrides.items() if v is not None})
    env_values = data.pop("env", None) or {}
    train_values = data.pop("train", None) or {}
    for key, value in (("env", env_values), ("train", train_values)):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: '{key}' must be a mapping")
    try:
        experiment_spec = from_mapping(ExperimentSpec, data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    base = load_yaml(CONFIG_DIR / experiment_spec.env_config) if experiment_spec.env_config else {}
    try:
        env = from_mapping(EnvConfig, {**base, **env_values})
    except ConfigError as err:
        raise ConfigError(f"{path}: env: {err}") from None
    experiment = Experiment(experiment_spec, env, dict(train_values))
    for x in experiment.settings():
        experiment.env_at(x)  # every setting must be a valid EnvConfig
    for method in experiment_spec.methods:
        if method in RL_METHODS:
            _check_train_values(experiment.train, experiment.train_values(method))
    return experiment


# Jobs ------------------------------------------------------------------------------------------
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
        payload: dict[str, Any] = {"schema": JOB_SCHEMA, "method": self.method, "env": self.env}
        if self.method not in REFERENCE_METHODS:
            payload.update(seed=self.seed, eval_episodes=self.eval_episodes, eval_seed=self.eval_seed)
        if self.method in RL_METHODS:
            payload.update(train=self.train)  # holds layout, seed and the episode budget
        text = json.dumps(payload, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def label(self) -> str:
        x = "" if self.x is None else f" x={self.x:g}"
        return f"{self.method}{x} seed={self.seed}"

    @property
    def stem(self) -> str:
        """File-name stem of the job's history and trainer directory."""
        x = "" if self.x is None else f"_x{self.x:g}"
        return f"{self.method}{x}_s{self.seed}_{self.config_hash[:8]}"


def make_jobs(experiment: Experiment) -> list[Job]:
    """All jobs of an experiment, the expensive ones (learners, larger settings) first."""
    spec_ = experiment.spec
    jobs = []
    for method in spec_.methods:
        seeds = [0] if method in REFERENCE_METHODS else range(spec_.seeds)
        for x in experiment.settings():
            env = as_dict(experiment.env_at(x))
            for seed in seeds:
                train = resolved_train_config(experiment.train_values(method), method, seed,
                                              spec_.train_episodes) if method in RL_METHODS else {}
                jobs.append(Job(spec_.name, method, x, seed, env, spec_.train_episodes, spec_.eval_episodes,
                                train))

    def cost(job: Job) -> tuple:
        learner = job.method in RL_METHODS
        return (not learner, -(job.train_episodes if learner else 0), -(job.x or 0), job.seed)

    return sorted(jobs, key=cost)


def resolved_train_config(values: dict[str, Any], method: str, seed: int, episodes: int) -> dict[str, Any]:
    """The full TrainConfig of a learner job as a plain dict (so equal settings hash equally,
    whichever file or override they came from); the raw values if the trainer is not installed."""
    values = {**values, "layout": method, "seed": seed, "episodes": episodes, "steps": None}
    try:
        cls = _train_config_class()
    except ConfigError:
        return values
    return as_dict(from_mapping(cls, values))


def _set_single_thread() -> None:
    """One thread per job: jobs run side by side, one per core."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _init_worker() -> None:
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"


def run_job(job: Job, out_dir: str | Path) -> dict[str, Any]:
    """Run one job and return its runs.csv row (the caller appends it)."""
    out_dir = Path(out_dir)
    started = time.perf_counter()
    env = from_mapping(EnvConfig, job.env)
    row: dict[str, Any] = {"experiment": job.experiment, "method": job.method,
                           "x": _fmt_x(job.x), "seed": job.seed,
                           "config_hash": job.config_hash, "eval_episodes": job.eval_episodes,
                           "train_episodes": job.train_episodes if job.method in RL_METHODS else 0,
                           "history": ""}
    if job.method == "lower_bound":
        row.update(mission_time_s=mission_time_lower_bound_s(env), mission_time_std=0.0, mission_time_ci95=0.0)
        row["eval_episodes"] = 0
    elif job.method == "analytic":
        eta = best_model_scale(env)
        row.update(eta=eta, quality=float(physics.reconstruction_quality(eta, env.quality_weights)),
                   energy_j=float(physics.computation_energy_j(
                       eta, env.latent_size, env.enc_coeff, env.enc_freq_hz, env.enc_cycles,
                       env.dec_coeff, env.dec_freq_hz, env.dec_cycles)))
        row["eval_episodes"] = 0
    else:
        if job.method in RL_METHODS:
            _set_single_thread()
            policy, history = _train(job, env, out_dir / "runs" / job.stem)
            if history:
                path = out_dir / "histories" / f"{job.stem}.csv.gz"
                _write_history(path, history)
                row["history"] = str(path.relative_to(out_dir))
            layout = job.method
        else:
            policy, layout = BASELINES[job.method](job.seed), "hybrid"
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
    for path in sorted([*ROOT.glob("uav_marl/*.py"), *ROOT.glob("trainers/*.py")]):
        if path.name not in ("experiments.py", "claims.py", "cli.py", "rllib.py"):
            digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:12]


# The learners ----------------------------------------------------------------------------------
def _train_config_class() -> type:
    try:
        from trainers.config import TrainConfig
    except ImportError as err:
        raise ConfigError(f"the RL methods need trainers.config.TrainConfig, which is not available ({err})") \
            from None
    return TrainConfig


def _check_train_values(train: dict[str, Any], values: dict[str, Any]) -> None:
    """Reject unknown or invalid TrainConfig values at load time, when the trainer exists."""
    try:
        cls = _train_config_class()
    except ConfigError:
        return  # reported when a learner job runs
    reserved = {"layout", "seed", "episodes"} & set(train)
    if reserved:
        raise ConfigError(f"train: {', '.join(sorted(reserved))} are set per job (methods, seeds, "
                          "train_episodes), not in the train mapping")
    try:
        from_mapping(cls, {**values, "episodes": 1, "steps": None})
    except ConfigError as err:
        raise ConfigError(f"train: {err}") from None


def _train(job: Job, env: EnvConfig, run_dir: Path) -> tuple[Any, list[dict[str, Any]]]:
    """Train one learner; returns its deterministic policy and its per-episode history."""
    from trainers.loop import train

    config = from_mapping(_train_config_class(), job.train)
    # The run directory is named by the job's hash: an interrupted job resumes from its checkpoint.
    result = train(config, env, out_dir=run_dir, resume=True, progress=False)
    return result.policy(deterministic=True), _history_rows(result.history)


def _history_rows(history: Any) -> list[dict[str, Any]]:
    """A TrainResult history (list of per-episode dicts, or dict of per-episode columns) as rows."""
    if history is None:
        return []
    if isinstance(history, dict):
        keys = list(history)
        length = len(next(iter(history.values()))) if keys else 0
        return [{k: _plain(history[k][i]) for k in keys} for i in range(length)]
    rows = []
    for item in history:
        item = dataclasses.asdict(item) if dataclasses.is_dataclass(item) else dict(item)
        rows.append({k: _plain(v) for k, v in item.items()})
    return rows


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def _write_history(path: Path, rows: list[dict[str, Any]]) -> None:
    """A per-episode history as CSV (gzip-compressed when the name ends in .gz; floats to 7
    significant digits, which keeps mission times exact and returns to 1e-7 relative)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = list(dict.fromkeys(k for row in rows for k in row))
    tmp = path.with_name(path.name + ".tmp")
    with _open_text(tmp, "w") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows({k: f"{v:.7g}" if isinstance(v, float) else v for k, v in row.items()} for row in rows)
    tmp.replace(path)


def _open_text(path: Path, mode: str) -> Any:
    gz = path.name.endswith(".gz") or path.name.endswith(".gz.tmp")
    return gzip.open(path, mode + "t", newline="") if gz else path.open(mode, newline="")


def history_mission_times(path: Path) -> np.ndarray:
    """Per-episode mission times of a history CSV (.csv or .csv.gz), in episode order."""
    with _open_text(Path(path), "r") as f:
        rows = list(csv.DictReader(f))
    key = next((k for k in ("mission_time_s", "mission_time", "episode_time_s") if rows and k in rows[0]), None)
    if key is None:
        raise ValueError(f"{path}: no mission_time_s column")
    if "episode" in rows[0]:
        rows.sort(key=lambda r: float(r["episode"]))
    return np.array([float(r[key]) for r in rows])


# runs.csv --------------------------------------------------------------------------------------
def read_runs(path: Path) -> list[dict[str, str]]:
    """Rows of runs.csv; a truncated last line (an interrupted write) is dropped."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [row for row in csv.DictReader(f)
                if row.get("config_hash") and row.get("finished_at") and None not in row]


def append_run(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists() or path.stat().st_size == 0
    if not new:
        with path.open("rb") as f:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":  # a line cut by an interruption: end it so this row stands alone
                with path.open("a") as g:
                    g.write("\n")
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RUN_FIELDS, extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow({k: _fmt(row.get(k, "")) for k in RUN_FIELDS})
        f.flush()
        os.fsync(f.fileno())


def _fmt_x(x: float | None) -> str:
    return "" if x is None else f"{x:g}"


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return value


# Running ---------------------------------------------------------------------------------------
def run_experiment(experiment: Experiment, out_root: str | Path = "results", jobs: int = 1,
                   progress: bool = True) -> dict[str, Any]:
    """Run the experiment's pending jobs, then write summary.csv and figure.png.

    Returns a dict with the out dir, the number of jobs, how many ran, how many were skipped and
    the failures (label, error) of jobs that raised (those get no row and re-run next time).
    """
    out_dir = Path(out_root) / experiment.spec.name
    out_dir.mkdir(parents=True, exist_ok=True)
    runs_path = out_dir / "runs.csv"
    all_jobs = make_jobs(experiment)
    done = {row["config_hash"] for row in read_runs(runs_path)}
    reused = reuse_sibling_runs(all_jobs, done, out_dir)
    done |= reused
    pending = [job for job in all_jobs if job.config_hash not in done]
    failures: list[tuple[str, str]] = []
    bar = _progress_bar(len(all_jobs), len(all_jobs) - len(pending), experiment.spec.name, progress)
    started = time.perf_counter()

    def finished(job: Job, row: dict[str, Any] | None, error: BaseException | None) -> None:
        if error is not None:
            failures.append((job.label, f"{type(error).__name__}: {error}"))
            print(f"job failed: {job.label}: {type(error).__name__}: {error}", file=sys.stderr)
        else:
            append_run(runs_path, row)
        if bar is not None:
            bar.set_postfix_str(job.label, refresh=False)
            bar.update(1)

    try:
        if jobs <= 1 or len(pending) <= 1:
            for job in pending:
                try:
                    row, error = run_job(job, out_dir), None
                except Exception as err:  # noqa: BLE001 - a failed job must not stop the sweep
                    row, error = None, err
                finished(job, row, error)
        else:
            _run_parallel(pending, out_dir, jobs, finished)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - started
    summary_rows = summarise_experiment(experiment, out_dir)
    write_summary(out_dir / "summary.csv", summary_rows)
    plot_experiment(experiment, summary_rows, out_dir / "figure.png", matching_runs(experiment, out_dir))
    return {"out_dir": out_dir, "jobs": len(all_jobs), "ran": len(pending) - len(failures),
            "skipped": len(all_jobs) - len(pending) - len(reused), "reused": len(reused), "failures": failures,
            "elapsed_s": elapsed}


def reuse_sibling_runs(jobs: list[Job], done: set[str], out_dir: Path) -> set[str]:
    """Copy finished jobs with the same hash from the other experiments under the same root.

    The settings overlap (Fig. 6's runs are Fig. 4's at N = 5; Fig. 5b's 100 Mb point is Fig. 4's
    N = 8; Fig. 5a's lambda = 0.5 is Fig. 4's N = 5), and a job's hash covers everything that
    determines its result, so a copy is exactly the row a re-run would give. Returns the hashes copied.
    """
    wanted = {job.config_hash: job for job in jobs if job.config_hash not in done
              and job.method not in REFERENCE_METHODS}
    copied: set[str] = set()
    if not wanted:
        return copied
    for sibling in sorted(p for p in out_dir.parent.glob("*/runs.csv") if p.parent != out_dir):
        for row in read_runs(sibling):
            job = wanted.get(row["config_hash"])
            if job is None or row["config_hash"] in copied:
                continue
            row = dict(row, experiment=job.experiment)
            if row.get("history"):
                source = sibling.parent / row["history"]
                if not source.exists():
                    continue
                target = out_dir / "histories" / source.name
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(source.read_bytes())
                row["history"] = str(target.relative_to(out_dir))
            append_run(out_dir / "runs.csv", row)
            copied.add(row["config_hash"])
    return copied


def _run_parallel(pending: list[Job], out_dir: Path, workers: int, finished: Any) -> None:
    """Run jobs in ``workers`` spawned processes; rows are written here, by one writer, as jobs end."""
    context = multiprocessing.get_context("spawn")
    executor = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker)
    futures: dict[Future, Job] = {}
    try:
        for job in pending:
            futures[executor.submit(run_job, job, out_dir)] = job
        remaining = set(futures)
        while remaining:
            complete, remaining = wait(remaining, return_when=FIRST_COMPLETED)
            for future in complete:
                error = future.exception()
                finished(futures[future], None if error else future.result(), error)
    except BaseException:
        # Interrupted: drop queued jobs and stop running ones (their trainer checkpoints stay, so
        # they resume next time); finished rows are already on disk.
        processes = list((getattr(executor, "_processes", None) or {}).values())
        executor.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        raise
    executor.shutdown(wait=True)


def _progress_bar(total: int, initial: int, name: str, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc=f"{name} jobs", unit="job", dynamic_ncols=True)


# Summaries -------------------------------------------------------------------------------------
def t95(n: int) -> float:
    """Two-sided 95% Student-t quantile for n samples (n - 1 degrees of freedom)."""
    return _T95[n - 2] if 2 <= n <= len(_T95) + 1 else 1.96


def stats(values: Iterable[float]) -> dict[str, float]:
    """n, mean, sample std and the Student-t 95% CI of the mean (half-width 0 for n = 1)."""
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "mean": math.nan, "std": math.nan, "ci95": math.nan}
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    return {"n": int(v.size), "mean": float(v.mean()), "std": std,
            "ci95": t95(v.size) * std / math.sqrt(v.size) if v.size > 1 else 0.0}


def _float(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def matching_runs(experiment: Experiment, out_dir: Path) -> dict[tuple[str, float | None], list[dict[str, str]]]:
    """runs.csv rows of the experiment's current jobs (stale rows of other settings left out), by
    (method, x), in seed order."""
    jobs = {job.config_hash: job for job in make_jobs(experiment)}
    grouped: dict[tuple[str, float | None], list[dict[str, str]]] = defaultdict(list)
    for row in read_runs(out_dir / "runs.csv"):
        job = jobs.get(row["config_hash"])
        if job is not None:
            grouped[(job.method, job.x)].append(row)
    for rows in grouped.values():
        rows.sort(key=lambda r: int(r["seed"]))
    return dict(grouped)


def summarise_experiment(experiment: Experiment, out_dir: Path) -> list[dict[str, Any]]:
    """Summary rows (one per method, setting and metric) from the runs that match the spec."""
    grouped = matching_runs(experiment, out_dir)
    out = []
    for method in experiment.spec.methods:
        for x in experiment.settings():
            rows = grouped.get((method, x), [])
            if not rows:
                continue
            for metric in METRICS:
                s = stats(_float(r[metric]) for r in rows)
                if s["n"]:
                    out.append(_summary_row(experiment.spec.name, method, x, metric, s))
    if experiment.spec.kind == "training":
        out.extend(_curve_rows(experiment, grouped, out_dir))
    return out


def _summary_row(name: str, method: str, x: float | None, metric: str, s: dict[str, float]) -> dict[str, Any]:
    return {"experiment": name, "method": method, "x": _fmt_x(x), "metric": metric, **s,
            "ci_low": s["mean"] - s["ci95"], "ci_high": s["mean"] + s["ci95"]}


def _curve_rows(experiment: Experiment, grouped: dict, out_dir: Path) -> list[dict[str, Any]]:
    """Training curves: mission time per bin of episodes, mean and CI over seeds (x = last episode)."""
    width = experiment.spec.curve_bin_episodes
    out = []
    for method in experiment.spec.methods:
        curves = [history_mission_times(out_dir / r["history"]) for r in grouped.get((method, None), [])
                  if r.get("history")]
        if not curves:
            continue
        length = min(c.size for c in curves)
        bins = max(1, length // width)
        binned = np.stack([c[:bins * width].reshape(bins, -1).mean(axis=1) if length >= width
                           else c[:length].mean(keepdims=True) for c in curves])
        for b in range(binned.shape[1]):
            episode = min((b + 1) * width, length)
            out.append(_summary_row(experiment.spec.name, method, float(episode), "train_mission_time_s",
                                    stats(binned[:, b])))
    return out


def write_summary(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUMMARY_FIELDS)
        writer.writeheader()
        writer.writerows({k: _fmt(r[k]) for k in SUMMARY_FIELDS} for r in rows)


def read_summary(path: Path) -> list[dict[str, Any]]:
    with Path(path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["x"] = None if r["x"] == "" else float(r["x"])
        for k in ("n", "mean", "std", "ci95", "ci_low", "ci_high"):
            r[k] = _float(r[k])
    return rows


# Figures ---------------------------------------------------------------------------------------
def _series(rows: list[dict[str, Any]], method: str, metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    picked = sorted((r for r in rows if r["method"] == method and r["metric"] == metric and r["x"] is not None
                     and r["x"] != ""), key=lambda r: float(r["x"]))
    x = np.array([float(r["x"]) for r in picked])
    return x, np.array([r["mean"] for r in picked]), np.array([r["ci95"] for r in picked])


def _line(ax: Any, x: np.ndarray, mean: np.ndarray, half: np.ndarray, method: str, label: str | None = None,
          clip: tuple[float, float] | None = None, **style: Any) -> None:
    """Mean line and its CI band; ``clip`` bounds the band to the quantity's range (mission time
    lies in [0, T_max], so a band beyond is drawn to the bound)."""
    kwargs = {**STYLES.get(method, {}), **style}
    color = kwargs.get("color")
    ax.plot(x, mean, label=label or LABELS.get(method, method), markersize=5, linewidth=1.6, **kwargs)
    if np.any(half > 0):
        low, high = mean - half, mean + half
        if clip is not None:
            low, high = np.clip(low, *clip), np.clip(high, *clip)
        ax.fill_between(x, low, high, color=color, alpha=0.12, linewidth=0)


def plot_experiment(experiment: Experiment, rows: list[dict[str, Any]], path: Path,
                    runs: dict[tuple[str, float | None], list[dict[str, str]]] | None = None) -> None:
    """The experiment's figure, from its summary rows (matplotlib, Agg backend); with ``runs``
    (see :func:`matching_runs`) each seed's value is drawn as a small dot beside the mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec_ = experiment.spec
    fig, ax = plt.subplots(figsize=(6.4, 5.6 if spec_.kind == "lambda" else 4.6), dpi=120)
    if spec_.kind == "sweep":
        _plot_sweep(ax, experiment, rows, runs or {})
    elif spec_.kind == "lambda":
        _plot_lambda(ax, experiment, rows)
    else:
        _plot_training(ax, experiment, rows)
    ax.set_title(f"{spec_.figure}: {spec_.title}" if spec_.figure else spec_.title, fontsize=10)
    ax.grid(True, alpha=0.3)
    fig.text(0.99, 0.01, _footnote(experiment, rows), ha="right", va="bottom", fontsize=6.5, color="0.35")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _footnote(experiment: Experiment, rows: list[dict[str, Any]]) -> str:
    seeds = sorted({int(r["n"]) for r in rows if r["method"] in RL_METHODS + BASELINE_METHODS
                    and r["metric"] == "mission_time_s"})
    seed_text = "/".join(str(s) for s in seeds) if seeds else "0"
    learners = [m for m in experiment.spec.methods if m in RL_METHODS]
    budget = f", {experiment.spec.train_episodes} training episodes" if learners else ""
    return (f"mean and 95% CI over {seed_text} seeds{budget}, {experiment.spec.eval_episodes} "
            f"evaluation episodes per seed")


def _plot_sweep(ax: Any, experiment: Experiment, rows: list[dict[str, Any]],
                runs: dict[tuple[str, float | None], list[dict[str, str]]]) -> None:
    spec_ = experiment.spec
    values = list(spec_.sweep_values)
    step = (max(values) - min(values)) / max(len(values) - 1, 1) if len(values) > 1 else 1.0
    seeded = [m for m in spec_.methods if m not in REFERENCE_METHODS]
    t_max = experiment.env.max_time_s
    axes = [ax]
    if spec_.zoom_x:
        inset = ax.inset_axes((0.42, 0.56, 0.34, 0.3))
        axes.append(inset)
    for axis in axes:
        for method in spec_.methods:
            x, mean, half = _series(rows, method, "mission_time_s")
            if x.size:
                _line(axis, x, mean, half, method, clip=(0.0, t_max))
            if method in seeded:  # each seed, offset sideways per method so the dots do not overlap
                offset = (seeded.index(method) - (len(seeded) - 1) / 2) * 0.04 * step
                dots = [(v + offset, _float(r["mission_time_s"])) for v in values
                        for r in runs.get((method, v), [])]
                if dots:
                    axis.scatter(*zip(*dots, strict=True), s=10, color=STYLES[method]["color"], alpha=0.6,
                                 linewidths=0, zorder=3)
    if spec_.zoom_x:
        lo, hi = spec_.zoom_x
        inside = [r["mean"] for r in rows if r["metric"] == "mission_time_s" and r["x"] not in (None, "")
                  and lo <= float(r["x"]) <= hi and r["method"] in RL_METHODS + ("greedy",)]
        if inside:
            inset.set_xlim(lo - 0.1 * step, hi + 0.1 * step)
            inset.set_ylim(min(inside) - 1.5, max(inside) + 1.5)
            inset.set_xticks([v for v in values if lo <= v <= hi])
            inset.tick_params(labelsize=7)
            inset.grid(True, alpha=0.3)
            inset.set_title("zoom (means)", fontsize=7)
            ax.indicate_inset_zoom(inset, edgecolor="0.4")
        else:
            inset.remove()
    ax.axhline(experiment.env.max_time_s, color="0.5", linestyle=":", linewidth=1,
               label=f"$T_{{max}}$ = {experiment.env.max_time_s:g} s")
    ax.set_xlabel(spec_.sweep_label or spec_.sweep_field)
    ax.set_ylabel("Mission time (s); dots: single seeds")
    ax.set_xticks(list(spec_.sweep_values))
    ax.set_ylim(0, experiment.env.max_time_s * 1.12)
    ax.legend(fontsize=7.5, loc="lower right", ncol=2, framealpha=0.9)


def analytic_curve(env: EnvConfig, lambdas: np.ndarray) -> dict[str, np.ndarray]:
    """eta*(lambda) of the per-bit utility and its Q and energy, on a grid of lambda values."""
    eta = np.array([best_model_scale(env.replace(quality_weight=float(lam))) for lam in lambdas])
    energy = physics.computation_energy_j(eta, env.latent_size, env.enc_coeff, env.enc_freq_hz, env.enc_cycles,
                                          env.dec_coeff, env.dec_freq_hz, env.dec_cycles)
    return {"eta": eta, "quality": physics.reconstruction_quality(eta, env.quality_weights), "energy_j": energy}


def _plot_lambda(ax: Any, experiment: Experiment, rows: list[dict[str, Any]]) -> None:
    spec_ = experiment.spec
    right = ax.twinx()
    ax.set_zorder(right.get_zorder() + 1)
    ax.patch.set_visible(False)
    panels = (("eta", ax, "tab:blue", "o", r"$\eta$"), ("quality", ax, "tab:green", "s", r"$Q(\eta)$"),
              ("energy_j", right, "tab:red", "^", "Energy"))
    handles = []
    for method in spec_.methods:
        if method == "analytic":
            continue
        name = LABELS.get(method, method)
        for metric, axis, color, marker, label in panels:
            x, mean, half = _series(rows, method, metric)
            if not x.size:
                continue
            (line,) = axis.plot(x, mean, color=color, marker=marker, markersize=6, linestyle="none",
                                label=f"{label}, {name}")
            if np.any(half > 0):
                axis.errorbar(x, mean, yerr=half, color=color, linestyle="none", capsize=3)
            handles.append(line)
    if "analytic" in spec_.methods:
        lo, hi = min(spec_.sweep_values), max(spec_.sweep_values)
        grid = np.linspace(lo, hi, 101)
        curve = analytic_curve(experiment.env, grid)
        names = {"eta": r"$\eta^*(\lambda)$ (analytic)", "quality": r"$Q(\eta^*)$ (analytic)",
                 "energy_j": r"Energy at $\eta^*$ (analytic)"}
        for metric, axis, color, _, _ in panels:
            (line,) = axis.plot(grid, curve[metric], color=color, linestyle="--", linewidth=1.1, alpha=0.8,
                                label=names[metric])
            handles.append(line)
    ax.set_xlabel(spec_.sweep_label or r"$\lambda$")
    ax.set_ylabel(r"Model scale $\eta$, quality $Q(\eta)$")
    right.set_ylabel("Computation energy per user (J)", color="tab:red")
    right.tick_params(axis="y", colors="tab:red")
    ax.set_ylim(0, 1.05)
    right.set_ylim(0, None)
    ax.set_xticks(list(spec_.sweep_values))
    ax.legend(handles=handles, labels=[h.get_label() for h in handles], fontsize=7.5, loc="upper center",
              bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)


def _plot_training(ax: Any, experiment: Experiment, rows: list[dict[str, Any]]) -> None:
    spec_ = experiment.spec
    for method in spec_.methods:
        if method in RL_METHODS:
            x, mean, half = _series(rows, method, "train_mission_time_s")
            if x.size:
                _line(ax, x, mean, half, method, marker="", clip=(0.0, experiment.env.max_time_s))
        else:
            value = next((r for r in rows if r["method"] == method and r["metric"] == "mission_time_s"), None)
            if value is not None:
                suffix = "" if method in REFERENCE_METHODS else " (evaluation)"
                ax.axhline(value["mean"], label=f"{LABELS.get(method, method)}{suffix}",
                           color=STYLES[method]["color"], linestyle=STYLES[method].get("linestyle", "--"),
                           linewidth=1.2)
    ax.axhline(experiment.env.max_time_s, color="0.5", linestyle=":", linewidth=1,
               label=f"$T_{{max}}$ = {experiment.env.max_time_s:g} s")
    ax.set_xlabel(f"Episode (mean of each {spec_.curve_bin_episodes})")
    ax.set_ylabel("Mission time (s)")
    ax.set_xlim(0, spec_.train_episodes)
    ax.set_ylim(0, experiment.env.max_time_s * 1.08)
    ax.legend(fontsize=8, loc="upper right")


# Command line ----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uav-marl experiment",
                                     description="Regenerate a figure of the paper (Sec. V) from seeded runs.")
    parser.add_argument("name", choices=(*EXPERIMENTS, "all", "report"),
                        help="users (Fig. 4), datasize (Fig. 5b), lambda (Fig. 5a), training (Fig. 6), all; "
                        "or report: the paper's claims checked against the runs under --out (OUT/claims.md)")
    parser.add_argument("--seeds", type=int, help="seeds per point (spec default: 3)")
    parser.add_argument("--episodes", type=int, help="training episodes per learner (overrides the spec)")
    parser.add_argument("--eval-episodes", type=int, help="evaluation episodes per job (spec default: 100)")
    parser.add_argument("--jobs", type=int, default=1, help="jobs run in parallel processes (default 1)")
    parser.add_argument("--quick", action="store_true", help="the spec's quick profile: tiny budgets, seconds")
    parser.add_argument("--out", default="results", help="results root; files go to OUT/NAME/ (default results)")
    parser.add_argument("--config", help="an experiment YAML to use instead of the packaged experiments/NAME.yaml")
    parser.add_argument("--plot-only", action="store_true", help="rebuild summary.csv and figure.png only")
    parser.add_argument("--dry-run", action="store_true", help="list the jobs and how many are pending")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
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
    if args.name == "report":
        from trainers.claims import claims_markdown, evaluate_claims, figure_tables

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
            rows = summarise_experiment(experiment, out_dir)
            write_summary(out_dir / "summary.csv", rows)
            plot_experiment(experiment, rows, out_dir / "figure.png", matching_runs(experiment, out_dir))
            print(f"{name}: wrote {out_dir / 'summary.csv'} and {out_dir / 'figure.png'}")
            continue
        report = run_experiment(experiment, args.out, jobs=args.jobs, progress=not args.no_progress)
        print(f"{name}: {report['ran']} jobs ran, {report['skipped']} already done, "
              f"{report['reused']} copied from sibling experiments, "
              f"{len(report['failures'])} failed, {report['elapsed_s']:.1f} s; "
              f"wrote {out_dir / 'summary.csv'} and {out_dir / 'figure.png'}")
        if report["failures"]:
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
