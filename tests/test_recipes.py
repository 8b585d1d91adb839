"""Smoke tests of the library recipes (trainers/recipes): a few updates of each library's own algorithm,
skipped when its extra is missing; and the tables of benchmarks/libraries.py on made-up records."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from trainers.recipes.common import (  # noqa: E402
    deterministic_policy,
    evaluate_result,
    native_networks,
    recipe_train_config,
    training_episode_summary,
)
from uav_marl.actions import CHANNEL_AGENT, CONTINUOUS_AGENT  # noqa: E402
from uav_marl.config import EnvConfig  # noqa: E402
from uav_marl.vector import UAVSemComVector  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = EnvConfig(max_time_s=20.0)


def needs(module: str):
    return pytest.mark.skipif(importlib.util.find_spec(module) is None, reason=f"{module} is not installed")


def probe_observations(count: int = 16) -> tuple[dict[str, np.ndarray], UAVSemComVector]:
    sim = UAVSemComVector(count, "hybrid", CONFIG)
    observations, _ = sim.reset(seed=123)
    return observations, sim


def check_trained(result, steps: int, seed: int) -> None:
    """The recipe ran ``steps`` env steps, its policy acts inside the spaces, and its weights moved away
    from the native initialisation that the same seed gives (the library's optimiser trained them)."""
    assert result.env_steps == steps and result.train_wall_s > 0
    observations, sim = probe_observations()
    actions = result.policy(observations, sim)
    m = CONFIG.num_channels
    assert actions[CHANNEL_AGENT].shape == (16, CONFIG.num_users)
    assert ((actions[CHANNEL_AGENT] >= 0) & (actions[CHANNEL_AGENT] <= m)).all()
    assert actions[CONTINUOUS_AGENT].shape == (16, 2 * CONFIG.num_users + 2)
    assert np.isfinite(actions[CONTINUOUS_AGENT]).all()
    untrained = native_networks(UAVSemComVector(1, "hybrid", CONFIG), recipe_train_config(seed, steps))
    before = deterministic_policy({a: net[0] for a, net in untrained.items()})(observations, sim)
    assert not np.allclose(before[CONTINUOUS_AGENT], actions[CONTINUOUS_AGENT])


def test_training_summary_is_over_the_last_finished_episodes():
    episodes = [(100.0, False)] * 50 + [(30.0, True)] * 60 + [(40.0, True)] * 40
    assert training_episode_summary(episodes) == {"train_mission_time_s": 34.0, "train_success": 1.0}
    assert training_episode_summary(np.array(episodes), last=150)["train_success"] == pytest.approx(100 / 150)
    assert training_episode_summary([]) == {}


@needs("skrl")
@pytest.mark.parametrize("env", ["batched", "per-copy"])
def test_skrl_ippo_trains_and_evaluates(env):
    from trainers.recipes import skrl_ippo

    copies, rollouts = (8, 16) if env == "batched" else (1, 32)
    result = skrl_ippo.train(CONFIG, steps=3 * copies * rollouts, seed=1, env=env, num_envs=copies,
                             rollouts=rollouts)
    check_trained(result, 3 * copies * rollouts, seed=1)
    record = evaluate_result(result, CONFIG, episodes=4)
    report = record["evaluation"]
    assert report["policy"]["episodes"] == 4 and "planner" in report["references"]
    assert record["env_steps_per_s"] == pytest.approx(result.env_steps / result.train_wall_s)


@needs("torchrl")
def test_torchrl_ppo_trains_on_the_batched_env():
    from trainers.recipes import torchrl_ppo

    result = torchrl_ppo.train(CONFIG, steps=3 * 8 * 16, seed=2, num_envs=8, rollout_steps=16)
    check_trained(result, 3 * 8 * 16, seed=2)
    assert result.settings["train_success"] >= 0.0  # episodes of T_max = 20 slots finished in training


@needs("torchrl")
def test_torchrl_ppo_per_copy_path_runs():
    from trainers.recipes import torchrl_ppo

    result = torchrl_ppo.train(CONFIG, steps=2 * 64, seed=3, env="per-copy", num_envs=1, rollout_steps=64)
    check_trained(result, 2 * 64, seed=3)


@needs("stable_baselines3")
def test_sb3_ppo_trains_on_the_centralised_vec_env():
    from trainers.recipes import sb3_ppo

    result = sb3_ppo.train(CONFIG, steps=3 * 8 * 16, seed=0, num_envs=8, n_steps=16)
    assert result.env_steps == 3 * 8 * 16
    observations, sim = probe_observations()
    actions = result.policy(observations, sim)
    assert ((actions[CHANNEL_AGENT] >= 0) & (actions[CHANNEL_AGENT] <= CONFIG.num_channels)).all()
    assert actions[CONTINUOUS_AGENT].shape == (16, 2 * CONFIG.num_users + 2)
    assert result.settings["train_mission_time_s"] <= CONFIG.max_time_s  # finished episodes reached the recipe


@needs("ray")
def test_rllib_recipe_trains_two_updates(tmp_path, monkeypatch):
    monkeypatch.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    from trainers.recipes import rllib_ppo

    result = rllib_ppo.train(CONFIG, steps=128, seed=0, out=str(tmp_path / "run"), num_envs=4, rollout_steps=16)
    assert result.settings["total_env_steps"] == 128 and result.settings["module"] == "native"
    check_trained(result, 128, seed=0)  # the policy comes back from RLlib's checkpoint
    observations, sim = probe_observations()
    powers = result.policy(observations, sim)[CONTINUOUS_AGENT][:, CONFIG.num_users:2 * CONFIG.num_users]
    assert powers.mean() > 0.5  # the native power head starts at P_max (RLlib's default module: mid-range, 0)


@needs("ray")
def test_native_rllib_module_is_the_native_policy_under_rllibs_distributions():
    """The RLModule's outputs, read by RLlib's own distributions, give the native actor's mode and
    log-probabilities, and its values are the native critic's."""
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    from trainers.rllib.native_module import native_module_class, native_module_config

    train = recipe_train_config(0, 1000, utility_advantage=False)
    observations, sim = probe_observations()
    for agent in sim.agents:
        spec = RLModuleSpec(module_class=native_module_class(), observation_space=sim.observation_space(agent),
                            action_space=sim.action_space(agent),
                            model_config=native_module_config(agent, train, CONFIG))
        module = spec.build()
        obs = torch.as_tensor(observations[agent])
        with torch.no_grad():
            inputs = module.forward_inference({Columns.OBS: obs})[Columns.ACTION_DIST_INPUTS]
            dist = module.get_inference_action_dist_cls().from_logits(inputs)
            native = module.actor(obs)
            assert torch.equal(dist.to_deterministic().sample(), native.mode().to(dist.sample().dtype))
            action = dist.sample()
            assert torch.allclose(dist.logp(action), native.log_prob(action), atol=1e-5)
            assert torch.allclose(module.compute_values({Columns.OBS: obs}), module.critic(obs))


@needs("ray")
def test_rllib_env_copies_follow_the_data_curriculum():
    from trainers.rllib.env_wrapper import env_context, env_creator

    curriculum = {"start_fraction": 0.5, "ramp_fraction": 0.5, "budget_steps": 40}
    env = env_creator(env_context("hybrid", CONFIG, 0.1, True, curriculum=curriculum))
    env.reset(seed=0)
    assert env.par_env.data_fraction == 0.5
    for _ in range(20):
        env.step({agent: env.action_space[agent].sample() for agent in env.agents})
    assert env.par_env.data_fraction == 1.0  # the ramp is over after half of the copy's 40 steps


def _record(key: str, seed: int, ratio: float, success: float, rate: float, env: str = "batched", **extra):
    planner = 33.0
    report = {"policy": {"mission_time_s": {"mean": ratio * planner}, "success_rate": success},
              "references": {"planner": {"mission_time_s": {"mean": planner}}}, "ratio_to_planner": ratio}
    return {"key": key, "library": key, "seed": seed, "budget_steps": 1000, "env": env, "env_steps": 1000,
            "env_steps_per_s": rate, "evaluation": None if "speed_pair" in extra else report, **extra}


def test_library_tables_report_medians_and_the_worst_seed():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import libraries
    finally:
        sys.path.pop(0)
    records = [_record("skrl", s, r, ok, rate) for s, r, ok, rate in
               [(0, 1.05, 1.0, 900.0), (1, 1.10, 0.97, 1000.0), (2, 1.30, 1.0, 1100.0)]]
    records.append(_record("native", 0, 1.02, 1.0, 5000.0))
    records += [_record("skrl", 0, 0, 0, rate, env=env, speed_pair="p-skrl") for env, rate in
                (("batched", 1500.0), ("per-copy", 100.0))]
    table = libraries.learning_table(records)
    assert table[2].startswith("| native | 1 |")  # native first, then the recipes in LIBRARIES order
    skrl_row = table[3].split(" | ")
    assert skrl_row[1] == "3" and skrl_row[3] == "1000"  # seeds, median env-steps/s
    assert skrl_row[5].startswith("1.100 (1.150 ± ")  # median ratio, then mean and CI over seeds
    assert skrl_row[6] == "97%"  # the worst seed's success
    rllib = [_record("rllib", s, r, 1.0, 1000.0, settings={"module": m}) for s, r, m in
             [(0, 1.30, "rllib"), (0, 1.07, "native"), (1, 1.09, "native")]]
    rows = libraries.learning_table(rllib)[2:]
    assert [row.split(" | ")[:2] for row in rows] == [["| rllib (native module)", "2"], ["| rllib (rllib module)", "1"]]
    speed = libraries.speed_table(records)
    assert speed[2] == "| skrl | 1000 | 1500 | 100 | 15.0x |"
