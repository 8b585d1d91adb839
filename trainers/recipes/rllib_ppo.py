"""RLlib's PPO (new API stack, one RLModule per agent) through the ``trainers.rllib`` backend.

    pip install -e ".[train,rllib]"
    python -m trainers.recipes.rllib_ppo --steps 2000000 --seed 0
    python -m trainers.recipes.rllib_ppo --steps 300000 --num-env-runners 1 --out runs/rllib-recipe

RLlib's PPO trains the native trainer's networks (``--module native``, the default): each agent's
actor and critic from :func:`trainers.ppo.make_ppo_learner` (per-user channel head, power mean
started at P_max, eta's initial sigma 0.1) inside an RLModule (:mod:`trainers.rllib.native_module`),
read through RLlib's own MultiCategorical and diagonal Gaussian, as the skrl and TorchRL recipes wrap
them in their model classes; ``--module rllib`` trains RLlib's default PPO module instead
(``trainers.config.RLLIB_BASE_VALUES``: one linear layer per user and channel, power mean mid-range,
a state-dependent log-std starting near 0). The rest is configs/train/hybrid.yaml through
``trainers.rllib`` (``uav-marl train --backend rllib``'s mapping, docs/interop.md) with the data
curriculum on (each env copy follows ``uav_marl.curriculum.data_curriculum`` over its share of the
budget: 0.5 U to U over the first 20%) and no separate utility advantage for eta (RLlib has one
advantage per module). 64 env copies (RLlib's vector env inside the driver with 0 env runners, or
split over ``--num-env-runners`` processes), 2048 env steps per update, 4 epochs of 512-step
minibatches, Adam 6e-4 annealed to 0, T_max reported as terminated. The env reaches RLlib through
RLlib's ``ParallelPettingZooEnv``: one PettingZoo env per copy, stepped one at a time (RLlib's
multi-agent env runner vectorises only copies of a ``MultiAgentEnv``, its 'sync' mode).
``--resume`` continues from the checkpoint in ``--out`` (a budget longer than one sitting).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from trainers.config import RLLIB_BASE_VALUES
from trainers.recipes.common import RecipeResult, recipe_train_config, run_recipe
from trainers.rllib.algorithm import MODULES
from uav_marl.config import EnvConfig


def train(env_config: EnvConfig, steps: int, seed: int = 0, num_env_runners: int = 0,
          out: str | None = None, resume: bool = False, num_envs: int = 64, rollout_steps: int = 32,
          module: str = "native") -> RecipeResult:
    """Train RLlib's PPO for ``steps`` env steps (whole updates of ``num_envs * rollout_steps``) into
    ``out`` (a temporary folder if None), on the native networks (``module`` 'native') or RLlib's
    default module ('rllib', with ``trainers.config.RLLIB_BASE_VALUES``)."""
    import ray

    from trainers.rllib.checkpoints import policy_from_checkpoint
    from trainers.rllib.ray_setup import init_ray, loopback_environment
    from trainers.rllib.training import train as rllib_train

    base = {key: value for key, value in RLLIB_BASE_VALUES.items() if key != "curriculum_data_fraction"} \
        if module == "rllib" else {"utility_advantage": False}
    train_config = recipe_train_config(seed, steps, num_envs=num_envs, rollout_steps=rollout_steps, **base)
    folder = Path(out) if out else Path(tempfile.mkdtemp(prefix="rllib-recipe-"))
    loopback_environment(None)
    init_ray(None, num_cpus=num_env_runners + 1)
    try:
        summary = rllib_train(train_config, env_config, folder, num_env_runners=num_env_runners,
                              restore=str(folder) if resume else None, verbose=False, module=module)
    finally:
        ray.shutdown()
    final = summary["final"]
    policy, _, _ = policy_from_checkpoint(summary["checkpoint"], deterministic=True, seed=seed)
    steps_this_call = round(final["env_steps_per_s"] * final["wall_s"])  # the rate is (steps - start) / wall
    settings = {"module": module, "num_env_runners": num_env_runners,
                "envs_per_env_runner": summary["envs_per_env_runner"], "total_env_steps": final["env_steps"],
                "out": str(folder),
                "train_mission_time_s": final.get("mission_time_s"), "train_success": final.get("success_rate")}
    return RecipeResult("RLlib PPO", policy, steps_this_call, summary["train_wall_s"], settings)


def add_arguments(parser: Any) -> None:
    parser.add_argument("--num-env-runners", type=int, default=0,
                        help="RLlib env runner processes (0: the driver samples; default 0)")
    parser.add_argument("--out", help="run folder (checkpoint, metrics.jsonl); default a temporary one")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    parser.add_argument("--module", choices=MODULES, default="native",
                        help="native: the native trainer's actor and critic inside an RLModule (default); "
                             "rllib: RLlib's default PPO module")


def main(argv: list[str] | None = None) -> int:
    return run_recipe(train, argv, "RLlib PPO on uav-marl (hybrid, N = 5)", 2_000_000, add_arguments)


if __name__ == "__main__":
    raise SystemExit(main())
