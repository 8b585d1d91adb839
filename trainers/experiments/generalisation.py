"""``uav-marl experiment generalisation``: learned policies on user placements and numbers of users
they never trained on, with the planner and greedy beside them on the same episodes.

Each learner of ``configs/experiments/generalisation.yaml`` trains once per seed (``uav-marl
train`` with its TrainConfig and EnvConfig values, placements drawn anew every episode), then is
evaluated deterministically at every N of ``eval_num_users`` that it can act on
(:mod:`trainers.policy_scope`: an MLP at its own N only, a ``deepsets`` network at any N).

Held-out placements: evaluation episode i is seeded with ``HELD_OUT_SEED + i`` (randomize_users
draws its placement from that seed at reset), the same fixed set for every learner, seed and N.
Training never starts a generator there: a run's copies are seeded with its env seed (below 2^30,
``trainers.loop.derived_seeds``) plus less than 2^16 (``k * num_envs + copy``), so below 2^31.

Files in ``OUT/generalisation/``: ``runs/`` (the trained runs, resumed where a run stopped),
``runs.csv`` (one row per learner, seed and N: the policy's, the planner's and greedy's mean time
on the same episodes, the paired difference to the planner with its 95% CI and the success rates),
``summary.csv`` (per learner and N, over seeds: the ratio to the planner, mean and Student-t 95%
CI), ``figure.png`` and ``claims.md`` (the acceptance checks of issue 26). Re-running evaluates only
the (learner, seed, N) rows that are missing.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainers.experiments.spec import EXPERIMENT_DIR
from uav_marl.config import ConfigError, EnvConfig, as_dict, from_mapping, load_yaml, spec, validate
from uav_marl.configs import CONFIG_DIR
from uav_marl.stats import mean_ci95, sample_stats

HELD_OUT_SEED = 2**31
RUN_COLUMNS = ("learner", "seed", "num_users", "config_hash", "eval_episodes", "mission_time_s", "success_rate",
               "planner_s", "planner_success_rate", "greedy_s", "greedy_success_rate", "ratio_to_planner",
               "minus_planner_s", "minus_planner_ci95", "train_wall_s", "trained_num_users")


@dataclass(frozen=True)
class Learner:
    """One learner of the experiment: its TrainConfig values and the N it trains at (without a mix)."""

    name: str
    num_users: int
    train: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class GeneralisationSpec:
    """The keys of ``experiments/generalisation.yaml`` but ``learners``, ``env`` and ``quick``."""

    title: str = spec("", "figure title")
    seeds: int = spec(5, "training seeds per learner", low=1, high=1000)
    train_episodes: int = spec(0, "training budget of every learner in episodes; 0: TrainConfig's default", low=0)
    eval_episodes: int = spec(100, "held-out evaluation episodes per (learner, seed, N)", low=1, high=1024)
    eval_num_users: tuple[int, ...] = spec((5, 8), "the N at which every learner is evaluated where it can act",
                                           low=1, high=64)
    env_config: str = spec("default.yaml", "EnvConfig YAML under configs/ that the env values apply to")

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class Generalisation:
    spec: GeneralisationSpec
    env: EnvConfig
    learners: tuple[Learner, ...]

    def train_config(self, learner: Learner, seed: int) -> Any:
        from trainers.config import TrainConfig

        values = {**learner.train, "seed": seed}
        if self.spec.train_episodes:
            values.update(episodes=self.spec.train_episodes, steps=None)
        # Runs go one after another here: no learner worker processes (trainers.parallel) beside them.
        return from_mapping(TrainConfig, {"learner_workers": 0, **values})

    def train_env(self, learner: Learner) -> EnvConfig:
        return self.env.replace(num_users=learner.num_users)


def load_generalisation(path: str | Path | None = None, quick: bool = False, **overrides: Any) -> Generalisation:
    """The experiment of ``path`` (default: the packaged one), its quick profile and ``overrides``
    (GeneralisationSpec fields; None values ignored) applied; unknown keys are ConfigErrors."""
    path = Path(path) if path else EXPERIMENT_DIR / "generalisation.yaml"
    data = load_yaml(path)
    profile = data.pop("quick", None) or {}
    if quick:
        data = {**data, **{k: v for k, v in profile.items() if k not in ("env", "train")},
                "env": {**(data.get("env") or {}), **(profile.get("env") or {})}}
    data.update({k: v for k, v in overrides.items() if v is not None})
    env_values, learner_values = data.pop("env", None) or {}, data.pop("learners", None) or {}
    shared_train = {**(data.pop("train", None) or {}), **((profile.get("train") or {}) if quick else {})}
    for name, values in learner_values.items():
        unknown = sorted(set(values) - {"num_users", "train"}) if isinstance(values, dict) else ["(not a mapping)"]
        if unknown:
            raise ConfigError(f"{path}: learners: {name}: unknown key(s) {', '.join(map(str, unknown))}; "
                              f"allowed: num_users, train")
    try:
        experiment_spec = from_mapping(GeneralisationSpec, data)
        base = load_yaml(CONFIG_DIR / experiment_spec.env_config) if experiment_spec.env_config else {}
        env = from_mapping(EnvConfig, {**base, **env_values})
        learners = tuple(Learner(name, int(v.get("num_users", env.num_users)),
                                 {**shared_train, **(v.get("train") or {})}) for name, v in learner_values.items())
    except (ConfigError, AttributeError, TypeError, ValueError) as err:
        raise ConfigError(f"{path}: {err}") from None
    if not learners:
        raise ConfigError(f"{path}: learners: name at least one learner")
    experiment = Generalisation(experiment_spec, env, learners)
    for learner in learners:
        experiment.train_config(learner, 0)  # every learner's TrainConfig must validate before anything runs
    return experiment


#: TrainConfig options added since the first rows were measured, left out of the hashes while they
#: hold the value those rows trained with.
ADDED_SINCE_FIRST_ROWS = {"move_head": "mlp"}


def hashed_train(experiment: Generalisation, learner: Learner, seed: int) -> dict[str, Any]:
    """The TrainConfig values a learner's hashes hold (``ADDED_SINCE_FIRST_ROWS`` left out at their value)."""
    return {k: v for k, v in as_dict(experiment.train_config(learner, seed)).items()
            if ADDED_SINCE_FIRST_ROWS.get(k, object()) != v}


def run_name(experiment: Generalisation, learner: Learner, seed: int) -> str:
    """The folder of a learner's run under ``runs/``, named by what it trains with: a changed learner
    trains anew instead of resuming a run of other settings."""
    train = {k: v for k, v in hashed_train(experiment, learner, seed).items() if k != "learner_workers"}
    payload = json.dumps({"train": train, "env": as_dict(experiment.train_env(learner))}, sort_keys=True)
    return f"{learner.name}_s{seed}_{hashlib.sha256(payload.encode()).hexdigest()[:8]}"


def config_hash(experiment: Generalisation, learner: Learner, seed: int, num_users: int) -> str:
    """What a row's numbers depend on: the training configs, the evaluation N and episodes."""
    payload = {"train": hashed_train(experiment, learner, seed), "env": as_dict(experiment.train_env(learner)),
               "num_users": num_users, "eval_episodes": experiment.spec.eval_episodes, "held_out": HELD_OUT_SEED}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def append_row(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RUN_COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow({k: row[k] for k in RUN_COLUMNS})


def _evaluate_point(policy: Any, env: EnvConfig, layout: str, episodes: int,
                    references: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """The policy on the held-out episodes at ``env``, paired with the references' results there."""
    from uav_marl.evaluation import run_episodes

    result = run_episodes(policy, env, layout, episodes, HELD_OUT_SEED)
    times, planner = result["mission_time_s"], references["planner"]["mission_time_s"]
    difference, half = mean_ci95(times - planner)
    return {"mission_time_s": float(times.mean()), "success_rate": float(result["success"].mean()),
            "planner_s": float(planner.mean()), "planner_success_rate": float(references["planner"]["success"].mean()),
            "greedy_s": float(references["greedy"]["mission_time_s"].mean()),
            "greedy_success_rate": float(references["greedy"]["success"].mean()),
            "ratio_to_planner": float(times.mean() / planner.mean()), "minus_planner_s": difference,
            "minus_planner_ci95": half}


def _references(env: EnvConfig, episodes: int) -> dict[str, dict[str, np.ndarray]]:
    from uav_marl.evaluation import REFERENCES, run_episodes

    return {name: run_episodes(REFERENCES[name], env, "hybrid", episodes, HELD_OUT_SEED)
            for name in ("planner", "greedy")}


def run_generalisation(experiment: Generalisation, out_root: str | Path = "results",
                       log: Any = print, max_runs: int | None = None) -> dict[str, Any]:
    """Train what is missing (at most ``max_runs`` runs; None: all), evaluate their missing rows, then
    write summary.csv, figure.png, claims.md. Returns the runs trained and those left pending."""
    from trainers.loop import scope_of, train
    from trainers.policy_scope import check_scope

    out = Path(out_root) / "generalisation"
    out.mkdir(parents=True, exist_ok=True)
    done = {row["config_hash"] for row in read_rows(out / "runs.csv")}
    references: dict[int, dict[str, dict[str, np.ndarray]]] = {}
    started, ran, trained, pending = time.perf_counter(), 0, 0, 0
    for learner in experiment.learners:
        for seed in range(experiment.spec.seeds):
            cfg, train_env = experiment.train_config(learner, seed), experiment.train_env(learner)
            points = []
            for n in experiment.spec.eval_num_users:
                env = experiment.env.replace(num_users=n)
                try:
                    check_scope(scope_of(cfg, train_env), env)
                except ConfigError:
                    continue  # a point this learner cannot act on
                if config_hash(experiment, learner, seed, n) not in done:
                    points.append((n, env))
            if not points:
                continue
            if max_runs is not None and trained >= max_runs:
                pending += 1
                continue
            trained += 1
            result = train(cfg, train_env, out_dir=out / "runs" / run_name(experiment, learner, seed), resume=True)
            policy = result.policy(deterministic=True)
            for n, env in points:
                references.setdefault(n, _references(env, experiment.spec.eval_episodes))
                row = _evaluate_point(policy, env, cfg.layout, experiment.spec.eval_episodes, references[n])
                row.update(learner=learner.name, seed=seed, num_users=n, eval_episodes=experiment.spec.eval_episodes,
                           config_hash=config_hash(experiment, learner, seed, n), train_wall_s=result.wall_time_s,
                           trained_num_users=" ".join(map(str, cfg.num_users_mix or (learner.num_users,))))
                append_row(out / "runs.csv", row)
                ran += 1
                log(f"{learner.name} seed {seed} N = {n}: {row['mission_time_s']:.2f} s, planner "
                    f"{row['planner_s']:.2f} s ({row['ratio_to_planner']:.3f}x), greedy {row['greedy_s']:.2f} s, "
                    f"success {row['success_rate']:.0%}")
    rows = summarise(experiment, read_rows(out / "runs.csv"))
    write_outputs(experiment, rows, out)
    return {"ran": ran, "trained": trained, "pending": pending, "elapsed_s": time.perf_counter() - started, "out": out}


def summarise(experiment: Generalisation, runs: list[dict[str, str]]) -> list[dict[str, Any]]:
    """Per (learner, N), over the seeds of this spec's rows: ratio to the planner (mean, 95% CI), the
    paired difference, greedy's ratio and the lowest success rate of any seed."""
    wanted = {config_hash(experiment, learner, seed, n): learner
              for learner in experiment.learners for seed in range(experiment.spec.seeds)
              for n in experiment.spec.eval_num_users}
    groups: dict[tuple[str, int], list[dict[str, str]]] = {}
    for row in runs:
        if row["config_hash"] in wanted:
            groups.setdefault((row["learner"], int(row["num_users"])), []).append(row)
    summary = []
    for (name, n), rows in sorted(groups.items()):
        ratio = sample_stats(float(r["ratio_to_planner"]) for r in rows)
        greedy = [float(r["greedy_s"]) / float(r["planner_s"]) for r in rows]
        summary.append({"learner": name, "num_users": n, "seeds": ratio["n"], "ratio_mean": ratio["mean"],
                        "ratio_ci95": ratio["ci95"], "minus_planner_s": float(np.mean([float(r["minus_planner_s"])
                                                                                        for r in rows])),
                        "minus_planner_episode_ci95": float(np.mean([float(r["minus_planner_ci95"]) for r in rows])),
                        "mission_time_s": float(np.mean([float(r["mission_time_s"]) for r in rows])),
                        "planner_s": float(np.mean([float(r["planner_s"]) for r in rows])),
                        "greedy_ratio": float(np.mean(greedy)),
                        "min_success_rate": min(float(r["success_rate"]) for r in rows),
                        "trained_num_users": rows[0]["trained_num_users"],
                        "mix": len(rows[0]["trained_num_users"].split()) > 1})
    return summary


def target_ratio(row: dict[str, Any]) -> float:
    """Issue 26's bound at a point: 1.04 on held-out placements at the N a fixed-N learner trained on,
    1.06 at an N of an any-N learner's mix, 1.10 at an N it never saw."""
    trained = str(row["num_users"]) in row["trained_num_users"].split()
    if trained:
        return 1.06 if row["mix"] else 1.04
    return 1.10


SUMMARY_COLUMNS = ("learner", "num_users", "seeds", "ratio_mean", "ratio_ci95", "minus_planner_s",
                   "minus_planner_episode_ci95", "mission_time_s",
                   "planner_s", "greedy_ratio", "min_success_rate", "trained_num_users")


def write_outputs(experiment: Generalisation, rows: list[dict[str, Any]], out: Path) -> None:
    with (out / "summary.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    (out / "claims.md").write_text(claims_markdown(experiment, rows))
    plot(experiment, rows, out / "figure.png")


def claims_markdown(experiment: Generalisation, rows: list[dict[str, Any]]) -> str:
    """Issue 26's acceptance checks, one line per (learner, N), with the seeds that were measured."""
    lines = [f"# {experiment.spec.title or 'Generalisation'}", "",
             f"Held-out placements: episodes seeded {HELD_OUT_SEED} + i, i < {experiment.spec.eval_episodes} "
             f"(randomize_users), deterministic policies; ratio = policy / planner mean time on the same "
             f"episodes, mean and Student-t 95% CI over the seeds measured (the spec asks for "
             f"{experiment.spec.seeds}); policy - planner: the mean over seeds of the paired per-episode "
             f"difference, +- the mean half-width of its 95% CI over the episodes.", "",
             "| learner | trained N | N | seeds | ratio to planner | policy - planner (s) | greedy / planner "
             "| lowest success | target | verdict |", "|---|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        target = target_ratio(row)
        met = row["ratio_mean"] <= target and row["min_success_rate"] == 1.0
        short = "" if row["seeds"] >= experiment.spec.seeds else f" ({row['seeds']} of {experiment.spec.seeds} seeds)"
        low, high = row["ratio_mean"] - row["ratio_ci95"], row["ratio_mean"] + row["ratio_ci95"]
        ci = f" [{low:.3f}, {high:.3f}]" if row["seeds"] >= 2 else ""
        lines.append(f"| {row['learner']} | {row['trained_num_users']} | {row['num_users']} | {row['seeds']} | "
                     f"{row['ratio_mean']:.3f}{ci} | {row['minus_planner_s']:+.2f} +- "
                     f"{row['minus_planner_episode_ci95']:.2f} | {row['greedy_ratio']:.3f} | "
                     f"{row['min_success_rate']:.0%} | <= {target:.2f}, 100% | {'met' if met else 'NOT met'}{short} |")
    return "\n".join(lines) + "\n"


def plot(experiment: Generalisation, rows: list[dict[str, Any]], path: Path) -> None:
    """Ratio to the planner against N, one line per learner (95% CI bars), greedy's ratio beside them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in dict.fromkeys(r["learner"] for r in rows):
        mine = [r for r in rows if r["learner"] == name]
        ci = [0.0 if math.isnan(r["ratio_ci95"]) else r["ratio_ci95"] for r in mine]
        ax.errorbar([r["num_users"] for r in mine], [r["ratio_mean"] for r in mine], yerr=ci, marker="o", capsize=3,
                    label=name)
    greedy: dict[int, float] = {}
    for r in rows:
        greedy.setdefault(r["num_users"], r["greedy_ratio"])
    if greedy:
        ax.plot(sorted(greedy), [greedy[n] for n in sorted(greedy)], "k--", marker="x", label="greedy")
    ax.axhline(1.0, color="grey", lw=1, label="planner")
    ax.set_xlabel("number of users N (held-out placements)")
    ax.set_ylabel("mean mission time / planner's")
    ax.set_title(experiment.spec.title or "Generalisation", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
