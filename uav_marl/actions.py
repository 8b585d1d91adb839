"""The action codec: from physical decisions to the normalised actions of every agent (for
non-learning policies), the joint channel code, and channels read from values in [-1, 1] (for the
SuperSuit adapter and the Gymnasium view).

A policy is a callable ``policy(observations, sim) -> actions``: it receives each agent's (B, obs)
observations and the :class:`~uav_marl.vector.UAVSemComVector` and returns each agent's normalised
(B, ...) action.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from uav_marl import physics
from uav_marl.config import EnvConfig

if TYPE_CHECKING:  # the simulator decodes its actions with this module
    from uav_marl.vector import UAVSemComVector

# The agents: the keys of every action and observation mapping (uav_marl.vector re-exports them).
CHANNEL_AGENT = "channel_agent"
CONTINUOUS_AGENT = "continuous_agent"
POWER_AGENT = "power_agent"

Policy = Callable[[dict[str, np.ndarray], "UAVSemComVector"], dict[str, np.ndarray]]


# Normalised actions in [-1, 1] <-> physical decisions: the simulator decodes with the first of each
# pair (its compiled kernel repeats the decoding in numba), the non-learning policies encode with the
# second.
def eta_from_action(action: np.ndarray, eta_min: float) -> np.ndarray:
    """Model scale in [eta_min, 1] of an action in [-1, 1]."""
    return eta_min + 0.5 * (action + 1.0) * (1.0 - eta_min)


def action_from_eta(eta: float, eta_min: float) -> float:
    # eta_min = 1 leaves one model scale: every eta action maps to it.
    eta_span = 1.0 - eta_min
    return 2.0 * (eta - eta_min) / eta_span - 1.0 if eta_span > 0 else 0.0


def power_from_action(action: np.ndarray, max_power_w: float) -> np.ndarray:
    """Transmit power in [0, P_max] W of an action in [-1, 1]."""
    return 0.5 * (action + 1.0) * max_power_w


def action_from_power(power_w: np.ndarray, max_power_w: float) -> np.ndarray:
    return 2.0 * np.asarray(power_w) / max_power_w - 1.0


def move_from_action(action: np.ndarray, max_move_m: float) -> np.ndarray:
    """UAV displacement per axis in [-V_max t_slot, V_max t_slot] m of an action in [-1, 1]."""
    return action * max_move_m


def action_from_move(move_m: np.ndarray, max_move_m: float) -> np.ndarray:
    """The action of a displacement, clipped to what one slot allows."""
    # Clipped before the division, which a tiny max_move_m would otherwise overflow.
    return (np.clip(move_m, -max_move_m, max_move_m) / max_move_m if max_move_m > 0
            else np.zeros_like(move_m))


def joint_channel_indices(code: np.ndarray, num_users: int, num_channels: int) -> np.ndarray:
    """(B, N) channel indices of (B,) joint codes: user 1 is the least significant base-(M+1) digit."""
    return (code[:, None] // (num_channels + 1) ** np.arange(num_users)) % (num_channels + 1)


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


def _full_scale_energy_j(config: EnvConfig) -> float:
    return float(physics.computation_energy_j(1.0, *config.energy_args))


def model_scale_utility(eta: np.ndarray, config: EnvConfig) -> np.ndarray:
    """Per-bit utility of model scale ``eta`` at the config's lambda (physics.model_scale_utility)."""
    return physics.model_scale_utility(eta, config.quality_weight, config.quality_weights,
                                       _full_scale_energy_j(config))


def best_model_scale(config: EnvConfig) -> float:
    """eta* maximising the per-bit utility at the config's lambda (see physics.optimal_model_scale)."""
    return physics.optimal_model_scale(config.quality_weight, config.quality_weights, _full_scale_energy_j(config),
                                       config.eta_min)


def normalised_actions(sim: UAVSemComVector, channel: np.ndarray, move_m: np.ndarray,
                       power_w: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Actions for every agent of ``sim``'s layout, at eta*, from channels, moves and (B, N) powers in W
    (P_max when None; ignored by the 'ep' layout, which transmits at P_max)."""
    cfg, layout = sim.config, sim.layout_spec
    b, n = sim.num_envs, cfg.num_users
    power_action = np.ones((b, n)) if power_w is None else action_from_power(power_w, cfg.max_power_w)
    continuous = np.empty((b, layout.continuous_action_size(n)), np.float32)
    continuous[:, layout.eta_entries(n)] = action_from_eta(best_model_scale(cfg), cfg.eta_min)
    continuous[:, layout.move_entries(n)] = action_from_move(move_m, cfg.max_move_m)
    actions = {CONTINUOUS_AGENT: continuous}
    for agent, entries in layout.power_entries(n).items():
        if agent not in actions:  # the power agent
            actions[agent] = np.empty((b, n), np.float32)
        actions[agent][:, entries] = power_action
    if cfg.channel_action == "joint":
        actions[CHANNEL_AGENT] = joint_channel_code(channel, cfg.num_channels)
    else:
        actions[CHANNEL_AGENT] = channel.astype(np.int64)
    return actions
