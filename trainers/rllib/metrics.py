"""What RLlib reports: mission time, success rate and env-unit returns per finished episode (a
callback on the env runners), and the numbers of one training iteration worth logging."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np


@functools.cache
def metrics_callback_class() -> type:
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
