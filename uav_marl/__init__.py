"""uav-marl: the UAV-assisted semantic communication system of Si et al. (GLOBECOM 2023) as a
PettingZoo environment, with baselines, experiments and (in the top-level ``trainers`` package)
independent PPO learners. Importing this package never imports torch."""

from uav_marl.config import ConfigError, EnvConfig
from uav_marl.env import ENV_NAME, UAVSemComEnv, env, parallel_env
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, LAYOUTS, POWER_AGENT, UAVSemComVector

__version__ = "0.1.0"

__all__ = [
    "CHANNEL_AGENT",
    "CONTINUOUS_AGENT",
    "ENV_NAME",
    "LAYOUTS",
    "POWER_AGENT",
    "ConfigError",
    "EnvConfig",
    "UAVSemComEnv",
    "UAVSemComVector",
    "__version__",
    "env",
    "parallel_env",
]
