"""The SuperSuit adapter (uav_marl.wrappers): shared spaces, the action/observation rules, and
SuperSuit's vector conversions with num_cpus 0 and 2."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import supersuit as ss
from gymnasium import spaces
from pettingzoo.test import parallel_api_test

import uav_marl
from uav_marl import CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT
from uav_marl.actions import box_to_index
from uav_marl.wrappers import homogenize, supersuit_vec_env


@pytest.mark.parametrize("layout", ["hybrid", "ep", "triple"])
@pytest.mark.parametrize("form", ["multidiscrete", "joint"])
def test_shared_spaces(layout, form):
    base = uav_marl.parallel_env(layout, num_users=4, channel_action=form)
    env = homogenize(base)
    agents = env.possible_agents
    assert agents == base.possible_agents
    obs_space, act_space = env.observation_space(agents[0]), env.action_space(agents[0])
    for agent in agents:
        assert env.observation_space(agent) is obs_space and env.action_space(agent) is act_space
    longest_obs = max(base.observation_space(a).shape[0] for a in agents)
    assert obs_space.shape == (longest_obs + len(agents),) and obs_space.dtype == np.float32
    np.testing.assert_array_equal(obs_space.low, [-1.0] * longest_obs + [0.0] * len(agents))
    assert np.all(obs_space.high == 1.0)
    widest = max(base.action_space(a).shape[0] if isinstance(base.action_space(a), spaces.Box) else 4
                 for a in agents)
    assert isinstance(act_space, spaces.Box) and act_space.shape == (widest,) and act_space.dtype == np.float32
    assert np.all(act_space.low == -1.0) and np.all(act_space.high == 1.0)
    without = homogenize(uav_marl.parallel_env(layout, num_users=4, channel_action=form), agent_indicator=False)
    assert without.observation_space(agents[0]).shape == (longest_obs,)


def test_observations_are_padded_and_tagged():
    base = uav_marl.parallel_env("triple")
    env = homogenize(uav_marl.parallel_env("triple"))
    raw, _ = base.reset(seed=3)
    obs, _ = env.reset(seed=3)
    width = env.observation_space(CHANNEL_AGENT).shape[0] - 3
    for k, agent in enumerate(env.possible_agents):
        o = obs[agent]
        assert env.observation_space(agent).contains(o)
        size = raw[agent].shape[0]
        np.testing.assert_array_equal(o[:size], raw[agent])
        np.testing.assert_array_equal(o[size:width], 0.0)
        np.testing.assert_array_equal(o[width:], np.eye(3)[k])
    assert np.array_equal(env.state(), base.state())  # the wrapper forwards state()


def test_box_to_index_rule():
    x = np.array([-1.0, -0.51, -0.49, -0.01, 0.0, 0.49, 0.51, 0.999, 1.0, -7.0, 7.0])
    # M = 3: four bins of width 0.5 on [-1, 1]; out-of-range values are clipped first.
    np.testing.assert_array_equal(box_to_index(x, 4), [0, 0, 1, 1, 2, 2, 3, 3, 3, 0, 3])
    np.testing.assert_array_equal(box_to_index(np.array([0.2, 0.2]), np.array([2, 5])), [1, 3])


def test_channel_actions_decoded_by_bins():
    env = homogenize(uav_marl.parallel_env("hybrid"))
    env.reset(seed=0)
    width = env.action_space(CHANNEL_AGENT).shape[0]
    channel_box = np.full(width, 0.9, dtype=np.float32)  # padding entries ignored
    channel_box[:5] = [-1.0, -0.3, 0.2, 0.8, 1.0]
    np.testing.assert_array_equal(env.decode_action(CHANNEL_AGENT, channel_box), [0, 1, 2, 3, 3])
    cont = np.linspace(-1, 1, width).astype(np.float32)
    np.testing.assert_array_equal(env.decode_action(CONTINUOUS_AGENT, cont), cont[:12])
    _, _, _, _, infos = env.step({CHANNEL_AGENT: channel_box, CONTINUOUS_AGENT: cont})
    np.testing.assert_array_equal(infos[CHANNEL_AGENT]["channel"], [0, 1, 2, 3, 3])


def test_joint_channel_actions_encode_the_digits():
    env = homogenize(uav_marl.parallel_env("triple", num_users=4, channel_action="joint"))
    env.reset(seed=0)
    width = env.action_space(CHANNEL_AGENT).shape[0]
    action = np.zeros(width, dtype=np.float32)
    action[:4] = [-0.9, 0.9, -0.4, 0.1]  # channels 0, 3, 1, 2
    assert env.decode_action(CHANNEL_AGENT, action) == 0 + 3 * 4 + 1 * 16 + 2 * 64
    actions = {a: np.zeros(width, dtype=np.float32) for a in env.agents}
    actions[CHANNEL_AGENT] = action
    _, _, _, _, infos = env.step(actions)
    np.testing.assert_array_equal(infos[CHANNEL_AGENT]["channel"], [0, 3, 1, 2])
    assert infos[POWER_AGENT]["power_w"][0] == pytest.approx(2.5)  # power agent read its first 4 entries


def test_bad_actions_raise():
    env = homogenize(uav_marl.parallel_env("hybrid"))
    env.reset(seed=0)
    width = env.action_space(CHANNEL_AGENT).shape[0]
    bad = np.zeros(width, dtype=np.float32)
    bad[2] = np.nan
    with pytest.raises(ValueError, match=r"channel_agent: action index 2 is nan"):
        env.step({CHANNEL_AGENT: bad, CONTINUOUS_AGENT: np.zeros(width, np.float32)})
    with pytest.raises(ValueError, match="continuous_agent"):
        env.step({CHANNEL_AGENT: np.zeros(width, np.float32), CONTINUOUS_AGENT: bad})
    with pytest.raises(ValueError, match="shape"):
        env.step({CHANNEL_AGENT: np.zeros(width + 1, np.float32), CONTINUOUS_AGENT: np.zeros(width, np.float32)})


@pytest.mark.parametrize("layout", ["hybrid", "triple"])
def test_wrapped_env_passes_parallel_api_test(layout):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parallel_api_test(homogenize(uav_marl.parallel_env(layout, max_time_s=10.0)), num_cycles=25)


def run_vector_env(vec, steps, num_agents, copies):
    obs, infos = vec.reset(seed=0)
    assert vec.num_envs == num_agents * copies
    assert obs.shape == (vec.num_envs, *vec.observation_space.shape[-1:])
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (vec.num_envs, *vec.action_space.shape[-1:])).astype(np.float32)
        obs, rewards, terms, truncs, infos = vec.step(actions)
        assert obs.shape[0] == rewards.shape[0] == vec.num_envs
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards))
        assert np.all(np.abs(obs) <= 1.0)
        # Every sub-env (agent) gets the env's infos (SuperSuit's reset infos differ by backend: not checked).
        assert len(infos) == vec.num_envs and all(info["remaining_bits"].shape == (5,) for info in infos)
        # The agents of one copy end together; the channel and continuous agents' rewards differ by
        # the out-of-area penalty only.
        done = (np.asarray(terms) | np.asarray(truncs)).astype(bool).reshape(copies, num_agents)
        assert np.all(done.all(axis=1) == done.any(axis=1))
        ended += int(done[:, 0].sum())
        r = np.asarray(rewards).reshape(copies, num_agents)
        assert np.all(np.isclose(r[:, 1] - r[:, 0], 0.0, atol=1e-4) | np.isclose(r[:, 1] - r[:, 0], -10.0, atol=1e-4))
    return ended


def test_concat_vec_envs_num_cpus_0():
    vec = supersuit_vec_env(uav_marl.parallel_env("hybrid", max_time_s=6.0), num_vec_envs=3, num_cpus=0)
    try:
        assert run_vector_env(vec, steps=13, num_agents=2, copies=3) == 6  # two truncations per copy
    finally:
        vec.close()


def test_concat_vec_envs_num_cpus_2():
    markov = ss.pettingzoo_env_to_vec_env_v1(homogenize(uav_marl.parallel_env("triple", max_time_s=6.0)))
    vec = ss.concat_vec_envs_v1(markov, 4, num_cpus=2, base_class="gymnasium")
    try:
        assert run_vector_env(vec, steps=13, num_agents=3, copies=4) == 8
    finally:
        vec.close()


def test_unwrapped_env_is_rejected_by_supersuit():
    """Why the adapter exists: SuperSuit refuses our mixed spaces as they are."""
    with pytest.raises(AssertionError, match="spaces not consistent"):
        ss.pettingzoo_env_to_vec_env_v1(uav_marl.parallel_env("hybrid"))
