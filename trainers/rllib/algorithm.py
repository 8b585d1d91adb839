"""TrainConfig mapped onto RLlib's PPO (new API stack, one RLModule per agent)."""

from __future__ import annotations

from typing import Any

from trainers.config import TrainConfig
from trainers.rllib.env_wrapper import ENV_ID, agent_to_module, env_context, register
from trainers.rllib.metrics import metrics_callback_class
from trainers.rllib.native_module import native_module_class, native_module_config
from uav_marl.config import ConfigError, EnvConfig
from uav_marl.vector import LAYOUTS


def envs_per_runner(train: TrainConfig, num_env_runners: int) -> int:
    """TrainConfig.num_envs copies in all, split over the env runners (the driver samples when 0)."""
    return max(1, train.num_envs // max(1, int(num_env_runners)))


#: The RLModules an RLlib run can train: 'rllib' (RLlib's default PPO module from a
#: ``DefaultModelConfig``) or 'native' (the native trainer's networks, :mod:`trainers.rllib.native_module`).
MODULES = ("rllib", "native")
#: The network options that only the native module honours.
NATIVE_NETWORK_OPTIONS = ("channel_head", "initial_power", "model_scale_log_std_init")


def check_supported(train: TrainConfig, module: str = "rllib") -> None:
    """ConfigError for TrainConfig options RLlib's PPO cannot honour with ``module``'s networks."""
    if module not in MODULES:
        raise ConfigError(f"module: {module!r} is not allowed; expected one of {', '.join(map(repr, MODULES))}")
    unsupported = {"clip_vloss": train.clip_vloss, "target_kl": train.target_kl is not None,
                   "norm_adv": not train.norm_adv, "utility_advantage": train.utility_advantage,
                   "potential_shaping": train.potential_shaping > 0.0, "normalize_obs": train.normalize_obs,
                   "squash_actions": train.squash_actions, "squash_model_scales": train.squash_model_scales,
                   "model_scale_log_std_init": train.model_scale_log_std_init is not None,
                   "channel_head": train.channel_head != "mlp",
                   "move_head": train.move_head not in ("auto", "mlp"),
                   "initial_power": train.initial_power != "mid",
                   "network": train.network != "mlp", "num_users_mix": bool(train.num_users_mix)}
    if module == "native":
        for name in NATIVE_NETWORK_OPTIONS:
            unsupported.pop(name)
    if any(unsupported.values()):
        names = ", ".join(k for k, bad in unsupported.items() if bad)
        raise ConfigError(f"{names}: not available in the rllib backend (RLlib clips the value loss itself, "
                          "has no KL early stop, always standardises advantages, has one advantage per agent, "
                          "learns from the env's rewards with its own networks and clipped Gaussians); use the "
                          "native trainer or clip_vloss false, target_kl null, norm_adv true, utility_advantage "
                          "false, potential_shaping 0, normalize_obs false, squash_actions false, "
                          "squash_model_scales false, model_scale_log_std_init null, channel_head mlp, "
                          "initial_power mid, network mlp, num_users_mix [], move_head auto or mlp (RLlib's own MLP)")


def copy_curriculum(train: TrainConfig, total_env_steps: int | None, copies: int) -> dict | None:
    """The data curriculum each env copy follows from its own steps (``uav_marl.curriculum.data_curriculum``):
    the TrainConfig's fractions over the copy's share of ``total_env_steps``; None without a curriculum."""
    if not train.has_data_curriculum or not total_env_steps:
        return None
    return {"start_fraction": train.curriculum_data_fraction, "ramp_fraction": train.curriculum_budget_fraction,
            "budget_steps": max(1, -(-int(total_env_steps) // copies))}


def build_algo_config(train: TrainConfig, env_config: EnvConfig, *, num_env_runners: int = 0,
                      envs_per_env_runner: int | None = None, rollout_fragment_length: int | str = "auto",
                      total_env_steps: int | None = None, module: str = "rllib") -> Any:
    """A ``PPOConfig`` (new API stack) training one RLModule per agent of ``train.layout``.

    Mapping: batch (num_envs * rollout_steps) -> ``train_batch_size_per_learner``; minibatch,
    epochs, gamma, GAE lambda, clip, value and entropy coefficients, global-norm gradient clip one
    to one; ``anneal_lr`` -> a linear lr schedule to 0 at ``total_env_steps``;
    ``bootstrap_truncation`` false -> T_max reported as termination (see the env wrapper); no value-loss
    clipping and no KL penalty (the native defaults); hidden sizes and
    activation -> each module's ``DefaultModelConfig`` with separate actor and critic networks;
    num_envs -> env copies, split over the env runners (``envs_per_env_runner`` overrides it), so an
    update holds num_envs * rollout_steps env steps as in the native loop. ``clip_vloss: true``,
    a ``target_kl``, ``norm_adv: false``, ``utility_advantage: true`` and ``potential_shaping > 0``
    have no RLlib counterpart and raise ConfigError. ``module`` 'native' trains the native trainer's
    actor and critic (:mod:`trainers.rllib.native_module`, honouring channel_head, initial_power and
    model_scale_log_std_init) instead of RLlib's default module.
    """
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec

    check_supported(train, module)
    register()
    if envs_per_env_runner is None:
        envs_per_env_runner = envs_per_runner(train, num_env_runners)
    agents = list(LAYOUTS[train.layout])
    copies = int(envs_per_env_runner) * max(1, int(num_env_runners))
    model = DefaultModelConfig(fcnet_hiddens=list(train.hidden_sizes), fcnet_activation=train.activation,
                               vf_share_layers=False)
    config = (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        .framework("torch")
        .environment(ENV_ID, env_config=env_context(train.layout, env_config, train.reward_scale,
                                                    curriculum=copy_curriculum(train, total_env_steps, copies),
                                                    truncation_ends_task=not train.bootstrap_truncation))
        .env_runners(num_env_runners=int(num_env_runners), num_envs_per_env_runner=int(envs_per_env_runner),
                     rollout_fragment_length=rollout_fragment_length, num_cpus_per_env_runner=1)
        .learners(num_learners=0)
        .multi_agent(policies=set(agents), policy_mapping_fn=agent_to_module, policies_to_train=agents)
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs=module_specs(agents, train, env_config, module)),
                   model_config=model)
        .training(
            train_batch_size_per_learner=train.batch_size, minibatch_size=train.minibatch_size,
            num_epochs=train.update_epochs, lr=learning_rate_schedule(train, total_env_steps),
            gamma=train.gamma, lambda_=train.gae_lambda,
            clip_param=train.clip_coef, vf_loss_coeff=train.vf_coef, entropy_coeff=train.ent_coef,
            vf_clip_param=1e9, use_kl_loss=False, kl_coeff=0.0,
            grad_clip=train.max_grad_norm, grad_clip_by="global_norm",
        )
        .callbacks(metrics_callback_class())
        .debugging(seed=train.seed, log_level="WARN")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
    return config


def learning_rate_schedule(train: TrainConfig, total_env_steps: int | None) -> Any:
    """RLlib's ``lr``: the constant rate, or with ``anneal_lr`` a linear schedule to 0 at ``total_env_steps``."""
    if train.anneal_lr and total_env_steps:
        return [[0, train.learning_rate], [int(total_env_steps), 0.0]]
    return train.learning_rate


def module_specs(agents: list[str], train: TrainConfig, env_config: EnvConfig, module: str) -> dict[str, Any]:
    """One ``RLModuleSpec`` per agent: RLlib's default module, or for ``module`` 'native' the native
    trainer's actor and critic (:mod:`trainers.rllib.native_module`)."""
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    if module == "native":
        return {a: RLModuleSpec(module_class=native_module_class(),
                                model_config=native_module_config(a, train, env_config)) for a in agents}
    return {a: RLModuleSpec() for a in agents}


def budget_env_steps(train: TrainConfig, env_config: EnvConfig) -> int:
    """The step budget, or for an episode budget its upper bound (every episode runs to T_max);
    the learning-rate schedule anneals over it."""
    if train.steps is not None:
        return int(train.steps)
    return int(train.episodes or 0) * env_config.max_steps
