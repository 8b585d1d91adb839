"""The memory a run's rollout buffers take, and the bound that refuses a run before it allocates them.

Every field of TrainConfig and EnvConfig lies in its declared range, yet their product may not fit:
4096 copies x 100,000 slots x 64 users x 16 channels stands for terabytes. Between two updates each
learner keeps, per copy and slot, its observation, its action and four numbers (log-probability,
value, reward, done), in float32, and holds them twice during the update (as collected and stacked).
:func:`rollout_bytes` counts exactly that, so it is a lower estimate (the networks' activations,
minibatches and the simulator come on top). A run whose estimate exceeds
:data:`MEMORY_FRACTION` of the machine's physical memory is refused (:func:`check_rollout_memory`).
"""

from __future__ import annotations

import math
import os

from trainers.config import TrainConfig
from uav_marl.config import ConfigError, EnvConfig
from uav_marl.layout import layout_named
from uav_marl.spaces import build_spaces

MEMORY_FRACTION = 0.5
FLOAT32_BYTES = 4
SCALARS_PER_SLOT = 4  # log-probability, value, reward, done
COPIES_HELD = 2  # as collected, and stacked for the update


def rollout_bytes(train_config: TrainConfig, env_config: EnvConfig) -> int:
    """Bytes of the rollout buffers of all learners (see the module docstring); with ``num_users_mix``,
    those of its largest N (one rollout per N in turn)."""
    num_users = max((*train_config.num_users_mix, env_config.num_users))
    layout = layout_named(train_config.layout)
    # The spaces alone (no simulator: it would compile the kernels before train says where the run goes).
    obs_spaces, act_spaces, _ = build_spaces(env_config.replace(num_users=num_users), layout)
    per_slot = sum(math.prod(obs_spaces[agent].shape) + math.prod(act_spaces[agent].shape) + SCALARS_PER_SLOT
                   for agent in layout.agents)
    return train_config.num_envs * train_config.rollout_steps * per_slot * FLOAT32_BYTES * COPIES_HELD


def physical_memory_bytes() -> int:
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_rollout_memory(train_config: TrainConfig, env_config: EnvConfig) -> None:
    """ConfigError naming the fields whose product sets the rollout's size, if its buffers would take
    more than MEMORY_FRACTION of this machine's memory."""
    needed, limit = rollout_bytes(train_config, env_config), int(MEMORY_FRACTION * physical_memory_bytes())
    if needed > limit:
        raise ConfigError(
            f"train.num_envs = {train_config.num_envs} x train.rollout_steps = {train_config.rollout_steps} with "
            f"num_users = {env_config.num_users}, num_channels = {env_config.num_channels}: the rollout buffers "
            f"alone would take {needed / 2**30:.1f} GiB, more than {MEMORY_FRACTION:.0%} of this machine's "
            f"{physical_memory_bytes() / 2**30:.1f} GiB; lower one of them")
