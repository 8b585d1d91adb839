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

The env receives Box actions clipped into the space, or tanh-squashed (every entry with
``squash_actions``, the continuous agent's model scales with ``squash_model_scales``); the learner
keeps the unclipped (pre-squash) sample, so the log-probability of the action it learns from is the
one it drew.

The learner interface the rollout loop relies on (see :class:`trainers.learner.Learner`):
``act(obs) -> env action`` (explore and remember), ``observe(reward, terminated, truncated,
final_obs)``, ``update(next_obs, progress) -> metrics``, ``predict(obs, deterministic)``
(side-effect free), ``state_dict()`` / ``load_state_dict()``.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from trainers.config import LOG_STD_HIGH, LOG_STD_LOW, TrainConfig

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
PAIR_FEATURES = 5  # per (user, channel) inputs of the per_user channel head (see Actor.pair_features)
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
    """Diagonal Gaussian over the last axis; log-probs and entropies summed over dimensions.

    ``squash`` (True: every dimension; a (D,) bool mask: those dimensions; None or False: none) makes
    the env action of a squashed dimension a = tanh(u) for u ~ N(mu, sigma^2): samples and stored
    actions are u, and the log-density of a is log N(u) - log(1 - tanh(u)^2) (the change of
    variables). The correction depends on u alone, so PPO's ratios are those of the Gaussian; the
    entropy of a is H(u) + E[log(1 - tanh(u)^2)], the expectation by 32-point Gauss-Hermite quadrature.
    """

    def __init__(self, mean: torch.Tensor, log_std: torch.Tensor,
                 squash: bool | torch.Tensor | None = None) -> None:
        self.mean = mean
        self.log_std = log_std.expand_as(mean)
        self.squash = None if squash is None or squash is False else squash

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        return self.log_prob_dims(action).sum(-1)

    def log_prob_dims(self, action: torch.Tensor) -> torch.Tensor:
        """(..., D) log-density of each dimension (they are independent)."""
        z = (action - self.mean) * torch.exp(-self.log_std)
        log_density = -0.5 * z * z - self.log_std - _HALF_LOG_2PI
        if self.squash is None:
            return log_density
        return log_density - self._masked(_log_tanh_jacobian(action))

    def entropy(self) -> torch.Tensor:
        gaussian = 0.5 + _HALF_LOG_2PI + self.log_std
        if self.squash is None:
            return gaussian.sum(-1)
        nodes, weights = _gauss_hermite(self.mean.dtype)
        u = self.mean.unsqueeze(-1) + math.sqrt(2.0) * torch.exp(self.log_std).unsqueeze(-1) * nodes
        expected_log_jacobian = (_log_tanh_jacobian(u) * weights).sum(-1) / math.sqrt(math.pi)
        return (gaussian + self._masked(expected_log_jacobian)).sum(-1)

    def _masked(self, per_dim: torch.Tensor) -> torch.Tensor:
        """``per_dim`` on the squashed dimensions, 0 on the others."""
        return per_dim if self.squash is True else torch.where(self.squash, per_dim, torch.zeros_like(per_dim))

    def sample(self, generator: torch.Generator | None) -> torch.Tensor:
        noise = torch.randn(self.mean.shape, generator=generator, dtype=self.mean.dtype)
        return self.mean + torch.exp(self.log_std) * noise

    def mode(self) -> torch.Tensor:
        return self.mean


def _log_tanh_jacobian(u: torch.Tensor) -> torch.Tensor:
    """log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|."""
    return 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))


@functools.cache
def _gauss_hermite(dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """32-point Gauss-Hermite nodes and weights, computed once per dtype (entropy runs per minibatch)."""
    nodes, weights = np.polynomial.hermite.hermgauss(32)
    return torch.as_tensor(nodes, dtype=dtype), torch.as_tensor(weights, dtype=dtype)


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
def layer_init(layer: nn.Linear, gain: float = math.sqrt(2.0)) -> nn.Linear:
    """Orthogonal weights with ``gain``, zero bias (the standard PPO initialisation)."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(in_dim: int, hidden: tuple[int, ...], activation: str) -> tuple[nn.Sequential, int]:
    act = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [layer_init(nn.Linear(in_dim, width)), act()]
        in_dim = width
    return nn.Sequential(*layers), in_dim


def squash_mask(config: TrainConfig, dim: int, model_scale_dims: int = 0) -> bool | torch.Tensor | None:
    """Which of a Box action's ``dim`` entries are tanh-squashed: all with ``squash_actions``, the
    first ``model_scale_dims`` (the etas) with ``squash_model_scales``, else none."""
    if config.squash_actions:
        return True
    if not (config.squash_model_scales and model_scale_dims):
        return None
    return torch.arange(dim) < model_scale_dims


def initial_log_std(config: TrainConfig, dim: int, model_scale_dims: int = 0) -> torch.Tensor:
    """(dim,) starting log std: ``log_std_init``, and ``model_scale_log_std_init`` on the first
    ``model_scale_dims`` entries (the etas) where it is set."""
    log_std = torch.full((dim,), float(config.log_std_init))
    if config.model_scale_log_std_init is not None:
        log_std[:model_scale_dims] = float(config.model_scale_log_std_init)
    return log_std


class Actor(nn.Module):
    """MLP body and a head shaped by the action space; ``forward`` returns a distribution.

    ``user_channels = (N, M)`` (the channel agent with ``channel_head: per_user``) replaces the
    MultiDiscrete head by one small scorer shared by every (user, channel) pair: the logit of user n
    on channel m (0 = not scheduled) is a function of the body's features of the whole observation and
    of that pair's own numbers (its CNR entry, its CNR relative to the user's mean, the user's
    remaining data, the channel's data-weighted CNR over all users). The observation must start with
    the N remaining-data entries and the N x M CNR block, as the channel agent's does.
    """

    def __init__(self, obs_dim: int, action_space: spaces.Space, config: TrainConfig,
                 user_channels: tuple[int, int] | None = None, initial_mean: np.ndarray | None = None,
                 model_scale_dims: int = 0) -> None:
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
            self.squash = squash_mask(config, dim, model_scale_dims)
            out = dim
            self.state_dependent_std = config.state_dependent_std
            log_std = initial_log_std(config, dim, model_scale_dims)
            if self.state_dependent_std:
                self.log_std_head = layer_init(nn.Linear(width, dim), 0.01)
                with torch.no_grad():
                    self.log_std_head.bias.copy_(log_std)
            else:
                self.log_std = nn.Parameter(log_std)
        else:
            raise TypeError(f"unsupported action space {action_space!r}")
        # Small last layer: the initial policy is close to uniform / zero-mean.
        self.head = layer_init(nn.Linear(width, out), 0.01)
        if initial_mean is not None:
            if self.kind != "gaussian" or np.shape(initial_mean) != (out,):
                raise ValueError(f"initial_mean: needs a Box action and shape ({out},), got {np.shape(initial_mean)}")
            with torch.no_grad():
                self.head.bias.copy_(torch.as_tensor(initial_mean, dtype=torch.float32))
        self.user_channels = user_channels
        if user_channels is not None:
            n, m = user_channels
            if self.kind != "categorical" or self.sizes != [m + 1] * n or obs_dim < n + n * m:
                raise ValueError(f"channel_head per_user needs MultiDiscrete([M+1] * N) for (N, M) = {user_channels} "
                                 "and an observation that starts with the remaining data and the CNR block")
            self.pair_body, pair_width = mlp(width + PAIR_FEATURES, (32,), config.activation)
            self.head = layer_init(nn.Linear(pair_width, 1), 0.01)

    def forward(self, obs: torch.Tensor,
                pairs: torch.Tensor | None = None) -> CategoricalDist | RaggedCategoricalDist | DiagGaussianDist:
        """The policy at ``obs``; ``pairs`` are the per_user head's :meth:`pair_features` of ``obs`` if
        the caller has them already (the update computes them once for the whole rollout)."""
        features = self.body(obs)
        if self.user_channels is not None:
            return CategoricalDist(self._pair_logits(self.pair_features(obs) if pairs is None else pairs, features))
        out = self.head(features)
        if self.kind == "categorical":
            return CategoricalDist(out.reshape(*out.shape[:-1], len(self.sizes), self.sizes[0]))
        if self.kind == "ragged":
            return RaggedCategoricalDist(out, self.sizes)
        if self.state_dependent_std:
            log_std = torch.clamp(self.log_std_head(features), LOG_STD_MIN, LOG_STD_MAX)
        else:
            # Kept in log_std_init's range: an entropy bonus or a large learning rate would raise it without
            # bound, until exp(log_std) overflows and the actions are NaN (within the range, the identity).
            log_std = torch.clamp(self.log_std, LOG_STD_LOW, LOG_STD_HIGH)
        return DiagGaussianDist(out, log_std, squash=self.squash)

    def pair_features(self, obs: torch.Tensor) -> torch.Tensor:
        """(..., N, M + 1, PAIR_FEATURES) own numbers of every (user, channel) pair of the per_user head:
        they depend on the observation alone, not on any parameter."""
        n, m = self.user_channels
        remaining = obs[..., :n]
        cnr = obs[..., n:n + n * m].reshape(*obs.shape[:-1], n, m)
        relative = cnr - cnr.mean(-1, keepdim=True)
        channel_load = (remaining.unsqueeze(-1) * cnr).mean(-2, keepdim=True).expand_as(cnr)
        zeros = torch.zeros_like(cnr[..., :1])
        return torch.stack([torch.cat([zeros, cnr], -1), torch.cat([zeros, relative], -1),
                            torch.cat([zeros, channel_load], -1),
                            remaining.unsqueeze(-1).expand(*remaining.shape, m + 1),
                            torch.cat([torch.ones_like(zeros), torch.zeros_like(cnr)], -1)], dim=-1)

    def _pair_logits(self, pairs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """(..., N, M + 1) logits from the shared scorer of every (user, channel) pair.

        The scorer's first layer acts on the concatenation [features, pair]; its product is split
        into the features' part, computed once per observation, and the pair's part, so the
        (N (M + 1))-fold product runs over PAIR_FEATURES inputs instead of width + PAIR_FEATURES.
        It is the same function as ``pair_body(cat([features, pair]))`` (rounded differently)."""
        linear, activation = self.pair_body
        w_context, w_pair = linear.weight.split([features.shape[-1], PAIR_FEATURES], dim=1)
        context = F.linear(features, w_context, linear.bias).unsqueeze(-2).unsqueeze(-2)
        return self.head(activation(context + F.linear(pairs, w_pair))).squeeze(-1)


class Critic(nn.Module):
    """MLP value estimate: (...,) for one output, (..., outputs) for several."""

    def __init__(self, obs_dim: int, config: TrainConfig, outputs: int = 1) -> None:
        super().__init__()
        self.body, width = mlp(obs_dim, config.hidden_sizes, config.activation)
        self.head = layer_init(nn.Linear(width, outputs), 1.0)
        self.outputs = outputs

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.head(self.body(obs))
        return out.squeeze(-1) if self.outputs == 1 else out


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
                 networks: tuple[nn.Module, nn.Module, nn.Module | None] | None = None) -> None:
        self.config = config
        self.action_space = action_space
        self.obs_dim = int(np.prod(observation_space.shape))
        if networks is None:
            self.actor = Actor(self.obs_dim, action_space, config, user_channels, initial_mean, model_scale_dims)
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
