"""The shared rollout loop: every agent's learner acts on its own observations of the same B copies.

``train(train_config, env_config)`` is the whole of ``uav-marl train``: seeding, the batched
simulator, per-agent rollouts and updates, logging (TensorBoard, ``metrics.csv``, ``episodes.csv``),
checkpoints and resume. It returns a :class:`TrainResult` whose :meth:`~TrainResult.policy` plugs
into :func:`uav_marl.evaluation.run_episodes`.

Per slot the loop calls ``act`` on every learner, steps the simulator once, and hands every learner
its own reward, the shared ``terminated`` / ``truncated`` flags and, where a copy finished, its last
observation (``final_obs``) to bootstrap truncated episodes from; the simulator autoresets finished
copies in the same step. Every ``rollout_steps`` slots each learner updates on its own data.
"""

from __future__ import annotations

import csv
import math
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from trainers.checkpoint import (
    CHECKPOINT_NAME,
    FORMAT,
    VERSION,
    CheckpointError,
    atomic_save,
    atomic_write_text,
    from_storable,
    load_checkpoint,
    to_storable,
)
from trainers.config import TrainConfig
from trainers.learner import Learner
from trainers.ppo import PPOLearner
from uav_marl.actions import Policy
from uav_marl.config import ConfigError, EnvConfig, as_dict, from_mapping
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, UAVSemComVector

# Fields that may differ between a checkpoint and the run resuming it.
RESUMABLE_CHANGES = ("episodes", "steps", "checkpoint_every")
RECENT_EPISODES = 100


# ---------------------------------------------------------------------------------------------
# Seeding
# ---------------------------------------------------------------------------------------------
def derived_seeds(seed: int, num_agents: int) -> tuple[int, list[int]]:
    """(env seed, one seed per learner) from the one training seed, via numpy's SeedSequence.

    The env seed is not ``seed`` itself, so training fading differs from the fading that
    ``uav-marl evaluate --seed`` episodes see."""
    words = np.random.SeedSequence([int(seed), 20231204]).generate_state(1 + num_agents)
    return int(words[0]) & 0x3FFFFFFF, [int(w) for w in words[1:]]


def seed_everything(seed: int) -> None:
    """The one seeding block: numpy's global RNG, torch's global RNG (network initialisation)."""
    np.random.seed(seed % 2**32)  # noqa: NPY002 -- the legacy global RNG, for user code that draws from it
    torch.manual_seed(seed)


def build_learners(train_config: TrainConfig, env_config: EnvConfig,
                   custom: Mapping[str, Learner] | None = None) -> dict[str, Learner]:
    """A PPOLearner for every agent of the layout (in agent order, after seeding), except those in
    ``custom``. Used by training and to rebuild learners from a checkpoint."""
    custom = dict(custom or {})
    if train_config.channel_head == "per_user" and env_config.channel_action != "multidiscrete":
        raise ConfigError("channel_head: 'per_user' needs channel_action 'multidiscrete' (one choice per user)")
    probe = UAVSemComVector(1, train_config.layout, env_config)
    unknown = sorted(set(custom) - set(probe.agents))
    if unknown:
        raise ValueError(f"learners: unknown agent(s) {unknown}; agents of layout {train_config.layout!r} "
                         f"are {list(probe.agents)}")
    seed_everything(train_config.seed)
    _, learner_seeds = derived_seeds(train_config.seed, len(probe.agents))
    learners: dict[str, Learner] = {}
    for agent, learner_seed in zip(probe.agents, learner_seeds, strict=True):
        if agent in custom:
            learners[agent] = custom[agent]
        else:
            # The first N entries of the continuous action are the model scales eta_n.
            utility_dims = env_config.num_users if train_config.utility_advantage and agent == CONTINUOUS_AGENT else 0
            per_user = train_config.channel_head == "per_user" and agent == CHANNEL_AGENT
            learners[agent] = PPOLearner(probe.observation_space(agent), probe.action_space(agent),
                                         train_config, seed=learner_seed, utility_dims=utility_dims,
                                         user_channels=(env_config.num_users, env_config.num_channels)
                                         if per_user else None)
    return learners


def potential_shaping(remaining_before: np.ndarray, remaining_after: np.ndarray, done: np.ndarray,
                      data_bits: float, coef: float, gamma: float) -> np.ndarray:
    """(B,) potential-based shaping gamma Phi(s') - Phi(s) added to every learner's reward.

    Phi(s) = -coef mean_n (U_res,n / U)^2, and Phi = 0 once an episode ends (terminated or
    truncated), so the shaping sums to the constant -Phi(s_0) over any episode (gamma = 1) and
    does not change which policies are optimal (Ng, Harada and Russell, 1999). Its per-slot value is
    about (2 coef / N) sum_n (U_res,n / U) (delivered_n / U): the planner's MaxWeight objective, a
    dense signal where the time penalty alone says little about a slot's channel choice.
    """
    def potential(remaining: np.ndarray) -> np.ndarray:
        return -coef * np.mean((remaining / data_bits) ** 2, axis=-1)

    return gamma * np.where(done, 0.0, potential(remaining_after)) - potential(remaining_before)


def make_policy(learners: Mapping[str, Learner], deterministic: bool = True, seed: int = 0) -> Policy:
    """A :data:`uav_marl.baselines.Policy` from trained learners: each agent acts on its own
    observation; stochastic actions come from one generator seeded with ``seed``."""
    generator = torch.Generator().manual_seed(int(seed))

    def policy(observations: dict[str, np.ndarray], sim: UAVSemComVector) -> dict[str, np.ndarray]:
        return {agent: learners[agent].predict(observations[agent], deterministic, generator)
                for agent in sim.agents}

    return policy


# ---------------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """What a training run produced.

    ``history`` holds one entry per finished episode (in the order they finished): ``episode``,
    ``global_step``, ``mission_time_s``, ``success`` and ``return/<agent>`` (undiscounted, env units).
    ``updates`` holds one dict per update (the rows of ``metrics.csv``).
    """

    learners: dict[str, Learner]
    train_config: TrainConfig
    env_config: EnvConfig
    history: dict[str, np.ndarray]
    updates: list[dict[str, float]]
    global_step: int
    wall_time_s: float
    out_dir: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def policy(self, deterministic: bool = True, seed: int = 0) -> Policy:
        return make_policy(self.learners, deterministic, seed)


# ---------------------------------------------------------------------------------------------
# Logging
# ---------------------------------------------------------------------------------------------
class RunLogger:
    """metrics.csv (one row per update), episodes.csv (one row per episode) and TensorBoard."""

    def __init__(self, out_dir: Path | None, agents: tuple[str, ...], resume_rows: tuple[int, int] | None,
                 global_step: int) -> None:
        self.out_dir = out_dir
        self.agents = agents
        self._writer = None
        self._metrics_fh = self._episodes_fh = None
        self._metrics_csv = self._episodes_csv = None
        self._metric_fields: list[str] | None = None
        self.episode_fields = ["episode", "global_step", "mission_time_s", "success",
                               *(f"return/{a}" for a in agents)]
        if out_dir is None:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        if resume_rows is not None:
            # Drop rows written after the checkpoint: the resumed run writes them again.
            self._metric_fields = _truncate_csv(out_dir / "metrics.csv", resume_rows[0])
            _truncate_csv(out_dir / "episodes.csv", resume_rows[1])
        else:  # a fresh run replaces any earlier logs in the directory
            for name in ("metrics.csv", "episodes.csv"):
                (out_dir / name).unlink(missing_ok=True)
        episodes_path = out_dir / "episodes.csv"
        new_file = not episodes_path.exists() or episodes_path.stat().st_size == 0
        self._episodes_fh = open(episodes_path, "a", newline="")
        self._episodes_csv = csv.writer(self._episodes_fh)
        if new_file:
            self._episodes_csv.writerow(self.episode_fields)
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard not installed: CSV logs only
            SummaryWriter = None
        if SummaryWriter is not None:
            # Events logged after the checkpoint (or by an earlier run here) are dropped by TensorBoard.
            purge = global_step + 1 if resume_rows is not None else 0
            self._writer = SummaryWriter(str(out_dir / "tb"), purge_step=purge)

    def episodes(self, rows: list[list[Any]]) -> None:
        if self._episodes_csv is not None and rows:
            self._episodes_csv.writerows(rows)

    def update(self, row: dict[str, float]) -> None:
        if self.out_dir is None:
            return
        if self._metrics_fh is None:
            path = self.out_dir / "metrics.csv"
            new = not path.exists() or path.stat().st_size == 0
            if self._metric_fields is None or new:
                self._metric_fields = list(row)
            self._metrics_fh = open(path, "a", newline="")
            self._metrics_csv = csv.DictWriter(self._metrics_fh, self._metric_fields, extrasaction="ignore",
                                               restval="")
            if new:
                self._metrics_csv.writeheader()
        self._metrics_csv.writerow(row)
        if self._writer is not None:
            step = int(row["global_step"])
            for key, value in row.items():
                if key in ("update", "global_step") or value is None or not math.isfinite(value):
                    continue
                tag = key if "/" in key and key.split("/")[0] in ("charts", "losses") else f"charts/{key}"
                self._writer.add_scalar(tag, value, step)

    def flush(self) -> None:
        for fh in (self._metrics_fh, self._episodes_fh):
            if fh is not None:
                fh.flush()
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        self.flush()
        for fh in (self._metrics_fh, self._episodes_fh):
            if fh is not None:
                fh.close()
        if self._writer is not None:
            self._writer.close()


def _truncate_csv(path: Path, rows: int) -> list[str] | None:
    """Keep the header and the first ``rows`` data rows of a CSV file; return its header."""
    if not path.exists():
        return None
    with open(path, newline="") as fh:
        lines = list(csv.reader(fh))
    if not lines:
        return None
    header, body = lines[0], lines[1:1 + rows]
    import io
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(body)
    atomic_write_text(path, buf.getvalue())
    return header


def _progress_bar(enabled: bool, config: TrainConfig, initial: int) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm
    total = config.episodes if config.episodes is not None else config.steps
    unit = "ep" if config.episodes is not None else "step"
    return tqdm(total=total, initial=min(initial, total), unit=unit, dynamic_ncols=True, mininterval=1.0,
                desc=f"train {config.layout}")


def write_run_config(out_dir: Path, train_config: TrainConfig, env_config: EnvConfig) -> None:
    """config.yaml: a train YAML (TrainConfig keys plus an ``env`` mapping) that reproduces the run."""
    data = as_dict(train_config)
    data["env"] = as_dict(env_config)
    atomic_write_text(out_dir / "config.yaml", yaml.safe_dump(data, sort_keys=False))


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
def train(train_config: TrainConfig, env_config: EnvConfig | None = None, out_dir: str | Path | None = None,
          resume: bool = False, progress: bool = False, learners: Mapping[str, Learner] | None = None,
          stop_after_updates: int | None = None) -> TrainResult:
    """Train one learner per agent of ``train_config.layout`` on ``env_config``.

    Args:
        train_config: hyperparameters and budget.
        env_config: the system (defaults if None).
        out_dir: run directory for logs and checkpoints; None keeps everything in memory.
        resume: continue from ``out_dir/checkpoint.pt`` (the configs must match the checkpoint's,
            except the budget and ``checkpoint_every``); starts fresh if there is no checkpoint yet.
        progress: show a tqdm progress bar on stderr.
        learners: replace some agents' PPOLearners by your own objects (see trainers.learner).
        stop_after_updates: stop (with a checkpoint) after this many updates in this call, whatever
            the budget; for tests and for splitting a run.
    """
    cfg = train_config
    env_config = env_config if env_config is not None else EnvConfig()
    out = Path(out_dir) if out_dir is not None else None
    torch.set_num_threads(cfg.torch_threads)

    checkpoint = None
    if resume:
        if out is None:
            raise ValueError("resume needs out_dir")
        if (out / CHECKPOINT_NAME).exists():
            checkpoint = load_checkpoint(out)
            check_compatible(checkpoint, cfg, env_config)

    learner_objs = build_learners(cfg, env_config, learners)
    agents = tuple(learner_objs)
    sim = UAVSemComVector(cfg.num_envs, cfg.layout, env_config, autoreset=True)
    env_seed, _ = derived_seeds(cfg.seed, len(agents))

    # Loop state (everything a checkpoint must hold besides learners and env).
    history: dict[str, list] = {key: [] for key in ("episode", "global_step", "mission_time_s", "success",
                                                    *(f"return/{a}" for a in agents))}
    updates: list[dict[str, float]] = []
    update_idx = global_step = episodes_done = 0
    wall_before = 0.0
    ep_return = {a: np.zeros(cfg.num_envs) for a in agents}
    if checkpoint is None:
        obs, _ = sim.reset(seed=env_seed)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            write_run_config(out, cfg, env_config)
    else:
        try:
            for agent in agents:
                learner_objs[agent].load_state_dict(checkpoint["learners"][agent])
            loop = from_storable(checkpoint["loop"])
            sim.set_state(from_storable(checkpoint["env"]))
            torch.set_rng_state(checkpoint["torch_rng"])
        except (KeyError, RuntimeError, ValueError, TypeError) as err:
            raise CheckpointError(f"checkpoint {checkpoint['path']} does not fit this configuration: "
                                  f"{str(err).splitlines()[0][:300]}") from None
        obs = {a: np.asarray(loop["obs"][a], dtype=np.float32) for a in agents}
        ep_return = {a: np.asarray(loop["ep_return"][a], dtype=np.float64) for a in agents}
        update_idx, global_step = int(loop["update"]), int(loop["global_step"])
        episodes_done, wall_before = int(loop["episodes"]), float(loop["wall_time_s"])
        history = {k: list(v) for k, v in loop["history"].items()}
        updates = list(loop["updates"])
        write_run_config(out, cfg, env_config)

    logger = RunLogger(out, agents, (len(updates), episodes_done) if checkpoint is not None else None, global_step)
    bar = _progress_bar(progress, cfg, episodes_done if cfg.episodes is not None else global_step)
    recent_time = deque(history["mission_time_s"][-RECENT_EPISODES:], maxlen=RECENT_EPISODES)
    recent_success = deque(history["success"][-RECENT_EPISODES:], maxlen=RECENT_EPISODES)

    def budget_spent() -> float:
        if cfg.episodes is not None:
            return episodes_done / cfg.episodes
        return global_step / cfg.steps

    def save() -> None:
        if out is None:
            return
        logger.flush()
        payload = {
            "format": FORMAT, "version": VERSION,
            "train_config": as_dict(cfg), "env_config": as_dict(env_config), "agents": list(agents),
            "learners": {a: learner_objs[a].state_dict() for a in agents},
            "loop": to_storable({"update": update_idx, "global_step": global_step, "episodes": episodes_done,
                                 "wall_time_s": wall_before + (time.perf_counter() - start),
                                 "obs": obs, "ep_return": ep_return, "history": history, "updates": updates}),
            "env": to_storable(sim.get_state()),
            "torch_rng": torch.get_rng_state(),
        }
        atomic_save(payload, out / CHECKPOINT_NAME)

    start = time.perf_counter()
    updates_this_call = 0
    try:
        while budget_spent() < 1.0 and (stop_after_updates is None or updates_this_call < stop_after_updates):
            frac = budget_spent()
            t_update = time.perf_counter()
            new_episode_rows: list[list[Any]] = []
            for _ in range(cfg.rollout_steps):
                actions = {a: learner_objs[a].act(obs[a]) for a in agents}
                remaining_before = sim.remaining_bits
                obs, rewards, terminated, truncated, info = sim.step(actions)
                final_obs = info.get("final_obs")
                shaping = 0.0
                if cfg.potential_shaping > 0.0:
                    shaping = potential_shaping(remaining_before, info["remaining_bits"], info["done"],
                                                env_config.data_bits, cfg.potential_shaping, cfg.gamma)
                for a in agents:
                    if getattr(learner_objs[a], "utility_dims", 0):
                        learner_objs[a].observe_utility(info["utility_weight"], info["user_utility"])
                    learner_objs[a].observe(rewards[a] + shaping, terminated, truncated,
                                            None if final_obs is None else final_obs[a])
                    ep_return[a] += rewards[a]
                global_step += cfg.num_envs
                done = info["done"]
                if done.any():
                    for i in np.flatnonzero(done):
                        row = [episodes_done, global_step, float(info["mission_time_s"][i]),
                               bool(info["success"][i]), *(float(ep_return[a][i]) for a in agents)]
                        for key, value in zip(history, row, strict=True):
                            history[key].append(value)
                        new_episode_rows.append(row)
                        recent_time.append(row[2])
                        recent_success.append(row[3])
                        episodes_done += 1
                    for a in agents:
                        ep_return[a][done] = 0.0
            metrics = {a: learner_objs[a].update(obs[a], frac) for a in agents}
            update_idx += 1
            updates_this_call += 1
            elapsed = time.perf_counter() - t_update
            row: dict[str, float] = {
                "update": update_idx, "global_step": global_step, "episodes": episodes_done,
                "wall_time_s": wall_before + time.perf_counter() - start,
                "steps_per_s": cfg.batch_size / max(elapsed, 1e-9),
                "charts/mission_time_s": float(np.mean([r[2] for r in new_episode_rows]))
                if new_episode_rows else math.nan,
                "charts/success_rate": float(np.mean([r[3] for r in new_episode_rows]))
                if new_episode_rows else math.nan,
            }
            for j, a in enumerate(agents):
                row[f"charts/return/{a}"] = (float(np.mean([r[4 + j] for r in new_episode_rows]))
                                             if new_episode_rows else math.nan)
            for a in agents:
                for key, value in metrics[a].items():
                    row[f"losses/{a}/{key}"] = float(value)
            updates.append(row)
            logger.episodes(new_episode_rows)
            logger.update(row)
            if bar is not None:
                bar.update((episodes_done if cfg.episodes is not None else global_step) - bar.n)
                bar.set_postfix_str(f"{row['steps_per_s']:.0f} steps/s, T {np.mean(recent_time):.1f} s, "
                                    f"success {np.mean(recent_success):.0%}" if recent_time else
                                    f"{row['steps_per_s']:.0f} steps/s", refresh=False)
            if update_idx % cfg.checkpoint_every == 0:
                save()
        save()
    finally:
        if bar is not None:
            bar.close()
        logger.close()

    hist = {k: np.asarray(v, dtype=bool if k == "success" else (np.int64 if k in ("episode", "global_step")
                                                                  else np.float64))
            for k, v in history.items()}
    return TrainResult(learner_objs, cfg, env_config, hist, updates, global_step,
                       wall_before + time.perf_counter() - start, out)


def check_compatible(checkpoint: dict[str, Any], train_config: TrainConfig, env_config: EnvConfig) -> None:
    """CheckpointError unless the checkpoint was made with these configs (budget changes allowed)."""
    saved_train = dict(checkpoint["train_config"])
    now_train = as_dict(train_config)
    diffs = [k for k in sorted(set(saved_train) | set(now_train))
             if k not in RESUMABLE_CHANGES and saved_train.get(k) != now_train.get(k)]
    saved_env, now_env = dict(checkpoint["env_config"]), as_dict(env_config)
    diffs += [f"env.{k}" for k in sorted(set(saved_env) | set(now_env)) if saved_env.get(k) != now_env.get(k)]
    if diffs:
        raise CheckpointError(f"checkpoint {checkpoint['path']} was made with a different configuration "
                              f"({', '.join(diffs[:8])}{', ...' if len(diffs) > 8 else ''}); resume with the "
                              f"run's own config")


def configs_from_checkpoint(checkpoint: dict[str, Any]) -> tuple[TrainConfig, EnvConfig]:
    """The TrainConfig and EnvConfig stored in a checkpoint (CheckpointError if they no longer validate)."""
    try:
        return (from_mapping(TrainConfig, checkpoint["train_config"]),
                from_mapping(EnvConfig, checkpoint["env_config"]))
    except (ConfigError, TypeError) as err:
        raise CheckpointError(f"checkpoint {checkpoint['path']} holds a configuration this version cannot "
                              f"read: {err}") from None


def load_learners(path: str | Path) -> tuple[dict[str, Learner], TrainConfig, EnvConfig]:
    """Rebuild the PPO learners of a native run directory or checkpoint file, for evaluation."""
    checkpoint = load_checkpoint(path)
    train_config, env_config = configs_from_checkpoint(checkpoint)
    learners = build_learners(train_config, env_config)
    try:
        for agent, learner in learners.items():
            learner.load_state_dict(checkpoint["learners"][agent])
    except (KeyError, RuntimeError, ValueError, TypeError) as err:
        raise CheckpointError(f"checkpoint {checkpoint['path']} does not fit its own configuration: "
                              f"{str(err).splitlines()[0][:300]}") from None
    return learners, train_config, env_config
