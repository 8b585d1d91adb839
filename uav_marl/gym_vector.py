"""Gymnasium ``VectorEnv`` of the centralised single-agent view over the batched simulator.

:class:`CentralisedVectorEnv` steps B copies of :class:`uav_marl.gym_view.CentralisedEnv` (with
``flatten=True``) in one call of :class:`~uav_marl.vector.UAVSemComVector`, instead of B Python envs
behind ``gymnasium.vector.SyncVectorEnv``. Copy i follows exactly the episodes of a single
``CentralisedEnv`` reset with seed s + i and given the same actions (tests/test_gym_vector.py).

**Spaces.** ``single_observation_space``, ``single_action_space``: the single view's (the global state
or the agents' observations concatenated; one flat ``Box(-1, 1)`` action, decoded as in
:mod:`uav_marl.gym_view`); ``observation_space`` and ``action_space`` are those batched.

**Autoreset: same step.** ``metadata["autoreset_mode"]`` is ``AutoresetMode.SAME_STEP``: a copy
that terminates or truncates is reset inside that ``step``; the returned observation is its new
episode's first, and ``infos["final_obs"]`` (an object array, ``infos["_final_obs"]`` its mask) and
``infos["final_info"]`` hold the last observation and the last step's info, with ``mission_time_s``
and ``success``: the layout of ``SyncVectorEnv(..., autoreset_mode=SAME_STEP)``. Gymnasium's default
is next step, where the step after an episode's end only resets that copy and ignores its action;
the batched simulator steps every copy in each call, so a next-step mode would have to leave some
copies out of a step. Gymnasium's vector observation wrappers (e.g. its vector
``NormalizeObservation``) accept only next-step envs; ``RecordEpisodeStatistics`` and Stable-Baselines3
(:mod:`uav_marl.integrations.sb3`, the same convention) take this one.

**Infos.** Every step: the env's info arrays (``rate_bps``, ``remaining_bits``, ..., ``out_of_area``)
for the copies that did not finish, each with its ``_key`` mask; the finished copies' in
``final_info``.

**Curriculum.** ``set_data_fraction`` / ``data_fraction`` act on every copy (uav_marl.curriculum), or
pass ``curriculum=DataCurriculum(budget_steps=...)`` to follow it from the env's own step count.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from uav_marl.config import EnvConfig
from uav_marl.curriculum import CurriculumClock, DataCurriculum
from uav_marl.env import STEP_INFO_ARRAYS, make_config
from uav_marl.gym_view import OBSERVATIONS, FlatActionCodec
from uav_marl.vector import CONTINUOUS_AGENT, UAVSemComVector

#: The single env's info keys at every step, and those added at an episode's last step.
INFO_KEYS = (*STEP_INFO_ARRAYS, "out_of_area")
FINAL_INFO_KEYS = (*INFO_KEYS, "mission_time_s", "success")


class CentralisedVectorEnv(VectorEnv):
    """B copies of the centralised view, stepped together (see the module docstring).

    Args:
        num_envs: B.
        layout: 'hybrid', 'ep' or 'triple'.
        config: an :class:`EnvConfig`, a mapping of its fields or None; keyword ``overrides`` as for
            ``parallel_env``.
        observation: 'state' (the global state) or 'concat' (the agents' observations).
        engine, num_threads: the simulator's (:class:`~uav_marl.vector.UAVSemComVector`).
        curriculum: a :class:`~uav_marl.curriculum.DataCurriculum` with ``budget_steps`` to follow
            from this env's step count (B per step), or None (U stays as set).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, layout: str = "hybrid", config: EnvConfig | dict | None = None, *,
                 observation: str = "state", engine: str = "kernel", num_threads: int = 1,
                 curriculum: DataCurriculum | None = None, **overrides: Any) -> None:
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation: {observation!r} is not allowed; expected one of {OBSERVATIONS}")
        self.config = make_config(config, **overrides)
        self.core = UAVSemComVector(num_envs, layout, self.config, autoreset=False, engine=engine,
                                    num_threads=num_threads)
        self.num_envs = self.core.num_envs
        self.layout = layout
        self.observation_mode = observation
        self.agents = self.core.agents
        self.codec = FlatActionCodec(spaces.Dict({a: self.core.action_space(a) for a in self.agents}),
                                     self.config.num_users, self.config.num_channels)
        self.single_action_space = self.codec.space
        self.single_observation_space = self._single_observation_space()
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.render_mode = None
        self.clock = CurriculumClock(curriculum, self.core) if curriculum is not None else None
        self._started = False

    def _single_observation_space(self) -> spaces.Box:
        if self.observation_mode == "state":
            return self.core.state_space
        parts = [self.core.observation_space(a) for a in self.agents]
        return spaces.Box(np.concatenate([p.low for p in parts]), np.concatenate([p.high for p in parts]),
                          dtype=np.float32)

    def _observe(self, per_agent: dict[str, np.ndarray], rows: np.ndarray | None = None) -> np.ndarray:
        """(B, obs) observations, or those of copies ``rows`` when ``per_agent`` holds only theirs."""
        if self.observation_mode == "state":
            state = self.core.state()
            return state if rows is None else state[rows]
        return np.concatenate([per_agent[a] for a in self.agents], axis=1)

    # Curriculum ---------------------------------------------------------------------------------
    @property
    def data_fraction(self) -> float:
        return self.core.data_fraction

    def set_data_fraction(self, fraction: float) -> None:
        """U of every copy's episodes from now on, as a fraction of ``config.data_bits``."""
        self.core.set_data_fraction(fraction)

    # Gymnasium API -------------------------------------------------------------------------------
    def reset(self, *, seed: int | Sequence[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every copy: an int seed s seeds copy i with s + i, a sequence one seed per copy."""
        super().reset(seed=seed if seed is None or np.isscalar(seed) else None)
        if options:
            raise ValueError(f"options: this env takes none, got {sorted(options)}")
        obs, _ = self.core.reset(seed=seed)
        self._started = True
        return self._observe(obs), {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        obs, rewards, terminated, truncated, info = self.core.step(self.codec.decode(actions))
        observations = self._observe(obs)
        done = terminated | truncated
        infos = {}
        if not done.all():  # as SyncVectorEnv: a key only where some copy has it
            running = ~done
            for key in INFO_KEYS:
                infos[key], infos[f"_{key}"] = info[key], running
        if done.any():
            finished = np.flatnonzero(done)
            infos.update(self._final_infos(info, done, finished, observations))
            observations = observations.copy()
            observations[finished] = self._observe(self.core.reset_copies(finished), finished)
        if self.clock is not None:
            self.clock.advance(self.num_envs)
        return observations, rewards[CONTINUOUS_AGENT].copy(), terminated.copy(), truncated.copy(), infos

    def _final_infos(self, info: dict[str, Any], done: np.ndarray, finished: np.ndarray,
                     observations: np.ndarray) -> dict[str, Any]:
        final_obs = np.full(self.num_envs, None, dtype=object)
        for i in finished:
            final_obs[i] = observations[i].copy()
        final_info: dict[str, Any] = {}
        for key in FINAL_INFO_KEYS:
            final_info[key], final_info[f"_{key}"] = info[key], done
        return {"final_obs": final_obs, "_final_obs": done, "final_info": final_info, "_final_info": done}

    def close_extras(self, **kwargs: Any) -> None:
        self._started = False
