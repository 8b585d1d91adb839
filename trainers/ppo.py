"""One PPO learner per agent (Sec. IV of the paper), written to be read top to bottom, CleanRL style.

Each agent owns an actor and a critic (:mod:`trainers.networks`), an Adam optimiser, a rollout buffer
and its own ``torch.Generator`` (action sampling and minibatch order), so agents never share
randomness or parameters. The policy's distribution follows the agent's action space
(:mod:`trainers.distributions`).

The env receives Box actions clipped into the space, or tanh-squashed (every entry with
``squash_actions``, the continuous agent's model scales with ``squash_model_scales``); the learner
keeps the unclipped (pre-squash) sample, so the log-probability of the action it learns from is the
one it drew.

:class:`PPOLearner` implements :class:`trainers.learner.UtilityLearner` (the interface the rollout
loop relies on, with the utility path); :func:`make_ppo_learner` builds one agent's from the layout
and the configs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from trainers.config import TrainConfig, resolved_move_head
from trainers.networks import Actor, Critic, move_gain
from trainers.per_user import per_user_networks
from uav_marl.config import ConfigError, EnvConfig
from uav_marl.layout import Layout
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, build_spaces

#: Where a tanh-squashed power entry starts for initial_power 'max': tanh never reaches the top of
#: [-1, 1], and tanh(3) = 0.995 is P_max to within 0.25%.
SQUASHED_TOP = 3.0


# ---------------------------------------------------------------------------------------------
# Advantage estimation
# ---------------------------------------------------------------------------------------------
def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
                gamma: float, gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a (T, B) rollout.

    ``dones[t]`` is 1 where the episode ended with step t (terminated or truncated); rewards of
    truncated steps already include ``gamma * V(final_obs)`` (see :meth:`PPOLearner.observe`), so
    nothing is bootstrapped across an episode boundary here. ``next_value`` (B,) is V of the
    observation after the last step.

    delta_t = r_t + gamma V_{t+1} (1 - done_t) - V_t;  A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}.
    Returns (advantages, returns = advantages + values).
    """
    steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(steps)):
        following = next_value if t == steps - 1 else values[t + 1]
        not_done = 1.0 - dones[t]
        delta = rewards[t] + gamma * following * not_done - values[t]
        last = delta + gamma * gae_lambda * not_done * last
        advantages[t] = last
    return advantages, advantages + values


class RunningMeanVar:
    """Running mean and variance of observations (parallel-batch update of Chan et al.), float64.

    ``normalise`` maps x to (x - mean) / sqrt(var + 1e-8), clipped to [-10, 10]: the fading part of
    the CNR observation varies by a few hundredths around its mean, which this makes O(1).
    """

    def __init__(self, dim: int) -> None:
        self.mean = np.zeros(dim)
        self.var = np.ones(dim)
        self.count = 0.0

    def update(self, batch: np.ndarray) -> None:
        batch_mean, batch_var, batch_count = batch.mean(axis=0), batch.var(axis=0), batch.shape[0]
        if self.count == 0.0:
            self.mean, self.var, self.count = batch_mean, batch_var, float(batch_count)
            return
        total = self.count + batch_count
        delta = batch_mean - self.mean
        self.mean = self.mean + delta * batch_count / total
        pooled = self.var * self.count + batch_var * batch_count + delta ** 2 * self.count * batch_count / total
        self.var = pooled / total
        self.count = total

    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        scale = torch.as_tensor(1.0 / np.sqrt(self.var + 1e-8), dtype=torch.float32)
        return torch.clamp((obs - torch.as_tensor(self.mean, dtype=torch.float32)) * scale, -10.0, 10.0)

    def state_dict(self) -> dict[str, Any]:
        return {"mean": torch.as_tensor(self.mean), "var": torch.as_tensor(self.var), "count": float(self.count)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.mean = state["mean"].numpy().astype(np.float64)
        self.var = state["var"].numpy().astype(np.float64)
        self.count = float(state["count"])


def clipped_surrogate(ratio: torch.Tensor, advantage: torch.Tensor, clip_coef: float) -> torch.Tensor:
    """PPO's clipped policy loss, mean over all entries: max(-A r, -A clip(r, 1 - eps, 1 + eps))."""
    return torch.max(-advantage * ratio, -advantage * torch.clamp(ratio, 1.0 - clip_coef, 1.0 + clip_coef)).mean()


# ---------------------------------------------------------------------------------------------
# The learner
# ---------------------------------------------------------------------------------------------
class PPOLearner:
    """PPO for one agent: acts on its own (B, obs) observations, learns from its own rewards.

    Args:
        observation_space: one copy's Box observation space.
        action_space: one copy's action space (Discrete, MultiDiscrete or Box).
        config: hyperparameters (the learner reads the PPO, network and rollout fields).
        seed: seeds this learner's ``torch.Generator``; network initialisation uses the global
            torch RNG, which the loop seeds once.
        initial_mean: (A,) starting mean of a Box action (the head's bias; its weights start near
            0), in the action space's units (before the tanh on squashed entries); None starts at 0.
        model_scale_dims: how many leading entries of a Box action are model scales (eta): tanh-squashed
            with ``squash_model_scales``, their log std started at ``model_scale_log_std_init``.
    """

    def __init__(self, observation_space: spaces.Box, action_space: spaces.Space, config: TrainConfig,
                 seed: int = 0, utility_dims: int = 0, user_channels: tuple[int, int] | None = None,
                 initial_mean: np.ndarray | None = None, model_scale_dims: int = 0,
                 networks: tuple[nn.Module, nn.Module, nn.Module | None] | None = None,
                 move_target: tuple[int, int, float, bool] | None = None) -> None:
        self.config = config
        self.action_space = action_space
        self.obs_dim = int(np.prod(observation_space.shape))
        if networks is None:
            self.actor = Actor(self.obs_dim, action_space, config, user_channels, initial_mean, model_scale_dims,
                               move_target)
            self.critic = Critic(self.obs_dim, config)
        else:
            self.actor, self.critic, utility_critic = networks
        self.is_box = isinstance(action_space, spaces.Box)
        if utility_dims and not (self.is_box and 0 < utility_dims < int(action_space.shape[0])):
            raise ValueError(f"utility_dims: {utility_dims} needs a Box action with more than that many dimensions")
        self.utility_dims = int(utility_dims)
        params = list(self.actor.parameters()) + list(self.critic.parameters())
        if self.utility_dims:
            self.utility_critic = Critic(self.obs_dim, config, outputs=self.utility_dims) if networks is None \
                else utility_critic
            params += list(self.utility_critic.parameters())
        # foreach: one multi-tensor kernel per step of the Adam update instead of a Python loop over the
        # parameters (torch uses the loop on CPU by default); same arithmetic per element, same results.
        self.optimizer = torch.optim.Adam(params, lr=config.learning_rate, eps=config.adam_eps, foreach=True)
        self.generator = torch.Generator().manual_seed(int(seed))
        if self.is_box:  # one number where every entry has the same bound: it fits an action at any N
            self._low, self._high = (torch.as_tensor(bound.flat[0] if np.all(bound == bound.flat[0]) else bound,
                                                     dtype=torch.float32) for bound in (action_space.low,
                                                                                        action_space.high))
        self.obs_stats = RunningMeanVar(self.obs_dim) if config.normalize_obs else None
        self.num_updates = 0
        self._reset_buffer()

    def _input(self, obs: np.ndarray) -> torch.Tensor:
        """The network input: the observation, standardised by the running statistics if enabled."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        return obs_t if self.obs_stats is None else self.obs_stats.normalise(obs_t)

    # Rollout ---------------------------------------------------------------------------------
    def _reset_buffer(self) -> None:
        self._obs: list[torch.Tensor] = []
        self._actions: list[torch.Tensor] = []
        self._logp: list[torch.Tensor] = []
        self._values: list[torch.Tensor] = []
        self._rewards: list[torch.Tensor] = []
        self._dones: list[torch.Tensor] = []
        self._utility: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []  # (weight, value, utility)

    def _to_env(self, action: torch.Tensor) -> np.ndarray:
        if self.is_box:
            squash = self.actor.squash
            if squash is None:
                return torch.clamp(action, self._low, self._high).numpy()
            # tanh(u) in (-1, 1), mapped onto [low, high]
            squashed = self._low + 0.5 * (torch.tanh(action) + 1.0) * (self._high - self._low)
            if squash is True:
                return squashed.numpy()
            return torch.where(squash, squashed, torch.clamp(action, self._low, self._high)).numpy()
        out = action.numpy().astype(np.int64)
        return out[..., 0] if isinstance(self.action_space, spaces.Discrete) else out

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Sample exploratory actions for (B, obs) observations and remember them for the update."""
        if self.obs_stats is not None:
            self.obs_stats.update(np.asarray(obs, dtype=np.float64).reshape(-1, self.obs_dim))
        obs_t = self._input(obs)
        dist = self.actor(obs_t)
        action = dist.sample(self.generator)
        self._obs.append(obs_t)
        self._actions.append(action)
        self._logp.append(dist.log_prob_dims(action) if self.utility_dims else dist.log_prob(action))
        self._values.append(self.critic(obs_t))
        return self._to_env(action)

    @torch.no_grad()
    def observe_utility(self, weight: np.ndarray, user_utility: np.ndarray) -> None:
        """Record the utility part of the last step's reward, per user: r_u = sum_n weight_n utility_n
        (the env's ``utility_weight`` and ``user_utility`` infos, (B, utility_dims) each). Called before
        :meth:`observe` by the loop when ``utility_dims`` is set."""
        self._utility.append((torch.as_tensor(weight, dtype=torch.float32), self.utility_critic(self._obs[-1]),
                              torch.as_tensor(user_utility, dtype=torch.float32)))

    @torch.no_grad()
    def observe(self, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                final_obs: np.ndarray | None = None) -> None:
        """Record the (B,) rewards of the last ``act``. With ``bootstrap_truncation`` (off by default) a
        truncated copy (T_max reached) bootstraps from its last observation, r += gamma V(final_obs);
        otherwise, and always for a terminated copy, the episode ends there."""
        cfg = self.config
        reward_t = torch.as_tensor(reward, dtype=torch.float32) * cfg.reward_scale
        truncated = np.asarray(truncated, dtype=bool)
        if truncated.any() and cfg.bootstrap_truncation:
            if final_obs is None:
                raise ValueError("observe: truncated copies need their final_obs to bootstrap from")
            idx = torch.as_tensor(np.flatnonzero(truncated))
            final_t = self._input(np.asarray(final_obs)[truncated])
            reward_t[idx] += cfg.gamma * self.critic(final_t)
        done = np.asarray(terminated, dtype=bool) | truncated
        self._rewards.append(reward_t)
        self._dones.append(torch.as_tensor(done, dtype=torch.float32))

    # Learning --------------------------------------------------------------------------------
    def update(self, next_obs: np.ndarray, progress: float = 0.0) -> dict[str, float]:
        """One PPO update from the rollout collected since the last one.

        ``next_obs`` (B, obs) are the observations after the last step (bootstrap values);
        ``progress`` in [0, 1] is the fraction of the budget spent (linear LR annealing).
        Returns scalar metrics (losses, entropy, KL, clip fraction, explained variance, lr).
        """
        cfg = self.config
        if len(self._rewards) != len(self._obs) or not self._obs:
            raise RuntimeError("update: call act() and observe() once per step before update()")
        lr = cfg.learning_rate * (1.0 - min(max(progress, 0.0), 1.0)) if cfg.anneal_lr else cfg.learning_rate
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        batch = self._flat_rollout(next_obs)
        n = batch["obs"].shape[0]
        mb_size = n // cfg.num_minibatches
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        stats: dict[str, list[float]] = {}
        for _ in range(cfg.update_epochs):
            order = torch.randperm(n, generator=self.generator)
            for start in range(0, mb_size * cfg.num_minibatches, mb_size):
                loss, parts = self._minibatch_loss(batch, order[start:start + mb_size])
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.optimizer.step()
                for key, value in parts.items():
                    stats.setdefault(key, []).append(value.item())
            if cfg.target_kl is not None and stats["approx_kl"][-1] > cfg.target_kl:
                break
        self.num_updates += 1
        returns, values = batch["returns"], batch["values"]
        var_y = float(returns.var())
        explained = math.nan if var_y == 0 else 1.0 - float((returns - values).var()) / var_y
        metrics = {k: float(np.mean(v)) for k, v in stats.items()}
        metrics.update(explained_variance=explained, learning_rate=lr)
        if self.is_box:
            with torch.no_grad():
                metrics["action_std"] = float(torch.exp(self.actor(batch["obs"][:256]).log_std).mean())
        return metrics

    def _flat_rollout(self, next_obs: np.ndarray) -> dict[str, torch.Tensor]:
        """The rollout since the last update as flat (T * B, ...) tensors with GAE advantages and
        returns (and, with ``utility_dims``, the eta advantage w_n (u_n - V_u,n(s))); empties the buffer."""
        cfg = self.config
        utility = [torch.stack(part) for part in zip(*self._utility, strict=True)] if self.utility_dims else None
        if utility is not None and utility[0].shape[0] != len(self._obs):
            raise RuntimeError("update: call observe_utility() once per step when utility_dims is set")
        obs, values = torch.stack(self._obs), torch.stack(self._values)
        with torch.no_grad():
            next_value = self.critic(self._input(next_obs))
            advantages, returns = compute_gae(torch.stack(self._rewards), values, torch.stack(self._dones),
                                              next_value, cfg.gamma, cfg.gae_lambda)
        n = obs.shape[0] * obs.shape[1]
        actions, logp_old = torch.stack(self._actions), torch.stack(self._logp)
        batch = {"obs": obs.reshape(n, -1), "actions": actions.reshape(n, *actions.shape[2:]),
                 "logp": logp_old.reshape(n, *logp_old.shape[2:]), "advantages": advantages.reshape(n),
                 "returns": returns.reshape(n), "values": values.reshape(n)}
        self._reset_buffer()
        if self.actor.user_channels is not None:  # parameter-free: once per update, not per minibatch
            batch["pairs"] = self.actor.pair_features(batch["obs"])
        if utility is not None:
            # eta changes nothing but this slot's utility, so its advantage is w_n (u_n - V_u,n(s)):
            # no bootstrapping, and none of the time and failure returns' noise (docs/training.md).
            weight, utility_value, user_utility = (part.reshape(n, -1) for part in utility)
            batch.update(utility_weight=weight, user_utility=user_utility,
                         utility_advantages=weight * (user_utility - utility_value))
        return batch

    def _minibatch_loss(self, batch: dict[str, torch.Tensor], mb: torch.Tensor) -> tuple[torch.Tensor,
                                                                                        dict[str, torch.Tensor]]:
        """The PPO loss of one minibatch (indices ``mb``) and its parts, for logging."""
        cfg = self.config
        obs = batch["obs"][mb]
        dist = self.actor(obs, batch["pairs"][mb] if "pairs" in batch else None)
        entropy = dist.entropy().mean()
        if self.utility_dims:
            dim_ratio = dist.log_prob_dims(batch["actions"][mb]) - batch["logp"][mb]
            etas = batch["utility_weight"].shape[-1]  # N of this rollout (any N with network 'deepsets')
            eta_log_ratio = dim_ratio[:, :etas]
            log_ratio = dim_ratio[:, etas:].sum(-1)
            total_log_ratio = log_ratio + eta_log_ratio.sum(-1)
        else:
            log_ratio = total_log_ratio = dist.log_prob(batch["actions"][mb]) - batch["logp"][mb]
        with torch.no_grad():
            approx_kl = ((total_log_ratio.exp() - 1.0) - total_log_ratio).mean()
            clip_frac = ((total_log_ratio.exp() - 1.0).abs() > cfg.clip_coef).float().mean()
        adv = batch["advantages"][mb]
        if cfg.norm_adv and adv.numel() > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        policy_loss = clipped_surrogate(log_ratio.exp(), adv, cfg.clip_coef)
        value, old_value, target = self.critic(obs), batch["values"][mb], batch["returns"][mb]
        if cfg.clip_vloss:
            clipped = old_value + torch.clamp(value - old_value, -cfg.clip_coef, cfg.clip_coef)
            value_loss = 0.5 * torch.max((value - target) ** 2, (clipped - target) ** 2).mean()
        else:
            value_loss = 0.5 * ((value - target) ** 2).mean()
        loss = policy_loss - cfg.ent_coef * entropy + cfg.vf_coef * value_loss
        parts = {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
                 "approx_kl": approx_kl, "clip_frac": clip_frac}
        if self.utility_dims:
            uadv = batch["utility_advantages"][mb]
            if cfg.norm_adv:  # scale only: a zero weight (no data sent) keeps a zero advantage
                uadv = uadv / (uadv.pow(2).mean().sqrt() + 1e-8)
            parts["utility_policy_loss"] = clipped_surrogate(eta_log_ratio.exp(), uadv, cfg.clip_coef)
            sent = batch["utility_weight"][mb] > 0.0
            residual = (self.utility_critic(obs) - batch["user_utility"][mb]) * sent
            parts["utility_value_loss"] = 0.5 * residual.pow(2).sum() / sent.sum().clamp(min=1)
            loss = loss + parts["utility_policy_loss"] + cfg.vf_coef * parts["utility_value_loss"]
        return loss, parts

    # Inference -------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, obs: np.ndarray, deterministic: bool = True,
                generator: torch.Generator | None = None) -> np.ndarray:
        """Actions for (B, obs) observations without touching the rollout buffer or this learner's
        generator: the mode when ``deterministic``, else a sample from ``generator``."""
        dist = self.actor(self._input(obs))
        return self._to_env(dist.mode() if deterministic else dist.sample(generator))

    @torch.no_grad()
    def value(self, obs: np.ndarray) -> np.ndarray:
        """Critic estimate V(obs) in scaled reward units."""
        return self.critic(self._input(obs)).numpy()

    # Checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimiser, sampling generator and update count (between updates only)."""
        if self._obs:
            raise RuntimeError("state_dict: a rollout is in progress; checkpoint between updates")
        state = {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
                 "num_updates": self.num_updates}
        if self.utility_dims:
            state["utility_critic"] = self.utility_critic.state_dict()
        if self.obs_stats is not None:
            state["obs_stats"] = self.obs_stats.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        if self.utility_dims:
            self.utility_critic.load_state_dict(state["utility_critic"])
        if self.obs_stats is not None:
            self.obs_stats.load_state_dict(state["obs_stats"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
        self._reset_buffer()


# ---------------------------------------------------------------------------------------------
# The factory: one agent's PPOLearner from the layout and the configs
# ---------------------------------------------------------------------------------------------
def initial_action_mean(train_config: TrainConfig, layout: Layout, agent: str, action_space: spaces.Space,
                        num_users: int) -> np.ndarray | None:
    """The starting mean of ``agent``'s Box action that ``initial_power`` asks for (None: zero)."""
    entries = layout.power_entries(num_users).get(agent)
    if train_config.initial_power == "mid" or entries is None:
        return None
    mean = np.zeros(action_space.shape, np.float32)
    mean[entries] = SQUASHED_TOP if train_config.squash_actions else 1.0  # 1.0: the top of [-1, 1], P_max
    return mean


def make_ppo_learner(layout: Layout, agent: str, train_config: TrainConfig, env_config: EnvConfig,
                     seed: int) -> PPOLearner:
    """The PPOLearner of ``agent`` in ``layout`` on ``env_config``'s spaces, as ``train_config`` asks.

    The continuous agent's first N action entries are the model scales eta_n (``model_scale_dims``;
    with ``utility_advantage`` also its utility path); with ``channel_head: per_user`` the channel
    agent gets the per-pair scorer; ``network: deepsets`` builds the per-user networks of
    :mod:`trainers.per_user` instead of the MLPs. Network initialisation draws from torch's global
    RNG: seed it first (:func:`trainers.loop.build_learners` does)."""
    if layout.name != train_config.layout:
        raise ValueError(f"layout: {layout.name!r} is not train_config.layout {train_config.layout!r}")
    if agent not in layout.agents:
        raise ValueError(f"agent: {agent!r} is not an agent of layout {layout.name!r}; expected one of "
                         f"{list(layout.agents)}")
    per_user = train_config.channel_head == "per_user" and agent == CHANNEL_AGENT
    if per_user and env_config.channel_action != "multidiscrete":
        raise ConfigError("channel_head: 'per_user' (the default) needs channel_action 'multidiscrete' (one choice "
                          "per user); with the joint code use --set train.channel_head=mlp")
    obs_spaces, act_spaces, _ = build_spaces(env_config, layout)
    etas = env_config.num_users if agent == CONTINUOUS_AGENT else 0
    utility_dims = etas if train_config.utility_advantage else 0
    action_space = act_spaces[agent]
    initial_mean = initial_action_mean(train_config, layout, agent, action_space, env_config.num_users)
    networks = None if train_config.network == "mlp" else \
        per_user_networks(agent, env_config, train_config, initial_mean, etas, bool(utility_dims))
    return PPOLearner(obs_spaces[agent], action_space, train_config, seed=seed, utility_dims=utility_dims,
                      user_channels=(env_config.num_users, env_config.num_channels)
                      if per_user and networks is None else None,
                      initial_mean=initial_mean, model_scale_dims=etas, networks=networks,
                      move_target=move_target(agent, train_config, env_config) if networks is None else None)


def move_target(agent: str, train_config: TrainConfig,
                env_config: EnvConfig) -> tuple[int, int, float, bool] | None:
    """(N, M, gain, data prior) of the MLP actor's TargetMove where ``move_head`` resolves to an attention head (the
    continuous agent only), else None (:func:`trainers.config.resolved_move_head`)."""
    head = resolved_move_head(train_config, env_config)
    if head == "mlp" or agent != CONTINUOUS_AGENT:
        return None
    return env_config.num_users, env_config.num_channels, move_gain(env_config), head == "data_attention"
