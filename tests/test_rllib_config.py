"""The RLlib backend's flag and config handling, which needs no Ray (runs without the extra)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from trainers.config import layout_from_flags
from trainers.rllib import algorithm, checkpoints, cli, ray_setup
from uav_marl.config import ConfigError


@pytest.mark.parametrize(("agents", "power", "layout", "expected"), [
    (None, None, None, None), (2, None, None, "hybrid"), (2, "equal", None, "ep"), (3, None, None, "triple"),
    (None, "equal", None, "ep"), (None, "learned", None, "hybrid"), (2, "learned", None, "hybrid"),
    (None, None, "triple", "triple"), (3, None, "triple", "triple"),
])
def test_layout_from_flags(agents, power, layout, expected):
    assert layout_from_flags(agents, power, layout) == expected


@pytest.mark.parametrize(("agents", "power", "layout"), [(3, "equal", None), (2, None, "triple"), (3, None, "ep")])
def test_conflicting_layout_flags(agents, power, layout):
    with pytest.raises(ConfigError):
        layout_from_flags(agents, power, layout)


def test_configs_from_args_like_the_native_cli(tmp_path):
    train_yaml = tmp_path / "train.yaml"
    train_yaml.write_text("learning_rate: 0.001\nenv:\n  num_users: 4\n")
    env_yaml = tmp_path / "env.yaml"
    env_yaml.write_text("num_channels: 2\n")
    train, env = cli.configs_from_args(str(train_yaml), ["max_time_s=30", "train.num_envs=8", "env.rician_k=3"],
                                         env_config_path=str(env_yaml), layout="triple", seed=4, steps=999)
    assert (train.layout, train.seed, train.steps, train.episodes) == ("triple", 4, 999, None)
    assert (train.learning_rate, train.num_envs) == (0.001, 8)
    assert (env.num_users, env.num_channels, env.max_time_s, env.rician_k) == (4, 2, 30.0, 3.0)
    # A file of EnvConfig fields only is read as the env part.
    _, env_only = cli.configs_from_args(str(env_yaml), [])
    assert env_only.num_channels == 2
    with pytest.raises(ConfigError):
        cli.configs_from_args(None, ["train.no_such_field=1"])
    with pytest.raises(ConfigError):
        cli.configs_from_args(None, ["no_such_field=1"])


def test_budget_and_envs_per_runner():
    train, env = cli.configs_from_args(None, [], episodes=10)
    assert algorithm.budget_env_steps(train, env) == 10 * env.max_steps
    assert algorithm.envs_per_runner(train, 0) == train.num_envs
    assert algorithm.envs_per_runner(train, 3) == train.num_envs // 3


@pytest.mark.parametrize("override", ["train.clip_vloss=true", "train.target_kl=0.02", "train.norm_adv=false",
                                      "train.utility_advantage=true", "train.potential_shaping=10"])
def test_unsupported_options_are_config_errors(override, capsys):
    train, _ = cli.configs_from_args(None, [override])
    with pytest.raises(ConfigError, match="rllib backend"):
        algorithm.check_supported(train)
    assert cli.main(["--set", override, "--steps", "10"]) == 2
    assert "not available in the rllib backend" in capsys.readouterr().err


def test_loopback_detection():
    for address in ("127.0.0.1:6379", "localhost:6379", "ray://127.0.0.1:10001", "[::1]:6379", "127.0.0.2"):
        assert ray_setup._is_loopback(address), address
    for address in ("10.0.0.5:6379", "192.168.1.2:6379", "head.example:6379"):
        assert not ray_setup._is_loopback(address), address


def test_not_a_checkpoint(tmp_path):
    assert not checkpoints.is_checkpoint(tmp_path) and not checkpoints.is_checkpoint(tmp_path / "missing")
    with pytest.raises(FileNotFoundError):
        checkpoints.read_checkpoint_meta(tmp_path)


def test_importing_the_backend_does_not_import_ray():
    code = "import sys, trainers.rllib; assert 'ray' not in sys.modules and 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
