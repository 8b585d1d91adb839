"""RLlib backend smoke tests (skipped without the ``rllib`` extra): Ray stays on loopback, PPO on the
new API stack trains hybrid and triple for two iterations with 0 env runners, and the checkpoint
round-trips (Algorithm restore, RLModule-only policy, evaluation report)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

# Read by Ray at import: keep the node address 127.0.0.1 (see trainers.rllib.ray_setup.loopback_environment).
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.pop("RAY_ADDRESS", None)
ray = pytest.importorskip("ray")
pytest.importorskip("ray.rllib")
torch = pytest.importorskip("torch")

from trainers.cli import main as uav_marl_main  # noqa: E402
from trainers.config import RLLIB_BASE_VALUES, build_configs  # noqa: E402
from trainers.rllib import algorithm, checkpoints, env_wrapper, metrics, ray_setup, training  # noqa: E402
from uav_marl.evaluation import run_episodes, summarise  # noqa: E402
from uav_marl.vector import LAYOUTS, UAVSemComVector  # noqa: E402

# RLlib re-registers its vector-env id with gymnasium each time an algorithm is built.
pytestmark = pytest.mark.filterwarnings("ignore:.*Overriding environment rllib-multi-agent-env:UserWarning")

# Two iterations of 100 env steps; episodes end by T_max = 20 s, so both iterations finish some.
TINY_TRAIN = {"steps": 200, "num_envs": 4, "rollout_steps": 25, "num_minibatches": 2, "update_epochs": 2,
              "hidden_sizes": [16, 16]}
TINY_ENV = {"max_time_s": 20.0}


@pytest.fixture(scope="module")
def ray_local():
    if ray.is_initialized():
        ray.shutdown()
    ray_setup.init_ray(num_cpus=2)
    yield ray
    ray.shutdown()


def test_ray_is_on_loopback(ray_local):
    assert ray_setup.node_addresses() == ["127.0.0.1"]
    assert ray.util.get_node_ip_address() == "127.0.0.1"
    gcs = ray.get_runtime_context().gcs_address
    assert gcs.startswith("127.0.0.1:"), gcs


def test_wrapper_agent_order_and_render():
    env = env_wrapper.env_creator({"layout": "triple", "config": {}, "render_mode": "ansi"})
    assert env.possible_agents == list(LAYOUTS["triple"])
    obs, _ = env.reset(seed=3)
    assert set(obs) == set(LAYOUTS["triple"]) and env.agents == list(LAYOUTS["triple"])
    assert isinstance(env.render(), str)  # RLlib's own render() passes a mode PettingZoo no longer takes
    actions = {a: env.action_space[a].sample() for a in env.agents}
    _, rewards, term, trunc, _ = env.step(actions)
    assert set(rewards) == set(LAYOUTS["triple"]) and "__all__" in term and "__all__" in trunc
    env.close()


def test_reward_scale_only_scales_rewards():
    raw = env_wrapper.env_creator({"layout": "hybrid", "config": {}, "reward_scale": 1.0})
    scaled = env_wrapper.env_creator({"layout": "hybrid", "config": {}, "reward_scale": 0.1})
    raw.reset(seed=1)
    scaled.reset(seed=1)
    actions = {a: raw.action_space[a].sample() for a in raw.agents}
    _, r1, _, _, i1 = raw.step(actions)
    _, r2, _, _, i2 = scaled.step(actions)
    for agent in r1:
        assert r2[agent] == pytest.approx(0.1 * r1[agent])
        np.testing.assert_array_equal(i1[agent]["delivered_bits"], i2[agent]["delivered_bits"])


def test_env_creator_defaults_are_the_train_config_defaults():
    from trainers.config import TrainConfig

    env = env_wrapper.env_creator({"config": {}})
    defaults = TrainConfig()
    assert env.reward_scale == defaults.reward_scale
    assert env.truncation_ends_task is (not defaults.bootstrap_truncation)
    assert env.possible_agents == list(LAYOUTS[defaults.layout])


@pytest.mark.parametrize("ends_task", [False, True])
def test_truncation_reported_as_termination_when_not_bootstrapping(ends_task):
    env = env_wrapper.env_creator({"layout": "hybrid", "config": {"max_time_s": 3.0},
                                   "truncation_ends_task": ends_task})
    env.reset(seed=0)
    for _ in range(3):
        _, _, term, trunc, infos = env.step({a: env.action_space[a].sample() for a in env.agents})
    assert term["__all__"] is ends_task and trunc["__all__"] is not ends_task
    assert infos["channel_agent"]["success"] is False and infos["channel_agent"]["mission_time_s"] == 3.0
    config = algorithm.build_algo_config(*build_configs({**RLLIB_BASE_VALUES, "layout": "hybrid"}, {}))
    assert config.env_config["truncation_ends_task"] is True  # TrainConfig.bootstrap_truncation defaults to false


@pytest.mark.parametrize("layout", ["hybrid", "triple"])
def test_train_two_iterations_and_checkpoint_round_trip(ray_local, tmp_path, layout):
    from ray.rllib.algorithms.algorithm import Algorithm
    from ray.rllib.core.columns import Columns

    train_config, env_config = build_configs({**RLLIB_BASE_VALUES, **TINY_TRAIN, "layout": layout}, TINY_ENV)
    summary = training.train(train_config, env_config, tmp_path, verbose=False, max_iterations=2)
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [m["iteration"] for m in lines] == [1, 2]
    final = summary["final"]
    assert final["env_steps"] == 200 and final["episodes"] >= 4
    assert 0 < final["mission_time_s"] <= 20.0 and 0.0 <= final["success_rate"] <= 1.0
    assert set(LAYOUTS[layout]) == {k.split("/", 1)[1] for k in final if k.startswith("return_env/")}

    ckpt = tmp_path / "checkpoint"
    assert checkpoints.is_checkpoint(tmp_path) and checkpoints.is_checkpoint(ckpt)
    assert not checkpoints.is_checkpoint(tmp_path / "x")
    policy, loaded_env, loaded_layout = checkpoints.policy_from_checkpoint(tmp_path, deterministic=True)
    assert loaded_layout == layout and loaded_env == env_config

    # The Algorithm restores from the checkpoint, acts like the RLModule-only policy, and trains on.
    algo = Algorithm.from_checkpoint(str(ckpt))
    try:
        sim = UAVSemComVector(3, layout, env_config)
        obs, _ = sim.reset(seed=5)
        ours = policy(obs, sim)
        for agent in LAYOUTS[layout]:
            module = algo.get_module(agent)
            out = module.forward_inference({Columns.OBS: torch.as_tensor(obs[agent])})
            dist = module.get_inference_action_dist_cls().from_logits(out[Columns.ACTION_DIST_INPUTS])
            expected = dist.to_deterministic().sample().numpy()
            space = sim.action_space(agent)
            if hasattr(space, "low"):
                expected = np.clip(expected, space.low, space.high)
            np.testing.assert_allclose(ours[agent], expected, rtol=1e-6, atol=1e-6)
        result = algo.train()
        assert metrics.iteration_metrics(result)["env_steps"] == 300  # the lifetime counter was restored
    finally:
        algo.stop()

    # What `uav-marl evaluate` runs on it: sampled actions are reproducible from the seed.
    first = summarise(run_episodes(checkpoints.policy_from_checkpoint(ckpt, seed=7)[0], env_config, layout, 3, 0))
    again = summarise(run_episodes(checkpoints.policy_from_checkpoint(ckpt, seed=7)[0], env_config, layout, 3, 0))
    assert first == again and first["episodes"] == 3


def test_cli_main_trains_ep_on_the_running_instance(ray_local, tmp_path, capsys):
    out = tmp_path / "run"
    sets = [f"--set=train.{k}={v}" for k, v in TINY_TRAIN.items() if k != "steps"]
    code = uav_marl_main(["train", "--backend", "rllib", "--agents", "2", "--power", "equal", "--steps", "100",
                          "--set", "max_time_s=20", *sets, "--out", str(out), "--quiet"])
    assert code == 0 and ray.is_initialized()  # main leaves a Ray instance it did not start running
    assert checkpoints.read_checkpoint_meta(out)["layout"] == "ep"
    assert "trained ep (rllib)" in capsys.readouterr().out


def test_cli_resume_continues_the_run(ray_local, tmp_path):
    sets = [f"--set=train.{k}={v}" for k, v in TINY_TRAIN.items() if k != "steps"]
    out = str(tmp_path / "run")
    rllib_train = ["train", "--backend", "rllib"]
    assert uav_marl_main([*rllib_train, "--agents", "2", "--steps", "100", "--set", "max_time_s=20", *sets,
                          "--out", out, "--quiet"]) == 0
    assert uav_marl_main([*rllib_train, "--out", out, "--resume", "--steps", "200", "--quiet"]) == 0
    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [(m["iteration"], m["env_steps"]) for m in lines] == [(1, 100), (2, 200)]


def test_tuner_gets_the_algorithm_class(ray_local, tmp_path):
    train_config, env_config = build_configs({**RLLIB_BASE_VALUES, **TINY_TRAIN, "steps": 100, "layout": "triple"},
                                             TINY_ENV)
    summary = training.tune_train(train_config, env_config, tmp_path, max_iterations=1)
    assert summary["final"]["env_steps"] == 100 and checkpoints.is_checkpoint(tmp_path)
    assert checkpoints.policy_from_checkpoint(tmp_path)[2] == "triple"
