"""The env as RLlib sees it: the PettingZoo ParallelEnv through our subclass of RLlib's
``ParallelPettingZooEnv``, built by :func:`env_creator` and registered under :data:`ENV_ID`."""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym

from trainers.config import TrainConfig
from uav_marl.config import EnvConfig, as_dict, from_mapping
from uav_marl.curriculum import data_curriculum

ENV_ID = "uav_semcom_v0_rllib"


def agent_to_module(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
    """RLlib policy mapping: every agent is trained by its own module, named after it."""
    return agent_id


@functools.cache
def _parallel_pettingzoo_env_class() -> type:
    """The wrapper class, defined on first use so that importing this module needs no Ray."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    class UAVParallelPettingZooEnv(ParallelPettingZooEnv):
        """RLlib's ``ParallelPettingZooEnv`` with its two traps removed, and optional reward scaling.

        RLlib's ``__init__`` takes the agent ids from a set; here ``agents``/``possible_agents``
        follow the env (and are kept in step with it). ``render()`` calls the raw env's
        ``render()`` without the mode argument PettingZoo no longer takes. Rewards are multiplied
        by ``reward_scale`` (TrainConfig.reward_scale, as the native learner does). With
        ``truncation_ends_task`` (TrainConfig.bootstrap_truncation false, the native default) an
        episode cut at T_max is reported to RLlib as terminated, so its PPO does not bootstrap
        there either. Infos are untouched: mission time and success stay the env's.
        """

        def __init__(self, env: Any, *, reward_scale: float, truncation_ends_task: bool) -> None:
            super().__init__(env)
            self.reward_scale = float(reward_scale)
            self.truncation_ends_task = bool(truncation_ends_task)
            self.possible_agents = list(env.possible_agents)
            self.agents = list(env.agents)
            # Spaces keyed by agent id (gymnasium's Dict sorts its keys; nothing depends on order).
            self.observation_space = gym.spaces.Dict({a: env.observation_space(a) for a in self.possible_agents})
            self.action_space = gym.spaces.Dict({a: env.action_space(a) for a in self.possible_agents})

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            obs, infos = super().reset(seed=seed, options=options)
            self.agents = list(self.par_env.agents)
            return obs, infos

        def step(self, action_dict):
            obs, rewards, terminateds, truncateds, infos = super().step(action_dict)
            if self.reward_scale != 1.0:
                rewards = {a: r * self.reward_scale for a, r in rewards.items()}
            if self.truncation_ends_task and any(truncateds.values()):
                # TrainConfig.bootstrap_truncation false: T_max ends the task (no bootstrap from V).
                terminateds = {a: bool(terminateds.get(a, False) or truncateds[a]) for a in truncateds}
                truncateds = dict.fromkeys(truncateds, False)
            self.agents = list(self.par_env.agents)
            return obs, rewards, terminateds, truncateds, infos

        def render(self):
            return self.par_env.render()

    return UAVParallelPettingZooEnv


def env_creator(env_context: dict) -> Any:
    """RLlib env factory: ``env_context`` holds ``layout``, ``config`` (EnvConfig as a dict),
    ``reward_scale``, ``truncation_ends_task`` and ``curriculum`` (see :func:`env_context`; missing entries take the
    TrainConfig defaults, as the native learner would); RLlib adds its worker/vector indices, which
    are ignored."""
    from uav_marl.env import parallel_env

    defaults = TrainConfig()
    config = from_mapping(EnvConfig, dict(env_context.get("config") or {}))
    raw = parallel_env(layout=env_context.get("layout", defaults.layout), config=config,
                       render_mode=env_context.get("render_mode"))
    if env_context.get("curriculum"):
        raw = data_curriculum(raw, **env_context["curriculum"])
    return _parallel_pettingzoo_env_class()(
        raw, reward_scale=env_context.get("reward_scale", defaults.reward_scale),
        truncation_ends_task=env_context.get("truncation_ends_task", not defaults.bootstrap_truncation))


def register() -> None:
    """Register :func:`env_creator` with RLlib under :data:`ENV_ID` (idempotent)."""
    from ray.tune.registry import register_env

    register_env(ENV_ID, env_creator)


def env_context(layout: str, env_config: EnvConfig, reward_scale: float, truncation_ends_task: bool,
                curriculum: dict | None = None) -> dict:
    """The env_config RLlib hands to :func:`env_creator` in every env runner; ``curriculum`` (the
    arguments of ``uav_marl.curriculum.data_curriculum``) makes each copy follow the data curriculum."""
    return {"layout": layout, "config": as_dict(env_config), "reward_scale": float(reward_scale),
            "truncation_ends_task": bool(truncation_ends_task), "curriculum": curriculum}
