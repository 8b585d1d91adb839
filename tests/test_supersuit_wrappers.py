"""SuperSuit's per-agent wrappers users put on the env: normalize_obs_v0, frame_stack_v1, and
clip_actions_v0 (which needs Box actions everywhere, so it goes over the homogenising adapter)."""

from __future__ import annotations

import numpy as np
import pytest

ss = pytest.importorskip("supersuit")
from pettingzoo.test import parallel_api_test  # noqa: E402

from uav_marl import parallel_env  # noqa: E402
from uav_marl.vector import CHANNEL_AGENT, LAYOUTS  # noqa: E402
from uav_marl.wrappers import homogenize  # noqa: E402

SHORT = {"max_time_s": 12.0}


def _actions(env, rng, scale=1.0):
    out = {}
    for agent in env.agents:
        space = env.action_space(agent)
        if hasattr(space, "low"):
            out[agent] = (scale * rng.uniform(-1.0, 1.0, space.shape)).astype(np.float32)
        else:
            out[agent] = space.sample()
    return out


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_normalize_obs_maps_the_env_box_to_unit_interval(layout):
    raw, wrapped = parallel_env(layout, **SHORT), ss.normalize_obs_v0(parallel_env(layout, **SHORT))
    for agent in raw.possible_agents:
        space = wrapped.observation_space(agent)
        assert np.all(space.low == 0.0) and np.all(space.high == 1.0)
    obs_raw, _ = raw.reset(seed=4)
    obs_wrapped, _ = wrapped.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(5):
        for agent in raw.possible_agents:
            np.testing.assert_allclose(obs_wrapped[agent], (obs_raw[agent] + 1.0) / 2.0, atol=1e-6)
        actions = _actions(raw, rng)
        obs_raw, *_ = raw.step(actions)
        obs_wrapped, *_ = wrapped.step(actions)


def test_frame_stack_keeps_the_last_frames():
    stack = 3
    raw, wrapped = parallel_env("triple", **SHORT), ss.frame_stack_v1(parallel_env("triple", **SHORT), stack)
    for agent in raw.possible_agents:
        assert wrapped.observation_space(agent).shape == (stack * raw.observation_space(agent).shape[0],)
    history = {a: [] for a in raw.possible_agents}
    obs_raw, _ = raw.reset(seed=2)
    obs_wrapped, _ = wrapped.reset(seed=2)
    rng = np.random.default_rng(1)
    for step in range(6):
        for agent in raw.possible_agents:
            history[agent].append(obs_raw[agent])
            frames = [np.zeros_like(obs_raw[agent])] * stack + history[agent]
            np.testing.assert_array_equal(obs_wrapped[agent], np.concatenate(frames[-stack:]), err_msg=f"step {step}")
        actions = _actions(raw, rng)
        obs_raw, *_ = raw.step(actions)
        obs_wrapped, *_ = wrapped.step(actions)


def test_clip_actions_over_the_adapter_equals_clipping_by_hand():
    wrapped = ss.clip_actions_v0(homogenize(parallel_env("hybrid", **SHORT)))
    reference = homogenize(parallel_env("hybrid", **SHORT))
    wrapped.reset(seed=9)
    reference.reset(seed=9)
    rng = np.random.default_rng(3)
    while wrapped.agents:
        actions = _actions(wrapped, rng, scale=3.0)  # mostly outside [-1, 1]
        out_w = wrapped.step(actions)
        out_r = reference.step({a: np.clip(x, -1.0, 1.0) for a, x in actions.items()})
        for agent in out_r[0]:
            np.testing.assert_array_equal(out_w[0][agent], out_r[0][agent])
            assert out_w[1][agent] == out_r[1][agent]


def test_clip_actions_needs_box_actions_on_every_agent():
    """On the raw env the channel agent's MultiDiscrete has no bounds: SuperSuit fails at step.
    (The raw env clips its Box actions itself, so clip_actions_v0 is only needed over the adapter.)"""
    env = ss.clip_actions_v0(parallel_env("hybrid"))
    env.reset(seed=0)
    with pytest.raises(AttributeError, match="low"):
        env.step({a: env.action_space(a).sample() for a in env.agents})
    assert not hasattr(env.action_space(CHANNEL_AGENT), "low")


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("chain", ["normalize", "frame_stack", "clip_adapter", "all"])
def test_wrapped_env_passes_parallel_api_test(layout, chain):
    env = parallel_env(layout, **SHORT)
    if chain == "normalize":
        env = ss.normalize_obs_v0(env)
    elif chain == "frame_stack":
        env = ss.frame_stack_v1(env, 4)
    elif chain == "clip_adapter":
        env = ss.clip_actions_v0(homogenize(env))
    else:
        env = ss.frame_stack_v1(ss.normalize_obs_v0(ss.clip_actions_v0(homogenize(env))), 2)
    parallel_api_test(env, num_cycles=30)


def test_full_chain_as_a_vector_env():
    """The usual single-policy recipe: adapter, per-agent wrappers, then SuperSuit's vector env."""
    env = ss.frame_stack_v1(ss.normalize_obs_v0(ss.clip_actions_v0(homogenize(parallel_env("triple", **SHORT)))), 2)
    vec = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 2, num_cpus=0, base_class="gymnasium")
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2 * 3, env.observation_space("channel_agent").shape[0])  # 2 copies x 3 agents
    assert np.all((obs >= 0.0) & (obs <= 1.0))
    for _ in range(30):  # runs across an episode end (T_max = 12 slots): autoreset by SuperSuit
        obs, rewards, terminated, truncated, infos = vec.step(np.full((6, 7), 2.0, np.float32))
    assert obs.shape[0] == 6 and rewards.shape == (6,)
    vec.close()
