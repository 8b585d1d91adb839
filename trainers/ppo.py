"""One PPO learner per agent (Sec. IV of the paper), written to be read top to bottom, CleanRL style.

Each agent owns an actor and a critic (separate MLPs, orthogonal init), an Adam optimiser, a
rollout buffer and its own ``torch.Generator`` (action sampling and minibatch order), so agents
never share randomness or parameters. The policy head follows the agent's action space:

===================  ==================================================================
``Discrete(n)``      Categorical over n logits (the paper's joint channel code)
``MultiDiscrete``    one independent Categorical per entry (per user); log-probs and
                     entropies are summed over the factors
``Box``              diagonal Gaussian N(mu, sigma^2) (the paper's mean and variance heads);
                     log sigma is a free parameter per dimension by default, or a head on the
                     actor features (``state_dependent_std``); summed over dimensions
===================  ==================================================================

The env receives Box actions clipped into the space; the learner keeps the unclipped sample, so the
log-probability of the action it learns from is the one it drew.

The learner interface the rollout loop relies on (see :class:`trainers.learner.Learner`):
``act(obs) -> env action`` (explore and remember), ``observe(reward, terminated, truncated,
final_obs)``, ``update(next_obs, progress) -> metrics``, ``predict(obs, deterministic)``
(side-effect free), ``state_dict()`` / ``load_state_dict()``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from trainers.config import TrainConfig

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------------------------
# Action distributions: plain tensor math, so each can be checked by hand (tests/test_trainers_ppo.py)
# ---------------------------------------------------------------------------------------------
class CategoricalDist:
    """One or more independent Categoricals over the last axis of ``logits`` (..., K, n).

    For ``Discrete`` the factor axis K has length 1; for ``MultiDiscrete`` with equal ``nvec`` it
    is one factor per entry. Log-probs and entropies are summed over the K factors.
    """

    def __init__(self, logits: torch.Tensor) -> None:
        self.log_p = torch.log_softmax(logits, dim=-1)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """(...) summed log-probability of integer actions (..., K)."""
        return self.log_p.gather(-1, action.long().unsqueeze(-1)).squeeze(-1).sum(-1)

    def entropy(self) -> torch.Tensor:
        return -(self.log_p.exp() * self.log_p).sum(-1).sum(-1)

    def sample(self, generator: torch.Generator | None) -> torch.Tensor:
        probs = self.log_p.exp()
        flat = probs.reshape(-1, probs.shape[-1])
        return torch.multinomial(flat, 1, generator=generator).reshape(probs.shape[:-1])

    def mode(self) -> torch.Tensor:
        return self.log_p.argmax(-1)


class RaggedCategoricalDist:
    """Independent Categoricals with different sizes (a MultiDiscrete with unequal ``nvec``)."""

    def __init__(self, logits: torch.Tensor, sizes: list[int]) -> None:
        self.parts = [CategoricalDist(chunk.unsqueeze(-2)) for chunk in torch.split(logits, sizes, dim=-1)]

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        return sum(d.log_prob(action[..., i:i + 1]) for i, d in enumerate(self.parts))

    def entropy(self) -> torch.Tensor:
        return sum(d.entropy() for d in self.parts)

    def sample(self, generator: torch.Generator | None) -> torch.Tensor:
        return torch.cat([d.sample(generator) for d in self.parts], dim=-1)

    def mode(self) -> torch.Tensor:
        return torch.cat([d.mode() for d in self.parts], dim=-1)


class DiagGaussianDist:
    """Diagonal Gaussian over the last axis; log-probs and entropies summed over dimensions."""

    def __init__(self, mean: torch.Tensor, log_std: torch.Tensor) -> None:
        self.mean = mean
        self.log_std = log_std.expand_as(mean)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        z = (action - self.mean) * torch.exp(-self.log_std)
        return (-0.5 * z * z - self.log_std - _HALF_LOG_2PI).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (0.5 + _HALF_LOG_2PI + self.log_std).sum(-1)

    def sample(self, generator: torch.Generator | None) -> torch.Tensor:
        noise = torch.randn(self.mean.shape, generator=generator, dtype=self.mean.dtype)
        return self.mean + torch.exp(self.log_std) * noise

    def mode(self) -> torch.Tensor:
        return self.mean


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
def layer_init(layer: nn.Linear, gain: float = math.sqrt(2.0), bias: float = 0.0) -> nn.Linear:
    """Orthogonal weights with ``gain``, constant bias (the standard PPO initialisation)."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(in_dim: int, hidden: tuple[int, ...], activation: str) -> tuple[nn.Sequential, int]:
    act = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [layer_init(nn.Linear(in_dim, width)), act()]
        in_dim = width
    return nn.Sequential(*layers), in_dim


class Actor(nn.Module):
    """MLP body and a head shaped by the action space; ``forward`` returns a distribution."""

    def __init__(self, obs_dim: int, action_space: spaces.Space, config: TrainConfig) -> None:
        super().__init__()
        self.body, width = mlp(obs_dim, config.hidden_sizes, config.activation)
        self.kind: str
        self.state_dependent_std = False
        if isinstance(action_space, spaces.Discrete):
            self.kind, self.sizes = "categorical", [int(action_space.n)]
            out = int(action_space.n)
        elif isinstance(action_space, spaces.MultiDiscrete):
            if action_space.nvec.ndim != 1:
                raise ValueError("MultiDiscrete action spaces must be one-dimensional")
            self.sizes = [int(n) for n in action_space.nvec]
            self.kind = "categorical" if len(set(self.sizes)) == 1 else "ragged"
            out = sum(self.sizes)
        elif isinstance(action_space, spaces.Box):
            if len(action_space.shape) != 1:
                raise ValueError("Box action spaces must be one-dimensional")
            self.kind = "gaussian"
            dim = int(action_space.shape[0])
            out = dim
            self.state_dependent_std = config.state_dependent_std
            if self.state_dependent_std:
                self.log_std_head = layer_init(nn.Linear(width, dim), 0.01, config.log_std_init)
            else:
                self.log_std = nn.Parameter(torch.full((dim,), float(config.log_std_init)))
        else:
            raise TypeError(f"unsupported action space {action_space!r}")
        # Small last layer: the initial policy is close to uniform / zero-mean.
        self.head = layer_init(nn.Linear(width, out), 0.01)

    def forward(self, obs: torch.Tensor) -> CategoricalDist | RaggedCategoricalDist | DiagGaussianDist:
        features = self.body(obs)
        out = self.head(features)
        if self.kind == "categorical":
            return CategoricalDist(out.reshape(*out.shape[:-1], len(self.sizes), self.sizes[0]))
        if self.kind == "ragged":
            return RaggedCategoricalDist(out, self.sizes)
        if self.state_dependent_std:
            log_std = torch.clamp(self.log_std_head(features), LOG_STD_MIN, LOG_STD_MAX)
        else:
            log_std = self.log_std
        return DiagGaussianDist(out, log_std)


class Critic(nn.Module):
    def __init__(self, obs_dim: int, config: TrainConfig) -> None:
        super().__init__()
        self.body, width = mlp(obs_dim, config.hidden_sizes, config.activation)
        self.head = layer_init(nn.Linear(width, 1), 1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(obs)).squeeze(-1)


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
    """

    def __init__(self, observation_space: spaces.Box, action_space: spaces.Space, config: TrainConfig,
                 seed: int = 0) -> None:
        self.config = config
        self.action_space = action_space
        self.obs_dim = int(np.prod(observation_space.shape))
        self.actor = Actor(self.obs_dim, action_space, config)
        self.critic = Critic(self.obs_dim, config)
        self.optimizer = torch.optim.Adam(list(self.actor.parameters()) + list(self.critic.parameters()),
                                          lr=config.learning_rate, eps=config.adam_eps)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.is_box = isinstance(action_space, spaces.Box)
        if self.is_box:
            self._low = torch.as_tensor(action_space.low, dtype=torch.float32)
            self._high = torch.as_tensor(action_space.high, dtype=torch.float32)
        self.num_updates = 0
        self._reset_buffer()

    # Rollout ---------------------------------------------------------------------------------
    def _reset_buffer(self) -> None:
        self._obs: list[torch.Tensor] = []
        self._actions: list[torch.Tensor] = []
        self._logp: list[torch.Tensor] = []
        self._values: list[torch.Tensor] = []
        self._rewards: list[torch.Tensor] = []
        self._dones: list[torch.Tensor] = []

    def _to_env(self, action: torch.Tensor) -> np.ndarray:
        if self.is_box:
            return torch.clamp(action, self._low, self._high).numpy()
        out = action.numpy().astype(np.int64)
        return out[..., 0] if isinstance(self.action_space, spaces.Discrete) else out

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Sample exploratory actions for (B, obs) observations and remember them for the update."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        dist = self.actor(obs_t)
        action = dist.sample(self.generator)
        self._obs.append(obs_t)
        self._actions.append(action)
        self._logp.append(dist.log_prob(action))
        self._values.append(self.critic(obs_t))
        return self._to_env(action)

    @torch.no_grad()
    def observe(self, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                final_obs: np.ndarray | None = None) -> None:
        """Record the (B,) rewards of the last ``act``. A truncated copy (T_max reached) bootstraps
        from its last observation: r += gamma V(final_obs); a terminated one does not."""
        cfg = self.config
        reward_t = torch.as_tensor(reward, dtype=torch.float32) * cfg.reward_scale
        truncated = np.asarray(truncated, dtype=bool)
        if truncated.any() and cfg.bootstrap_truncation:
            if final_obs is None:
                raise ValueError("observe: truncated copies need their final_obs to bootstrap from")
            idx = torch.as_tensor(np.flatnonzero(truncated))
            final_t = torch.as_tensor(np.asarray(final_obs)[truncated], dtype=torch.float32)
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
        obs = torch.stack(self._obs)
        actions = torch.stack(self._actions)
        logp_old = torch.stack(self._logp)
        values = torch.stack(self._values)
        rewards = torch.stack(self._rewards)
        dones = torch.stack(self._dones)
        self._reset_buffer()
        with torch.no_grad():
            next_value = self.critic(torch.as_tensor(next_obs, dtype=torch.float32))
            advantages, returns = compute_gae(rewards, values, dones, next_value, cfg.gamma, cfg.gae_lambda)

        n = obs.shape[0] * obs.shape[1]
        b_obs = obs.reshape(n, -1)
        b_actions = actions.reshape(n, *actions.shape[2:])
        b_logp, b_adv = logp_old.reshape(n), advantages.reshape(n)
        b_returns, b_values = returns.reshape(n), values.reshape(n)
        mb_size = n // cfg.num_minibatches
        params = list(self.actor.parameters()) + list(self.critic.parameters())
        stats: dict[str, list[float]] = {k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl",
                                                          "clip_frac")}
        for _ in range(cfg.update_epochs):
            order = torch.randperm(n, generator=self.generator)
            for start in range(0, mb_size * cfg.num_minibatches, mb_size):
                mb = order[start:start + mb_size]
                dist = self.actor(b_obs[mb])
                logp = dist.log_prob(b_actions[mb])
                entropy = dist.entropy().mean()
                log_ratio = logp - b_logp[mb]
                ratio = log_ratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1.0) - log_ratio).mean()
                    clip_frac = ((ratio - 1.0).abs() > cfg.clip_coef).float().mean()
                adv = b_adv[mb]
                if cfg.norm_adv and adv.numel() > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                policy_loss = torch.max(-adv * ratio,
                                        -adv * torch.clamp(ratio, 1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef)).mean()
                value = self.critic(b_obs[mb])
                if cfg.clip_vloss:
                    clipped = b_values[mb] + torch.clamp(value - b_values[mb], -cfg.clip_coef, cfg.clip_coef)
                    value_loss = 0.5 * torch.max((value - b_returns[mb]) ** 2,
                                                 (clipped - b_returns[mb]) ** 2).mean()
                else:
                    value_loss = 0.5 * ((value - b_returns[mb]) ** 2).mean()
                loss = policy_loss - cfg.ent_coef * entropy + cfg.vf_coef * value_loss
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.optimizer.step()
                for key, val in (("policy_loss", policy_loss), ("value_loss", value_loss), ("entropy", entropy),
                                 ("approx_kl", approx_kl), ("clip_frac", clip_frac)):
                    stats[key].append(val.item())
            if cfg.target_kl is not None and stats["approx_kl"][-1] > cfg.target_kl:
                break
        self.num_updates += 1
        var_y = float(b_returns.var())
        explained = math.nan if var_y == 0 else 1.0 - float((b_returns - b_values).var()) / var_y
        metrics = {k: float(np.mean(v)) for k, v in stats.items()}
        metrics.update(explained_variance=explained, learning_rate=lr)
        if self.is_box:
            with torch.no_grad():
                metrics["action_std"] = float(torch.exp(self.actor(b_obs[:256]).log_std).mean())
        return metrics

    # Inference -------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, obs: np.ndarray, deterministic: bool = True,
                generator: torch.Generator | None = None) -> np.ndarray:
        """Actions for (B, obs) observations without touching the rollout buffer or this learner's
        generator: the mode when ``deterministic``, else a sample from ``generator``."""
        dist = self.actor(torch.as_tensor(obs, dtype=torch.float32))
        return self._to_env(dist.mode() if deterministic else dist.sample(generator))

    @torch.no_grad()
    def value(self, obs: np.ndarray) -> np.ndarray:
        """Critic estimate V(obs) in scaled reward units."""
        return self.critic(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    # Checkpoints -----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimiser, sampling generator and update count (between updates only)."""
        if self._obs:
            raise RuntimeError("state_dict: a rollout is in progress; checkpoint between updates")
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
                "num_updates": self.num_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
        self._reset_buffer()
