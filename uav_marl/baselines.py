"""Non-learning policies and a lower bound on mission time.

A policy is a callable ``policy(observations, sim) -> actions``: it receives each agent's (B, obs)
observations and the :class:`~uav_marl.vector.UAVSemComVector` (baselines read its true state,
which a learner does not see) and returns each agent's normalised (B, ...) action.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from uav_marl import physics
from uav_marl.config import EnvConfig
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT, UAVSemComVector

Policy = Callable[[dict[str, np.ndarray], UAVSemComVector], dict[str, np.ndarray]]


def best_model_scale(config: EnvConfig) -> float:
    """eta* maximising the per-bit utility at the config's lambda (see physics.optimal_model_scale)."""
    full_scale_energy_j = float(physics.computation_energy_j(
        1.0, config.latent_size, config.enc_coeff, config.enc_freq_hz, config.enc_cycles,
        config.dec_coeff, config.dec_freq_hz, config.dec_cycles))
    return physics.optimal_model_scale(config.quality_weight, config.quality_weights, full_scale_energy_j,
                                       config.eta_min)


def normalised_actions(sim: UAVSemComVector, channel: np.ndarray, move_m: np.ndarray) -> dict[str, np.ndarray]:
    """Actions for every agent of ``sim``'s layout, at P_max and eta*, from channels and moves."""
    cfg = sim.config
    b, n = sim.num_envs, cfg.num_users
    eta_action = 2.0 * (best_model_scale(cfg) - cfg.eta_min) / (1.0 - cfg.eta_min) - 1.0
    move = np.clip(move_m / cfg.max_move_m, -1.0, 1.0) if cfg.max_move_m > 0 else np.zeros_like(move_m)
    parts = [np.full((b, n), eta_action)]
    if sim.layout == "hybrid":
        parts.append(np.ones((b, n)))
    parts.append(move)
    actions = {CONTINUOUS_AGENT: np.concatenate(parts, axis=-1).astype(np.float32)}
    if cfg.channel_action == "joint":
        actions[CHANNEL_AGENT] = np.sum(channel * (cfg.num_channels + 1) ** np.arange(n), axis=-1)
    else:
        actions[CHANNEL_AGENT] = channel.astype(np.int64)
    if sim.layout == "triple":
        actions[POWER_AGENT] = np.ones((b, n), dtype=np.float32)
    return actions


def spread_channels(remaining_bits: np.ndarray, num_channels: int) -> np.ndarray:
    """(B, N) channels 1..M dealt round-robin over each copy's unfinished users, 0 for finished ones."""
    active = remaining_bits > 0
    rank = np.cumsum(active, axis=-1) - 1
    return np.where(active, rank % num_channels + 1, 0)


def greedy(observations: dict[str, np.ndarray], sim: UAVSemComVector) -> dict[str, np.ndarray]:
    """Fly at full speed toward the data-weighted centroid of unfinished users; P_max; eta*;
    channels dealt round-robin over unfinished users so each channel carries few of them."""
    weights = sim.remaining_bits
    total = np.maximum(weights.sum(axis=-1, keepdims=True), 1e-12)
    centroid = np.einsum("bn,bnk->bk", weights, sim.users_xy_m) / total
    return normalised_actions(sim, spread_channels(weights, sim.config.num_channels), centroid - sim.uav_xy_m)


def hover(observations: dict[str, np.ndarray], sim: UAVSemComVector) -> dict[str, np.ndarray]:
    """Stay at the start position; P_max; eta*; round-robin channels over unfinished users."""
    return normalised_actions(sim, spread_channels(sim.remaining_bits, sim.config.num_channels),
                              np.zeros_like(sim.uav_xy_m))


def make_random(seed: int | None = None) -> Policy:
    """Uniformly random actions from each agent's action space, from its own generator."""
    rng = np.random.default_rng(seed)

    def random_policy(observations: dict[str, np.ndarray], sim: UAVSemComVector) -> dict[str, np.ndarray]:
        actions: dict[str, np.ndarray] = {}
        for agent in sim.agents:
            space = sim.action_space(agent)
            if hasattr(space, "nvec"):
                actions[agent] = rng.integers(0, space.nvec, size=(sim.num_envs, *space.shape))
            elif hasattr(space, "n"):
                actions[agent] = rng.integers(0, space.n, size=sim.num_envs)
            else:
                actions[agent] = rng.uniform(-1.0, 1.0, size=(sim.num_envs, *space.shape)).astype(np.float32)
        return actions

    return random_policy


BASELINES: dict[str, Callable[[int | None], Policy]] = {
    "greedy": lambda seed: greedy,
    "hover": lambda seed: hover,
    "random": make_random,
}


def mission_time_lower_bound_s(config: EnvConfig) -> float:
    """A lower bound on the expected mission time (documented in docs/model.md).

    Idealised: every user at distance H from the UAV at once (the closest possible), P_max,
    mean fading E|g|^2 = 1 inside log2 (Jensen: E log2(1+X) <= log2(1+E X)), and users split evenly
    over the M channels, which maximises sum_m log2(1 + k_m a) for concave log (sum k_m = N). A channel's
    NOMA sum rate is B log2(1 + sum p Gamma), so the system delivers at most
    M B log2(1 + N a / M) bit/s, with a = P_max beta_0 H^-alpha / sigma^2; and one user alone gets at most
    B log2(1 + a). Since the expected throughput of every slot, given the past, is at most that
    rate, E[T] >= T_lb = max(N U / sum rate, U / single-user rate) (optional stopping).
    """
    cfg = config
    a = cfg.max_power_w * cfg.ref_gain * cfg.uav_height_m ** (-cfg.path_loss_exponent) / cfg.noise_power_w
    n, m = cfg.num_users, cfg.num_channels
    channels_used = min(n, m)
    sum_rate = channels_used * cfg.bandwidth_hz * math.log2(1.0 + n * a / channels_used)
    single_rate = cfg.bandwidth_hz * math.log2(1.0 + a)
    return max(n * cfg.data_bits / sum_rate, cfg.data_bits / single_rate)
