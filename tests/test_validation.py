"""Input validation: actions (hypothesis), configs and YAML, a 10^5-step soak for NaN/inf, the CLI."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import uav_marl
from trainers.cli import main as cli_main
from uav_marl import CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT, ConfigError, EnvConfig, UAVSemComVector
from uav_marl.baselines import make_random
from uav_marl.configs import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

layouts = st.sampled_from(["hybrid", "ep", "triple"])
forms = st.sampled_from(["multidiscrete", "joint"])


def make_env(layout, n=5, form="multidiscrete", **kw):
    env = uav_marl.parallel_env(layout, num_users=n, channel_action=form, **kw)
    env.reset(seed=0)
    return env


def valid_actions(env):
    actions = {a: env.action_space(a).sample() for a in env.agents}
    return {a: np.asarray(v) for a, v in actions.items()}


def index_named(message, index):
    """The message names the flat index either as ``index 3`` or ``index (3,)``."""
    return re.search(rf"index \(?{index}\b", message) is not None


# Actions -------------------------------------------------------------------------------------------
extreme_floats = st.one_of(st.sampled_from([-1e30, -1e6, -1.0, -0.0, 0.0, 1.0, 1e6, 1e30, -3.4e38, 3.4e38]),
                           st.floats(-1e3, 1e3, allow_nan=False))


@SETTINGS
@given(layout=layouts, n=st.integers(1, 8), data=st.data())
def test_out_of_range_continuous_actions_are_clipped(layout, n, data):
    """Any finite continuous action gives exactly what its clip to [-1, 1] gives."""
    raw_env, clipped_env = make_env(layout, n), make_env(layout, n)
    actions = valid_actions(raw_env)
    clipped = dict(actions)
    for agent in (CONTINUOUS_AGENT, POWER_AGENT):
        if agent in actions:
            shape = raw_env.action_space(agent).shape
            values = np.array(data.draw(st.lists(extreme_floats, min_size=shape[0], max_size=shape[0])))
            actions[agent] = values.astype(data.draw(st.sampled_from([np.float32, np.float64])))
            clipped[agent] = np.clip(actions[agent], -1, 1)
    obs_a, rew_a, _, _, info_a = raw_env.step(actions)
    obs_b, rew_b, _, _, info_b = clipped_env.step(clipped)
    assert rew_a == rew_b
    for key in ("eta", "power_w", "uav_xy_m", "rate_bps", "delivered_bits"):
        np.testing.assert_array_equal(info_a[CHANNEL_AGENT][key], info_b[CHANNEL_AGENT][key])
    cfg = raw_env.config
    info = info_a[CHANNEL_AGENT]
    assert np.all((info["eta"] >= cfg.eta_min) & (info["eta"] <= 1.0))
    assert np.all((info["power_w"] >= 0) & (info["power_w"] <= cfg.max_power_w))
    assert np.all(np.abs(info["uav_xy_m"] - np.array(cfg.uav_start_xy_m)) <= cfg.max_move_m + 1e-9)
    for agent, o in obs_a.items():
        assert raw_env.observation_space(agent).contains(o)


@SETTINGS
@given(layout=layouts, n=st.integers(1, 8), data=st.data())
def test_nan_and_inf_raise_naming_agent_and_index(layout, n, data):
    env = make_env(layout, n)
    actions = valid_actions(env)
    agent = data.draw(st.sampled_from([a for a in env.agents]))
    bad = data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    action = np.asarray(actions[agent], dtype=np.float64).copy()
    index = data.draw(st.integers(0, action.size - 1))
    action[index] = bad
    actions[agent] = action
    with pytest.raises(ValueError) as err:
        env.step(actions)
    message = str(err.value)
    assert agent in message and index_named(message, index), message
    assert "nan" in message.lower() or "inf" in message.lower()


@SETTINGS
@given(layout=layouts, form=forms, data=st.data())
def test_wrong_shapes_raise_naming_agent(layout, form, data):
    env = make_env(layout, 4, form)
    actions = valid_actions(env)
    agent = data.draw(st.sampled_from(list(env.agents)))
    shape = env.action_space(agent).shape
    # (1, *shape) is excluded: it is the batched form of one copy, which the env accepts.
    wrong = data.draw(st.sampled_from([(), (1,), (shape[0] + 1,) if shape else (2,), (2, *shape), (*shape, 1),
                                       (0,)]).filter(lambda s: s not in (shape, (1, *shape))))
    actions[agent] = np.zeros(wrong, dtype=np.int64 if agent == CHANNEL_AGENT else np.float32)
    with pytest.raises(ValueError, match=agent):
        env.step(actions)


@SETTINGS
@given(n=st.integers(1, 8), data=st.data())
def test_out_of_range_channel_raises_naming_index(n, data):
    env = make_env("hybrid", n)
    m = env.config.num_channels
    actions = valid_actions(env)
    channel = np.asarray(actions[CHANNEL_AGENT]).copy()
    index = data.draw(st.integers(0, n - 1))
    channel[index] = data.draw(st.one_of(st.integers(-10**6, -1), st.integers(m + 1, 10**6)))
    actions[CHANNEL_AGENT] = channel
    with pytest.raises(ValueError) as err:
        env.step(actions)
    assert CHANNEL_AGENT in str(err.value) and index_named(str(err.value), index), str(err.value)


@SETTINGS
@given(n=st.integers(1, 6), code=st.one_of(st.integers(-10**6, -1), st.integers(0, 10**6)))
def test_joint_code_range(n, code):
    env = make_env("hybrid", n, "joint")
    actions = valid_actions(env)
    actions[CHANNEL_AGENT] = np.int64(code)
    if 0 <= code < 4**n:
        _, _, _, _, infos = env.step(actions)
        digits = [(code // 4**k) % 4 for k in range(n)]
        np.testing.assert_array_equal(infos[CHANNEL_AGENT]["channel"], digits)
    else:
        with pytest.raises(ValueError, match=CHANNEL_AGENT):
            env.step(actions)


def test_other_bad_actions():
    env = make_env("triple")
    good = valid_actions(env)
    cases = [
        ({**good, CHANNEL_AGENT: np.array([0, 1, 2.5, 3, 1])}, CHANNEL_AGENT),        # non-integer channel
        ({**good, CHANNEL_AGENT: np.array(["a"] * 5)}, CHANNEL_AGENT),                # not numeric
        ({a: v for a, v in good.items() if a != POWER_AGENT}, POWER_AGENT),          # missing agent
        ({**good, "intruder": np.zeros(3)}, "intruder"),                              # unknown agent
    ]
    for actions, name in cases:
        with pytest.raises(ValueError, match=name):
            env.step(actions)
    # A rejected action leaves the env untouched: the next valid step equals a fresh env's first step.
    fresh = make_env("triple")
    _, r1, _, _, i1 = env.step(good)
    _, r2, _, _, i2 = fresh.step(good)
    assert r1 == r2
    np.testing.assert_array_equal(i1[CHANNEL_AGENT]["remaining_bits"], i2[CHANNEL_AGENT]["remaining_bits"])
    np.testing.assert_array_equal(i1[CHANNEL_AGENT]["cnr"], i2[CHANNEL_AGENT]["cnr"])


def test_python_lists_and_integer_dtypes_are_accepted():
    env = make_env("hybrid")
    actions = {CHANNEL_AGENT: [1, 2, 3, 0, 1], CONTINUOUS_AGENT: [0.0] * 12}
    _, _, _, _, infos = env.step(actions)
    np.testing.assert_array_equal(infos[CHANNEL_AGENT]["channel"], [1, 2, 3, 0, 1])
    env.step({CHANNEL_AGENT: np.array([1, 1, 1, 1, 1], dtype=np.int8), CONTINUOUS_AGENT: np.zeros(12, int)})


# Configs -------------------------------------------------------------------------------------------
BAD_VALUES = {
    # field: (bad values, text of the allowed range that the error must name). The large and tiny
    # values are those that overflowed or gave NaN before the ranges were finite (issue 13).
    "num_users": ([0, -1, 65, 100], "[1, 64]"),
    "num_channels": ([0, 17], "[1, 16]"),
    "area_size_m": ([0.0, -5.0, 5e-324, 1e6, float("inf"), float("nan")], "[1, 100000]"),
    "uav_height_m": ([0.0, -1.0, 0.5, 1e200], "[1, 10000]"),
    "max_speed_mps": ([-0.1, 1e300], "[0, 1000]"),
    "slot_s": ([0.0, -1.0, 1e-10], "[0.001, 1000]"),
    "max_time_s": ([0.0, float("nan"), 1e300], "[0.001, 1e+06]"),
    "bandwidth_hz": ([0.0, -5e6, 1e300], "[1, 1e+10]"),
    "max_power_w": ([0.0, 1e300], "[1e-06, 1000]"),
    "ref_gain_db": ([1.0, -201.0, float("nan")], "[-200, 0]"),
    "path_loss_exponent": ([1.9, 6.1], "[2, 6]"),
    "rician_k": ([-1.0, 1e300], "[0, 1e+12]"),
    "noise_power_w": ([0.0, -1e-9, 5e-324, 2.0], "[1e-20, 1]"),
    "data_bits": ([0.0, -1.0, 5e-324, 1e300], "[1, 1e+15]"),
    "enc_cycles": ([-1.0, 1e300], "[0, 1e+12]"),
    "enc_coeff": ([-1.0, 1e300], "[0, 1e-20]"),
    "enc_freq_hz": ([-1.0, 1e300], "[0, 1e+11]"),
    "eta_min": ([0.0, 1.5, -0.1, 1e-300], "[1e-06, 1]"),
    "quality_weight": ([-0.01, 1.01], "[0, 1]"),
    "time_penalty_per_s": ([-1.0, 1e300], "[0, 1e+06]"),
    "fail_penalty": ([1.0, -1e300], "[-1e+09, 0]"),
    "out_of_area_penalty": ([0.5, -1e300], "[-1e+09, 0]"),
    "latent_size": ([0, 10**7], "[1, 1000000]"),
    "placement_seed": ([-1, 2**64], "[0, 9223372036854775807]"),
    "channel_action": (["both", ""], "'multidiscrete', 'joint'"),
    "utility_reward": (["per_step"], "'per_bit', 'per_slot'"),
}


@pytest.mark.parametrize(("name", "value", "allowed"),
                         [(name, value, allowed) for name, (values, allowed) in BAD_VALUES.items() for value in values])
def test_bad_config_values_name_field_and_range(name, value, allowed):
    with pytest.raises(ConfigError) as err:
        EnvConfig(**{name: value})
    message = str(err.value)
    assert message.startswith(name) and allowed in message, message


@settings(max_examples=40, deadline=None)
@given(name=st.sampled_from(["num_users", "num_channels", "latent_size", "placement_seed"]),
       value=st.one_of(st.sampled_from(["five", "", "5", "1e3"]), st.floats(0.1, 5.9).filter(lambda v: v != int(v)),
                       st.just(True), st.just([3]), st.just(None), st.sampled_from([float("nan"), float("inf")])))
def test_wrong_type_for_integer_fields(name, value):
    with pytest.raises(ConfigError, match=f"^{name}: expected an integer"):
        EnvConfig(**{name: value})


def test_wrong_types_and_shapes():
    cases = [
        ({"area_size_m": "big"}, "area_size_m"), ({"area_size_m": [200.0]}, "area_size_m"),
        ({"area_size_m": True}, "area_size_m"), ({"randomize_users": 1}, "randomize_users"),
        ({"observe_time": "yes"}, "observe_time"), ({"channel_action": 3}, "channel_action"),
        ({"quality_weights": (1.0, 2.0, 3.0)}, "quality_weights"), ({"quality_weights": 1.0}, "quality_weights"),
        ({"quality_weights": (1.0, float("nan"), 3.0, 4.0)}, "quality_weights[1]"),
        ({"uav_start_xy_m": (0.0,)}, "uav_start_xy_m"), ({"uav_start_xy_m": (300.0, 0.0)}, "uav_start_xy_m"),
        ({"uav_start_xy_m": (-1.0, 0.0)}, "uav_start_xy_m"),
        ({"user_positions_m": ((0.0, 0.0),)}, "user_positions_m"),
        ({"user_positions_m": ((0.0, 0.0),) * 4 + ((0.0, 201.0),)}, "user_positions_m[4]"),
        ({"user_positions_m": ((1.0, 1.0),) * 5, "randomize_users": True}, "randomize_users"),
        ({"cnr_obs_range_db": (10.0, -40.0)}, "cnr_obs_range_db"),
        ({"channel_action": "joint", "num_users": 16, "num_channels": 8}, "channel_action"),
    ]
    for kwargs, name in cases:
        with pytest.raises(ConfigError) as err:
            EnvConfig(**kwargs)
        assert str(err.value).startswith(name), (kwargs, str(err.value))


@pytest.mark.parametrize(("n", "m", "size", "int64"), [(16, 8, "1.853e+15", False), (64, 16, "5.607e+78", True)])
def test_joint_channel_code_too_large_names_size_and_factorised_form(n, m, size, int64):
    with pytest.raises(ConfigError) as err:
        EnvConfig(channel_action="joint", num_users=n, num_channels=m)
    message = str(err.value)
    assert f"Discrete({m + 1}^{n}) = Discrete({size})" in message and "multidiscrete" in message, message
    assert ("int64" in message) == int64, message
    assert EnvConfig(channel_action="joint", num_users=15, num_channels=3).num_users == 15  # 4^15 < 2^31


def test_unknown_keys_are_errors():
    with pytest.raises(ConfigError, match="unknown EnvConfig key.*num_user"):
        EnvConfig().replace(num_user=4)
    with pytest.raises(ConfigError, match="num_user"):
        uav_marl.parallel_env(num_user=4)
    with pytest.raises(TypeError):
        EnvConfig(num_user=4)  # the dataclass itself


def test_config_is_frozen_and_replace_validates():
    cfg = EnvConfig()
    with pytest.raises(AttributeError):
        cfg.num_users = 3  # type: ignore[misc]
    assert cfg.replace(num_users=7).num_users == 7 and cfg.num_users == 5
    with pytest.raises(ConfigError, match="num_users"):
        cfg.replace(num_users=99)
    assert EnvConfig(ref_gain_db=-30).ref_gain == pytest.approx(1e-3)
    # floor: an episode never runs past T_max (10 s / 0.3 s = 33 whole slots = 9.9 s)
    assert EnvConfig(max_time_s=10.0, slot_s=0.3).max_steps == 33
    assert EnvConfig(max_time_s=100.0, slot_s=1.0).max_steps == 100


def test_numpy_scalars_are_accepted():
    # e.g. a sweep over np.arange(4, 9) or values read back from a float32 array
    assert EnvConfig(num_users=np.int64(5), latent_size=np.int32(512)).num_users == 5
    assert EnvConfig(max_power_w=np.float32(2.0)).max_power_w == 2.0


def test_config_mapping_given_to_the_env():
    assert uav_marl.parallel_env(config={"num_users": 4}, num_channels=2).config.num_channels == 2
    assert uav_marl.parallel_env(config={"num_users": 4}).config.num_users == 4
    with pytest.raises(ConfigError, match="num_userz"):
        uav_marl.parallel_env(config={"num_userz": 4})
    with pytest.raises(ValueError, match="layout"):
        uav_marl.parallel_env("quadruple")
    with pytest.raises(ValueError, match="render_mode"):
        uav_marl.parallel_env(render_mode="video")


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 64), m=st.integers(1, 16), lam=st.floats(0, 1), area=st.floats(1.0, 1e4),
       k=st.floats(0, 100), alpha=st.floats(2, 6))
def test_valid_configs_construct(n, m, lam, area, k, alpha):
    cfg = EnvConfig(num_users=n, num_channels=m, quality_weight=lam, area_size_m=area, rician_k=k,
                    path_loss_exponent=alpha)
    assert (cfg.num_users, cfg.num_channels, cfg.quality_weight) == (n, m, lam)
    assert cfg.replace() == cfg


@pytest.mark.parametrize("path", sorted(CONFIG_DIR.glob("*.yaml")), ids=lambda p: p.name)
def test_yaml_configs_load(path):
    cfg = EnvConfig.from_yaml(path)
    assert isinstance(cfg, EnvConfig)
    if path.name == "easy.yaml":
        assert cfg.ref_gain_db == -30.0 and cfg.replace(ref_gain_db=-40.0) == EnvConfig()
    if path.name == "paper.yaml":
        assert cfg.ref_gain_db == pytest.approx(-61.4) and cfg.noise_power_w == pytest.approx(0.25)
    env = uav_marl.parallel_env(config=cfg)
    env.reset(seed=0)


def test_yaml_errors(tmp_path):
    unknown = tmp_path / "unknown.yaml"
    unknown.write_text("num_users: 4\nnum_userz: 5\n")
    with pytest.raises(ConfigError, match="num_userz"):
        EnvConfig.from_yaml(unknown)
    bad_value = tmp_path / "bad.yaml"
    bad_value.write_text("num_users: 65\n")
    with pytest.raises(ConfigError, match=r"num_users.*\[1, 64\]"):
        EnvConfig.from_yaml(bad_value)
    bad_type = tmp_path / "type.yaml"
    bad_type.write_text("quality_weight: high\n")
    with pytest.raises(ConfigError, match=r"quality_weight.*\[0, 1\]"):
        EnvConfig.from_yaml(bad_type)
    not_mapping = tmp_path / "list.yaml"
    not_mapping.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        EnvConfig.from_yaml(not_mapping)
    broken = tmp_path / "broken.yaml"
    broken.write_text("num_users: [1\n")
    with pytest.raises(ConfigError, match="YAML"):
        EnvConfig.from_yaml(broken)
    with pytest.raises(ConfigError, match="cannot read"):
        EnvConfig.from_yaml(tmp_path / "missing.yaml")
    ok = tmp_path / "ok.yaml"
    ok.write_text("num_users: 6\nuser_positions_m: null\nquality_weights: [-0.08, 10.7, -0.79, 1.09]\n")
    cfg = EnvConfig.from_yaml(ok, num_channels=2)
    assert (cfg.num_users, cfg.num_channels, cfg.quality_weights) == (6, 2, (-0.08, 10.7, -0.79, 1.09))


# Soak: 10^5 random env-steps -------------------------------------------------------------------------
def assert_finite_tree(tree, where):
    if isinstance(tree, dict):
        for key, value in tree.items():
            assert_finite_tree(value, f"{where}.{key}")
    else:
        arr = np.asarray(tree)
        if arr.dtype.kind in "fc":
            assert np.all(np.isfinite(arr)), where


@pytest.mark.parametrize(("layout", "num_envs", "overrides"), [
    ("hybrid", 1000, {}),                                      # defaults: 10^5 env-steps, truncation at T_max
    ("triple", 300, {"ref_gain_db": -20.0, "observe_time": True, "randomize_users": True}),  # fast missions
    ("ep", 300, {"ref_gain_db": 0.0, "uav_height_m": 1.0, "rician_k": 0.0, "num_users": 8,  # extreme CNR
                 "channel_action": "joint", "observe_user_positions": True}),
])
def test_random_steps_stay_finite(layout, num_envs, overrides):
    sim = UAVSemComVector(num_envs, layout, EnvConfig(**overrides))
    policy = make_random(0)
    obs, _ = sim.reset(seed=0)
    rng = np.random.default_rng(1)
    episodes_done = 0
    for step in range(100):
        actions = policy(obs, sim)
        if step % 3 == 0:  # corners of the continuous boxes, too
            for agent in (CONTINUOUS_AGENT, POWER_AGENT):
                if agent in actions:
                    actions[agent] = rng.choice([-1.0, 1.0], actions[agent].shape).astype(np.float32)
        obs, rewards, terminated, truncated, info = sim.step(actions)
        episodes_done += int(np.sum(terminated | truncated))
        assert_finite_tree(obs, "obs")
        assert_finite_tree(rewards, "rewards")
        assert_finite_tree(info, "info")
        for agent, o in obs.items():
            assert o.dtype == np.float32 and np.all(np.abs(o) <= 1.0), agent
        assert np.all(np.isfinite(sim.state()))
        assert np.all(info["remaining_bits"] >= 0)
    assert episodes_done >= num_envs


# CLI -----------------------------------------------------------------------------------------------
def uav_marl_command():
    """The installed ``uav-marl`` console script beside this interpreter (``-m`` if not installed)."""
    script = Path(sys.executable).parent / "uav-marl"
    return [str(script)] if script.exists() else [sys.executable, "-m", "trainers.cli"]


def test_cli_baseline_greedy_subprocess():
    result = subprocess.run([*uav_marl_command(), "baseline", "greedy", "--episodes", "5"],
                            capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert "greedy" in result.stdout and "success 100%" in result.stdout and "over 5 episodes" in result.stdout
    bad = subprocess.run([*uav_marl_command(), "baseline", "greedy", "--episodes", "2",
                          "--set", "num_users=0"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert bad.returncode == 2
    assert "num_users" in bad.stderr and "[1, 64]" in bad.stderr and "Traceback" not in bad.stderr


def test_cli_help_version_and_unknown_command(capsys):
    from importlib.metadata import version

    from trainers.cli import COMMANDS

    assert cli_main(["--help"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    for name, description in COMMANDS.items():
        assert f"  {name:<11} {description}" in captured.out.splitlines()
    assert cli_main(["--version"]) == 0
    assert capsys.readouterr().out == f"uav-marl {uav_marl.__version__}\n"
    assert uav_marl.__version__ == version("uav-marl")  # the installed metadata reads the same source
    assert cli_main(["tran"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.splitlines()[0] == "uav-marl: unknown command 'tran' (did you mean train?)"


def test_unknown_key_suggests_the_closest_field(capsys):
    assert cli_main(["baseline", "greedy", "--episodes", "1", "--set", "num_user=3"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1
    assert err.startswith("config error: unknown EnvConfig key(s): num_user (did you mean num_users?); allowed")
    with pytest.raises(ConfigError) as info:
        EnvConfig.from_yaml(CONFIG_DIR / "default.yaml", zzzz=1)
    assert "zzzz;" in str(info.value) and "did you mean" not in str(info.value)


def test_cli_errors_in_process(capsys, tmp_path):
    assert cli_main(["baseline", "greedy", "--episodes", "1", "--set", "bogus=1"]) == 2
    assert "bogus" in capsys.readouterr().err
    assert cli_main(["baseline", "greedy", "--episodes", "1", "--set", "quality_weight=2"]) == 2
    assert "quality_weight" in capsys.readouterr().err
    assert cli_main(["baseline", "greedy", "--episodes", "1", "--set", "novalue"]) == 2
    assert "key=value" in capsys.readouterr().err
    cfg = tmp_path / "c.yaml"
    cfg.write_text("num_usrs: 3\n")
    assert cli_main(["baseline", "hover", "--episodes", "1", "--config", str(cfg)]) == 2
    assert "num_usrs" in capsys.readouterr().err
    assert cli_main(["nonsense"]) == 2
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["baseline", "greedy", "--episodes", "0"])
    assert exit_info.value.code == 2
    assert cli_main(["baseline", "greedy", "--episodes", "3", "--set", "num_users=4", "--json"]) == 0
    out = capsys.readouterr().out
    assert '"success_rate": 1.0' in out and '"episodes": 3' in out
