"""Non-learning policies: greedy, hover, random and (from :mod:`uav_marl.planning`) the planner.

A policy is a callable ``policy(observations, sim) -> actions``: it receives each agent's (B, obs)
observations and the :class:`~uav_marl.vector.UAVSemComVector` (baselines read its true state,
which a learner does not see) and returns each agent's normalised (B, ...) action.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from uav_marl.actions import Policy, normalised_actions
from uav_marl.planning import make_planner
from uav_marl.vector import UAVSemComVector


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
    "planner": make_planner,
    "hover": lambda seed: hover,
    "random": make_random,
}
