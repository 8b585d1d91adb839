"""The Stable-Baselines3 VecEnv over the batched centralised view (skipped without the ``sb3``
extra): the same steps, terminal observations and episode results as SB3's DummyVecEnv over B
single views seeded s + i; the data curriculum through env_method; PPO trains on it."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor  # noqa: E402

from uav_marl.gym_view import CentralisedEnv  # noqa: E402
from uav_marl.integrations.sb3 import UAVSemComVecEnv  # noqa: E402

SHORT = {"max_time_s": 6.0, "data_bits": 4e5}  # random actions finish some missions, not all


def test_same_steps_as_dummy_vec_env():
    ours = UAVSemComVecEnv(3, "hybrid", **SHORT)
    theirs = DummyVecEnv([lambda: CentralisedEnv("hybrid", flatten=True, **SHORT) for _ in range(3)])
    assert ours.observation_space == theirs.observation_space and ours.action_space == theirs.action_space
    ours.seed(21)
    theirs.seed(21)
    np.testing.assert_array_equal(ours.reset(), theirs.reset())
    rng = np.random.default_rng(1)
    ends = {False: 0, True: 0}
    for _ in range(30):
        actions = rng.uniform(-1.0, 1.0, (3, *ours.action_space.shape)).astype(np.float32)
        obs, rewards, dones, infos = ours.step(actions)
        ref_obs, ref_rewards, ref_dones, ref_infos = theirs.step(actions)
        np.testing.assert_allclose(obs, ref_obs, atol=1e-6)
        np.testing.assert_allclose(rewards, ref_rewards, rtol=1e-6)
        np.testing.assert_array_equal(dones, ref_dones)
        for i in np.flatnonzero(dones):
            np.testing.assert_allclose(infos[i]["terminal_observation"], ref_infos[i]["terminal_observation"],
                                       atol=1e-6)
            for key in ("TimeLimit.truncated", "mission_time_s", "success"):
                assert infos[i][key] == ref_infos[i][key], key
            ends[infos[i]["success"]] += 1
    assert ends[True] > 0 and ends[False] > 0


def test_env_method_reaches_every_copy_and_ppo_learns_a_step():
    venv = VecMonitor(UAVSemComVecEnv(4, "hybrid", max_time_s=5.0), info_keywords=("mission_time_s", "success"))
    assert venv.env_method("set_data_fraction", 0.5) == [None] * 4
    assert venv.get_attr("data_fraction") == [0.5] * 4
    with pytest.raises(ValueError, match="select all"):
        venv.env_method("set_data_fraction", 1.0, indices=[0])
    model = PPO("MlpPolicy", venv, n_steps=10, batch_size=20, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [16]})
    model.learn(80)
    assert model.num_timesteps == 80
    assert len(model.ep_info_buffer) == 16 and all(e["mission_time_s"] == 5.0 for e in model.ep_info_buffer)
    venv.close()
