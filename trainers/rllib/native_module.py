"""The native trainer's networks as an RLlib RLModule, so RLlib's PPO (its learner, loss and env
runners) trains the actor and critic that :func:`trainers.ppo.make_ppo_learner` builds.

RLlib's default PPO module (``DefaultModelConfig``) gives every Box entry a state-dependent log-std
starting near 0 (sigma about 1 on a [-1, 1] range, so the env's clip pulls eta towards its bound), a
zero-mean power head (P_max / 2) and one linear layer per user and channel. The native networks
start the power mean at P_max, eta's sigma at 0.1 and score each (user, channel) pair with one
shared head (``TrainConfig.channel_head``, ``initial_power``, ``model_scale_log_std_init``). The
module plugs in through RLlib's public RLModule API (``RLModuleSpec(module_class=...)``, a
``TorchRLModule`` implementing ``ValueFunctionAPI``); the distributions are RLlib's own
(``TorchMultiCategorical`` over the per-user logits, ``TorchDiagGaussian`` over mean and log-std).
"""

from __future__ import annotations

import functools
from typing import Any

from trainers.config import TrainConfig
from uav_marl.config import EnvConfig, as_dict, from_mapping


def native_module_config(agent: str, train: TrainConfig, env_config: EnvConfig) -> dict[str, Any]:
    """The ``model_config`` of one agent's module: the agent and both configs as plain dicts (they
    travel in RLlib's checkpoints and to its env runners)."""
    return {"agent": agent, "train_config": as_dict(train), "env_config": as_dict(env_config)}


@functools.cache
def native_module_class() -> type:
    """The RLModule class, defined on first use so that importing this module needs no Ray or torch."""
    import gymnasium as gym
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.distribution.torch.torch_distribution import TorchDiagGaussian, TorchMultiCategorical
    from ray.rllib.core.rl_module.apis.value_function_api import ValueFunctionAPI
    from ray.rllib.core.rl_module.torch.torch_rl_module import TorchRLModule

    from trainers.ppo import make_ppo_learner
    from trainers.recipes.common import actor_output
    from uav_marl.layout import layout_named

    class NativePPOModule(TorchRLModule, ValueFunctionAPI):
        """One agent's native actor and critic (``model_config``: :func:`native_module_config`)."""

        def setup(self) -> None:
            train = from_mapping(TrainConfig, self.model_config["train_config"])
            env_config = from_mapping(EnvConfig, self.model_config["env_config"])
            learner = make_ppo_learner(layout_named(train.layout), self.model_config["agent"], train, env_config,
                                       train.seed)
            self.actor, self.critic = learner.actor, learner.critic
            if isinstance(self.action_space, gym.spaces.MultiDiscrete):
                self.action_dist_cls = TorchMultiCategorical.get_partial_dist_cls(
                    input_lens=[int(n) for n in self.action_space.nvec])
            else:
                self.action_dist_cls = TorchDiagGaussian

        def _forward(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
            logits, log_std = actor_output(self.actor, batch[Columns.OBS])
            if log_std is not None:
                logits = torch.cat([logits, log_std.expand_as(logits)], dim=-1)
            return {Columns.ACTION_DIST_INPUTS: logits}

        def compute_values(self, batch: dict[str, Any], embeddings: Any = None) -> Any:
            return self.critic(batch[Columns.OBS])

    return NativePPOModule
