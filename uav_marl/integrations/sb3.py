"""Stable-Baselines3 ``VecEnv`` of the centralised view over the batched simulator.

Stable-Baselines3 takes its own ``VecEnv`` class, not Gymnasium's ``VectorEnv``. :class:`UAVSemComVecEnv`
is that class over :class:`uav_marl.gym_vector.CentralisedVectorEnv`: B copies in one call, with
SB3's conventions, so ``PPO("MlpPolicy", UAVSemComVecEnv(B))`` trains on them directly.

- ``seed(s)`` then ``reset()``: copy i gets seed s + i (SB3's rule, Gymnasium's), so it follows the
  episodes of a single ``CentralisedEnv(flatten=True)`` reset with seed s + i, as a ``DummyVecEnv``
  of B such envs does (tests/test_sb3_vec_env.py).
- ``step_wait`` returns (obs, rewards, dones, infos) with ``dones = terminated | truncated``; a
  finished copy is reset in the same step and its info dict holds ``terminal_observation``,
  ``TimeLimit.truncated`` and the episode's ``mission_time_s`` and ``success`` (pass
  ``info_keywords=("mission_time_s", "success")`` to SB3's ``VecMonitor`` to log them); the other
  copies' info dicts are empty (the per-step info arrays stay in ``last_infos``, Gymnasium's layout).
- ``get_attr`` / ``env_method`` reach the one batched env: a method acts on every copy at once
  (``env_method("set_data_fraction", 0.5)``: the data curriculum), so ``indices`` must select all.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from uav_marl.gym_vector import CentralisedVectorEnv


class UAVSemComVecEnv(VecEnv):
    """B copies of the flat centralised view as one SB3 ``VecEnv`` (see the module docstring).

    Args:
        num_envs: B.
        layout: 'hybrid', 'ep' or 'triple'.
        **kwargs: the other arguments of :class:`~uav_marl.gym_vector.CentralisedVectorEnv`
            (``config``, ``observation``, ``engine``, ``num_threads``, ``curriculum``, EnvConfig fields).
    """

    def __init__(self, num_envs: int = 1, layout: str = "hybrid", **kwargs: Any) -> None:
        self.venv = CentralisedVectorEnv(num_envs, layout, **kwargs)
        self.last_infos: dict[str, Any] = {}
        self._actions: np.ndarray | None = None
        super().__init__(self.venv.num_envs, self.venv.single_observation_space, self.venv.single_action_space)

    def reset(self) -> np.ndarray:
        seeds = self._seeds
        if any(s is None for s in seeds) and any(s is not None for s in seeds):
            raise ValueError(f"seeds: either every copy is seeded or none, got {seeds}")
        obs, self.last_infos = self.venv.reset(seed=None if seeds[0] is None else [int(s) for s in seeds])
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        actions, self._actions = self._actions, None
        obs, rewards, terminated, truncated, infos = self.venv.step(actions)
        self.last_infos = infos
        dones = terminated | truncated
        out: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            final = infos["final_info"]
            for i in np.flatnonzero(dones):
                out[i] = {"terminal_observation": infos["final_obs"][i],
                          "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                          "mission_time_s": float(final["mission_time_s"][i]), "success": bool(final["success"][i])}
        return obs, rewards.astype(np.float32), dones, out

    def close(self) -> None:
        self.venv.close()

    # The copies share one env object: attributes and methods are that object's -------------------
    def _all_copies(self, indices: Any) -> int:
        selected = list(self._get_indices(indices))
        if sorted(selected) != list(range(self.num_envs)):
            raise ValueError(f"indices: the {self.num_envs} copies are one batched env; select all of them "
                             f"(indices=None), got {indices!r}")
        return len(selected)

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self.venv, attr_name)] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        self._all_copies(indices)
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        count = self._all_copies(indices)
        return [getattr(self.venv, method_name)(*method_args, **method_kwargs)] * count

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(list(self._get_indices(indices)))

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs
