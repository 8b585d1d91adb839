"""The largest system, N = 64 users and M = 16 channels, in every layout: the baselines (the planner
above its enumeration limit, so with its local-search channels) act on it and the PPO learners
train on it and act. The PettingZoo API checks at this size are in tests/test_env_api.py."""

from __future__ import annotations

import numpy as np
import pytest

from trainers.config import TrainConfig
from trainers.loop import train
from uav_marl import CHANNEL_AGENT, EnvConfig, UAVSemComVector
from uav_marl.baselines import BASELINES
from uav_marl.evaluation import run_episodes

LARGEST = EnvConfig(num_users=64, num_channels=16, ref_gain_db=-30.0, max_time_s=4.0)


@pytest.mark.parametrize("layout", ["hybrid", "ep", "triple"])
@pytest.mark.parametrize("baseline", sorted(BASELINES))
def test_baselines_act_at_the_largest_size(layout, baseline):
    sim = UAVSemComVector(1, layout, LARGEST, autoreset=False)
    obs, _ = sim.reset(seed=0)
    policy = BASELINES[baseline](0)
    slots = 1 if baseline == "planner" else LARGEST.max_steps  # the planner's local search takes ~1 s a slot here
    for _ in range(slots):
        obs, _, _, _, info = sim.step(policy(obs, sim))
        assert np.all((info["channel"] >= 0) & (info["channel"] <= 16))
        assert np.all(np.isfinite(info["rate_bps"])) and np.all(np.isfinite(obs[CHANNEL_AGENT]))
        assert np.count_nonzero(info["rate_bps"]) > 0  # users are scheduled and deliver


@pytest.mark.parametrize("layout", ["hybrid", "ep", "triple"])
def test_learners_train_and_act_at_the_largest_size(layout):
    config = TrainConfig(layout=layout, num_envs=2, rollout_steps=4, steps=16, episodes=None, hidden_sizes=(16,),
                         update_epochs=1, num_minibatches=1, checkpoint_every=1)
    result = train(config, LARGEST)
    assert len(result.updates) == 2 and result.history
    episodes = run_episodes(result.policy(), LARGEST, layout, episodes=2, seed=0)
    assert np.all(episodes["mission_time_s"] > 0)
