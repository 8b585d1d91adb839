"""Versioned entry module (PettingZoo convention): ``from uav_marl import uav_semcom_v0``."""

from uav_marl.env import UAVSemComEnv, env, parallel_env

__all__ = ["UAVSemComEnv", "env", "parallel_env"]
