"""Stable-Baselines3's PPO on the centralised view: one controller for both agents, B copies in one VecEnv.

    pip install -e ".[train,sb3]"
    python -m trainers.recipes.sb3_ppo --steps 2000000 --seed 0

The env is :class:`uav_marl.integrations.sb3.UAVSemComVecEnv` (64 copies of the flat centralised view:
the global state in, one ``Box(-1, 1)`` action out, the first N entries binned into each user's channel),
following the data curriculum (``uav_marl.curriculum``: 0.5 U to U over the first 20% of the budget).
:class:`TaskEndsAtTmax` multiplies the rewards by 0.1 and drops ``TimeLimit.truncated``, so SB3 treats
T_max as the end of the task (the native ``bootstrap_truncation: false``). The reward is the continuous
agent's (the shared reward plus the out-of-area penalty).

Settings (``configs/train/hybrid.yaml``'s where SB3 has them): ``n_steps`` 32 x 64 copies = 2048 env
steps per update, 4 epochs of 512-step minibatches, Adam 6e-4 annealed linearly to 0, gamma 0.99, GAE
lambda 0.95, clip 0.2, no entropy bonus, value loss x 0.5, gradient norm 0.5, separate 64-64 tanh actor
and critic, initial log-std -0.5. SB3's own MLP policy: no per-user channel head, the power mean starts
mid-range, one joint advantage for every action entry.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnvWrapper

from trainers.recipes.common import RecipeResult, recipe_train_config, run_recipe, training_episode_summary
from uav_marl.config import EnvConfig
from uav_marl.curriculum import DataCurriculum
from uav_marl.integrations.sb3 import UAVSemComVecEnv
from uav_marl.vector import UAVSemComVector


class TaskEndsAtTmax(VecEnvWrapper):
    """Rewards x ``reward_scale``; a copy cut at T_max is reported as terminated (no bootstrap);
    finished episodes' mission time and success are kept in ``episodes``."""

    def __init__(self, venv: Any, reward_scale: float) -> None:
        super().__init__(venv)
        self.reward_scale = float(reward_scale)
        self.episodes: list[tuple[float, bool]] = []

    def reset(self) -> np.ndarray:
        return self.venv.reset()

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            info.pop("TimeLimit.truncated", None)
            if "mission_time_s" in info:
                self.episodes.append((float(info["mission_time_s"]), bool(info["success"])))
        return obs, rewards * self.reward_scale, dones, infos


def central_policy(model: PPO, codec: Any) -> Any:
    """A :data:`uav_marl.actions.Policy`: SB3's deterministic action on the global state, decoded per agent."""

    def policy(observations: dict[str, np.ndarray], sim: UAVSemComVector) -> dict[str, np.ndarray]:
        flat, _ = model.predict(sim.state(), deterministic=True)
        return codec.decode(flat)

    return policy


def train(env_config: EnvConfig, steps: int, seed: int = 0, num_envs: int = 64, n_steps: int = 32) -> RecipeResult:
    """Train SB3's PPO for ``steps`` env steps (whole updates of ``num_envs * n_steps``)."""
    torch.set_num_threads(1)
    cfg = recipe_train_config(seed, steps)
    curriculum = DataCurriculum(cfg.curriculum_data_fraction, cfg.curriculum_budget_fraction, budget_steps=steps)
    raw = UAVSemComVecEnv(num_envs, "hybrid", config=env_config, curriculum=curriculum)
    env = TaskEndsAtTmax(raw, cfg.reward_scale)
    batch = num_envs * n_steps
    model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=batch // cfg.num_minibatches, n_epochs=cfg.update_epochs,
                learning_rate=lambda remaining: cfg.learning_rate * remaining, gamma=cfg.gamma,
                gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_coef, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
                max_grad_norm=cfg.max_grad_norm, seed=seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": {"pi": list(cfg.hidden_sizes), "vf": list(cfg.hidden_sizes)},
                               "activation_fn": torch.nn.Tanh, "log_std_init": cfg.log_std_init})
    updates = max(1, steps // batch)
    started = time.perf_counter()
    model.learn(total_timesteps=updates * batch)
    wall = time.perf_counter() - started
    settings = {"num_envs": num_envs, "n_steps": n_steps, **training_episode_summary(env.episodes)}
    return RecipeResult("SB3 PPO (centralised)", central_policy(model, raw.venv.codec), int(model.num_timesteps),
                        wall, settings)


def main(argv: list[str] | None = None) -> int:
    return run_recipe(train, argv, "Stable-Baselines3 PPO on uav-marl's centralised view (hybrid, N = 5)", 2_000_000)


if __name__ == "__main__":
    raise SystemExit(main())
