"""Training hyperparameters: the :class:`TrainConfig` schema lives here, the values in YAML
(``configs/train/{hybrid,triple,ep}.yaml``).

The schema machinery is :mod:`uav_marl.config`'s (``spec`` fields with a doc and an allowed range,
unknown keys are errors). A train YAML file holds TrainConfig keys and, optionally, an ``env``
entry: either a mapping of :class:`~uav_marl.config.EnvConfig` fields or the path of an EnvConfig
YAML file (relative to the train file).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from uav_marl.config import (
    ConfigError,
    EnvConfig,
    as_dict,
    from_mapping,
    load_yaml,
    parse_set_option,
    validate,
)
from uav_marl.config import field_docs as _field_docs
from uav_marl.config import spec as _spec
from uav_marl.vector import LAYOUTS

MAX_HIDDEN_LAYERS = 8
MOVE_HEADS = ("auto", "mlp", "attention", "data_attention")
#: (low, high) of a Gaussian head's log std where it is a free parameter: the allowed log_std_init values,
#: and the range the parameter is clamped to while learning (trainers.networks; the per-user networks).
LOG_STD_BOUNDS = (-20.0, 2.0)


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of the shared rollout loop and of every agent's PPO learner.

    The defaults are the tuned values for ``uav-marl train --agents 2`` at the default EnvConfig
    (they are repeated, with comments, in ``configs/train/hybrid.yaml``). Triple PPO and Equal Power
    use the same values, changing only ``layout``. "Env step" means one slot of one copy: an update
    consumes ``num_envs * rollout_steps`` env steps per agent.
    """

    # What to train -----------------------------------------------------------------------------
    layout: str = _spec("hybrid", "agents: 'hybrid' (Hybrid Action, 2 agents), 'ep' (Equal Power, 2 agents), "
                        "'triple' (Triple PPO, adds power_agent)", choices=tuple(LAYOUTS))
    # torch.manual_seed takes at most 2^64 - 1; the bound is EnvConfig.placement_seed's.
    seed: int = _spec(0, "one seed for torch (network init, sampling, minibatches) and the env copies", low=0,
                      high=2**63 - 1)

    # Budget: exactly one of episodes / steps ---------------------------------------------------
    episodes: int | None = _spec(30000, "budget in finished episodes (the paper trains 5000); training stops "
                                 "after the update in which it is reached; null to budget by steps", low=1)
    steps: int | None = _spec(None, "budget in env steps (slots summed over copies), rounded up to whole "
                              "updates; used when episodes is null", low=1)

    # Rollout -----------------------------------------------------------------------------------
    num_envs: int = _spec(64, "B, copies of the system stepped together", low=1, high=4096)
    rollout_steps: int = _spec(32, "slots per copy collected between two updates", low=1, high=100000)

    # Curriculum --------------------------------------------------------------------------------
    curriculum_data_fraction: float = _spec(0.5, "U of the training episodes at the start, as a fraction of "
                                            "the env's data_bits; it grows linearly to data_bits over the "
                                            "first curriculum_budget_fraction of the budget, so that the first, "
                                            "random missions finish and the time reward has a gradient (1: "
                                            "no curriculum; docs/training.md)", low=0,
                                            low_open=True, high=1)
    curriculum_budget_fraction: float = _spec(0.2, "share of the budget (episodes or steps) after which the "
                                              "curriculum's U is the env's data_bits (relative to the budget, "
                                              "as anneal_lr: a budget extended on resume stretches it)", low=0,
                                              low_open=True, high=1)

    # PPO ---------------------------------------------------------------------------------------
    gamma: float = _spec(0.99, "discount factor per slot", low=0, high=1)
    gae_lambda: float = _spec(0.95, "GAE lambda (0 = one-step TD, 1 = Monte Carlo)", low=0, high=1)
    learning_rate: float = _spec(6e-4, "Adam step size of actor and critic (6e-4: docs/training.md)", low=0,
                                 low_open=True, high=1)
    anneal_lr: bool = _spec(True, "decay the learning rate linearly to 0 over the budget")
    # Adam adds eps in float32, where below about 1e-45 it is 0 and a parameter with no gradient gets 0 / 0 = NaN.
    adam_eps: float = _spec(1e-5, "Adam epsilon", low=1e-12, high=1)
    update_epochs: int = _spec(4, "passes over each rollout per update", low=1, high=1000)
    num_minibatches: int = _spec(4, "minibatches per epoch (the rollout is split evenly)", low=1)
    clip_coef: float = _spec(0.2, "PPO ratio clip epsilon", low=0, low_open=True, high=1)
    clip_vloss: bool = _spec(False, "clip the value update around the rollout's values (CleanRL option)")
    ent_coef: float = _spec(0.0, "entropy bonus coefficient, for every agent", low=0, high=1)
    vf_coef: float = _spec(0.5, "value loss coefficient", low=0, high=10)
    # 1e6 is in effect no clipping; the bound keeps it far inside float32, where torch computes the norm.
    max_grad_norm: float = _spec(0.5, "clip the global gradient norm of each loss (actor and critic together)",
                                 low=0, low_open=True, high=1e6)
    norm_adv: bool = _spec(True, "normalise advantages per minibatch (zero mean, unit std)")
    target_kl: float | None = _spec(None, "stop an update's epochs early when the approximate KL exceeds "
                                    "this; null never stops", low=0, low_open=True, high=1)
    bootstrap_truncation: bool = _spec(False, "true: a copy truncated at T_max bootstraps r + gamma V(final_obs); "
                                       "false (default): T_max ends the task, as its fail_penalty says (see "
                                       "docs/training.md: bootstrapping there traps the learners)")
    normalize_obs: bool = _spec(False, "standardise each learner's observations by running mean and variance "
                                "(kept in checkpoints; frozen in predict)")
    utility_advantage: bool = _spec(True, "the continuous agent's eta dimensions learn from their own advantage, "
                                    "w_n (u_n - V_u,n(s)) of the utility part of the reward (eta changes nothing "
                                    "else); the other dimensions from the full reward's GAE (docs/training.md)")
    potential_shaping: float = _spec(0.0, "coef of the potential Phi(s) = -coef mean_n (U_res,n/U)^2 whose "
                                     "shaping gamma Phi(s') - Phi(s) every learner adds to its reward (0 = off); "
                                     "policy-invariant, dense (docs/training.md); reward units", low=0, high=1e6)
    # Rewards are scaled in float32: 1e3 times the env's largest per-slot reward (about 3e9: fail and
    # out-of-area penalties of 1e9, 1e6 per s over 1000 s slots) plus potential_shaping's 1e6 is about 3e12,
    # and a return over a 1e5-slot rollout, squared in the value loss, stays below float32's 3.4e38.
    reward_scale: float = _spec(0.1, "rewards are multiplied by this before learning (returns of ~-40..-200 "
                                "become ~-4..-20); logs keep the env's units", low=0, low_open=True, high=1e3)

    # Networks ----------------------------------------------------------------------------------
    # At most MAX_HIDDEN_LAYERS of width 1024: about 8M weights per network, 1 GB with Adam's moments for
    # every network of Triple PPO; a width of 1e8 would not fit in memory.
    hidden_sizes: tuple[int, ...] = _spec((64, 64), "hidden layer widths of every actor and critic MLP "
                                          f"(1 to {MAX_HIDDEN_LAYERS} layers)", low=1, high=1024)
    activation: str = _spec("tanh", "hidden activation", choices=("tanh", "relu"))
    log_std_init: float = _spec(-0.5, "initial log standard deviation of the Gaussian heads", low=LOG_STD_BOUNDS[0],
                                high=LOG_STD_BOUNDS[1])
    model_scale_log_std_init: float | None = _spec(-2.3, "initial log standard deviation of the continuous "
                                                   "agent's N model-scale entries (eta): -2.3 is sigma 0.10 of "
                                                   "the [-1, 1] range, so the exploration noise does not pull "
                                                   "the mean to the bound eta = 1 (benchmarks/eta_bias.py); "
                                                   "null: log_std_init", low=LOG_STD_BOUNDS[0], high=LOG_STD_BOUNDS[1])
    channel_head: str = _spec("per_user", "channel agent's head: 'mlp' (a linear layer per user and channel) or "
                              "'per_user' (one scorer shared by every user-channel pair; factorised channels only)",
                              choices=("mlp", "per_user"))
    network: str = _spec("mlp", "every agent's actor and critic: 'mlp' (MLPs over the whole observation, sized for "
                         "the env's N and M) or 'deepsets' (per-user, permutation-equivariant networks whose "
                         "parameters do not depend on N, trainers/per_user.py: the policy acts at any N)",
                         choices=("mlp", "deepsets"))
    num_users_mix: tuple[int, ...] = _spec((), "N of the training episodes, one rollout (and update) per N in turn, "
                                           "each N with its own num_envs copies whose episodes go on at its next "
                                           "turn; empty: the env's num_users alone; needs network 'deepsets'",
                                           low=1, high=64)
    move_head: str = _spec("auto", "the continuous agent's UAV-move mean: 'mlp' (an output of the actor like "
                           "every other entry), 'attention' (plus the step to a target point, the users' positions "
                           "weighted by a softmax of learned per-user scores) or 'data_attention' (the same with "
                           "log U_res,n / U added to each score: untrained, it flies to the data-weighted centroid "
                           "of the users, greedy's flight); the attention heads need the users' positions observed; "
                           "'auto': data_attention where they are (randomize_users or observe_user_positions), else "
                           "mlp (docs/training.md)", choices=MOVE_HEADS)
    initial_power: str = _spec("max", "where the power dimensions' mean starts: 'max' (the head's bias at "
                               "the top of the range, P_max: the equal-power point, which the planner finds "
                               "optimal, docs/model.md) or 'mid' (CleanRL's zero-mean head, P_max / 2)",
                               choices=("mid", "max"))
    squash_actions: bool = _spec(False, "Box actions are tanh(u), u Gaussian (log-probs with the tanh Jacobian), "
                                 "instead of a Gaussian clipped into the space: reaches the bounds smoothly")
    squash_model_scales: bool = _spec(False, "the continuous agent's N model-scale entries (eta) alone are tanh(u), "
                                      "u Gaussian (log-probs with the tanh Jacobian); its powers and move stay "
                                      "clipped Gaussians: eta near 1 without the clip's pull to the bound")
    state_dependent_std: bool = _spec(False, "Gaussian log-std from a head on the actor features instead of "
                                      "a free parameter per dimension")

    # Bookkeeping -------------------------------------------------------------------------------
    checkpoint_every: int = _spec(25, "updates between two checkpoints (one is always written at the end)",
                                  low=1, high=10**6)
    torch_threads: int = _spec(1, "torch intra-op threads (small MLPs: 1 is fastest on 2 cores)", low=1, high=256)
    learner_workers: int = _spec(1, "worker processes that hold the learners of all agents but the first, which act "
                                 "and learn there while the main process does the first agent's (0: all in the "
                                 "main process; Linux with torch_threads 1 only, else 0); the numbers are the "
                                 "same either way, only the wall time differs", low=0, high=64)

    def __post_init__(self) -> None:
        validate(self)
        if self.episodes is None and self.steps is None:
            raise ConfigError("episodes/steps: give one budget (both are None)")
        if self.episodes is not None and self.steps is not None:
            raise ConfigError("episodes/steps: give one budget, not both (set the other to null)")
        if not 1 <= len(self.hidden_sizes) <= MAX_HIDDEN_LAYERS:
            raise ConfigError(f"hidden_sizes: {len(self.hidden_sizes)} hidden layers; allowed 1 to "
                              f"{MAX_HIDDEN_LAYERS}")
        if self.num_users_mix and self.network != "deepsets":
            raise ConfigError(f"num_users_mix: {list(self.num_users_mix)} needs network 'deepsets' (an 'mlp' "
                              f"network is sized for one N); set train.network=deepsets")
        if len(set(self.num_users_mix)) != len(self.num_users_mix):
            raise ConfigError(f"num_users_mix: {list(self.num_users_mix)} names an N twice")
        if self.num_minibatches > self.num_envs * self.rollout_steps:
            raise ConfigError(f"num_minibatches: {self.num_minibatches} exceeds the rollout size "
                              f"num_envs * rollout_steps = {self.num_envs * self.rollout_steps}")

    @property
    def batch_size(self) -> int:
        """Env steps per agent per update (num_envs * rollout_steps)."""
        return self.num_envs * self.rollout_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def has_data_curriculum(self) -> bool:
        """Whether the training episodes start with less data than the env's (curriculum_data_fraction < 1)."""
        return self.curriculum_data_fraction < 1.0

    def replace(self, **changes: Any) -> TrainConfig:
        """A validated copy with some fields changed; unknown names raise ConfigError."""
        return from_mapping(TrainConfig, as_dict(self), **changes)


# Learner options RLlib's PPO has no counterpart for. A --backend rllib run starts from these values
# instead of the native defaults; choosing the native ones explicitly there is refused
# (trainers.rllib.algorithm.check_supported).
RLLIB_BASE_VALUES: dict[str, Any] = {"channel_head": "mlp", "utility_advantage": False, "initial_power": "mid",
                                     "model_scale_log_std_init": None, "curriculum_data_fraction": 1.0}


def resolved_move_head(config: TrainConfig, env_config: EnvConfig) -> str:
    """The move head ``config.move_head`` names on ``env_config`` ('auto' resolved); ConfigError for an
    attention head where the users' positions are not observed."""
    if config.move_head == "auto":
        return "data_attention" if env_config.observes_positions else "mlp"
    if config.move_head != "mlp" and not env_config.observes_positions:
        raise ConfigError(f"move_head: {config.move_head!r} needs the users' positions observed; set "
                          f"randomize_users=true or observe_user_positions=true (or move_head mlp)")
    return config.move_head


def field_docs() -> list[tuple[str, Any, str, str]]:
    """(name, default, doc, allowed range) of every TrainConfig field (for the README table)."""
    return _field_docs(TrainConfig)


def layout_for(agents: int, power: str | None) -> str:
    """``--agents 2`` is Hybrid Action, ``--agents 2 --power equal`` Equal Power, ``--agents 3`` Triple PPO."""
    if agents == 2:
        return "ep" if power == "equal" else "hybrid"
    if agents == 3:
        if power == "equal":
            raise ConfigError("--agents 3 --power equal: Triple PPO learns the powers; Equal Power has 2 agents")
        return "triple"
    raise ConfigError(f"--agents: {agents} is not allowed; expected 2 or 3")


def layout_from_flags(agents: int | None, power: str | None, layout: str | None) -> str | None:
    """The layout named by ``--agents``/``--power``/``--layout``, as the native CLI reads them."""
    chosen: list[tuple[str, str]] = []
    if agents is not None:
        flag = f"--agents {agents}" + (" --power equal" if power == "equal" else "")
        chosen.append((flag, layout_for(agents, power)))
    elif power == "equal":
        chosen.append(("--power equal", "ep"))
    elif power == "learned" and layout is None:
        chosen.append(("--power learned", "hybrid"))
    if layout is not None:
        chosen.append(("--layout", layout))
    layouts = {name for _, name in chosen}
    if len(layouts) > 1:
        raise ConfigError("conflicting layout flags: " + ", ".join(f"{flag} -> {name}" for flag, name in chosen))
    return layouts.pop() if layouts else None


def apply_set_options(assignments: list[str], train_values: dict, env_values: dict) -> None:
    """Route CLI ``--set key=value`` items: ``train.key`` to TrainConfig values, ``env.key`` or a bare
    key to EnvConfig values (both dicts are updated in place)."""
    for item in assignments:
        key, value = parse_set_option(item)
        if key.startswith("train."):
            train_values[key[len("train."):]] = value
        elif key.startswith("env."):
            env_values[key[len("env."):]] = value
        else:
            env_values[key] = value


def load_train_yaml(path: str | Path) -> tuple[dict, dict]:
    """Read a train YAML file: (TrainConfig values, EnvConfig values from its optional ``env`` entry)."""
    path = Path(path)
    values = load_yaml(path)
    env = values.pop("env", None)
    if env is None:
        env_values: dict = {}
    elif isinstance(env, str):
        env_path = Path(env) if Path(env).is_absolute() else path.parent / env
        env_values = load_yaml(env_path)
    elif isinstance(env, dict):
        env_values = dict(env)
    else:
        raise ConfigError(f"config file {path}: 'env' must be a mapping of EnvConfig fields or a file path")
    return values, env_values


def config_file_values(path: str | Path) -> tuple[dict, dict]:
    """(TrainConfig values, EnvConfig values) of a ``--config`` file: a file of EnvConfig fields only is
    the env part, any other file a train YAML (``load_train_yaml``)."""
    values = load_yaml(path)
    if values and set(values) <= {f.name for f in fields(EnvConfig)}:
        return {}, values
    return load_train_yaml(path)


def build_configs(train_values: dict | None = None, env_values: dict | None = None) -> tuple[TrainConfig,
                                                                                             EnvConfig]:
    """Validated (TrainConfig, EnvConfig) from plain mappings; unknown keys are ConfigErrors."""
    train_values = dict(train_values or {})
    # A budget given one way switches the other off, so `steps: 1000` alone is enough.
    if "steps" in train_values and train_values["steps"] is not None and "episodes" not in train_values:
        train_values["episodes"] = None
    return from_mapping(TrainConfig, train_values), from_mapping(EnvConfig, env_values or {})


def to_yaml(config: TrainConfig, header: str = "") -> str:
    """A commented YAML listing of every field (``key: value  # doc; allowed range``): how the files
    in configs/train/ are written, so their comments always match the schema."""
    import yaml

    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    defaults = TrainConfig()
    for name, _default, doc, allowed in field_docs():
        value = getattr(config, name)
        plain = list(value) if isinstance(value, tuple) else value
        text = yaml.safe_dump({name: plain}, default_flow_style=True, width=1000).strip()[1:-1]
        note = "" if value == getattr(defaults, name) else " (differs from the TrainConfig default)"
        lines.append(f"{text}  # {doc}; allowed {allowed}{note}")
    return "\n".join(lines) + "\n"
