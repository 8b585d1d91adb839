"""The simulator's spaces: each agent's observation and action space and the global state's, from
an EnvConfig and a Layout, and the fixed user placement (uav_marl.env's spec lists what each entry is)."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from uav_marl.actions import CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT
from uav_marl.config import EnvConfig
from uav_marl.layout import Layout


def observation_sizes(config: EnvConfig) -> dict[str, int]:
    """Length of each agent's observation vector and of the global state."""
    n, m = config.num_users, config.num_channels
    time = int(config.observe_time)
    positions = 2 * n if config.observes_positions else 0
    return {
        CHANNEL_AGENT: n + n * m + time,
        CONTINUOUS_AGENT: n + n * m + 2 + positions + time,
        POWER_AGENT: n + n * m + 2 + positions + time,
        "state": n + n * m + 2 + 2 * n + 1,
    }


def build_spaces(config: EnvConfig, layout: Layout) -> tuple[dict[str, spaces.Space], dict[str, spaces.Space],
                                                             spaces.Box]:
    """Observation spaces, action spaces (per agent) and the state space, built once per env."""
    n, m = config.num_users, config.num_channels
    sizes = observation_sizes(config)
    obs_spaces: dict[str, spaces.Space] = {}
    act_spaces: dict[str, spaces.Space] = {}
    for agent in layout.agents:
        obs_spaces[agent] = spaces.Box(-1.0, 1.0, (sizes[agent],), np.float32)
    if config.channel_action == "joint":
        act_spaces[CHANNEL_AGENT] = spaces.Discrete((m + 1) ** n)
    else:
        act_spaces[CHANNEL_AGENT] = spaces.MultiDiscrete(np.full(n, m + 1, dtype=np.int64))
    act_spaces[CONTINUOUS_AGENT] = spaces.Box(-1.0, 1.0, (layout.continuous_action_size(n),), np.float32)
    if layout.has_power_agent:
        act_spaces[POWER_AGENT] = spaces.Box(-1.0, 1.0, (n,), np.float32)
    state_space = spaces.Box(-1.0, 1.0, (sizes["state"],), np.float32)
    return obs_spaces, act_spaces, state_space


def fixed_user_positions(config: EnvConfig) -> np.ndarray:
    """(N, 2) user positions in m: the explicit ones, or a uniform draw from ``placement_seed``."""
    if config.user_positions_m is not None:
        return np.asarray(config.user_positions_m, dtype=np.float64)
    rng = np.random.default_rng(config.placement_seed)
    return rng.uniform(0.0, config.area_size_m, size=(config.num_users, 2))
