"""The data curriculum on the env side: the runtime data fraction of the ParallelEnv, the simulator
and the vector view, the schedule (the native trainer's), the env-side drives; the ParallelEnv's
space dicts; the episode's result read through vector wrappers that autoreset."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from pettingzoo.test import parallel_api_test

from trainers.config import TrainConfig
from trainers.loop import curriculum_data_bits
from uav_marl import ConfigError, UAVSemComVector, parallel_env
from uav_marl.curriculum import UPDATES, CurriculumClock, DataCurriculum, data_curriculum
from uav_marl.gym_vector import CentralisedVectorEnv
from uav_marl.gym_view import CentralisedEnv
from uav_marl.vector import CHANNEL_AGENT, LAYOUTS


def zero_actions(env) -> dict[str, np.ndarray]:
    return {a: np.zeros(env.action_space(a).shape, env.action_space(a).dtype) for a in env.agents}


def test_schedule_is_the_native_trainers():
    cfg = TrainConfig(curriculum_data_fraction=0.3, curriculum_budget_fraction=0.4)
    curriculum = DataCurriculum(0.3, 0.4)
    for spent in (0.0, 0.1, 0.2999, 0.4, 0.7, 1.0):
        assert curriculum_data_bits(cfg, 1e8, spent) == 1e8 * curriculum.fraction(spent)
    assert curriculum.fraction(0.0) == 0.3 and curriculum.fraction(0.2) == pytest.approx(0.65)
    assert curriculum.fraction(0.4) == 1.0 and DataCurriculum().fraction(1.0) == 1.0
    for bad in ({"start_fraction": 0.0}, {"ramp_fraction": 1.5}, {"budget_steps": 0}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            DataCurriculum(**bad)


def test_parallel_env_data_fraction_and_space_dicts():
    env = parallel_env("triple", num_users=3)
    assert env.data_fraction == 1.0  # the paper's setting by default
    for agent in env.possible_agents:
        assert env.observation_spaces[agent] is env.observation_space(agent)
        assert env.action_spaces[agent] is env.action_space(agent)
    env.set_data_fraction(0.25)
    env.reset(seed=0)
    *_, infos = env.step(zero_actions(env))
    assert env.data_fraction == 0.25 and env.config.data_bits == 1e8  # the env's U stays the paper's
    assert infos[CHANNEL_AGENT]["remaining_bits"].max() <= 0.25e8
    env.set_data_fraction(1)
    *_, infos = env.step(zero_actions(env))
    assert infos[CHANNEL_AGENT]["remaining_bits"].max() <= 0.25e8  # a running episode keeps its data
    for bad in (0, 1.5, float("nan"), "0.5", True):
        with pytest.raises(ConfigError, match="data_fraction"):
            env.set_data_fraction(bad)


def test_vector_and_view_data_fraction():
    sim = UAVSemComVector(3, "hybrid", {"data_bits": 4e7})
    sim.set_data_fraction(0.5)
    sim.reset(seed=0)
    assert sim.full_data_bits == 4e7 and sim.config.data_bits == 2e7 and sim.data_fraction == 0.5
    np.testing.assert_array_equal(sim.remaining_bits, 2e7)
    view = CentralisedVectorEnv(2, "hybrid")
    view.set_data_fraction(0.5)
    assert view.data_fraction == 0.5 and view.core.config.data_bits == 5e7


def test_clock_steps_the_fraction_over_the_ramp():
    sim = UAVSemComVector(1, "hybrid")
    clock = CurriculumClock(DataCurriculum(0.5, 0.5, budget_steps=4000), sim)
    seen = {sim.data_fraction}
    for _ in range(4000):
        clock.advance(1)
        seen.add(sim.data_fraction)
    assert min(seen) == 0.5 and sim.data_fraction == 1.0
    assert len(seen) == UPDATES + 1  # the start, then one value per point of the ramp (the last is 1)
    assert sorted(seen) == pytest.approx([0.5 + 0.5 * k / UPDATES for k in range(UPDATES + 1)])
    with pytest.raises(ConfigError, match="budget_steps"):
        CurriculumClock(DataCurriculum(), sim)


def test_wrapped_parallel_env_follows_its_own_steps():
    env = data_curriculum(parallel_env("hybrid", max_time_s=4.0), 0.5, 0.5, budget_steps=40)
    parallel_api_test(data_curriculum(parallel_env("hybrid", max_time_s=4.0), budget_steps=40), num_cycles=30)
    assert env.data_fraction == 0.5
    env.reset(seed=0)
    for _ in range(20):
        if not env.agents:
            env.reset()
        env.step(zero_actions(env))
    assert env.data_fraction == 1.0
    view = CentralisedVectorEnv(4, "hybrid", curriculum=DataCurriculum(0.5, 0.2, budget_steps=400))
    view.reset(seed=0)
    assert view.data_fraction == 0.5
    for _ in range(20):
        view.step(np.zeros(view.action_space.shape, np.float32))
    assert view.data_fraction == 1.0  # 80 env steps = 20% of 400


@pytest.mark.parametrize(("num_cpus", "base_class"), [(0, "gymnasium"), (2, "gymnasium"), (0, "stable_baselines3")])
def test_episode_result_through_supersuit_vector_envs(num_cpus, base_class):
    """mission_time_s and success reach the caller of SuperSuit's vector envs, which reset finished
    copies (with num_cpus > 0 inside their worker processes)."""
    ss = pytest.importorskip("supersuit")
    pytest.importorskip(base_class)
    from uav_marl.wrappers import homogenize

    markov = ss.pettingzoo_env_to_vec_env_v1(homogenize(parallel_env("hybrid", max_time_s=3.0)))
    vec = ss.concat_vec_envs_v1(markov, 2, num_cpus=num_cpus, base_class=base_class)
    vec.reset()
    try:
        for _ in range(3):
            *_, done, infos = vec.step(np.zeros((vec.num_envs, *vec.action_space.shape), np.float32))
        assert np.asarray(done).all() and len(infos) == 2 * len(LAYOUTS["hybrid"])
        assert all(info["mission_time_s"] == 3.0 and info["success"] is False for info in infos)
    finally:
        vec.close()


def test_episode_result_through_gymnasium_sync_vector_env():
    for mode in AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP:
        sync = SyncVectorEnv([lambda: CentralisedEnv("hybrid", flatten=True, max_time_s=3.0)] * 2, autoreset_mode=mode)
        sync.reset(seed=0)
        for _ in range(3):
            *_, infos = sync.step(np.zeros(sync.action_space.shape, np.float32))
        result = infos if mode is AutoresetMode.NEXT_STEP else infos["final_info"]
        np.testing.assert_array_equal(result["mission_time_s"], [3.0, 3.0])
        assert result["_success"].all() and not result["success"].any()
