"""What the recipes share: the native networks as plain torch modules, a
deterministic :data:`uav_marl.actions.Policy` from actors, and the command line that trains a recipe
and evaluates it against greedy and the planner on the same episodes (:func:`uav_marl.evaluation.evaluate`)."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainers.config import TrainConfig
from uav_marl.actions import CHANNEL_AGENT, CONTINUOUS_AGENT, Policy
from uav_marl.config import EnvConfig, from_mapping, load_yaml
from uav_marl.evaluation import evaluate, format_references, format_summary
from uav_marl.vector import UAVSemComVector

#: Evaluation episodes and their seed: episode i is seeded with EVAL_SEED + i for every policy.
EVAL_EPISODES = 100
EVAL_SEED = 10_000


@dataclass
class RecipeResult:
    """A trained recipe: its deterministic policy and what the training cost."""

    library: str
    policy: Policy
    env_steps: int
    train_wall_s: float
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def env_steps_per_s(self) -> float:
        return self.env_steps / max(self.train_wall_s, 1e-9)


def native_networks(sim: UAVSemComVector, train_config: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """{agent: (actor, critic)}: the native trainer's torch modules for each agent (per-user channel
    head, power mean started at P_max, eta's small initial std), built as ``trainers.loop`` builds them.
    A recipe wraps them into its library's model classes; the library's own algorithm trains them."""
    from trainers.loop import build_learners

    learners = build_learners(train_config, sim.config)
    return {agent: (learners[agent].actor, learners[agent].critic) for agent in sim.agents}


def actor_output(actor: Any, obs: Any) -> tuple[Any, Any]:
    """(logits flattened to (..., N (M + 1)), None) of a channel actor, (mean, log_std) of a Gaussian one."""
    dist = actor(obs)
    if hasattr(dist, "log_p"):
        return dist.log_p.flatten(-2), None
    return dist.mean, dist.log_std


def deterministic_policy(actors: Mapping[str, Any]) -> Policy:
    """The mode of each actor: per user the most likely channel, the Gaussian mean for Box actions
    (the env clips it into the space)."""
    import torch

    def policy(observations: dict[str, np.ndarray], sim: UAVSemComVector) -> dict[str, np.ndarray]:
        out = {}
        with torch.no_grad():
            for agent in sim.agents:
                out[agent] = actors[agent](torch.as_tensor(observations[agent])).mode().numpy()
        return out

    return policy


def training_episode_summary(episodes: Any, last: int = 100) -> dict[str, float]:
    """``train_mission_time_s`` and ``train_success``: the means over the ``last`` finished training
    episodes, given as (mission_time_s, success) rows in the order they ended; {} without any."""
    recent = np.asarray(episodes, dtype=np.float64).reshape(-1, 2)[-last:]
    if not len(recent):
        return {}
    return {"train_mission_time_s": float(recent[:, 0].mean()), "train_success": float(recent[:, 1].mean())}


def native_recipe_result(library: str, networks: Mapping[str, tuple[Any, Any]], env_steps: int,
                         train_wall_s: float, settings: dict[str, Any], episodes: Any) -> RecipeResult:
    """The :class:`RecipeResult` of a recipe that trained :func:`native_networks`: the deterministic
    policy of their actors, ``settings`` with the :func:`training_episode_summary` of ``episodes``."""
    policy = deterministic_policy({agent: actor for agent, (actor, _) in networks.items()})
    return RecipeResult(library, policy, env_steps, train_wall_s, {**settings, **training_episode_summary(episodes)})


def recipe_train_config(seed: int, steps: int, **changes: Any) -> TrainConfig:
    """configs/train/hybrid.yaml's values (the TrainConfig defaults) with the seed and step budget."""
    return TrainConfig(seed=seed, episodes=None, steps=steps).replace(**changes)


def recipe_parser(description: str, default_steps: int) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--steps", type=int, default=default_steps, help=f"env-step budget (default {default_steps})")
    parser.add_argument("--seed", type=int, default=0, help="seed of the networks and the training episodes")
    parser.add_argument("--env-config", help="an EnvConfig YAML (default: configs/default.yaml, N = 5)")
    parser.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES,
                        help=f"evaluation episodes, seeded {EVAL_SEED} + i for every policy (default {EVAL_EPISODES})")
    parser.add_argument("--json", type=Path, help="write the result (training cost and evaluation) to this file")
    return parser


def env_config_from(path: str | None) -> EnvConfig:
    return from_mapping(EnvConfig, load_yaml(path)) if path else EnvConfig()


def evaluate_result(result: RecipeResult, env_config: EnvConfig, episodes: int = EVAL_EPISODES) -> dict[str, Any]:
    """The training cost and :func:`uav_marl.evaluation.evaluate`'s report of the deterministic policy."""
    started = time.perf_counter()
    report = evaluate(result.policy, env_config, "hybrid", episodes, EVAL_SEED)
    return {"library": result.library, "env_steps": result.env_steps, "train_wall_s": result.train_wall_s,
            "env_steps_per_s": result.env_steps_per_s, "settings": result.settings,
            "evaluation_wall_s": time.perf_counter() - started, "evaluation": report}


def run_recipe(train: Callable[..., RecipeResult], argv: list[str] | None, description: str,
               default_steps: int, add_arguments: Callable[[argparse.ArgumentParser], None] | None = None) -> int:
    """Parse the command line, train, evaluate the deterministic policy, print (and write JSON)."""
    parser = recipe_parser(description, default_steps)
    if add_arguments is not None:
        add_arguments(parser)
    args = vars(parser.parse_args(argv))
    env_config = env_config_from(args.pop("env_config"))
    episodes, out = args.pop("eval_episodes"), args.pop("json")
    result = train(env_config=env_config, **args)
    record = evaluate_result(result, env_config, episodes)
    print(f"{result.library}: {result.env_steps} env steps in {result.train_wall_s:.1f} s "
          f"({result.env_steps_per_s:.0f} env-steps/s)")
    report = record["evaluation"]
    print(format_summary(f"{result.library} (deterministic)", report["policy"]))
    print("\n".join(format_references(result.library, report)))
    if out is not None:
        out.write_text(json.dumps(record, indent=2, default=float))
    return 0


__all__ = ["CHANNEL_AGENT", "CONTINUOUS_AGENT", "EVAL_EPISODES", "EVAL_SEED", "RecipeResult", "actor_output",
           "deterministic_policy", "evaluate_result", "native_networks", "native_recipe_result",
           "recipe_train_config", "run_recipe", "training_episode_summary"]
