"""The Gymnasium VectorEnv of the centralised view: the same steps, infos and episodes as Gymnasium's
own SyncVectorEnv over B single CentralisedEnv copies (same-step autoreset, seeds s + i), Gymnasium's
vector API conventions, and bad input."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.wrappers.vector import RecordEpisodeStatistics

from uav_marl.gym_vector import CentralisedVectorEnv
from uav_marl.gym_view import CentralisedEnv

ROOT = Path(__file__).resolve().parents[1]
# Little data and a short T_max: random actions finish some missions and run out of time in others.
SHORT = {"max_time_s": 6.0}


def assert_infos_equal(ours: dict, theirs: dict) -> None:
    """The same keys and masks, and equal values wherever the mask is set (Gymnasium leaves the
    other rows unspecified)."""
    assert sorted(ours) == sorted(theirs)
    for key, value in theirs.items():
        if key.startswith("_"):
            np.testing.assert_array_equal(ours[key], value, err_msg=key)
        elif isinstance(value, dict):
            assert_infos_equal(ours[key], value)
        else:
            mask = theirs[f"_{key}"]
            if key == "final_obs":
                for i in np.flatnonzero(mask):
                    np.testing.assert_allclose(ours[key][i], value[i], atol=1e-6)
            else:
                np.testing.assert_allclose(np.asarray(ours[key])[mask], np.asarray(value)[mask], atol=1e-6,
                                           err_msg=key)


@pytest.mark.parametrize(("layout", "observation", "data_bits"),
                         [("hybrid", "state", 4e5), ("triple", "concat", 4e5), ("ep", "state", 5e6)])
def test_same_steps_as_sync_vector_env(layout, observation, data_bits):
    copies, short = 3, {**SHORT, "data_bits": data_bits}  # EP sends at P_max: it needs more data to run out of time
    ours = CentralisedVectorEnv(copies, layout, observation=observation, **short)
    theirs = SyncVectorEnv([lambda: CentralisedEnv(layout, flatten=True, observation=observation, **short)
                            for _ in range(copies)], autoreset_mode=AutoresetMode.SAME_STEP)
    assert ours.single_observation_space == theirs.single_observation_space
    assert ours.single_action_space == theirs.single_action_space
    assert ours.observation_space == theirs.observation_space and ours.action_space == theirs.action_space
    obs, _ = ours.reset(seed=11)
    np.testing.assert_array_equal(obs, theirs.reset(seed=11)[0])
    rng = np.random.default_rng(0)
    ends = {"terminated": 0, "truncated": 0}
    for _ in range(30):
        action = rng.uniform(-1.0, 1.0, ours.action_space.shape).astype(np.float32)
        mine, ref = ours.step(action), theirs.step(action)
        np.testing.assert_allclose(mine[0], ref[0], atol=1e-6)
        np.testing.assert_allclose(mine[1], ref[1], rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(mine[2], ref[2])
        np.testing.assert_array_equal(mine[3], ref[3])
        assert_infos_equal(mine[4], ref[4])
        assert ours.observation_space.contains(mine[0])
        ends["terminated"] += int(mine[2].sum())
        ends["truncated"] += int(mine[3].sum())
    assert ends["terminated"] > 0 and ends["truncated"] > 0  # both kinds of end crossed
    theirs.close()
    ours.close()


def test_final_info_holds_the_episode_result():
    env = CentralisedVectorEnv(2, "hybrid", max_time_s=3.0)
    env.reset(seed=0)
    zeros = np.zeros(env.action_space.shape, np.float32)
    for _ in range(2):
        *_, infos = env.step(zeros)
        assert "final_info" not in infos and infos["_remaining_bits"].all()
    obs, _, terminated, truncated, infos = env.step(zeros)
    assert truncated.all() and not terminated.any()
    np.testing.assert_array_equal(infos["final_info"]["mission_time_s"], [3.0, 3.0])
    np.testing.assert_array_equal(infos["final_info"]["success"], [False, False])
    assert infos["_final_obs"].all() and "remaining_bits" not in infos  # every copy was reset
    assert obs[0][0] == pytest.approx(1.0)  # the new episode: U_res / U = 1
    recorded = RecordEpisodeStatistics(CentralisedVectorEnv(2, "hybrid", max_time_s=3.0))
    recorded.reset(seed=0)
    for _ in range(3):
        *_, infos = recorded.step(zeros)
    np.testing.assert_array_equal(infos["episode"]["l"], [3, 3])  # Gymnasium's wrapper reads the same-step ends


def test_vector_api_conventions():
    env = CentralisedVectorEnv(4, "hybrid", num_users=3)
    assert env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    first, info = env.reset(seed=5)
    assert info == {} and first.dtype == np.float32 and env.observation_space.contains(first)
    np.testing.assert_array_equal(env.reset(seed=5)[0], first)  # reseeding repeats the episodes
    np.testing.assert_array_equal(env.reset(seed=[5, 6, 7, 8])[0], first)
    single = CentralisedEnv("hybrid", flatten=True, num_users=3)
    np.testing.assert_array_equal(single.reset(seed=7)[0], first[2])  # copy i is seeded s + i
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert reward.shape == terminated.shape == truncated.shape == (4,)
    assert reward.dtype == np.float64 and terminated.dtype == np.bool_


def test_bad_input():
    env = CentralisedVectorEnv(2, "hybrid")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(env.action_space.shape, np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(env.single_action_space.shape, np.float32))
    bad = np.zeros(env.action_space.shape, np.float32)
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="index 2.*copy 1"):
        env.step(bad)
    with pytest.raises(ValueError, match="observation"):
        CentralisedVectorEnv(2, observation="pixels")
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"data_fraction": 0.5})


def test_adapter_speed_benchmark_runs(capsys):
    """benchmarks/adapter_speed.py on a tiny budget: it works and prints positive rates (not how fast)."""
    spec = importlib.util.spec_from_file_location("adapter_speed", ROOT / "benchmarks" / "adapter_speed.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(["--copies", "2", "--duration", "0.02", "--repeats", "1", "--libraries", "gymnasium"])
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| gymnasium")][0]
    batched, per_copy = (float(cell.replace(",", "")) for cell in row.split("|")[2:4])
    assert batched > 0 and per_copy > 0
