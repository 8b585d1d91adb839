"""SuperSuit adapter: one observation Box and one action Box shared by every agent.

SuperSuit's ``pettingzoo_env_to_vec_env_v1`` turns a ParallelEnv into a vector env whose sub-envs
are the agents, so every agent must have the same observation space and the same action space. Our
agents do not: the channel agent acts in ``MultiDiscrete([M+1] * N)`` (or ``Discrete((M+1)^N)``),
the continuous and power agents in ``Box(-1, 1)`` of different lengths, and their observations have
different lengths. :func:`homogenize` wraps the env (a PettingZoo ``BaseParallelWrapper``) so that:

**Observations.** Each agent's observation is zero-padded at the end to the longest observation,
``D_obs`` entries (SuperSuit's own ``homogenize_ops``, as in ``pad_observations_v0``); with
``agent_indicator=True`` (default) a one-hot agent id of ``len(possible_agents)`` entries is
appended, 1 at the agent's position in ``possible_agents`` (SuperSuit's ``agent_indicator`` utils,
as in ``agent_indicator_v0``). The shared space is ``Box(low, 1, (D_obs + K,), float32)`` with
``low = -1`` on the padded observation and ``0`` on the indicator.

**Actions.** The shared action space is ``Box(-1, 1, (D_act,), float32)``, where ``D_act`` is the
largest number of entries any agent needs. Each agent reads the first entries it needs and ignores
the rest:

- a ``Box`` agent (continuous, power) takes its first ``k`` entries unchanged (the env clips values
  outside [-1, 1], as it documents);
- the channel agent takes its first N entries ``x_n``; each is clipped to [-1, 1] and mapped to
  user n's channel ``I_n = min(floor((x_n + 1) / 2 * (M + 1)), M)``: [-1, 1] is cut into M + 1 equal
  bins, the lowest meaning 0 = not scheduled and the highest channel M. With ``channel_action="joint"``
  the N indices are encoded as the env's joint code ``sum_n I_n (M+1)^(n-1)``. Any other
  ``MultiDiscrete(nvec)`` maps entry k to ``nvec[k]`` bins the same way, a plain ``Discrete(n)``
  its first entry to ``n`` bins.

NaN or inf in a channel action raises ValueError naming the agent and the index (the env does the
same for the Box agents). The wrapped env keeps ``state()``, ``state_space``, ``render()`` and the
infos of the original.

Typical use::

    import supersuit as ss
    from uav_marl import parallel_env
    from uav_marl.wrappers import homogenize

    vec = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(homogenize(parallel_env())),
                                num_vec_envs=4, num_cpus=0, base_class="gymnasium")

or :func:`supersuit_vec_env`, which does exactly that.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from uav_marl.actions import box_to_index, joint_channel_code

__all__ = ["HomogenizedParallelEnv", "homogenize", "supersuit_vec_env"]


class HomogenizedParallelEnv(BaseParallelWrapper):
    """A ParallelEnv whose agents share one observation Box and one action Box (see the module doc).

    Args:
        env: the ParallelEnv to wrap (e.g. ``uav_marl.parallel_env(...)``).
        agent_indicator: append a one-hot agent id to every observation.
    """

    def __init__(self, env: ParallelEnv, agent_indicator: bool = True) -> None:
        # Imported here, not at module level: importing uav_marl (and gym_view, which needs only
        # box_to_index) must work without SuperSuit, which only the dev extra installs.
        from supersuit.utils import agent_indicator as indicator_ops
        from supersuit.utils.action_transforms import homogenize_ops

        super().__init__(env)
        self._pad_observation = homogenize_ops.homogenize_observations
        self._append_indicator = indicator_ops.change_observation
        self.agent_indicator = bool(agent_indicator)
        agents = list(env.possible_agents)
        obs_spaces = [env.observation_space(a) for a in agents]
        for agent, space in zip(agents, obs_spaces, strict=True):
            if not (isinstance(space, spaces.Box) and len(space.shape) == 1):
                raise ValueError(f"{agent}: homogenize needs 1-D Box observations, got {space}")
        homogenize_ops.check_homogenize_spaces(obs_spaces)
        self._padded_obs_space = homogenize_ops.homogenize_spaces(obs_spaces)
        self._indicator_map = indicator_ops.get_indicator_map(agents, False)
        if self.agent_indicator:
            self._obs_space = indicator_ops.change_obs_space(self._padded_obs_space, len(agents))
        else:
            self._obs_space = self._padded_obs_space
        # How many leading entries of the shared action each agent reads, and how to decode them.
        self._decoders: dict[Any, tuple[str, Any]] = {}
        width = 1
        for agent in agents:
            kind, arg, size = self._decoder_for(env.action_space(agent))
            self._decoders[agent] = (kind, arg)
            width = max(width, size)
        self._act_space = spaces.Box(-1.0, 1.0, (width,), np.float32)

    def _decoder_for(self, space: spaces.Space) -> tuple[str, Any, int]:
        if isinstance(space, spaces.Box):
            if len(space.shape) != 1:
                raise ValueError(f"homogenize needs 1-D Box actions, got {space}")
            return "box", space.shape[0], space.shape[0]
        if isinstance(space, spaces.MultiDiscrete):
            nvec = np.asarray(space.nvec, dtype=np.int64)
            if nvec.ndim != 1:
                raise ValueError(f"homogenize needs a 1-D MultiDiscrete, got {space}")
            return "multidiscrete", nvec, nvec.size
        if isinstance(space, spaces.Discrete):
            config = getattr(self.env.unwrapped, "config", None)
            if config is not None and getattr(config, "channel_action", None) == "joint":
                n, m = config.num_users, config.num_channels
                if (m + 1) ** n != space.n:
                    raise ValueError(f"joint channel space {space} does not match (M+1)^N = {(m + 1) ** n}")
                return "joint", (n, m + 1), n
            return "discrete", int(space.n), 1
        raise ValueError(f"homogenize supports Box, MultiDiscrete and Discrete actions, got {space}")

    # Spaces ------------------------------------------------------------------------------------
    def observation_space(self, agent: Any) -> spaces.Box:
        """The shared observation Box (the same object for every agent and call)."""
        return self._obs_space

    def action_space(self, agent: Any) -> spaces.Box:
        """The shared action Box (the same object for every agent and call)."""
        return self._act_space

    # Translation -------------------------------------------------------------------------------
    def decode_action(self, agent: Any, action: Any) -> Any:
        """The original env's action of ``agent`` for a shared-Box ``action`` (rule in the module doc)."""
        kind, arg = self._decoders[agent]
        arr = np.asarray(action)
        if arr.shape != self._act_space.shape:
            raise ValueError(f"{agent}: action has shape {arr.shape}; expected {self._act_space.shape}")
        if kind == "box":
            return arr[:arg]
        head = np.asarray(arr[: (arg[0] if kind == "joint" else np.size(arg))], dtype=np.float64)
        bad = ~np.isfinite(head)
        if bad.any():
            index = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{agent}: action index {index} is {head[index]}; NaN and inf are not allowed")
        if kind == "multidiscrete":
            return box_to_index(head, arg)
        if kind == "joint":
            _, base = arg
            return np.int64(joint_channel_code(box_to_index(head, base), base - 1))
        return np.int64(box_to_index(head[0], arg))

    def transform_observation(self, agent: Any, observation: np.ndarray) -> np.ndarray:
        """Pad ``observation`` to the shared length and append the agent's one-hot id."""
        padded = self._pad_observation(self._padded_obs_space, observation)
        if self.agent_indicator:
            padded = self._append_indicator(padded, self._padded_obs_space,
                                            (self._indicator_map[agent], len(self._indicator_map)))
        return padded.astype(np.float32, copy=False)

    # ParallelEnv -------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        observations, infos = self.env.reset(seed=seed, options=options)
        return {a: self.transform_observation(a, o) for a, o in observations.items()}, infos

    def step(self, actions: dict[Any, Any]) -> tuple[dict, dict, dict, dict, dict]:
        decoded = {agent: self.decode_action(agent, action) for agent, action in actions.items()}
        observations, rewards, terminations, truncations, infos = self.env.step(decoded)
        observations = {a: self.transform_observation(a, o) for a, o in observations.items()}
        return observations, rewards, terminations, truncations, infos


def homogenize(env: ParallelEnv, agent_indicator: bool = True) -> HomogenizedParallelEnv:
    """Wrap a ParallelEnv so all agents share one observation Box and one action Box.

    The rules (zero padding, one-hot agent id, channel bins) are in this module's docstring. The
    result can be passed to SuperSuit's ``pettingzoo_env_to_vec_env_v1``.
    """
    return HomogenizedParallelEnv(env, agent_indicator=agent_indicator)


def supersuit_vec_env(env: ParallelEnv, num_vec_envs: int = 1, num_cpus: int = 0,
                      base_class: str = "gymnasium", agent_indicator: bool = True) -> Any:
    """``concat_vec_envs_v1(pettingzoo_env_to_vec_env_v1(homogenize(env)), ...)``.

    The vector env has ``num_vec_envs * len(env.possible_agents)`` sub-envs: copy c's agents are
    the entries ``c * K .. c * K + K - 1`` in ``possible_agents`` order.
    """
    import supersuit as ss

    markov = ss.pettingzoo_env_to_vec_env_v1(homogenize(env, agent_indicator=agent_indicator))
    return ss.concat_vec_envs_v1(markov, num_vec_envs, num_cpus=num_cpus, base_class=base_class)
