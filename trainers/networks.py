"""The actor and critic networks of one PPO agent: MLPs with orthogonal initialisation.

The actor's head follows the agent's action space (:mod:`trainers.distributions`); for a Box action
log sigma is a free parameter per dimension by default, or a head on the actor features
(``state_dependent_std``). The channel agent's ``per_user`` head scores every (user, channel) pair with
one shared scorer (:class:`Actor`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from trainers.config import LOG_STD_BOUNDS, TrainConfig
from trainers.distributions import CategoricalDist, DiagGaussianDist, RaggedCategoricalDist

#: (low, high) the log-std head's output is clamped to with ``state_dependent_std`` (the free log-std
#: parameter's range is trainers.config.LOG_STD_BOUNDS).
HEAD_LOG_STD_BOUNDS = (-5.0, 2.0)
PAIR_FEATURES = 5  # per (user, channel) inputs of the per_user channel heads (see pair_features)
# log(U_res / U) of a finished user in data_attention's prior: its weight is 1e-6 of a user with all its data left.
REMAINING_FLOOR = 1e-6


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


def pair_features(remaining: torch.Tensor, cnr: torch.Tensor) -> torch.Tensor:
    """(..., N, M + 1, PAIR_FEATURES) own numbers of every (user, channel) pair, column 0 being "not
    scheduled": the CNR entry, the CNR relative to the user's mean, the channel's data-weighted mean
    CNR over the users, the user's remaining data and a "not scheduled" flag. No parameter."""
    m = cnr.shape[-1]
    relative = cnr - cnr.mean(-1, keepdim=True)
    channel_load = (remaining.unsqueeze(-1) * cnr).mean(-2, keepdim=True).expand_as(cnr)
    zeros = torch.zeros_like(cnr[..., :1])
    return torch.stack([torch.cat([zeros, cnr], -1), torch.cat([zeros, relative], -1),
                        torch.cat([zeros, channel_load], -1),
                        remaining.unsqueeze(-1).expand(*remaining.shape, m + 1),
                        torch.cat([torch.ones_like(zeros), torch.zeros_like(cnr)], -1)], dim=-1)


def observed_positions(obs: torch.Tensor, num_users: int, num_channels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(UAV (..., 2), users (..., N, 2)): the positions in a continuous or power agent's observation
    that observes the users' (uav_marl.spaces: remaining data N, CNR N x M, UAV 2, users 2 N, ...)."""
    uav = num_users + num_users * num_channels
    users = obs[..., uav + 2:uav + 2 + 2 * num_users].reshape(*obs.shape[:-1], num_users, 2)
    return obs[..., uav:uav + 2], users


class TargetMove(nn.Module):
    """The step toward a target point that ``move_head: attention`` / ``data_attention`` adds to the
    UAV-move mean: target = sum_n w_n x_n over the observed user positions, w = softmax(s + prior),
    s_n a learned per-user score, prior_n = log(U_res,n / U) for 'data_attention' (else 0), and the
    step gain (target - x_uav), in action units. ``gain`` = L / (2 V_max t_slot) turns an offset in
    the observation's position units (2 x / L - 1) into the move action that covers it in one slot,
    so a target within reach is reached and a farther one approached at full speed per axis (eq. 18
    clips each axis). The scores' layer starts small: untrained, the target is the users' plain mean
    ('attention') or the data-weighted centroid ('data_attention').

    ``num_users`` N: the scores are one layer from the whole observation's features (..., in_dim) to
    (..., N); None: from each user's own features (..., N, in_dim), one layer shared by the users."""

    def __init__(self, in_dim: int, num_users: int | None, gain: float, data_prior: bool) -> None:
        super().__init__()
        self.per_user = num_users is None
        self.scores = layer_init(nn.Linear(in_dim, 1 if self.per_user else num_users), 0.01)
        self.gain, self.data_prior = float(gain), bool(data_prior)

    def forward(self, features: torch.Tensor, remaining: torch.Tensor, users_xy: torch.Tensor,
                uav_xy: torch.Tensor) -> torch.Tensor:
        """(..., 2) step; remaining (..., N), users_xy (..., N, 2), uav_xy (..., 2)."""
        scores = self.scores(features)
        if self.per_user:
            scores = scores.squeeze(-1)
        if self.data_prior:
            scores = scores + torch.log(remaining.clamp_min(REMAINING_FLOOR))
        weights = torch.softmax(scores, -1)
        target = (weights.unsqueeze(-1) * users_xy).sum(-2)
        return self.gain * (target - uav_xy)


def move_gain(env_config) -> float:
    """TargetMove's gain for ``env_config``: L / (2 V_max t_slot) (0 where the UAV cannot move)."""
    return env_config.area_size_m / (2.0 * env_config.max_move_m) if env_config.max_move_m > 0 else 0.0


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
                 model_scale_dims: int = 0, move_target: tuple[int, int, float, bool] | None = None) -> None:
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
        self.move_users = None
        if move_target is not None:
            n, m, gain, data_prior = move_target
            if self.kind != "gaussian" or out < 2 or obs_dim < n + n * m + 2 + 2 * n:
                raise ValueError("move_target needs a Box action ending with the UAV move and an "
                                 f"observation holding the UAV's and the {n} users' positions after the CNR block")
            self.move_users = (n, m)
            self.target_move = TargetMove(width, n, gain, data_prior)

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
        if self.move_users is not None:
            out = torch.cat([out[..., :-2], out[..., -2:] + self._target_step(obs, features)], -1)
        if self.state_dependent_std:
            log_std = torch.clamp(self.log_std_head(features), *HEAD_LOG_STD_BOUNDS)
        else:
            # Kept in log_std_init's range: an entropy bonus or a large learning rate would raise it without
            # bound, until exp(log_std) overflows and the actions are NaN (within the range, the identity).
            log_std = torch.clamp(self.log_std, *LOG_STD_BOUNDS)
        return DiagGaussianDist(out, log_std, squash=self.squash)

    def _target_step(self, obs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """TargetMove's step, reading the continuous observation's remaining data, UAV position and
        user positions (uav_marl.vector's layout)."""
        n, m = self.move_users
        uav, users = observed_positions(obs, n, m)
        return self.target_move(features, obs[..., :n], users, uav)

    def pair_features(self, obs: torch.Tensor) -> torch.Tensor:
        """(..., N, M + 1, PAIR_FEATURES) :func:`pair_features` of the observation's remaining data and
        CNR block: they depend on the observation alone, not on any parameter."""
        n, m = self.user_channels
        return pair_features(obs[..., :n], obs[..., n:n + n * m].reshape(*obs.shape[:-1], n, m))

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
