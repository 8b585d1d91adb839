"""Per-user, permutation-equivariant actor and critic (``network: deepsets``): one set of parameters
for any number of users N.

Every agent's observation is N per-user rows and a few global entries (``uav_marl.vector``: the
remaining data U_res,n / U, the N x M CNR block, then the UAV's (x, y) for the continuous and power
agents, the users' (x, y) where positions are observed, the elapsed time where it is). The networks
read N from the observation's length, cut it into one token per user,

    token_n = [U_res,n / U, CNR_n,1..M, (x_n, y_n, x_n - x_uav, y_n - y_uav), global entries],

and apply a DeepSets block (Zaheer et al., 2017): h_n = phi(token_n), then
z_n = rho([h_n, mean_k h_k]), so every user sees the others through their mean. Every per-user
output is a function of z_n alone (the same weights for every user), every global one of
mean_n z_n and the global entries: permuting the users permutes the per-user outputs and leaves
the global ones as they are, and no parameter's shape depends on N (M stays the training M: the
tokens hold the CNR row).

====================  ==========================================================================
channel agent         logits of user n on channel m (0 = not scheduled): a scorer of z_n and the
                      pair's own numbers (:func:`pair_features`), as ``channel_head: per_user``
continuous agent      the Gaussian means of eta_n (and, in 'hybrid', of P_n) from z_n; the UAV
                      move's from mean_n z_n and the global entries; one log std per output kind
power agent           the Gaussian mean of P_n from z_n
critic                V(s) from mean_n z_n and the global entries; the utility critic's V_u,n
                      (one per user, ``utility_advantage``) from z_n
====================  ==========================================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from trainers.config import LOG_STD_BOUNDS, TrainConfig, resolved_move_head
from trainers.distributions import CategoricalDist, DiagGaussianDist
from trainers.networks import (
    PAIR_FEATURES,
    TargetMove,
    initial_log_std,
    layer_init,
    mlp,
    move_gain,
    observed_positions,
    pair_features,
)
from uav_marl.actions import CHANNEL_AGENT, POWER_AGENT
from uav_marl.config import ConfigError, EnvConfig
from uav_marl.layout import PowerSource, layout_named

#: TrainConfig options the per-user networks do not offer (they need a fixed action size).
UNSUPPORTED = {"normalize_obs": "its running statistics have one entry per observation entry",
               "state_dependent_std": "the log std is one free parameter per output kind",
               "squash_model_scales": "use squash_actions (every entry) instead"}


def check_options(config: TrainConfig) -> None:
    """ConfigError naming a TrainConfig option that ``network: deepsets`` does not offer."""
    for name, why in UNSUPPORTED.items():
        if getattr(config, name):
            raise ConfigError(f"{name}: true is not offered with network 'deepsets' ({why}); set it false or use "
                              f"network 'mlp'")


@dataclass(frozen=True)
class ObservationLayout:
    """Where one agent's observation keeps what, for any N (see the module docstring)."""

    num_channels: int
    uav: bool  # the UAV's (x, y) after the CNR block (continuous and power agents)
    positions: bool  # the users' (x, y) after the UAV's
    time: bool  # t / T_max, last

    @classmethod
    def of(cls, agent: str, env_config: EnvConfig) -> ObservationLayout:
        uav = agent != CHANNEL_AGENT
        return cls(env_config.num_channels, uav, uav and env_config.observes_positions, env_config.observe_time)

    @property
    def global_dim(self) -> int:
        return 2 * self.uav + self.time

    @property
    def token_dim(self) -> int:
        return 1 + self.num_channels + 4 * self.positions + self.global_dim

    def num_users(self, obs_dim: int) -> int:
        per_user = 1 + self.num_channels + 2 * self.positions
        users, rest = divmod(obs_dim - self.global_dim, per_user)
        if rest or users < 1:
            raise ValueError(f"observation of {obs_dim} entries does not fit N users of {per_user} entries and "
                             f"{self.global_dim} global ones (M = {self.num_channels})")
        return users

    def users_xy(self, obs: torch.Tensor) -> torch.Tensor:
        """(..., N, 2) the users' observed positions (``positions`` layouts only)."""
        return observed_positions(obs, self.num_users(obs.shape[-1]), self.num_channels)[1]

    def split(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(tokens (..., N, token_dim), global entries (..., global_dim), remaining (..., N), CNR (..., N, M))."""
        n, m = self.num_users(obs.shape[-1]), self.num_channels
        lead = obs.shape[:-1]
        remaining = obs[..., :n]
        cnr = obs[..., n:n + n * m].reshape(*lead, n, m)
        k = n + n * m
        uav = obs[..., k:k + 2 * self.uav]
        k += 2 * self.uav
        parts = [remaining.unsqueeze(-1), cnr]
        if self.positions:
            users = obs[..., k:k + 2 * n].reshape(*lead, n, 2)
            k += 2 * n
            parts += [users, users - uav.unsqueeze(-2)]
        glob = torch.cat([uav, obs[..., k:k + self.time]], -1)
        tokens = torch.cat([*parts, glob.unsqueeze(-2).expand(*lead, n, glob.shape[-1])], -1)
        return tokens, glob, remaining, cnr


class SetEncoder(nn.Module):
    """One DeepSets block over the user tokens: z_n = rho([phi(token_n), mean_k phi(token_k)]), phi
    the hidden layers of ``hidden_sizes`` but the last (the one layer where there is one), rho the last:
    as deep as the MLP, and each layer runs once per user."""

    def __init__(self, layout: ObservationLayout, config: TrainConfig) -> None:
        super().__init__()
        self.layout = layout
        self.phi, width = mlp(layout.token_dim, config.hidden_sizes[:-1] or config.hidden_sizes, config.activation)
        self.rho, self.width = mlp(2 * width, (config.hidden_sizes[-1],), config.activation)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(z (..., N, width), global entries, remaining (..., N), CNR (..., N, M))."""
        tokens, glob, remaining, cnr = self.layout.split(obs)
        h = self.phi(tokens)
        z = self.rho(torch.cat([h, h.mean(-2, keepdim=True).expand_as(h)], -1))
        return z, glob, remaining, cnr


def output_kinds(agent: str, layout: str) -> tuple[int, int]:
    """(outputs per user, global outputs) of a Box agent: its action is the per-user outputs block
    by block ([eta_1..eta_N, P_1..P_N] in 'hybrid'), then the global ones (the UAV move)."""
    if agent == POWER_AGENT:
        return 1, 0
    return (2 if layout_named(layout).power_source == PowerSource.CONTINUOUS_ACTION else 1), 2


class PerUserActor(nn.Module):
    """The policy of one agent at any N: a CategoricalDist (channel agent) or a DiagGaussianDist."""

    user_channels = None  # the pair features are computed here, not by the learner

    def __init__(self, agent: str, layout: str, env_config: EnvConfig, config: TrainConfig,
                 initial_mean: np.ndarray | None = None, model_scale_dims: int = 0) -> None:
        super().__init__()
        self.encoder = SetEncoder(ObservationLayout.of(agent, env_config), config)
        width = self.encoder.width
        self.channel = agent == CHANNEL_AGENT
        self.squash = True if config.squash_actions else None
        if self.channel:
            self.pair_body, pair_width = mlp(width + PAIR_FEATURES, (32,), config.activation)
            self.head = layer_init(nn.Linear(pair_width, 1), 0.01)
            return
        self.per_user, self.globals = output_kinds(agent, layout)
        n = env_config.num_users
        dim = self.per_user * n + self.globals
        mean = np.zeros(dim, np.float32) if initial_mean is None else np.asarray(initial_mean, np.float32)
        log_std = initial_log_std(config, dim, model_scale_dims)
        picks = [j * n for j in range(self.per_user)]  # each kind's entries are equal over the users
        self.user_head = self._head(width, mean[picks])
        self.user_log_std = nn.Parameter(log_std[picks].clone())
        if self.globals:
            self.global_head = self._head(width + self.encoder.layout.global_dim, mean[dim - self.globals:])
            self.global_log_std = nn.Parameter(log_std[dim - self.globals:].clone())
        self.target_move = None
        head = resolved_move_head(config, env_config)
        if head != "mlp" and agent != POWER_AGENT:
            self.target_move = TargetMove(width, None, move_gain(env_config), head == "data_attention")

    @staticmethod
    def _head(width: int, bias: np.ndarray) -> nn.Linear:
        """Small last layer (the initial policy is near its bias), the bias at the starting mean."""
        head = layer_init(nn.Linear(width, len(bias)), 0.01)
        with torch.no_grad():
            head.bias.copy_(torch.as_tensor(bias))
        return head

    def forward(self, obs: torch.Tensor, pairs: torch.Tensor | None = None) -> CategoricalDist | DiagGaussianDist:
        z, glob, remaining, cnr = self.encoder(obs)
        if self.channel:
            linear, activation = self.pair_body  # its product split into z's part (once per user) and the pair's
            w_user, w_pair = linear.weight.split([z.shape[-1], PAIR_FEATURES], dim=1)
            hidden = F.linear(z, w_user, linear.bias).unsqueeze(-2) + F.linear(pair_features(remaining, cnr), w_pair)
            return CategoricalDist(self.head(activation(hidden)).squeeze(-1))
        n = z.shape[-2]
        user_mean = self.user_head(z).transpose(-1, -2).reshape(*z.shape[:-2], self.per_user * n)
        log_std = torch.clamp(self.user_log_std, *LOG_STD_BOUNDS).repeat_interleave(n)
        if self.globals:
            pooled = torch.cat([z.mean(-2), glob], -1)
            move = self.global_head(pooled)
            if self.target_move is not None:
                move = move + self.target_move(z, remaining, self.encoder.layout.users_xy(obs), glob[..., :2])
            user_mean = torch.cat([user_mean, move], -1)
            log_std = torch.cat([log_std, torch.clamp(self.global_log_std, *LOG_STD_BOUNDS)])
        return DiagGaussianDist(user_mean, log_std, squash=self.squash)


class PerUserCritic(nn.Module):
    """V(s) (..., ) from the pooled users and the global entries, or (``per_user``) one value per user
    (..., N), for the utility critic."""

    def __init__(self, agent: str, env_config: EnvConfig, config: TrainConfig, per_user: bool = False) -> None:
        super().__init__()
        self.encoder = SetEncoder(ObservationLayout.of(agent, env_config), config)
        self.per_user = per_user
        inputs = self.encoder.width + (0 if per_user else self.encoder.layout.global_dim)
        self.head = layer_init(nn.Linear(inputs, 1), 1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        z, glob, _, _ = self.encoder(obs)
        if self.per_user:
            return self.head(z).squeeze(-1)
        return self.head(torch.cat([z.mean(-2), glob], -1)).squeeze(-1)


def per_user_networks(agent: str, env_config: EnvConfig, config: TrainConfig, initial_mean: np.ndarray | None,
                      model_scale_dims: int, utility: bool) -> tuple[nn.Module, nn.Module, nn.Module | None]:
    """(actor, critic, utility critic or None) of ``agent`` for a PPOLearner of ``network: deepsets``."""
    check_options(config)
    actor = PerUserActor(agent, config.layout, env_config, config, initial_mean, model_scale_dims)
    critic = PerUserCritic(agent, env_config, config)
    return actor, critic, PerUserCritic(agent, env_config, config, per_user=True) if utility else None
