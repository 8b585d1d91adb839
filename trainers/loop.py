"""The shared rollout loop: every agent's learner acts on its own observations of the same B copies.

``train(train_config, env_config)`` is the whole of ``uav-marl train``: seeding, the batched
simulator, per-agent rollouts and updates, logging (:mod:`trainers.logger`: TensorBoard,
``metrics.csv``, ``episodes.csv``), checkpoints (:mod:`trainers.checkpoint`) and resume. It returns
a :class:`TrainResult` whose :meth:`~TrainResult.policy` plugs into
:func:`uav_marl.evaluation.run_episodes`.

Per slot the loop calls ``act`` on every learner, steps the simulator once, and hands every learner
its own reward, the shared ``terminated`` / ``truncated`` flags and, where a copy finished, its last
observation (``final_obs``), from which a learner may bootstrap a truncated episode (PPOLearner does
only with ``bootstrap_truncation``, off by default); the simulator autoresets finished copies in the
same step. Every ``rollout_steps`` slots each learner updates on its own data.
"""

from __future__ import annotations

import ctypes
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainers.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    RunState,
    check_compatible,
    checkpoint_payload,
    configs_from_checkpoint,
    discard_previous_run,
    from_storable,
    load_checkpoint,
    logged_rows,
    save_checkpoint,
    to_storable,
)
from trainers.config import TrainConfig
from trainers.learner import Learner
from trainers.logger import (
    EpisodeRow,
    EpisodeTracker,
    RunLogger,
    progress_bar,
    update_row,
    write_run_config,
)
from trainers.memory_bound import check_rollout_memory
from trainers.parallel import LearnerGroup
from trainers.policy_scope import policy_scope
from trainers.ppo import make_ppo_learner
from trainers.rundir import hold_directory
from uav_marl.actions import Policy
from uav_marl.config import ConfigError, EnvConfig
from uav_marl.curriculum import DataCurriculum
from uav_marl.layout import layout_named
from uav_marl.vector import UAVSemComVector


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


def keep_freed_memory() -> None:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the system
    (Linux with glibc; elsewhere this does nothing). Called by :func:`train`; process-wide.

    A PPO update allocates and frees the same few-MB tensors (the per_user head's pair activations
    and their gradients) hundreds of times. With glibc's adaptive defaults many of them are mmapped
    or trimmed away on free, so each reuse page-faults again (docs/performance.md counts the faults).
    Fixed thresholds (the mmap one at the cap glibc's adaptation would reach) leave peak memory as it
    was and no number computed changes."""
    if not sys.platform.startswith("linux"):
        return
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # another C library (musl, ...)
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # from glibc's malloc.h
    mallopt(m_mmap_threshold, 32 * 2**20)
    mallopt(m_trim_threshold, 128 * 2**20)


def build_learners(train_config: TrainConfig, env_config: EnvConfig,
                   custom: Mapping[str, Learner] | None = None) -> dict[str, Learner]:
    """A PPOLearner for every agent of the layout (in agent order, after seeding), except those in
    ``custom``. Used by training and to rebuild learners from a checkpoint."""
    custom = dict(custom or {})
    layout = layout_named(train_config.layout)
    unknown = sorted(set(custom) - set(layout.agents))
    if unknown:
        raise ValueError(f"learners: unknown agent(s) {unknown}; agents of layout {layout.name!r} are "
                         f"{list(layout.agents)}")
    seed_everything(train_config.seed)
    _, learner_seeds = derived_seeds(train_config.seed, len(layout.agents))
    return {agent: custom[agent] if agent in custom
            else make_ppo_learner(layout, agent, train_config, env_config, learner_seed)
            for agent, learner_seed in zip(layout.agents, learner_seeds, strict=True)}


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


def curriculum_data_bits(cfg: TrainConfig, data_bits: float, spent: float) -> float:
    """U of the training episodes after ``spent`` (0..1) of the budget: ``curriculum_data_fraction``
    of ``data_bits`` at the start, growing linearly to ``data_bits`` at ``curriculum_budget_fraction``."""
    return data_bits * DataCurriculum(cfg.curriculum_data_fraction, cfg.curriculum_budget_fraction).fraction(spent)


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
    start_step: int = 0  # global_step when this call began: the resumed step, or 0

    def policy(self, deterministic: bool = True, seed: int = 0) -> Policy:
        return make_policy(self.learners, deterministic, seed)


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------
class TrainingRun:
    """One call of :func:`train`: the learners, the simulator, the loop state and the logs."""

    def __init__(self, cfg: TrainConfig, env_config: EnvConfig, out: Path | None,
                 learners: Mapping[str, Learner] | None, checkpoint: dict[str, Any] | None) -> None:
        self.cfg, self.env_config, self.out = cfg, env_config, out
        self.learners = build_learners(cfg, env_config, learners)
        self.agents = tuple(self.learners)
        # One simulator per N of num_users_mix (the env's N alone without one); each rollout plays one, in
        # turn, and the others' copies wait, their observations and running returns in ``paused``.
        self.sims = [UAVSemComVector(cfg.num_envs, cfg.layout, config, autoreset=True)
                     for config in training_env_configs(cfg, env_config)]
        self.paused: list[tuple[dict[str, np.ndarray], dict[str, np.ndarray]] | None] = [None] * len(self.sims)
        if checkpoint is None:
            env_seed, _ = derived_seeds(cfg.seed, len(self.agents))
            for k, sim in enumerate(self.sims):
                obs, _ = sim.reset(seed=env_seed + k * cfg.num_envs)
                self.paused[k] = (obs, {a: np.zeros(cfg.num_envs) for a in self.agents})
            obs, ep_return = self.paused[0]
            self.paused[0] = None
            self.state = RunState(obs=obs, ep_return=ep_return, history=EpisodeTracker.empty_history(self.agents))
        else:
            self.state = self._restore(checkpoint)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            if checkpoint is None:
                discard_previous_run(out)
            write_run_config(out, cfg, env_config)
        self.tracker = EpisodeTracker(self.state, self.agents)
        # Forked before the logger starts TensorBoard's writer thread: a fork copies only the calling thread.
        self.group = LearnerGroup(self.learners, cfg.learner_workers, cfg.torch_threads)
        try:
            resumed_rows = (len(self.state.updates), self.state.episodes) if checkpoint is not None else None
            self.logger = RunLogger(out, self.agents, resumed_rows, self.state.global_step)
        except BaseException:
            self.group.close(sync=False)
            raise
        self.started = time.perf_counter()
        self.start_step = self.state.global_step

    @property
    def sim(self) -> UAVSemComVector:
        """The simulator whose turn it is: the one N of the mix that the next rollout plays."""
        return self.sims[self.state.update % len(self.sims)]

    def _next_turn(self) -> None:
        """After an update, the next N of the mix takes over: its copies' observations and running returns."""
        if len(self.sims) == 1:
            return
        done, coming = (self.state.update - 1) % len(self.sims), self.state.update % len(self.sims)
        self.paused[done] = (self.state.obs, self.state.ep_return)
        (self.state.obs, self.state.ep_return), self.paused[coming] = self.paused[coming], None

    def _restore(self, checkpoint: dict[str, Any]) -> RunState:
        loop = checkpoint["loop"]  # load_checkpoint has checked its counters
        updates, history = logged_rows(self.out, self.agents, loop["update"], loop["episodes"])
        try:
            for agent in self.agents:
                self.learners[agent].load_state_dict(checkpoint["learners"][agent])
            state = RunState.from_payload(loop, self.agents, history, updates)
            if len(self.sims) == 1:
                self.sims[0].set_state(from_storable(checkpoint["env"]))
            else:
                self._restore_mix(checkpoint)
            torch.set_rng_state(checkpoint["torch_rng"])
        except (KeyError, RuntimeError, ValueError, TypeError) as err:
            raise CheckpointError(f"checkpoint {checkpoint['path']} does not fit this configuration: "
                                  f"{str(err).splitlines()[0][:300]}") from None
        return state

    def _restore_mix(self, checkpoint: dict[str, Any]) -> None:
        """The simulators of every N of the mix and the waiting copies' observations and returns."""
        for sim, sim_state in zip(self.sims, checkpoint["env"], strict=True):
            sim.set_state(from_storable(sim_state))
        self.paused = [None if entry is None else
                       ({a: np.asarray(entry["obs"][a], np.float32) for a in self.agents},
                        {a: np.asarray(entry["ep_return"][a], np.float64) for a in self.agents})
                       for entry in from_storable(checkpoint["paused"])]
        if len(self.paused) != len(self.sims):
            raise ValueError(f"paused: {len(self.paused)} entries for {len(self.sims)} sizes of the mix")

    def budget_spent(self) -> float:
        if self.cfg.episodes is not None:
            return self.state.episodes / self.cfg.episodes
        return self.state.global_step / self.cfg.steps

    def wall_time_s(self) -> float:
        return self.state.wall_time_s + time.perf_counter() - self.started

    def rollout(self) -> list[EpisodeRow]:
        """``rollout_steps`` slots of every copy; returns the episodes that finished."""
        cfg, state, finished = self.cfg, self.state, []
        if cfg.has_data_curriculum:
            # A function of the budget spent, which checkpoints hold: a resumed run sets the same U.
            data_bits = curriculum_data_bits(cfg, self.env_config.data_bits, self.budget_spent())
            if data_bits != self.sim.config.data_bits:  # constant once the ramp is over
                self.sim.set_data_bits(data_bits)
        for _ in range(cfg.rollout_steps):
            actions = self.group.act(state.obs)
            remaining_before = self.sim.remaining_bits
            state.obs, rewards, terminated, truncated, info = self.sim.step(actions)
            final_obs = info.get("final_obs")
            shaping = 0.0
            if cfg.potential_shaping > 0.0:
                shaping = potential_shaping(remaining_before, info["remaining_bits"], info["done"],
                                            self.sim.config.data_bits, cfg.potential_shaping, cfg.gamma)
            self.group.observe((info["utility_weight"], info["user_utility"]),
                               {a: (rewards[a] + shaping, terminated, truncated,
                                    None if final_obs is None else final_obs[a]) for a in self.agents})
            self.tracker.add_rewards(rewards)
            state.global_step += cfg.num_envs
            if info["done"].any():
                finished += self.tracker.finish(info["done"], info)
        return finished

    def update(self, finished: list[EpisodeRow], frac: float, started: float) -> dict[str, float]:
        """Every learner's update on its rollout (``frac``: the budget spent before it, for the
        learning-rate schedule), then the metrics.csv row (logged)."""
        metrics = self.group.update(self.state.obs, frac)
        self.state.update += 1
        steps_per_s = self.cfg.batch_size / max(time.perf_counter() - started, 1e-9)
        row = update_row(self.state, finished, self.agents, self.wall_time_s(), steps_per_s, metrics)
        if self.cfg.has_data_curriculum:
            row["charts/data_bits"] = self.sim.config.data_bits
        self.state.updates.append(row)
        self.logger.episodes([r.csv_row() for r in finished])
        self.logger.update(row)
        self._next_turn()
        return row

    def save(self) -> None:
        if self.out is None:
            return
        self.logger.flush()
        payload = checkpoint_payload(
            self.cfg, self.env_config, self.agents, policy_scope=scope_of(self.cfg, self.env_config),
            learners=self.group.state_dicts(), loop=self.state.to_payload(self.wall_time_s()),
            env=(to_storable(self.sim.get_state()) if len(self.sims) == 1 else
                 [to_storable(sim.get_state()) for sim in self.sims]),
            torch_rng=torch.get_rng_state(),
            paused=None if len(self.sims) == 1 else
            [None if entry is None else to_storable({"obs": entry[0], "ep_return": entry[1]}) for entry in self.paused])
        save_checkpoint(payload, self.out / CHECKPOINT_NAME)

    def result(self) -> TrainResult:
        history = {k: np.asarray(v, dtype=bool if k == "success" else
                                 (np.int64 if k in ("episode", "global_step") else np.float64))
                   for k, v in self.state.history.items()}
        return TrainResult(self.learners, self.cfg, self.env_config, history, self.state.updates,
                           self.state.global_step, self.wall_time_s(), self.out, start_step=self.start_step)


def train(train_config: TrainConfig, env_config: EnvConfig | None = None, out_dir: str | Path | None = None,
          resume: bool = False, progress: bool = False, learners: Mapping[str, Learner] | None = None,
          stop_after_updates: int | None = None) -> TrainResult:
    """Train one learner per agent of ``train_config.layout`` on ``env_config``.

    For the whole process, this sets torch's intra-op threads (``torch_threads``) and glibc's malloc
    thresholds (:func:`keep_freed_memory`).

    Args:
        train_config: hyperparameters and budget.
        env_config: the system (defaults if None).
        out_dir: run directory for logs and checkpoints, held for the call (DirectoryInUse if another
            run holds it); None keeps everything in memory.
        resume: continue from ``out_dir/checkpoint.pt`` (the configs must match the checkpoint's,
            except :data:`~trainers.checkpoint.RESUMABLE_CHANGES`); starts fresh if there is no
            checkpoint yet.
        progress: show a tqdm progress bar on stderr.
        learners: replace some agents' PPOLearners by your own objects (see trainers.learner).
        stop_after_updates: stop (with a checkpoint) after this many updates in this call, whatever
            the budget; for tests and for splitting a run.
    """
    out = Path(out_dir) if out_dir is not None else None
    if resume and out is None:
        raise ValueError("resume needs out_dir")
    # Before the run directory is made and anything allocated.
    check_rollout_memory(train_config, env_config if env_config is not None else EnvConfig())
    if out is None:
        return train_held(train_config, env_config, None, None, progress, learners, stop_after_updates)
    # One writer per run directory; SIGTERM cleans up *.tmp. The checkpoint is read with the directory
    # held, so that no other run can replace it in between.
    with hold_directory(out):
        checkpoint = load_checkpoint(out) if resume and (out / CHECKPOINT_NAME).exists() else None
        return train_held(train_config, env_config, out, checkpoint, progress, learners, stop_after_updates)


def train_held(train_config: TrainConfig, env_config: EnvConfig | None, out: Path | None,
               checkpoint: dict[str, Any] | None, progress: bool = False,
               learners: Mapping[str, Learner] | None = None, stop_after_updates: int | None = None) -> TrainResult:
    """:func:`train` for a caller that holds the run directory ``out`` already (``uav-marl train``, see
    :func:`trainers.rundir.hold_directory`) and has read the checkpoint to resume from (None: a new run)."""
    env_config = env_config if env_config is not None else EnvConfig()
    torch.set_num_threads(train_config.torch_threads)
    keep_freed_memory()
    if checkpoint is not None:
        check_compatible(checkpoint, train_config, env_config)
    return _run_to_budget(TrainingRun(train_config, env_config, out, learners, checkpoint), progress,
                          stop_after_updates)


def _run_to_budget(run: TrainingRun, progress: bool, stop_after_updates: int | None) -> TrainResult:
    """Updates until the budget is spent (or ``stop_after_updates`` in this call), checkpointing as configured."""
    cfg = run.cfg
    bar = None
    updates_this_call = 0
    finished = False
    try:
        bar = progress_bar(progress, cfg, run.state.episodes if cfg.episodes is not None else run.state.global_step)
        while run.budget_spent() < 1.0 and (stop_after_updates is None or updates_this_call < stop_after_updates):
            frac, started = run.budget_spent(), time.perf_counter()
            row = run.update(run.rollout(), frac, started)
            updates_this_call += 1
            if bar is not None:
                bar.update((run.state.episodes if cfg.episodes is not None else run.state.global_step) - bar.n)
                bar.set_postfix_str(run.tracker.progress_text(row["steps_per_s"]), refresh=False)
            if run.state.update % cfg.checkpoint_every == 0:
                run.save()
        run.save()
        finished = True
    finally:
        try:
            if bar is not None:
                bar.close()
            run.group.close(sync=finished)  # the final save has synced the learners where there is a run directory
        finally:
            run.logger.close()
    return run.result()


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


def training_env_configs(train_config: TrainConfig, env_config: EnvConfig) -> list[EnvConfig]:
    """The EnvConfig of every N the run trains on: ``env_config`` at each N of ``num_users_mix`` (its own
    placement from placement_seed, or random ones), or ``env_config`` alone without a mix."""
    if not train_config.num_users_mix:
        return [env_config]
    if env_config.user_positions_m is not None:
        raise ConfigError("num_users_mix: the explicit user_positions_m fix N; draw the placements from "
                          "placement_seed or set randomize_users")
    return [env_config.replace(num_users=n) for n in train_config.num_users_mix]


def scope_of(train_config: TrainConfig, env_config: EnvConfig) -> dict[str, Any]:
    """What the policy of a run with these configs can act on (:func:`trainers.policy_scope.policy_scope`)."""
    return policy_scope(env_config, train_config.layout, any_num_users=train_config.network == "deepsets",
                        trained_num_users=train_config.num_users_mix or None)
