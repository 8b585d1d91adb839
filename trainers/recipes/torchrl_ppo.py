"""TorchRL's IPPO on the batched env: TorchRL's collector, GAE and ClipPPOLoss, one loss per agent group.

    pip install -e ".[train,torchrl]"
    python -m trainers.recipes.torchrl_ppo --steps 2000000 --seed 0       # the documented setting
    python -m trainers.recipes.torchrl_ppo --steps 8192 --env per-copy     # TorchRL's PettingZooWrapper

``--env batched`` (the default) collects from :class:`uav_marl.integrations.torchrl_env.UAVSemComTorchRLEnv`
(B = 64 copies in one ``EnvBase``, one group per agent); ``--env per-copy`` from one ParallelEnv in
TorchRL's ``PettingZooWrapper`` (``ONE_GROUP_PER_AGENT``, categorical actions), as TorchRL's docs plug
one in. Both follow the data curriculum (``uav_marl.curriculum``: 0.5 U to U over the first 20% of the
budget).

Settings (``configs/train/hybrid.yaml``'s): 2048 env steps per batch (32 slots x 64 copies), 4 epochs of
4 minibatches, Adam 6e-4 (eps 1e-5) annealed linearly to 0, gamma 0.99, GAE lambda 0.95, clip 0.2,
advantages standardised per minibatch, squared-error value loss x 0.5, gradient norm 0.5 per agent, no
entropy bonus, rewards x 0.1; the GAE treats T_max as the end of the task (``terminated`` is read from
the ``done`` key, as the native ``bootstrap_truncation: false``). Each agent group has its own
``ProbabilisticActor`` (per-user ``Categorical`` channels, an ``IndependentNormal`` for the Box) over the
native trainer's networks (per-user channel head, power mean at P_max, eta's initial std 0.1), its own
critic on its own observation, its own ``ClipPPOLoss`` and Adam.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import distributions
from torchrl.collectors import Collector
from torchrl.modules import IndependentNormal, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from trainers.recipes.common import (
    CHANNEL_AGENT,
    RecipeResult,
    native_networks,
    native_recipe_result,
    recipe_train_config,
    run_recipe,
)
from uav_marl.config import EnvConfig
from uav_marl.curriculum import DataCurriculum, DataCurriculumEnv
from uav_marl.env import parallel_env
from uav_marl.vector import UAVSemComVector

EPOCHS, MINIBATCHES = 4, 4


class UserChannels(distributions.Independent):
    """One Categorical per user over logits (..., N, M + 1); log-probs summed over the users."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__(distributions.Categorical(logits=logits), 1)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.base_dist.logits.argmax(-1)


class DistributionParameters(torch.nn.Module):
    """The native actor's distribution parameters: the per-user logits, or (loc, scale)."""

    def __init__(self, actor: torch.nn.Module) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, observation: torch.Tensor) -> Any:
        dist = self.actor(observation)
        if hasattr(dist, "log_p"):
            return dist.log_p
        return dist.mean, dist.log_std.exp()


class ValueHead(torch.nn.Module):
    """The native critic with the trailing value dimension TorchRL's losses expect."""

    def __init__(self, critic: torch.nn.Module) -> None:
        super().__init__()
        self.critic = critic

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.critic(observation).unsqueeze(-1)


def group_modules(agent: str, actor: torch.nn.Module, critic: torch.nn.Module) -> tuple[Any, Any]:
    """(ProbabilisticActor, value module) of one agent group, reading ``(agent, "observation")``."""
    obs = [(agent, "observation")]
    if agent == CHANNEL_AGENT:
        params, dist_class, names = [(agent, "logits")], UserChannels, ["logits"]
    else:
        params, dist_class, names = [(agent, "loc"), (agent, "scale")], IndependentNormal, ["loc", "scale"]
    module = TensorDictModule(DistributionParameters(actor), in_keys=obs, out_keys=params)
    policy = ProbabilisticActor(module, in_keys=dict(zip(names, params, strict=True)), out_keys=[(agent, "action")],
                                distribution_class=dist_class, return_log_prob=True,
                                log_prob_key=(agent, "action_log_prob"))
    value = TensorDictModule(ValueHead(critic), in_keys=obs, out_keys=[(agent, "state_value")])
    return policy, value


def ppo_loss(agent: str, policy: Any, value: Any) -> ClipPPOLoss:
    loss = ClipPPOLoss(policy, value, clip_epsilon=0.2, entropy_bonus=False, critic_coeff=0.5,
                       loss_critic_type="l2", normalize_advantage=True)
    loss.set_keys(reward=(agent, "reward"), done=(agent, "done"), terminated=(agent, "done"),
                  action=(agent, "action"), sample_log_prob=(agent, "action_log_prob"),
                  value=(agent, "state_value"), advantage=(agent, "advantage"), value_target=(agent, "value_target"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    return loss


def make_env(env: str, env_config: EnvConfig, seed: int, curriculum: DataCurriculum, num_envs: int) -> Any:
    """The batched env of ``num_envs`` copies, or one ParallelEnv (following the curriculum itself) in
    TorchRL's PettingZooWrapper."""
    if env == "batched":
        from uav_marl.integrations.torchrl_env import UAVSemComTorchRLEnv

        batched = UAVSemComTorchRLEnv(num_envs, "hybrid", env_config, curriculum=curriculum)
        batched.set_seed(seed)
        return batched
    if env == "per-copy":
        from torchrl.envs.libs.pettingzoo import PettingZooWrapper
        from torchrl.envs.utils import MarlGroupMapType

        raw = DataCurriculumEnv(parallel_env("hybrid", config=env_config), curriculum)
        return PettingZooWrapper(env=raw, group_map=MarlGroupMapType.ONE_GROUP_PER_AGENT, categorical_actions=True,
                                 seed=seed)
    raise ValueError(f"env: {env!r} is not allowed; expected 'batched' or 'per-copy'")


def update(batch: Any, losses: dict[str, ClipPPOLoss], optimizers: dict[str, Any], reward_scale: float) -> None:
    """GAE on the batch, then EPOCHS x MINIBATCHES clipped-PPO steps per agent."""
    with torch.no_grad():
        for agent, loss in losses.items():
            batch["next", agent, "reward"] = batch["next", agent, "reward"] * reward_scale
            loss.value_estimator(batch, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
    flat = batch.reshape(-1)
    for _ in range(EPOCHS):
        for rows in torch.randperm(flat.shape[0]).chunk(MINIBATCHES):
            minibatch = flat[rows]
            for agent, loss in losses.items():
                values = loss(minibatch)
                total = values["loss_objective"] + values["loss_critic"]
                optimizers[agent].zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
                optimizers[agent].step()


def train(env_config: EnvConfig, steps: int, seed: int = 0, env: str = "batched", num_envs: int = 64,
          rollout_steps: int = 32) -> RecipeResult:
    """Train TorchRL's IPPO for ``steps`` env steps, in whole batches of ``num_envs * rollout_steps``
    (the per-copy env collects the same batch from its one copy)."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    train_config = recipe_train_config(seed, steps)
    curriculum = DataCurriculum(train_config.curriculum_data_fraction, train_config.curriculum_budget_fraction,
                                budget_steps=steps)
    torchrl_env = make_env(env, env_config, seed, curriculum, num_envs)
    batch_steps = num_envs * rollout_steps
    networks = native_networks(UAVSemComVector(1, "hybrid", env_config), train_config)
    modules = {agent: group_modules(agent, *net) for agent, net in networks.items()}
    losses = {agent: ppo_loss(agent, *pair) for agent, pair in modules.items()}
    optimizers = {agent: torch.optim.Adam(loss.parameters(), lr=6e-4, eps=1e-5) for agent, loss in losses.items()}
    batches = max(1, steps // batch_steps)
    collector = Collector(torchrl_env, TensorDictSequential(*(policy for policy, _ in modules.values())),
                          frames_per_batch=batch_steps, total_frames=batches * batch_steps)
    finished: list[torch.Tensor] = []
    started = time.perf_counter()
    for index, batch in enumerate(collector):
        if ("next", "mission_time_s") in batch.keys(True):
            done = batch["next", "done"].squeeze(-1)
            finished.append(torch.stack([batch["next", "mission_time_s"].squeeze(-1)[done],
                                         batch["next", "success"].squeeze(-1)[done].float()], -1))
        update(batch, losses, optimizers, train_config.reward_scale)
        for optimizer in optimizers.values():
            optimizer.param_groups[0]["lr"] = 6e-4 * (1.0 - (index + 1) / batches)
        collector.update_policy_weights_()
    wall = time.perf_counter() - started
    collector.shutdown()
    episodes = torch.cat(finished).numpy() if finished else []
    return native_recipe_result("TorchRL PPO", networks, batches * batch_steps, wall,
                                {"env": env, "batch_steps": batch_steps}, episodes)


def add_arguments(parser: Any) -> None:
    parser.add_argument("--env", choices=("batched", "per-copy"), default="batched",
                        help="batched: UAVSemComTorchRLEnv (default); per-copy: TorchRL's PettingZooWrapper")


def main(argv: list[str] | None = None) -> int:
    return run_recipe(train, argv, "TorchRL IPPO on uav-marl (hybrid, N = 5)", 2_000_000, add_arguments)


if __name__ == "__main__":
    raise SystemExit(main())
