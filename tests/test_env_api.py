"""PettingZoo's own API checks on every layout, N in {4, 5, 8} (M = 3) with both channel action forms
and N = 64, M = 16 (the largest, MultiDiscrete only), plus space identity, observation bounds,
rendering and importing without torch."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

os.environ.setdefault("MPLBACKEND", "Agg")  # headless rendering, before matplotlib is imported

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test, seed_test, state_test
from pettingzoo.utils import parallel_to_aec

import uav_marl
from uav_marl import uav_semcom_v0

LAYOUTS = ("hybrid", "ep", "triple")
NUM_USERS = (4, 5, 8)
CHANNEL_ACTIONS = ("multidiscrete", "joint")
GRID = [(layout, n, 3, form) for layout in LAYOUTS for n in NUM_USERS for form in CHANNEL_ACTIONS]
GRID += [(layout, 64, 16, "multidiscrete") for layout in LAYOUTS]  # joint: (M+1)^N codes are refused

# PettingZoo warns about choices that are deliberate here: descriptive agent names, agents with
# different spaces (the paper's hybrid action), MultiDiscrete actions. Any other warning fails a test.
BENIGN_WARNINGS = (
    "We recommend agents to be named in the format",
    "Agents have different observation space sizes",
    "Agents have different action space sizes",
    "Observations are different shapes",
    "The class of action spaces is different between two agents",
    "The class of observation spaces is different between two agents",
    "Action space for each agent probably should be gymnasium.spaces.box or gymnasium.spaces.discrete",
)


class no_unexpected_warnings:
    """Record warnings and fail on any that is not in BENIGN_WARNINGS."""

    def __enter__(self):
        self._ctx = warnings.catch_warnings(record=True)
        self.records = self._ctx.__enter__()
        warnings.simplefilter("always")
        return self

    def __exit__(self, *exc):
        self._ctx.__exit__(*exc)
        if exc[0] is None:
            unexpected = [str(w.message) for w in self.records
                          if not any(b in str(w.message) for b in BENIGN_WARNINGS)]
            assert not unexpected, unexpected
        return False


def make_kwargs(n, m, form, **extra):
    # A short T_max so the checks run through whole episodes, truncation included.
    return {"num_users": n, "num_channels": m, "channel_action": form, "max_time_s": 12.0, **extra}


@pytest.mark.parametrize(("layout", "n", "m", "form"), GRID)
def test_parallel_api(layout, n, m, form):
    with no_unexpected_warnings():
        parallel_api_test(uav_marl.parallel_env(layout, **make_kwargs(n, m, form)), num_cycles=30)


@pytest.mark.parametrize(("layout", "n", "m", "form"), GRID)
def test_aec_api(layout, n, m, form):
    with no_unexpected_warnings():
        api_test(parallel_to_aec(uav_marl.parallel_env(layout, **make_kwargs(n, m, form))), num_cycles=30)
        api_test(uav_marl.env(layout, **make_kwargs(n, m, form)), num_cycles=30)


@pytest.mark.parametrize(("layout", "n", "m", "form"), GRID)
def test_aec_seed(layout, n, m, form):
    with no_unexpected_warnings():
        seed_test(lambda: uav_marl.env(layout, **make_kwargs(n, m, form)), num_cycles=30)


@pytest.mark.parametrize(("layout", "n", "m", "form"), GRID)
def test_state(layout, n, m, form):
    with no_unexpected_warnings():
        state_test(uav_marl.env(layout, **make_kwargs(n, m, form)),
                   uav_marl.parallel_env(layout, **make_kwargs(n, m, form)), num_cycles=20)
    env = uav_marl.parallel_env(layout, **make_kwargs(n, m, form))
    env.reset(seed=0)
    assert env.state().shape == env.state_space.shape == (n + n * m + 2 + 2 * n + 1,)
    assert env.state().dtype == np.float32


@pytest.mark.parametrize(("layout", "n", "m", "form"), GRID)
def test_api_with_termination(layout, n, m, form):
    """Episodes that end by termination (a small payload) also pass the API checks."""
    kwargs = make_kwargs(n, m, form, data_bits=2e6, ref_gain_db=-30.0)
    with no_unexpected_warnings():
        parallel_api_test(uav_marl.parallel_env(layout, **kwargs), num_cycles=30)
        api_test(uav_marl.env(layout, **kwargs), num_cycles=30)


def test_max_cycles():
    with no_unexpected_warnings():
        max_cycles_test(uav_semcom_v0)


def is_image(frame):
    return isinstance(frame, np.ndarray) and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


# Rendering costs ~0.2 s a frame on the CI machine: a covering set in which every layout, every N and
# both channel forms appear at least once.
@pytest.mark.parametrize(("layout", "n", "m", "form"), [("hybrid", 4, 3, "multidiscrete"), ("ep", 5, 3, "joint"),
                                                        ("triple", 8, 3, "multidiscrete"),
                                                        ("hybrid", 64, 16, "multidiscrete")])
def test_render(layout, n, m, form):
    def env_fn(render_mode=None):
        return uav_marl.env(layout, render_mode=render_mode, **make_kwargs(n, m, form))

    with no_unexpected_warnings():
        render_test(env_fn, custom_tests={"rgb_array": is_image, "ansi": lambda s: isinstance(s, str) and s})


@pytest.mark.parametrize(("layout", "n", "m", "form"), GRID)
def test_spaces_are_the_same_objects(layout, n, m, form):
    env = uav_marl.parallel_env(layout, num_users=n, num_channels=m, channel_action=form)
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
    env.reset(seed=0)
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
    aec = uav_marl.env(layout, num_users=n, num_channels=m, channel_action=form)
    for agent in aec.possible_agents:
        assert aec.action_space(agent) is aec.action_space(agent)


@pytest.mark.parametrize(("layout", "n", "m", "form"), GRID)
def test_declared_spaces(layout, n, m, form):
    env = uav_marl.parallel_env(layout, num_users=n, num_channels=m, channel_action=form)
    assert env.possible_agents == list(uav_marl.LAYOUTS[layout])
    channel_space = env.action_space("channel_agent")
    if form == "joint":
        assert isinstance(channel_space, spaces.Discrete) and channel_space.n == (m + 1) ** n
    else:
        assert isinstance(channel_space, spaces.MultiDiscrete)
        np.testing.assert_array_equal(channel_space.nvec, [m + 1] * n)
    cont = env.action_space("continuous_agent")
    assert isinstance(cont, spaces.Box) and cont.dtype == np.float32
    assert cont.shape == ((2 * n + 2,) if layout == "hybrid" else (n + 2,))
    assert np.all(cont.low == -1) and np.all(cont.high == 1)
    if layout == "triple":
        power = env.action_space("power_agent")
        assert power.shape == (n,) and np.all(power.low == -1) and np.all(power.high == 1)
    assert env.observation_space("channel_agent").shape == (n + n * m,)
    assert env.observation_space("continuous_agent").shape == (n + n * m + 2,)
    assert env.metadata["name"] == "uav_semcom_v0"


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("flags", [{}, {"observe_time": True}, {"observe_user_positions": True},
                                   {"randomize_users": True, "observe_time": True}])
def test_observations_inside_their_box(layout, flags):
    """Random play through whole episodes, over extreme and random actions; easy config so some
    episodes terminate and users finish (remaining data reaches 0)."""
    env = uav_marl.parallel_env(layout, ref_gain_db=-30.0, max_time_s=30.0, **flags)
    rng = np.random.default_rng(0)
    n, m = env.config.num_users, env.config.num_channels
    extra = int(flags.get("observe_time", False)) + (2 * n if flags.get("observe_user_positions")
                                                     or flags.get("randomize_users") else 0)
    assert env.observation_space("continuous_agent").shape == (n + n * m + 2 + extra,)
    for episode in range(3):
        obs, _ = env.reset(seed=episode)
        while True:
            for agent, o in obs.items():
                space = env.observation_space(agent)
                assert o.dtype == np.float32 and o.shape == space.shape
                assert space.contains(o), (agent, o)
            if not env.agents:
                break
            actions = {}
            for agent in env.agents:
                space = env.action_space(agent)
                if isinstance(space, spaces.Box):
                    # Alternate uniform draws with the corners of the box.
                    actions[agent] = (rng.uniform(-1, 1, space.shape) if rng.random() < 0.5
                                      else rng.choice([-1.0, 1.0], space.shape)).astype(np.float32)
                else:
                    actions[agent] = space.sample()
            obs, *_ = env.step(actions)


def test_observation_normalisation():
    """U_res / U and 2 x / L - 1 blocks hold the documented values."""
    env = uav_marl.parallel_env("hybrid", uav_start_xy_m=(50.0, 150.0))
    obs, _ = env.reset(seed=0)
    n, m = 5, 3
    np.testing.assert_allclose(obs["channel_agent"][:n], 1.0)  # nothing sent yet
    np.testing.assert_allclose(obs["continuous_agent"][n + n * m:], [-0.5, 0.5])
    np.testing.assert_array_equal(obs["channel_agent"], obs["continuous_agent"][: n + n * m])
    actions = {"channel_agent": np.array([1, 2, 3, 1, 2]),
               "continuous_agent": np.concatenate([np.zeros(n), np.ones(n), [0.0, 0.0]]).astype(np.float32)}
    obs, _, _, _, infos = env.step(actions)
    info = infos["channel_agent"]
    np.testing.assert_allclose(obs["channel_agent"][:n], info["remaining_bits"] / env.config.data_bits, rtol=1e-6)


def test_rendered_frame_has_a_legend_of_its_colours():
    from matplotlib.figure import Figure

    from uav_marl.render import Snapshot, _draw

    env = uav_marl.parallel_env(render_mode="rgb_array", num_channels=3)
    env.reset(seed=0)
    actions = {"channel_agent": np.array([1, 3, 3, 0, 1]), "continuous_agent": np.zeros(12, np.float32)}
    env.step(actions)
    snapshot = Snapshot.from_core(env.core, 0, env._trail, env._last_info)  # what env.render() draws
    ax = Figure().add_subplot(1, 1, 1)
    _draw(ax, snapshot)
    labels = [text.get_text() for text in ax.get_legend().get_texts()]
    assert labels[:4] == ["UAV", "UAV path", "user, all data left", "user, done"]
    assert labels[4:] == ["uplink on channel 1", "uplink on channel 3"]


def test_rgb_array_and_ansi():
    env = uav_marl.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert is_image(frame) and frame.shape[0] > 50 and frame.shape[1] > 50
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 5  # something is drawn
    text_env = uav_marl.parallel_env(render_mode="ansi")
    text_env.reset(seed=0)
    before = text_env.render()
    assert isinstance(before, str)
    actions = {a: text_env.action_space(a).sample() for a in text_env.agents}
    text_env.step(actions)
    after = text_env.render()
    assert isinstance(after, str) and after != before
    assert len(after.splitlines()) >= 1 + text_env.config.num_users
    assert uav_marl.parallel_env().render() is None


def test_import_without_torch_or_supersuit():
    """``import uav_marl`` and every module of it (and stepping the env, also through gym_view)
    works where neither torch nor SuperSuit can be imported."""
    code = (
        "import sys\n"
        "sys.modules['torch'] = None  # any 'import torch' now raises ImportError\n"
        "sys.modules['supersuit'] = None\n"
        "import uav_marl, uav_marl.vector, uav_marl.baselines, uav_marl.evaluation, uav_marl.cli\n"
        "import uav_marl.wrappers, uav_marl.gym_view, uav_marl.uav_semcom_v0\n"
        "env = uav_marl.parallel_env()\n"
        "env.reset(seed=0)\n"
        "env.step({a: env.action_space(a).sample() for a in env.agents})\n"
        "central = uav_marl.gym_view.CentralisedEnv(flatten=True)\n"
        "central.reset(seed=0)\n"
        "central.step(central.action_space.sample())\n"
        "print('ok')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
    # Where they are installed, importing the package must still not pull them in.
    code = ("import sys, uav_marl, uav_marl.cli, uav_marl.baselines, uav_marl.gym_view, uav_marl.wrappers\n"
            "assert 'torch' not in sys.modules and 'supersuit' not in sys.modules, sorted(sys.modules)\n"
            "print('ok')")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_joint_channel_code_is_what_the_env_decodes():
    """uav_marl.actions.joint_channel_code (used by the baselines, the SuperSuit adapter and the
    Gymnasium view) encodes channels exactly as the env's joint action space decodes them."""
    from uav_marl import CHANNEL_AGENT, CONTINUOUS_AGENT, EnvConfig, UAVSemComVector
    from uav_marl.actions import joint_channel_code

    channels = np.random.default_rng(0).integers(0, 4, size=(6, 5))
    continuous = np.zeros((6, 12), np.float32)
    infos = []
    for channel_action, action in (("joint", joint_channel_code(channels, 3)), ("multidiscrete", channels)):
        sim = UAVSemComVector(6, "hybrid", EnvConfig(channel_action=channel_action), autoreset=False)
        sim.reset(seed=1)
        infos.append(sim.step({CHANNEL_AGENT: action, CONTINUOUS_AGENT: continuous})[4])
    np.testing.assert_array_equal(infos[0]["channel"], channels)
    np.testing.assert_array_equal(infos[0]["channel"], infos[1]["channel"])
