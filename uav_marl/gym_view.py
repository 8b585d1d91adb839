"""Gymnasium single-agent view: one centralised controller chooses every agent's action.

Single-agent libraries (Stable-Baselines3, CleanRL scripts, ...) can train a centralised baseline
on the same system as the multi-agent learners. :class:`CentralisedEnv` wraps the PettingZoo
``ParallelEnv`` (:func:`uav_marl.parallel_env`), so dynamics, seeding, infos and rendering are the
env's own.

**Observation.** ``observation="state"`` (default): the global state ``state()`` of the env spec,
``Box(-1, 1, (N + N*M + 2 + 2N + 1,), float32)`` = {U_res, h, x_uav, y_uav, users, time}.
``observation="concat"``: every agent's own observation concatenated in ``possible_agents`` order.

**Action.** ``flatten=False`` (default): ``Dict({agent: agent's action space})``, e.g. in
``hybrid`` ``{"channel_agent": MultiDiscrete([M+1]*N), "continuous_agent": Box(-1, 1, (2N+2,))}``.
``flatten=True``: one ``Box(-1, 1, (N + sum of the Box agents' sizes,), float32)``: the first N
entries are the users' channels, entry n cut into M + 1 equal bins of [-1, 1]
(``I_n = min(floor((x_n + 1) / 2 * (M + 1)), M)``, the lowest bin 0 = not scheduled, as in
:mod:`uav_marl.wrappers`; with ``channel_action="joint"`` the N indices are encoded into the joint
code), then the continuous agent's entries, then (``triple``) the power agent's, all unchanged.

**Reward.** The continuous agent's reward: the shared per-slot reward r_time + r_u (+ r_fail on
the truncating step) plus the out-of-area penalty of a move that would leave the area, so the
return is the objective U-hat - T of eq. (10) minus the penalties. (Summing the agents' rewards
would count the shared part once per agent.)

**Episode end and infos.** ``terminated`` when all data is delivered, ``truncated`` at T_max; the
info dict is the env's (the same for every agent), with ``mission_time_s`` and ``success`` at the
last step.

``gymnasium.make("uav_marl/UAVSemComCentral-v0", layout=..., flatten=...)`` builds it too, once
``uav_marl`` is imported (or, without an import, ``gymnasium.make("uav_marl:uav_marl/UAVSemComCentral-v0")``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from uav_marl.actions import box_to_index, joint_channel_code
from uav_marl.config import EnvConfig
from uav_marl.env import UAVSemComEnv
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT

GYM_ID = "uav_marl/UAVSemComCentral-v0"
OBSERVATIONS = ("state", "concat")


class FlatActionCodec:
    """The flat ``Box`` action of the centralised view and its decoding into every agent's action,
    for a batch of B actions at once (the rule of the module docstring).

    Args:
        agent_spaces: the agents' action spaces (channel agent first), as the env's.
        num_users: N.
        num_channels: M.
    """

    def __init__(self, agent_spaces: spaces.Dict, num_users: int, num_channels: int) -> None:
        self.agents = tuple(agent_spaces.keys())
        self._n, self._m = num_users, num_channels
        self._joint = isinstance(agent_spaces[CHANNEL_AGENT], spaces.Discrete)
        self._box_agents = [a for a in self.agents if a != CHANNEL_AGENT]
        self._box_sizes = [int(agent_spaces[a].shape[0]) for a in self._box_agents]
        self.space = spaces.Box(-1.0, 1.0, (num_users + sum(self._box_sizes),), np.float32)
        self._channel_bins = np.full(num_users, num_channels + 1, dtype=np.int64)

    def decode(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """Each agent's (B, ...) action of (B, D) flat actions: channel indices (or the joint code)
        as int64, the Box agents' entries as float32 (the env clips them)."""
        flat = np.asarray(flat, dtype=np.float64)
        if flat.ndim != 2 or flat.shape[1] != self.space.shape[0]:
            raise ValueError(f"action has shape {flat.shape}; expected (B, {self.space.shape[0]})")
        n = self._n
        channel_part = flat[:, :n]
        if not np.all(np.isfinite(channel_part)):
            copy, bad = (int(i) for i in np.argwhere(~np.isfinite(channel_part))[0])
            raise ValueError(f"action index {bad} (user {bad}'s channel) is {channel_part[copy, bad]} (copy {copy}); "
                             f"NaN and inf are not allowed")
        channels = box_to_index(channel_part, self._channel_bins)
        out: dict[str, np.ndarray] = {CHANNEL_AGENT: joint_channel_code(channels, self._m) if self._joint
                                      else channels}
        start = n
        for agent, size in zip(self._box_agents, self._box_sizes, strict=True):
            out[agent] = flat[:, start:start + size].astype(np.float32)
            start += size
        return out


class CentralisedEnv(gym.Env):
    """A ``gymnasium.Env`` over all agents of a layout (see the module docstring).

    Args:
        layout: 'hybrid', 'ep' or 'triple'.
        config: an :class:`EnvConfig`, a mapping or None; keyword overrides as for ``parallel_env``.
        flatten: one Box action instead of a Dict of the agents' actions.
        observation: 'state' (global state) or 'concat' (the agents' observations).
        render_mode: None, 'human', 'rgb_array' or 'ansi' (the env's renderer).
    """

    metadata = {"render_modes": ["human", "rgb_array", "ansi"], "render_fps": 4}

    def __init__(self, layout: str = "hybrid", config: EnvConfig | dict | None = None, *, flatten: bool = False,
                 observation: str = "state", render_mode: str | None = None, **overrides: Any) -> None:
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation: {observation!r} is not allowed; expected one of {OBSERVATIONS}")
        self.env = UAVSemComEnv(layout=layout, render_mode=render_mode, config=config, **overrides)
        self.config = self.env.config
        self.layout = layout
        self.flatten = bool(flatten)
        self.observation_mode = observation
        self.render_mode = render_mode
        self.agents = tuple(self.env.possible_agents)
        if observation == "state":
            self.observation_space = self.env.state_space
        else:
            parts = [self.env.observation_space(a) for a in self.agents]
            low = np.concatenate([p.low for p in parts]).astype(np.float32)
            high = np.concatenate([p.high for p in parts]).astype(np.float32)
            self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.dict_action_space = spaces.Dict({a: self.env.action_space(a) for a in self.agents})
        self.codec = FlatActionCodec(self.dict_action_space, self.config.num_users, self.config.num_channels)
        self.action_space = self.codec.space if self.flatten else self.dict_action_space
        self._done = True

    # Actions -----------------------------------------------------------------------------------
    def unflatten_action(self, action: np.ndarray) -> dict[str, np.ndarray | int]:
        """The env's per-agent actions from a flat Box action (see the module docstring)."""
        flat = np.asarray(action, dtype=np.float64).reshape(-1)
        if flat.shape != self.codec.space.shape:
            raise ValueError(f"action has shape {flat.shape}; expected {self.codec.space.shape}")
        batched = self.codec.decode(flat[None])
        return {agent: (int(value[0]) if value.ndim == 1 else value[0]) for agent, value in batched.items()}

    def to_env_actions(self, action: Any) -> dict[str, Any]:
        if self.flatten:
            return self.unflatten_action(action)
        if not isinstance(action, dict):
            raise ValueError(f"action must be a dict over {list(self.agents)} (or use flatten=True)")
        return dict(action)  # the env names a missing, unknown or malformed agent action

    # Observations ------------------------------------------------------------------------------
    def _observation(self, per_agent: dict[str, np.ndarray]) -> np.ndarray:
        if self.observation_mode == "state":
            return self.env.state().astype(np.float32, copy=False)
        return np.concatenate([per_agent[a] for a in self.agents]).astype(np.float32, copy=False)

    # Gymnasium API -----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        obs, _ = self.env.reset(seed=seed, options=options)
        self._done = False
        return self._observation(obs), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        obs, rewards, terminations, truncations, infos = self.env.step(self.to_env_actions(action))
        terminated = bool(terminations[CONTINUOUS_AGENT])
        truncated = bool(truncations[CONTINUOUS_AGENT])
        self._done = terminated or truncated
        return (self._observation(obs), float(rewards[CONTINUOUS_AGENT]), terminated, truncated,
                dict(infos[CONTINUOUS_AGENT]))

    def render(self) -> np.ndarray | str | None:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def centralised_env(layout: str = "hybrid", config: EnvConfig | dict | None = None, *, flatten: bool = False,
                    observation: str = "state", render_mode: str | None = None, **overrides: Any) -> CentralisedEnv:
    """The single-agent view; ``overrides`` are EnvConfig field names."""
    return CentralisedEnv(layout, config, flatten=flatten, observation=observation, render_mode=render_mode,
                          **overrides)


def register() -> None:
    """Register :data:`GYM_ID` with gymnasium (``import uav_marl`` does it; idempotent)."""
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="uav_marl.gym_view:CentralisedEnv")
