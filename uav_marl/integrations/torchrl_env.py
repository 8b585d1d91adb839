"""TorchRL environment over the batched simulator: B copies in one ``EnvBase`` with ``batch_size=[B]``.

:class:`UAVSemComTorchRLEnv` is laid out as TorchRL's VMAS environment is (and as its
``PettingZooWrapper`` with ``MarlGroupMapType.ONE_GROUP_PER_AGENT`` lays out one env): one group per
agent, each group a nested key holding that agent's entries with a group dimension of 1, so TorchRL's
collectors, its multi-agent modules and its PPO losses (``loss.set_keys(reward=(group, "reward"),
done=(group, "done"), terminated=(group, "terminated"))``) run on it directly.

| key | shape | spec |
|---|---|---|
| `(agent, "observation")` | (B, 1, obs) | `Bounded(-1, 1)` float32, the agent's observation |
| `("channel_agent", "action")` | (B, 1, N) | `Categorical(M + 1)` int64, user n's channel 0..M |
| the same, `channel_action="joint"` | (B, 1) | `Categorical((M+1)^N)` int64, the joint code |
| `("continuous_agent", "action")`, `("power_agent", "action")` | (B, 1, D) | `Bounded(-1, 1)` float32 |
| `(agent, "reward")` | (B, 1, 1) | float32, the agent's reward |
| `"done"`, `"terminated"`, `"truncated"` | (B, 1) | bool; the same under every group, (B, 1, 1) |
| `"state"` | (B, S) | `Bounded(-1, 1)` float32, the global state (for centralised critics) |
| `"mission_time_s"`, `"success"` | (B, 1) | float32 elapsed s, bool all data delivered (at a done step: the result) |

Episodes: copy i follows exactly the episodes of a single ParallelEnv seeded s + i
(``set_seed(s)`` or ``reset(seed=s)``; tests/test_torchrl_env.py). A finished copy is not reset inside
``step``: TorchRL resets it (``_reset`` with a partial mask, as its collectors and ``rollout`` do);
resetting a running copy is allowed too. Each copy continues its own generator across resets.

The data curriculum: ``set_data_fraction`` / ``data_fraction``, or ``curriculum=DataCurriculum(
budget_steps=...)`` to follow it from the env's own step count (B per step); see uav_marl.curriculum.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from uav_marl.config import EnvConfig
from uav_marl.curriculum import CurriculumClock, DataCurriculum
from uav_marl.env import make_config
from uav_marl.vector import UAVSemComVector

DONE_KEYS = ("done", "terminated", "truncated")


def _box_spec(space: spaces.Box) -> Bounded:
    """The spec of one agent's Box with the group dimension of 1 in front."""
    return Bounded(low=torch.as_tensor(space.low)[None], high=torch.as_tensor(space.high)[None],
                   shape=(1, *space.shape), dtype=torch.float32)


def _action_spec(space: spaces.Space) -> Bounded | Categorical:
    if isinstance(space, spaces.Box):
        return _box_spec(space)
    if isinstance(space, spaces.Discrete):
        return Categorical(n=int(space.n), shape=(1,), dtype=torch.int64)
    return Categorical(n=int(space.nvec[0]), shape=(1, len(space.nvec)), dtype=torch.int64)


def _flag_spec(shape: tuple[int, ...]) -> Categorical:
    return Categorical(n=2, shape=shape, dtype=torch.bool)


class UAVSemComTorchRLEnv(EnvBase):
    """B copies of the system as one TorchRL env (see the module docstring).

    Args:
        num_envs: B.
        layout: 'hybrid', 'ep' or 'triple'.
        config: an :class:`EnvConfig`, a mapping of its fields or None; keyword ``overrides`` as for
            ``parallel_env``.
        device: where the tensors are put (the simulator runs on the CPU).
        engine, num_threads: the simulator's (:class:`~uav_marl.vector.UAVSemComVector`).
        curriculum: a :class:`~uav_marl.curriculum.DataCurriculum` with ``budget_steps``, or None.
    """

    def __init__(self, num_envs: int = 1, layout: str = "hybrid", config: EnvConfig | dict | None = None, *,
                 device: str | torch.device = "cpu", engine: str = "kernel", num_threads: int = 1,
                 curriculum: DataCurriculum | None = None, **overrides: Any) -> None:
        env_config = make_config(config, **overrides)
        core = UAVSemComVector(num_envs, layout, env_config, autoreset=False, engine=engine, num_threads=num_threads)
        super().__init__(device=device, batch_size=torch.Size([core.num_envs]))
        self.core, self.config, self.layout = core, env_config, layout
        self.agents = core.agents
        self.group_map = {agent: [agent] for agent in self.agents}
        self.clock = CurriculumClock(curriculum, core) if curriculum is not None else None
        self._pending_seed: int | None = None
        self._observations: dict[str, np.ndarray] | None = None
        self._make_specs()

    def _make_specs(self) -> None:
        observation = Composite({agent: Composite({"observation": _box_spec(self.core.observation_space(agent))},
                                                  shape=(1,)) for agent in self.agents})
        observation["state"] = Bounded(low=-1.0, high=1.0, shape=self.core.state_space.shape, dtype=torch.float32)
        observation["mission_time_s"] = Unbounded(shape=(1,), dtype=torch.float32)
        observation["success"] = _flag_spec((1,))
        self.full_observation_spec_unbatched = observation
        self.full_action_spec_unbatched = Composite({
            agent: Composite({"action": _action_spec(self.core.action_space(agent))}, shape=(1,))
            for agent in self.agents})
        self.full_reward_spec_unbatched = Composite({
            agent: Composite({"reward": Unbounded(shape=(1, 1), dtype=torch.float32)}, shape=(1,))
            for agent in self.agents})
        done = Composite({key: _flag_spec((1,)) for key in DONE_KEYS})
        for agent in self.agents:
            done[agent] = Composite({key: _flag_spec((1, 1)) for key in DONE_KEYS}, shape=(1,))
        self.full_done_spec_unbatched = done

    # Curriculum ---------------------------------------------------------------------------------
    @property
    def data_fraction(self) -> float:
        return self.core.data_fraction

    def set_data_fraction(self, fraction: float) -> None:
        """U of every copy's episodes from now on, as a fraction of ``config.data_bits``."""
        self.core.set_data_fraction(fraction)

    # EnvBase ----------------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        # Applied at the next full reset, so that copy i's first episode is that of seed s + i.
        self._pending_seed = None if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, seed: int | None = None, **kwargs: Any
               ) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        if mask is None or mask.all() or self._observations is None:
            seed = self._pending_seed if seed is None else int(seed)
            self._pending_seed = None
            self._observations, _ = self.core.reset(seed=seed)
        elif mask.any():
            rows = np.flatnonzero(mask)
            fresh = self.core.reset_copies(rows)
            self._observations = {agent: obs.copy() for agent, obs in self._observations.items()}
            for agent, obs in fresh.items():
                self._observations[agent][rows] = obs
        b = self.core.num_envs
        return self._output(self._observations, None, np.zeros(b, bool), np.zeros(b, bool), np.zeros(b, np.float32),
                            np.zeros(b, bool))

    def _reset_mask(self, tensordict: TensorDictBase | None) -> np.ndarray | None:
        """The copies to reset: any of the ``_reset`` entries (root or per group), None for all."""
        if tensordict is None:
            return None
        masks = [tensordict.get(key) for key in self.reset_keys if key in tensordict.keys(True)]
        if not masks:
            return None
        mask = torch.zeros(self.batch_size, dtype=torch.bool)
        for value in masks:
            mask |= value.reshape(self.batch_size[0], -1).any(-1).cpu()
        return mask.numpy()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = {agent: tensordict.get((agent, "action")).squeeze(1).cpu().numpy() for agent in self.agents}
        obs, rewards, terminated, truncated, info = self.core.step(actions)
        self._observations = obs
        if self.clock is not None:
            self.clock.advance(self.core.num_envs)
        return self._output(obs, rewards, terminated, truncated, info["mission_time_s"], terminated.copy())

    def _output(self, obs: dict[str, np.ndarray], rewards: dict[str, np.ndarray] | None, terminated: np.ndarray,
                truncated: np.ndarray, mission_time_s: np.ndarray, success: np.ndarray) -> TensorDictBase:
        b = self.core.num_envs
        flags = {"terminated": torch.from_numpy(terminated).reshape(b, 1),
                 "truncated": torch.from_numpy(truncated).reshape(b, 1)}
        flags["done"] = flags["terminated"] | flags["truncated"]
        group_flags = {key: value.unsqueeze(1) for key, value in flags.items()}
        out: dict[str, Any] = dict(flags)
        for agent in self.agents:
            group = {"observation": torch.from_numpy(obs[agent]).unsqueeze(1), **group_flags}
            if rewards is not None:
                group["reward"] = torch.from_numpy(rewards[agent].astype(np.float32)).reshape(b, 1, 1)
            out[agent] = TensorDict(group, batch_size=(b, 1), device=self.device)
        out["state"] = torch.from_numpy(self.core.state())
        out["mission_time_s"] = torch.from_numpy(mission_time_s.astype(np.float32)).reshape(b, 1)
        out["success"] = torch.from_numpy(success).reshape(b, 1)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)
