"""The Gymnasium single-agent view passes gymnasium's env checker and follows the ParallelEnv."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from uav_marl import parallel_env
from uav_marl.gym_view import GYM_ID, CentralisedEnv
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, LAYOUTS, POWER_AGENT


@pytest.mark.parametrize("env_id", [GYM_ID, f"uav_marl:{GYM_ID}"])
def test_gymnasium_make_in_a_fresh_process(env_id):
    """``import uav_marl`` alone registers the id (this process has imported gym_view already, so the
    check runs in a new one); the ``module:id`` form works with no import at all."""
    import_line = "" if env_id.startswith("uav_marl:") else "import uav_marl\n"
    code = (f"import gymnasium\n{import_line}"
            f"env = gymnasium.make({env_id!r}, layout='triple', flatten=True)\n"
            "obs, _ = env.reset(seed=0)\n"
            "print(type(env.unwrapped).__name__, obs.shape)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[0] == "CentralisedEnv"


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("flatten", [False, True])
@pytest.mark.parametrize("observation", ["state", "concat"])
def test_check_env(layout, flatten, observation):
    env = CentralisedEnv(layout, flatten=flatten, observation=observation, max_time_s=15.0)
    check_env(env, skip_render_check=True)


@pytest.mark.parametrize("flatten", [False, True])
def test_check_env_joint_channel_action_and_render(flatten):
    # Through gymnasium.make, so the checker also tries the other render modes from the spec.
    env = gym.make(GYM_ID, layout="triple", flatten=flatten, channel_action="joint", num_users=3,
                   render_mode="ansi").unwrapped
    check_env(env)
    env.reset(seed=0)
    assert isinstance(env.render(), str)


def test_spaces():
    n, m = 5, 3
    env = CentralisedEnv("triple", flatten=False)
    assert set(env.action_space.spaces) == {CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT}
    assert env.observation_space.shape == (n + n * m + 2 + 2 * n + 1,)
    flat = CentralisedEnv("triple", flatten=True)
    assert flat.action_space.shape == (n + (n + 2) + n,)
    hybrid = CentralisedEnv("hybrid", flatten=True, observation="concat")
    assert hybrid.action_space.shape == (n + 2 * n + 2,)
    assert hybrid.observation_space.shape == ((n + n * m) + (n + n * m + 2),)


def test_unflatten_bins_and_joint_code():
    env = CentralisedEnv("hybrid", flatten=True, num_users=3, num_channels=2)
    action = np.zeros(env.action_space.shape, np.float32)
    action[:3] = [-1.0, 0.0, 1.0]  # bins of [-1, 1] cut in M + 1 = 3: 0, 1, 2
    action[3:] = 0.25
    decoded = env.unflatten_action(action)
    np.testing.assert_array_equal(decoded[CHANNEL_AGENT], [0, 1, 2])
    np.testing.assert_array_equal(decoded[CONTINUOUS_AGENT], np.full(2 * 3 + 2, 0.25, np.float32))
    joint = CentralisedEnv("hybrid", flatten=True, num_users=3, num_channels=2, channel_action="joint")
    assert joint.unflatten_action(action)[CHANNEL_AGENT] == 0 + 1 * 3 + 2 * 9
    with pytest.raises(ValueError, match="index 1"):
        env.unflatten_action(np.where(np.arange(action.size) == 1, np.nan, action))
    with pytest.raises(ValueError, match="shape"):
        env.unflatten_action(action[:-1])


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_follows_parallel_env(layout):
    """Same seed and actions: the view's reward is the continuous agent's, its info the env's."""
    view = CentralisedEnv(layout, observation="concat", max_time_s=30.0)
    par = parallel_env(layout, max_time_s=30.0)
    obs, _ = view.reset(seed=11)
    par_obs, _ = par.reset(seed=11)
    np.testing.assert_array_equal(obs, np.concatenate([par_obs[a] for a in par.possible_agents]))
    view.action_space.seed(3)
    done = False
    steps = 0
    while not done:
        action = view.action_space.sample()
        obs, reward, terminated, truncated, info = view.step(action)
        par_obs, rewards, terms, truncs, infos = par.step(action)
        np.testing.assert_array_equal(obs, np.concatenate([par_obs[a] for a in LAYOUTS[layout]]))
        assert reward == rewards[CONTINUOUS_AGENT]
        assert terminated == terms[CHANNEL_AGENT] and truncated == truncs[CHANNEL_AGENT]
        np.testing.assert_array_equal(info["delivered_bits"], infos[CHANNEL_AGENT]["delivered_bits"])
        done = terminated or truncated
        steps += 1
    assert info["mission_time_s"] == steps and info["success"] == terminated
    with pytest.raises(RuntimeError, match="reset"):
        view.step(action)


def test_gymnasium_make():
    env = gym.make(GYM_ID, layout="ep", flatten=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and "rate_bps" in info
    env.close()


def test_bad_observation_mode():
    with pytest.raises(ValueError, match="observation"):
        CentralisedEnv(observation="pixels")


def test_stable_baselines3_trains_on_the_flat_view():
    """SB3 takes Box actions (no Dict): its own checker and a few PPO steps on flatten=True."""
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = CentralisedEnv("triple", flatten=True, max_time_s=20.0)
    sb3_check_env(env, warn=True)
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)
