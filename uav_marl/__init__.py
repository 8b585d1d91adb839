"""uav-marl: the UAV-assisted semantic communication system of Si et al. (GLOBECOM 2023) as a
PettingZoo environment, with baselines, experiments and (in the top-level ``trainers`` package)
independent PPO learners. Importing this package never imports torch or SuperSuit."""

from uav_marl.config import ConfigError, EnvConfig
from uav_marl.env import ENV_NAME, UAVSemComEnv, env, parallel_env
from uav_marl.gym_view import GYM_ID
from uav_marl.gym_view import register as _register_with_gymnasium
from uav_marl.layout import Layout, layout_named
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, LAYOUTS, POWER_AGENT, UAVSemComVector

__version__ = "0.1.0"

# So that gymnasium.make(GYM_ID) works after a plain `import uav_marl`, as the README shows.
_register_with_gymnasium()

__all__ = [
    "CHANNEL_AGENT",
    "CONTINUOUS_AGENT",
    "ENV_NAME",
    "GYM_ID",
    "LAYOUTS",
    "POWER_AGENT",
    "ConfigError",
    "EnvConfig",
    "Layout",
    "UAVSemComEnv",
    "UAVSemComVector",
    "__version__",
    "env",
    "layout_named",
    "parallel_env",
]
