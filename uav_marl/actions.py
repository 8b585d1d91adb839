"""The action codec: from physical decisions to the normalised actions of every agent (for
non-learning policies), the joint channel code, and channels read from values in [-1, 1] (for the
SuperSuit adapter and the Gymnasium view).

A policy is a callable ``policy(observations, sim) -> actions``: it receives each agent's (B, obs)
observations and the :class:`~uav_marl.vector.UAVSemComVector` and returns each agent's normalised
(B, ...) action.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from uav_marl import physics
from uav_marl.config import EnvConfig
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT, UAVSemComVector

Policy = Callable[[dict[str, np.ndarray], UAVSemComVector], dict[str, np.ndarray]]


def joint_channel_code(channels: np.ndarray, num_channels: int) -> np.ndarray:
    """The ``channel_action="joint"`` action of (..., N) channel indices in 0..M:
    ``sum_n I_n (M+1)^(n-1)``, an integer in [0, (M+1)^N)."""
    channels = np.asarray(channels, dtype=np.int64)
    return np.sum(channels * (num_channels + 1) ** np.arange(channels.shape[-1], dtype=np.int64), axis=-1)


def box_to_index(x: np.ndarray, n: np.ndarray | int) -> np.ndarray:
    """Map values in [-1, 1] to integers 0..n-1 by cutting [-1, 1] into n equal bins.

    ``index = min(floor((clip(x, -1, 1) + 1) / 2 * n), n - 1)``; ``n`` broadcasts against ``x``.
    """
    n = np.asarray(n, dtype=np.int64)
    scaled = np.floor((np.clip(np.asarray(x, dtype=np.float64), -1.0, 1.0) + 1.0) * 0.5 * n)
    return np.minimum(scaled.astype(np.int64), n - 1)


def best_model_scale(config: EnvConfig) -> float:
    """eta* maximising the per-bit utility at the config's lambda (see physics.optimal_model_scale)."""
    full_scale_energy_j = float(physics.computation_energy_j(1.0, *config.energy_args))
    return physics.optimal_model_scale(config.quality_weight, config.quality_weights, full_scale_energy_j,
                                       config.eta_min)


def normalised_actions(sim: UAVSemComVector, channel: np.ndarray, move_m: np.ndarray,
                       power_w: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Actions for every agent of ``sim``'s layout, at eta*, from channels, moves and (B, N) powers in W
    (P_max when None; ignored by the 'ep' layout, which transmits at P_max)."""
    cfg = sim.config
    b, n = sim.num_envs, cfg.num_users
    eta_span = 1.0 - cfg.eta_min
    # eta_min = 1 leaves one model scale: every eta action maps to it.
    eta_action = 2.0 * (best_model_scale(cfg) - cfg.eta_min) / eta_span - 1.0 if eta_span > 0 else 0.0
    # Clipped before the division, which a tiny max_move_m would otherwise overflow.
    move = (np.clip(move_m, -cfg.max_move_m, cfg.max_move_m) / cfg.max_move_m if cfg.max_move_m > 0
            else np.zeros_like(move_m))
    power_action = np.ones((b, n)) if power_w is None else 2.0 * np.asarray(power_w) / cfg.max_power_w - 1.0
    parts = [np.full((b, n), eta_action)]
    if sim.layout == "hybrid":
        parts.append(power_action)
    parts.append(move)
    actions = {CONTINUOUS_AGENT: np.concatenate(parts, axis=-1).astype(np.float32)}
    if cfg.channel_action == "joint":
        actions[CHANNEL_AGENT] = joint_channel_code(channel, cfg.num_channels)
    else:
        actions[CHANNEL_AGENT] = channel.astype(np.int64)
    if sim.layout == "triple":
        actions[POWER_AGENT] = power_action.astype(np.float32)
    return actions
