"""Ray RLlib backend: PPO on RLlib's new API stack, one policy (RLModule) per agent.

``uav-marl train --backend rllib ...`` calls :func:`main` with the remaining arguments; it can also
be run as ``python -m trainers.rllib``. Everything the native trainer is configured with applies
here too: the same ``--config`` YAML (a train file of :class:`~trainers.config.TrainConfig` keys
with an optional ``env`` entry; a file of :class:`~uav_marl.config.EnvConfig` fields only is also
read), ``--env-config`` and ``--set`` overrides (``KEY=VALUE`` for EnvConfig, ``train.KEY=VALUE``
for TrainConfig), as in :mod:`trainers.cli`. The PPO hyperparameters are mapped onto RLlib's (see
:func:`build_algo_config`); what RLlib cannot express is listed in ``docs/interop.md``.

The env reaches RLlib through its PettingZoo wrapper, ``ParallelPettingZooEnv``, registered under
:data:`ENV_ID`. Two traps of that wrapper are handled by our subclass of it (:func:`env_creator`): it
builds its agent list from a set (so the order changes between processes; we take the env's own
``possible_agents`` and never rely on order anyway, every mapping is by agent id), and its
``render()`` passes an argument PettingZoo >= 1.24 no longer accepts (we render the raw env).

Ray is started on loopback by default (node address 127.0.0.1, no dashboard, no usage stats),
unless ``--address`` (or ``RAY_ADDRESS``) names a running cluster; then the ``uav_marl`` and
``trainers`` packages are shipped to its workers through ``runtime_env`` ``py_modules``.

Run folder (``--out``): ``checkpoint/`` (an RLlib Algorithm checkpoint plus ``uav_marl_rllib.json``:
layout, EnvConfig, TrainConfig), ``metrics.jsonl`` (one line per training iteration) and
``summary.json``. :func:`is_checkpoint` and :func:`policy_from_checkpoint` let ``uav-marl
evaluate`` report an RLlib checkpoint exactly like a native one. Importing this module does not
import Ray; only training and loading a checkpoint do.
"""

from __future__ import annotations

import argparse
import functools
import ipaddress
import json
import logging
import os
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from trainers.config import (
    TrainConfig,
    apply_set_options,
    build_configs,
    layout_from_flags,
    load_train_yaml,
)
from uav_marl.config import ConfigError, EnvConfig, as_dict, from_mapping, load_yaml
from uav_marl.vector import LAYOUTS

ENV_ID = "uav_semcom_v0_rllib"
META_FILE = "uav_marl_rllib.json"
CHECKPOINT_DIR = "checkpoint"
# RLlib's Algorithm checkpoint keeps each RLModule here (COMPONENT_LEARNER_GROUP / COMPONENT_LEARNER /
# COMPONENT_RL_MODULE / <module id>); a module can be rebuilt from it without the Algorithm or Ray.
MODULES_SUBDIR = ("learner_group", "learner", "rl_module")
LOOPBACK = "127.0.0.1"

_ENV_FIELDS = {name for name in EnvConfig.__dataclass_fields__}
_TRAIN_FIELDS = {name for name in TrainConfig.__dataclass_fields__}


# ---------------------------------------------------------------------------------------------
# Agents and layouts
# ---------------------------------------------------------------------------------------------
def agent_to_module(agent_id: str, episode: Any = None, **kwargs: Any) -> str:
    """RLlib policy mapping: every agent is trained by its own module, named after it."""
    return agent_id


# ---------------------------------------------------------------------------------------------
# The env as RLlib sees it
# ---------------------------------------------------------------------------------------------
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

        def __init__(self, env: Any, reward_scale: float = 1.0, truncation_ends_task: bool = False) -> None:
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
    """RLlib env factory: ``env_context`` holds ``layout``, ``config`` (EnvConfig as a dict) and
    ``reward_scale``; RLlib adds its worker/vector indices, which are ignored."""
    from uav_marl.env import parallel_env

    config = from_mapping(EnvConfig, dict(env_context.get("config") or {}))
    raw = parallel_env(layout=env_context.get("layout", "hybrid"), config=config,
                       render_mode=env_context.get("render_mode"))
    return _parallel_pettingzoo_env_class()(raw, reward_scale=env_context.get("reward_scale", 1.0),
                                            truncation_ends_task=env_context.get("truncation_ends_task", False))


def register() -> None:
    """Register :func:`env_creator` with RLlib under :data:`ENV_ID` (idempotent)."""
    from ray.tune.registry import register_env

    register_env(ENV_ID, env_creator)


def env_context(layout: str, env_config: EnvConfig, reward_scale: float = 1.0,
                truncation_ends_task: bool = False) -> dict:
    return {"layout": layout, "config": as_dict(env_config), "reward_scale": float(reward_scale),
            "truncation_ends_task": bool(truncation_ends_task)}


# ---------------------------------------------------------------------------------------------
# Metrics: mission time and success rate from the env's final infos
# ---------------------------------------------------------------------------------------------
@functools.cache
def _callback_class() -> type:
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class UAVMetricsCallback(RLlibCallback):
        """Logs, per finished episode, ``mission_time_s``, ``success_rate`` and each agent's
        return in env units (``return_env/<agent>``) into the EnvRunner metrics (windowed means)."""

        def on_episode_end(self, *, episode, env_runner=None, metrics_logger=None, env=None, env_index=0,
                           rl_module=None, **kwargs) -> None:
            if metrics_logger is None:
                return
            final = episode.get_infos(-1)
            info = next((i for i in final.values() if isinstance(i, dict) and "mission_time_s" in i), None)
            window = 100
            scale = 1.0
            if env_runner is not None:
                window = int(getattr(env_runner.config, "metrics_num_episodes_for_smoothing", 100) or 100)
                scale = float(env_runner.config.env_config.get("reward_scale", 1.0)) or 1.0
            if info is not None:
                metrics_logger.log_value("mission_time_s", float(info["mission_time_s"]), reduce="mean",
                                         window=window)
                metrics_logger.log_value("success_rate", float(bool(info["success"])), reduce="mean",
                                         window=window)
            for agent_id, agent_episode in episode.agent_episodes.items():
                metrics_logger.log_value(("return_env", agent_id), float(agent_episode.get_return()) / scale,
                                         reduce="mean", window=window)

    return UAVMetricsCallback


# ---------------------------------------------------------------------------------------------
# Algorithm config: TrainConfig mapped onto RLlib's PPO
# ---------------------------------------------------------------------------------------------
def envs_per_runner(train: TrainConfig, num_env_runners: int) -> int:
    """TrainConfig.num_envs copies in all, split over the env runners (the driver samples when 0)."""
    return max(1, train.num_envs // max(1, int(num_env_runners)))


def check_supported(train: TrainConfig) -> None:
    """ConfigError for TrainConfig options RLlib's PPO cannot honour."""
    unsupported = {"clip_vloss": train.clip_vloss, "target_kl": train.target_kl is not None,
                   "norm_adv": not train.norm_adv, "utility_advantage": train.utility_advantage,
                   "potential_shaping": train.potential_shaping > 0.0}
    if any(unsupported.values()):
        names = ", ".join(k for k, bad in unsupported.items() if bad)
        raise ConfigError(f"{names}: not available in the rllib backend (RLlib clips the value loss itself, "
                          "has no KL early stop, always standardises advantages, has one advantage per agent "
                          "and learns from the env's rewards); use the native trainer or clip_vloss false, "
                          "target_kl null, norm_adv true, utility_advantage false, potential_shaping 0")


def build_algo_config(train: TrainConfig, env_config: EnvConfig, *, num_env_runners: int = 0,
                      envs_per_env_runner: int | None = None, rollout_fragment_length: int | str = "auto",
                      total_env_steps: int | None = None) -> Any:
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
    have no RLlib counterpart and raise ConfigError.
    """
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    check_supported(train)
    register()
    if envs_per_env_runner is None:
        envs_per_env_runner = envs_per_runner(train, num_env_runners)
    agents = list(LAYOUTS[train.layout])
    lr: Any = train.learning_rate
    if train.anneal_lr and total_env_steps:
        lr = [[0, train.learning_rate], [int(total_env_steps), 0.0]]
    model = DefaultModelConfig(fcnet_hiddens=list(train.hidden_sizes), fcnet_activation=train.activation,
                               vf_share_layers=False)
    config = (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        .framework("torch")
        .environment(ENV_ID, env_config=env_context(train.layout, env_config, train.reward_scale,
                                                    truncation_ends_task=not train.bootstrap_truncation))
        .env_runners(num_env_runners=int(num_env_runners), num_envs_per_env_runner=int(envs_per_env_runner),
                     rollout_fragment_length=rollout_fragment_length, num_cpus_per_env_runner=1)
        .learners(num_learners=0)
        .multi_agent(policies=set(agents), policy_mapping_fn=agent_to_module, policies_to_train=agents)
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={a: RLModuleSpec() for a in agents}),
                   model_config=model)
        .training(
            train_batch_size_per_learner=train.batch_size, minibatch_size=train.minibatch_size,
            num_epochs=train.update_epochs, lr=lr, gamma=train.gamma, lambda_=train.gae_lambda,
            clip_param=train.clip_coef, vf_loss_coeff=train.vf_coef, entropy_coeff=train.ent_coef,
            vf_clip_param=1e9, use_kl_loss=False, kl_coeff=0.0,
            grad_clip=train.max_grad_norm, grad_clip_by="global_norm",
        )
        .callbacks(_callback_class())
        .debugging(seed=train.seed, log_level="WARN")
        .reporting(metrics_num_episodes_for_smoothing=100)
    )
    return config


# ---------------------------------------------------------------------------------------------
# Ray on loopback (or a given cluster)
# ---------------------------------------------------------------------------------------------
def _is_loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0] if ":" in address else address
    host = host.removeprefix("ray://").strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def loopback_environment(address: str | None = None) -> str | None:
    """Set the environment Ray reads at import for a local or loopback cluster; returns the address
    to join (``address``, else ``RAY_ADDRESS``, else None for a private local instance).

    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` makes Ray keep 127.0.0.1 as the node address instead of
    resolving it to the machine's external interface; it must be set before ``import ray`` and
    only for loopback (a driver joining a remote cluster must advertise a reachable address).
    """
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is None or address == "auto" or _is_loopback(address):
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    return address


def init_ray(address: str | None = None, *, num_cpus: int | None = None, ship_package: bool = True) -> Any:
    """Start (or join) Ray for training.

    Without ``address`` (and without ``RAY_ADDRESS``) a private Ray instance starts on this machine
    with node address 127.0.0.1, no dashboard and no usage stats, so no connection leaves loopback
    (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` stops Ray from replacing 127.0.0.1 by the machine's
    external interface). With ``address`` ('auto', 'host:6379' or 'ray://host:10001') it joins that
    cluster and, if ``ship_package``, ships ``uav_marl`` and ``trainers`` to its workers.
    """
    address = loopback_environment(address)
    import ray

    if ray.is_initialized():
        return ray
    if address is None:
        ray.init(_node_ip_address=LOOPBACK, include_dashboard=False, num_cpus=num_cpus,
                 log_to_driver=False, configure_logging=True, logging_level="warning")
    else:
        runtime_env = None
        if ship_package:
            import trainers
            import uav_marl

            # __path__, not __file__: an editable install may expose trainers as a namespace package.
            runtime_env = {"py_modules": [next(iter(uav_marl.__path__)), next(iter(trainers.__path__))]}
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=False, logging_level="warning")
    return ray


def node_addresses() -> list[str]:
    """Advertised addresses of every alive node, and of this driver, of the running Ray instance."""
    import ray

    nodes = [n["NodeManagerAddress"] for n in ray.nodes() if n.get("Alive", True)]
    return sorted(set(nodes) | {ray.util.get_node_ip_address()})


# ---------------------------------------------------------------------------------------------
# Results, checkpoints and policies
# ---------------------------------------------------------------------------------------------
def iteration_metrics(result: dict) -> dict[str, Any]:
    """The numbers of one ``algo.train()`` result worth logging, as plain floats."""
    runners = result.get("env_runners", {})
    out: dict[str, Any] = {
        "iteration": int(result.get("training_iteration", 0)),
        "env_steps": int(runners.get("num_env_steps_sampled_lifetime",
                                     result.get("num_env_steps_sampled_lifetime", 0))),
        "episodes": int(runners.get("num_episodes_lifetime", 0)),
    }
    for key in ("mission_time_s", "success_rate", "episode_len_mean", "episode_return_mean"):
        if key in runners and runners[key] is not None and np.isfinite(runners[key]):
            out[key] = float(runners[key])
    for agent, value in (runners.get("return_env") or {}).items():
        out[f"return_env/{agent}"] = float(value)
    return out


def save_checkpoint(algo: Any, path: str | Path, train: TrainConfig, env_config: EnvConfig) -> Path:
    """``algo.save_to_path`` plus the uav_marl metadata that :func:`policy_from_checkpoint` reads."""
    path = Path(path).resolve()
    algo.save_to_path(str(path))
    meta = {"backend": "rllib", "layout": train.layout, "agents": list(LAYOUTS[train.layout]),
            "env_config": as_dict(env_config), "train_config": as_dict(train)}
    try:
        import ray

        meta["ray_version"] = ray.__version__
    except ImportError:  # pragma: no cover - save_to_path needs Ray
        pass
    (path / META_FILE).write_text(json.dumps(meta, indent=2))
    return path


def _checkpoint_dir(path: str | Path) -> Path | None:
    path = Path(path)
    for candidate in (path, path / CHECKPOINT_DIR):
        if (candidate / META_FILE).is_file() and (candidate / Path(*MODULES_SUBDIR)).is_dir():
            return candidate.resolve()  # RLlib reads checkpoints through pyarrow, which needs absolute paths
    return None


def is_checkpoint(path: str | Path) -> bool:
    """True if ``path`` is an RLlib checkpoint written by this module, or a run folder holding one.
    Needs no Ray, so the CLI can ask before choosing a loader."""
    return _checkpoint_dir(path) is not None


def read_checkpoint_meta(path: str | Path) -> dict:
    ckpt = _checkpoint_dir(path)
    if ckpt is None:
        raise FileNotFoundError(f"{path}: not an RLlib checkpoint of uav-marl (no {META_FILE} beside "
                                f"{'/'.join(MODULES_SUBDIR)})")
    return json.loads((ckpt / META_FILE).read_text())


def policy_from_checkpoint(path: str | Path, deterministic: bool = False, seed: int = 0) -> tuple[Any, EnvConfig, str]:
    """(policy, EnvConfig, layout) from an RLlib checkpoint (or its run folder).

    The policy is a :data:`uav_marl.baselines.Policy`: each agent's RLModule, rebuilt from the
    checkpoint without the Algorithm (no Ray cluster needed), maps its (B, obs) observations to
    (B, ...) actions through ``forward_inference`` and the module's inference distribution, as
    RLlib's env runner does: a sample (the default, like ``uav-marl evaluate``) drawn from a torch
    generator state of its own seeded with ``seed``, or the mode if ``deterministic``. Box actions
    are clipped into the space (the env would clip them too).
    """
    import torch
    from gymnasium import spaces
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.rl_module import RLModule

    ckpt = _checkpoint_dir(path)
    meta = read_checkpoint_meta(path)
    env_config = from_mapping(EnvConfig, meta["env_config"])
    layout = meta["layout"]
    # RLlib's own from_checkpoint logs a deprecation warning about its internal RLModuleConfig.
    rl_module_logger = logging.getLogger("ray.rllib.core.rl_module.rl_module")
    level = rl_module_logger.level
    rl_module_logger.setLevel(logging.ERROR)
    try:
        modules = {agent: RLModule.from_checkpoint(str(ckpt.joinpath(*MODULES_SUBDIR, agent)))
                   for agent in LAYOUTS[layout]}
    finally:
        rl_module_logger.setLevel(level)
    for module in modules.values():
        module.eval()
    dists = {agent: module.get_inference_action_dist_cls() for agent, module in modules.items()}
    # RLlib's distributions sample from torch's global generator: keep a private state and swap it in.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        rng_state = [torch.get_rng_state()]

    def rllib_policy(observations: dict[str, np.ndarray], sim: Any) -> dict[str, np.ndarray]:
        actions: dict[str, np.ndarray] = {}
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.set_rng_state(rng_state[0])
            for agent, module in modules.items():
                obs = torch.as_tensor(np.asarray(observations[agent], dtype=np.float32))
                out = module.forward_inference({Columns.OBS: obs})
                dist = dists[agent].from_logits(out[Columns.ACTION_DIST_INPUTS])
                if deterministic:
                    dist = dist.to_deterministic()
                action = dist.sample().cpu().numpy()
                space = sim.action_space(agent) if sim is not None else module.action_space
                if isinstance(space, spaces.Box):
                    action = np.clip(action, space.low, space.high).astype(np.float32)
                else:
                    action = action.astype(np.int64)
                actions[agent] = action
            rng_state[0] = torch.get_rng_state()
        return actions

    return rllib_policy, env_config, layout


# ---------------------------------------------------------------------------------------------
# Configuration from the command line (the native trainer's flags, trainers.cli)
# ---------------------------------------------------------------------------------------------
def configs_from_args(config_path: str | None, assignments: Sequence[str], *, env_config_path: str | None = None,
                      layout: str | None = None, seed: int | None = None, steps: int | None = None,
                      episodes: int | None = None, num_envs: int | None = None) -> tuple[TrainConfig, EnvConfig]:
    """(TrainConfig, EnvConfig) exactly as ``uav-marl train`` builds them: defaults < ``--config``
    (train YAML with an optional ``env`` entry; a file of EnvConfig fields only is read as the env
    part) < ``--env-config`` < ``--set`` (``KEY`` or ``env.KEY``: EnvConfig; ``train.KEY``:
    TrainConfig) < explicit flags."""
    train_values: dict[str, Any] = {}
    env_values: dict[str, Any] = {}
    if config_path:
        raw = load_yaml(config_path)
        if raw and set(raw) <= _ENV_FIELDS:
            env_values.update(raw)
        else:
            train_part, env_part = load_train_yaml(config_path)
            train_values.update(train_part)
            env_values.update(env_part)
    if env_config_path:
        env_values.update(load_yaml(env_config_path))
    apply_set_options(assignments, train_values, env_values)
    if layout is not None:
        train_values["layout"] = layout
    if seed is not None:
        train_values["seed"] = seed
    if episodes is not None:
        train_values.update(episodes=episodes, steps=None)
    if steps is not None:
        train_values.update(steps=steps, episodes=None)
    if num_envs is not None:
        train_values["num_envs"] = num_envs
    return build_configs(train_values, env_values)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uav-marl train --backend rllib",
        description="Train one PPO policy per agent with Ray RLlib (new API stack, PettingZoo wrapper). "
                    "Hyperparameters: TrainConfig (uav_marl/configs/train/*.yaml); the system: EnvConfig.")
    parser.add_argument("--agents", type=int, choices=(2, 3), default=None,
                        help="2: channel + continuous agents (Hybrid Action, default); 3: adds power_agent "
                             "(Triple PPO)")
    parser.add_argument("--power", choices=("learned", "equal"), default=None,
                        help="'equal': every user at P_max (Equal Power benchmark, layout 'ep')")
    parser.add_argument("--layout", choices=tuple(LAYOUTS), default=None, help="the layout directly")
    parser.add_argument("--num-env-runners", type=int, default=0,
                        help="remote sampling actors (0: sample in the driver process)")
    parser.add_argument("--envs-per-env-runner", type=int, default=None,
                        help="env copies stepped by each env runner (default: TrainConfig.num_envs split over the "
                             "runners)")
    parser.add_argument("--address", default=None,
                        help="join a running Ray cluster ('auto', 'HOST:6379'); default: RAY_ADDRESS if set, else "
                             "a private local Ray on 127.0.0.1")
    parser.add_argument("--no-ship-package", action="store_true",
                        help="with --address: do not ship uav_marl/trainers through runtime_env (workers have them)")
    budget = parser.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, help="budget in env steps (whole training iterations)")
    budget.add_argument("--episodes", type=int, help="budget in finished episodes")
    parser.add_argument("--seed", type=int, default=None, help="RLlib seed (modules, env runners' env seeds)")
    parser.add_argument("--config", help="train YAML: TrainConfig keys and an optional 'env' mapping or file")
    parser.add_argument("--env-config", help="YAML file of EnvConfig fields (e.g. uav_marl/configs/easy.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one EnvConfig field, or a TrainConfig field as train.KEY=VALUE (repeatable)")
    parser.add_argument("--num-envs", type=int, default=None,
                        help="TrainConfig.num_envs: with rollout_steps it sets the train batch (env steps per update)")
    parser.add_argument("--out", default=None, help="run folder (default runs/rllib-<layout>-s<seed>)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint (its own configuration is used)")
    parser.add_argument("--tune", action="store_true", help="run through ray.tune.Tuner instead of a plain loop")
    parser.add_argument("--quiet", action="store_true", help="no per-iteration lines")
    return parser


def budget_env_steps(train: TrainConfig, env_config: EnvConfig) -> int:
    """The step budget, or for an episode budget its upper bound (every episode runs to T_max);
    the learning-rate schedule anneals over it."""
    if train.steps is not None:
        return int(train.steps)
    return int(train.episodes or 0) * env_config.max_steps


def _budget_reached(metrics: dict, train: TrainConfig) -> bool:
    if train.steps is not None:
        return metrics["env_steps"] >= train.steps
    return metrics["episodes"] >= (train.episodes or 0)


def _format_line(m: dict, rate: float) -> str:
    parts = [f"iter {m['iteration']:4d}", f"steps {m['env_steps']:8d}", f"episodes {m['episodes']:6d}"]
    if "mission_time_s" in m:
        parts.append(f"mission time {m['mission_time_s']:6.2f} s")
    if "success_rate" in m:
        parts.append(f"success {m['success_rate']:4.0%}")
    parts.append(f"{rate:7.0f} env-steps/s")
    return " | ".join(parts)


def train(train_config: TrainConfig, env_config: EnvConfig, out: str | Path, *, num_env_runners: int = 0,
          envs_per_env_runner: int | None = None, restore: str | None = None, verbose: bool = True,
          max_iterations: int | None = None) -> dict[str, Any]:
    """Train with a plain ``algo.train()`` loop until the budget is reached; returns the summary.

    Ray must be initialised (see :func:`init_ray`). ``max_iterations`` caps the loop (tests).
    The driver's torch uses ``train_config.torch_threads`` threads (remote env runners get one
    thread each from Ray); small MLPs are several times slower with more threads on two cores.
    """
    import torch

    torch.set_num_threads(train_config.torch_threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    total = budget_env_steps(train_config, env_config)
    config = build_algo_config(train_config, env_config, num_env_runners=num_env_runners,
                               envs_per_env_runner=envs_per_env_runner, total_env_steps=total)
    started = time.perf_counter()
    algo = config.build_algo()
    build_s = time.perf_counter() - started
    if restore:
        ckpt = _checkpoint_dir(restore)
        algo.restore_from_path(str((ckpt if ckpt is not None else Path(restore)).resolve()))
    metrics_path = out / "metrics.jsonl"
    history: list[dict] = []
    iteration = 0
    train_started = time.perf_counter()
    start_steps = None
    try:
        with metrics_path.open("a") as log:
            while True:
                result = algo.train()
                iteration += 1
                m = iteration_metrics(result)
                if start_steps is None:
                    start_steps = m["env_steps"] - int(result.get("env_runners", {}).get("num_env_steps_sampled", 0))
                elapsed = time.perf_counter() - train_started
                m["wall_s"] = elapsed
                m["env_steps_per_s"] = (m["env_steps"] - start_steps) / max(elapsed, 1e-9)
                history.append(m)
                log.write(json.dumps(m) + "\n")
                log.flush()
                if verbose:
                    print(_format_line(m, m["env_steps_per_s"]), flush=True)
                if iteration % train_config.checkpoint_every == 0:
                    save_checkpoint(algo, out / CHECKPOINT_DIR, train_config, env_config)
                if _budget_reached(m, train_config) or (max_iterations is not None and iteration >= max_iterations):
                    break
        ckpt = save_checkpoint(algo, out / CHECKPOINT_DIR, train_config, env_config)
    finally:
        algo.stop()
    summary = {"backend": "rllib", "layout": train_config.layout, "checkpoint": str(ckpt),
               "iterations": iteration, "build_s": build_s, "train_wall_s": time.perf_counter() - train_started,
               "final": history[-1] if history else {},
               "num_env_runners": num_env_runners, "envs_per_env_runner": config.num_envs_per_env_runner}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def tune_train(train_config: TrainConfig, env_config: EnvConfig, out: str | Path, *, num_env_runners: int = 0,
               envs_per_env_runner: int | None = None, max_iterations: int | None = None) -> dict[str, Any]:
    """The same training through ``ray.tune.Tuner``. The Tuner gets the config's algorithm class,
    never its registered name (a name makes Tune import every RLlib algorithm)."""
    from ray import tune

    out = Path(out).resolve()
    total = budget_env_steps(train_config, env_config)
    config = build_algo_config(train_config, env_config, num_env_runners=num_env_runners,
                               envs_per_env_runner=envs_per_env_runner, total_env_steps=total)
    stop: dict[str, Any] = ({"env_runners/num_env_steps_sampled_lifetime": train_config.steps}
                            if train_config.steps is not None
                            else {"env_runners/num_episodes_lifetime": train_config.episodes})
    if max_iterations is not None:
        stop["training_iteration"] = max_iterations
    tuner = tune.Tuner(
        config.algo_class,
        param_space=config,
        run_config=tune.RunConfig(
            name="tune", storage_path=str(out), stop=stop, verbose=0,
            checkpoint_config=tune.CheckpointConfig(checkpoint_at_end=True, num_to_keep=1),
        ),
    )
    started = time.perf_counter()
    result = tuner.fit().get_best_result()
    wall = time.perf_counter() - started
    if result.error:
        raise RuntimeError(f"tune trial failed: {result.error}")
    # The trial's checkpoint becomes the run folder's, so `uav-marl evaluate OUT` finds it.
    ckpt = out / CHECKPOINT_DIR
    if ckpt.exists():
        shutil.rmtree(ckpt)
    shutil.copytree(result.checkpoint.path, ckpt)
    meta = {"backend": "rllib", "layout": train_config.layout, "agents": list(LAYOUTS[train_config.layout]),
            "env_config": as_dict(env_config), "train_config": as_dict(train_config),
            "tune_checkpoint": str(result.checkpoint.path)}
    (ckpt / META_FILE).write_text(json.dumps(meta, indent=2))
    summary = {"backend": "rllib", "layout": train_config.layout, "checkpoint": str(ckpt), "tune": True,
               "train_wall_s": wall, "final": iteration_metrics(result.metrics)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.num_env_runners < 0:
        parser.error(f"--num-env-runners: {args.num_env_runners} is out of range; allowed [0, inf)")
    for name in ("envs_per_env_runner", "episodes", "steps", "num_envs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"--{name.replace('_', '-')}: {value} is out of range; allowed [1, inf)")
    restore = None
    try:
        if args.resume:
            if args.out is None or not is_checkpoint(args.out):
                parser.error("--resume needs --out RUN_DIR holding an RLlib checkpoint")
            meta = read_checkpoint_meta(args.out)
            train_config = from_mapping(TrainConfig, meta["train_config"])
            env_config = from_mapping(EnvConfig, meta["env_config"])
            if args.steps is not None:
                train_config = train_config.replace(steps=args.steps, episodes=None)
            if args.episodes is not None:
                train_config = train_config.replace(episodes=args.episodes, steps=None)
            restore = args.out
        else:
            layout = layout_from_flags(args.agents, args.power, args.layout)
            train_config, env_config = configs_from_args(
                args.config, args.set, env_config_path=args.env_config, layout=layout, seed=args.seed,
                steps=args.steps, episodes=args.episodes, num_envs=args.num_envs)
        check_supported(train_config)
    except ConfigError as err:
        print(f"config error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out or f"runs/rllib-{train_config.layout}-s{train_config.seed}")
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        print("the rllib backend needs the rllib extra: pip install 'uav-marl[rllib]'", file=sys.stderr)
        return 2
    loopback_environment(args.address)
    import ray

    owns_ray = not ray.is_initialized()
    init_ray(args.address, num_cpus=max(os.cpu_count() or 1, args.num_env_runners + 1),
             ship_package=not args.no_ship_package)
    print(f"ray {ray.__version__}: node(s) at {', '.join(node_addresses())}; layout {train_config.layout} "
          f"({', '.join(LAYOUTS[train_config.layout])}); {args.num_env_runners} env runner(s) x "
          f"{args.envs_per_env_runner or envs_per_runner(train_config, args.num_env_runners)} env(s)", flush=True)
    try:
        if args.tune:
            summary = tune_train(train_config, env_config, out, num_env_runners=args.num_env_runners,
                                 envs_per_env_runner=args.envs_per_env_runner)
        else:
            summary = train(train_config, env_config, out, num_env_runners=args.num_env_runners,
                            envs_per_env_runner=args.envs_per_env_runner, restore=restore,
                            verbose=not args.quiet)
    finally:
        if owns_ray:
            ray.shutdown()
    final = summary.get("final", {})
    print(f"trained {train_config.layout} (rllib): {final.get('episodes', 0)} episodes, "
          f"{final.get('env_steps', 0)} env steps in {summary.get('train_wall_s', float('nan')):.1f} s; "
          f"mission time {final.get('mission_time_s', float('nan')):.2f} s, "
          f"success {final.get('success_rate', float('nan')):.0%} (last 100 episodes)\n"
          f"checkpoint: {summary['checkpoint']}  (uav-marl evaluate {out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
