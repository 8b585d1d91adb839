"""skrl's IPPO on the batched simulator: one skrl model pair per agent, skrl's memories, losses and trainer.

    pip install -e ".[train,skrl]"
    python -m trainers.recipes.skrl_ippo --steps 2000000 --seed 0        # the documented setting
    python -m trainers.recipes.skrl_ippo --steps 20000 --env per-copy     # skrl's own PettingZoo wrapper

``--env batched`` (the default) steps B = ``num_envs`` copies of :class:`uav_marl.vector.UAVSemComVector`
in one call through :class:`BatchedSkrlEnv`, a subclass of skrl's public ``MultiAgentEnvWrapper``;
``--env per-copy`` wraps one PettingZoo ``ParallelEnv`` with skrl's ``wrap_env(..., wrapper="pettingzoo")``
(num_envs 1), the way skrl's documentation plugs in a PettingZoo env.

Settings (``configs/train/hybrid.yaml``'s where skrl has them): rollouts of 32 slots x 64 copies, 4
epochs of 4 minibatches, Adam 6e-4 annealed linearly to 0, gamma 0.99, GAE lambda 0.95, clip 0.2, no
value clipping, value loss x 0.5, gradient norm 0.5, no entropy bonus, rewards x 0.1 (skrl's
``rewards_shaper``); T_max ends the task (reported as terminated: the fail penalty says so, and skrl's GAE
would otherwise bootstrap from the next episode's first observation); the data curriculum from 0.5 U to U
over the first 20% of the budget (``uav_marl.curriculum``). The networks are the native trainer's
(per-user channel head, power mean at P_max, eta's initial std 0.1) inside skrl's model mixins. skrl
standardises advantages over the whole rollout (native: per minibatch) and has no separate utility
advantage for eta (native ``utility_advantage``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from skrl.envs.wrappers.torch import MultiAgentEnvWrapper, wrap_env
from skrl.memories.torch import RandomMemory
from skrl.models.torch import DeterministicMixin, GaussianMixin, Model, MultiCategoricalMixin
from skrl.multi_agents.torch.ippo import IPPO
from skrl.trainers.torch import SequentialTrainer

from trainers.recipes.common import (
    CHANNEL_AGENT,
    RecipeResult,
    actor_output,
    native_networks,
    native_recipe_result,
    recipe_train_config,
    run_recipe,
)
from uav_marl.config import EnvConfig
from uav_marl.curriculum import CurriculumClock, DataCurriculum, DataCurriculumEnv
from uav_marl.env import parallel_env
from uav_marl.vector import UAVSemComVector

#: Env steps per update (configs/train/hybrid.yaml: num_envs 64 x rollout_steps 32).
BATCH_STEPS = 2048


class BatchedSkrlEnv(MultiAgentEnvWrapper):
    """skrl's multi-agent env interface over B copies of :class:`UAVSemComVector` (autoreset inside).

    ``curriculum``, if given, is followed from the env steps of all copies together (its
    ``budget_steps`` is the training's budget). With ``truncation_ends_task`` an episode cut at T_max is reported as
    terminated. Finished episodes' ``mission_time_s`` and ``success`` are kept in ``episodes``.
    """

    def __init__(self, sim: UAVSemComVector, seed: int, curriculum: DataCurriculum | None = None,
                 truncation_ends_task: bool = True) -> None:
        super().__init__(sim)
        self.sim, self.seed, self.truncation_ends_task = sim, int(seed), truncation_ends_task
        self.clock = CurriculumClock(curriculum, sim) if curriculum is not None else None
        self.episodes: list[tuple[float, bool]] = []
        self._spaces = {"obs": {a: sim.observation_space(a) for a in sim.agents},
                        "act": {a: sim.action_space(a) for a in sim.agents}}

    possible_agents = property(lambda self: list(self.sim.agents))
    agents = possible_agents
    observation_spaces = property(lambda self: self._spaces["obs"])
    action_spaces = property(lambda self: self._spaces["act"])
    state_spaces = property(lambda self: dict.fromkeys(self.sim.agents, self.sim.state_space))

    def _tensors(self, observations: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {agent: torch.from_numpy(obs) for agent, obs in observations.items()}

    def reset(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        observations, infos = self.sim.reset(seed=self.seed)
        return self._tensors(observations), infos

    def step(self, actions: dict[str, torch.Tensor]) -> tuple[Any, ...]:
        env_actions = {agent: action.numpy().astype(np.int64 if agent == CHANNEL_AGENT else np.float32)
                       for agent, action in actions.items()}
        observations, rewards, terminated, truncated, info = self.sim.step(env_actions)
        if self.clock is not None:
            self.clock.advance(self.sim.num_envs)
        done = info["done"]
        self.episodes += zip(info["mission_time_s"][done].tolist(), info["success"][done].tolist(), strict=True)
        if self.truncation_ends_task:
            terminated, truncated = done, np.zeros_like(truncated)
        column = {"terminated": torch.from_numpy(terminated).unsqueeze(-1),
                  "truncated": torch.from_numpy(truncated).unsqueeze(-1)}
        agents = self.sim.agents
        return (self._tensors(observations),
                {a: torch.from_numpy(r.astype(np.float32)).unsqueeze(-1) for a, r in rewards.items()},
                dict.fromkeys(agents, column["terminated"]), dict.fromkeys(agents, column["truncated"]), {})

    def state(self) -> dict[str, torch.Tensor]:
        return dict.fromkeys(self.sim.agents, torch.from_numpy(self.sim.state()))

    def render(self, *args: Any, **kwargs: Any) -> None:
        return None

    def close(self) -> None:
        return None


class ChannelPolicy(MultiCategoricalMixin, Model):
    """skrl MultiCategorical model over the native channel actor's logits."""

    def __init__(self, actor: torch.nn.Module, observation_space: Any, action_space: Any) -> None:
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device="cpu")
        MultiCategoricalMixin.__init__(self, unnormalized_log_prob=True)
        self.actor = actor

    def compute(self, inputs: dict[str, Any], role: str = "") -> tuple[torch.Tensor, dict]:
        return actor_output(self.actor, inputs["observations"])[0], {}


class BoxPolicy(GaussianMixin, Model):
    """skrl Gaussian model over the native continuous actor's mean and log-std (its own clamp)."""

    def __init__(self, actor: torch.nn.Module, observation_space: Any, action_space: Any) -> None:
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device="cpu")
        GaussianMixin.__init__(self, clip_actions=False, clip_log_std=False)
        self.actor = actor

    def compute(self, inputs: dict[str, Any], role: str = "") -> tuple[torch.Tensor, dict]:
        mean, log_std = actor_output(self.actor, inputs["observations"])
        return mean, {"log_std": log_std}


class Value(DeterministicMixin, Model):
    """skrl deterministic model over the native critic: V of the agent's own observation."""

    def __init__(self, critic: torch.nn.Module, observation_space: Any, action_space: Any) -> None:
        Model.__init__(self, observation_space=observation_space, action_space=action_space, device="cpu")
        DeterministicMixin.__init__(self)
        self.critic = critic

    def compute(self, inputs: dict[str, Any], role: str = "") -> tuple[torch.Tensor, dict]:
        return self.critic(inputs["observations"]).unsqueeze(-1), {}


def ippo_config(agents: list[str], num_updates: int, rollouts: int, reward_scale: float) -> dict[str, Any]:
    """IPPO_CFG values (see the module docstring); the learning rate decays once per epoch."""
    epochs = 4
    decay = {"lr_lambda": lambda k: max(0.0, 1.0 - k / (num_updates * epochs))}
    return {"rollouts": rollouts, "learning_epochs": epochs, "mini_batches": 4, "discount_factor": 0.99,
            "gae_lambda": 0.95, "learning_rate": 6e-4, "learning_rate_scheduler": torch.optim.lr_scheduler.LambdaLR,
            "learning_rate_scheduler_kwargs": dict.fromkeys(agents, decay),
            "grad_norm_clip": 0.5, "ratio_clip": 0.2, "value_clip": 0.0, "value_loss_scale": 0.5,
            "entropy_loss_scale": 0.0, "time_limit_bootstrap": False,
            "rewards_shaper": lambda rewards, timestep, timesteps: rewards * reward_scale,
            "experiment": {"write_interval": 0, "checkpoint_interval": 0},
            # skrl 2.1.1 refuses these kwargs' default {} for more than one agent: one empty mapping per agent.
            **{f"{name}_preprocessor_kwargs": dict.fromkeys(agents, {}) for name in ("observation", "state", "value")}}


def build_env(env: str, env_config: EnvConfig, num_envs: int, seed: int, curriculum: DataCurriculum) -> Any:
    """The batched adapter, or one ParallelEnv (following the curriculum itself) in skrl's PettingZoo wrapper."""
    if env == "batched":
        return BatchedSkrlEnv(UAVSemComVector(num_envs, "hybrid", env_config), seed, curriculum)
    if env == "per-copy":
        raw = DataCurriculumEnv(parallel_env("hybrid", config=env_config), curriculum)
        return wrap_env(raw, wrapper="pettingzoo", verbose=False)
    raise ValueError(f"env: {env!r} is not allowed; expected 'batched' or 'per-copy'")


def train(env_config: EnvConfig, steps: int, seed: int = 0, env: str = "batched", num_envs: int = 64,
          rollouts: int | None = None) -> RecipeResult:
    """Train skrl's IPPO for ``steps`` env steps (rounded down to whole vector steps). ``rollouts``
    None keeps 2048 env steps per update: 32 slots of 64 batched copies, 2048 slots of the one per-copy env."""
    from skrl.utils import set_seed

    torch.set_num_threads(1)
    set_seed(seed)
    train_config = recipe_train_config(seed, steps)
    copies = num_envs if env == "batched" else 1
    rollouts = rollouts or max(1, BATCH_STEPS // copies)
    vector_steps = max(1, steps // copies)
    curriculum = DataCurriculum(train_config.curriculum_data_fraction, train_config.curriculum_budget_fraction,
                                budget_steps=steps)
    wrapped = build_env(env, env_config, copies, seed, curriculum)
    networks = native_networks(UAVSemComVector(1, "hybrid", env_config), train_config)
    models = {}
    for agent, (actor, critic) in networks.items():
        obs_space, act_space = wrapped.observation_spaces[agent], wrapped.action_spaces[agent]
        policy_class = ChannelPolicy if agent == CHANNEL_AGENT else BoxPolicy
        models[agent] = {"policy": policy_class(actor, obs_space, act_space),
                         "value": Value(critic, obs_space, act_space)}
    memories = {agent: RandomMemory(memory_size=rollouts, num_envs=copies) for agent in networks}
    agent = IPPO(possible_agents=list(networks), models=models, memories=memories,
                 observation_spaces=wrapped.observation_spaces, action_spaces=wrapped.action_spaces,
                 state_spaces=wrapped.state_spaces, device="cpu",
                 cfg=ippo_config(list(networks), max(1, vector_steps // rollouts), rollouts, train_config.reward_scale))
    trainer = SequentialTrainer(env=wrapped, agents=agent, cfg={"timesteps": vector_steps, "headless": True,
                                                               "disable_progressbar": True,
                                                               "close_environment_at_exit": False})
    started = time.perf_counter()
    trainer.train()
    wall = time.perf_counter() - started
    episodes = wrapped.episodes if isinstance(wrapped, BatchedSkrlEnv) else []
    return native_recipe_result("skrl IPPO", networks, vector_steps * copies, wall,
                                {"env": env, "num_envs": copies, "rollouts": rollouts}, episodes)


def add_arguments(parser: Any) -> None:
    parser.add_argument("--env", choices=("batched", "per-copy"), default="batched",
                        help="batched: UAVSemComVector in one call (default); per-copy: skrl's PettingZoo wrapper")
    parser.add_argument("--num-envs", type=int, default=64, help="copies of the batched env (default 64)")
    parser.add_argument("--rollouts", type=int, help="slots per copy between updates (default: 2048 / copies)")


def main(argv: list[str] | None = None) -> int:
    return run_recipe(train, argv, "skrl IPPO on uav-marl (hybrid, N = 5)", 2_000_000, add_arguments)


if __name__ == "__main__":
    raise SystemExit(main())
