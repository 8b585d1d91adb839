"""The RLlib backend's flag and config handling, which needs no Ray (runs without the extra)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from trainers.cli import configs_from_args, train_parser
from trainers.cli import main as uav_marl_main
from trainers.config import layout_from_flags
from trainers.rllib import algorithm, checkpoints, ray_setup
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


def rllib_configs(*flags: str):
    """(TrainConfig, EnvConfig) as ``uav-marl train --backend rllib FLAGS`` builds them."""
    parser = train_parser()
    return configs_from_args(parser.parse_args(["--backend", "rllib", *flags]), parser)


def test_configs_from_args_like_the_native_cli(tmp_path):
    train_yaml = tmp_path / "train.yaml"
    train_yaml.write_text("learning_rate: 0.001\nenv:\n  num_users: 4\n")
    env_yaml = tmp_path / "env.yaml"
    env_yaml.write_text("num_channels: 2\n")
    train, env = rllib_configs("--config", str(train_yaml), "--set", "max_time_s=30", "--set", "train.num_envs=8",
                               "--set", "env.rician_k=3", "--env-config", str(env_yaml), "--layout", "triple",
                               "--seed", "4", "--steps", "999")
    assert (train.layout, train.seed, train.steps, train.episodes) == ("triple", 4, 999, None)
    assert (train.learning_rate, train.num_envs) == (0.001, 8)
    assert (env.num_users, env.num_channels, env.max_time_s, env.rician_k) == (4, 2, 30.0, 3.0)
    # A file of EnvConfig fields only is read as the env part (by both backends: one front end).
    for backend in ("native", "rllib"):
        parser = train_parser()
        _, env_only = configs_from_args(parser.parse_args(["--backend", backend, "--config", str(env_yaml)]), parser)
        assert env_only.num_channels == 2
    with pytest.raises(ConfigError):
        rllib_configs("--set", "train.no_such_field=1")
    with pytest.raises(ConfigError):
        rllib_configs("--set", "no_such_field=1")


def test_rllib_runs_start_from_the_options_it_can_honour():
    train, _ = rllib_configs()
    native, _ = configs_from_args(train_parser().parse_args([]), train_parser())
    assert (native.channel_head, native.utility_advantage) == ("per_user", True)
    assert (train.channel_head, train.utility_advantage) == ("mlp", False)
    algorithm.check_supported(train)  # the rllib backend's defaults are accepted


def test_budget_and_envs_per_runner():
    train, env = rllib_configs("--episodes", "10")
    assert algorithm.budget_env_steps(train, env) == 10 * env.max_steps
    assert algorithm.envs_per_runner(train, 0) == train.num_envs
    assert algorithm.envs_per_runner(train, 3) == train.num_envs // 3


@pytest.mark.parametrize("override", ["train.clip_vloss=true", "train.target_kl=0.02", "train.norm_adv=false",
                                      "train.utility_advantage=true", "train.potential_shaping=10",
                                      "train.normalize_obs=true", "train.squash_actions=true",
                                      "train.squash_model_scales=true", "train.model_scale_log_std_init=-2",
                                      "train.channel_head=per_user", "train.initial_power=max"])
def test_unsupported_options_are_config_errors(override, capsys, tmp_path):
    train, _ = rllib_configs("--set", override)
    with pytest.raises(ConfigError, match="rllib backend"):
        algorithm.check_supported(train)
    assert uav_marl_main(["train", "--backend", "rllib", "--set", override, "--steps", "10",
                          "--out", str(tmp_path / "run")]) == 2
    assert "not available in the rllib backend" in capsys.readouterr().err


@pytest.mark.parametrize("override", ["train.model_scale_log_std_init=-2", "train.channel_head=per_user",
                                      "train.initial_power=max"])
def test_the_native_module_honours_the_native_network_options(override):
    train, _ = rllib_configs("--set", override)
    algorithm.check_supported(train, "native")
    with pytest.raises(ConfigError, match="utility_advantage"):
        algorithm.check_supported(train.replace(utility_advantage=True), "native")
    with pytest.raises(ConfigError, match="module"):
        algorithm.check_supported(train, "default")


def test_the_data_curriculum_reaches_every_env_copy():
    """curriculum_data_fraction < 1 is accepted; each copy follows it over its share of the budget."""
    train, _ = rllib_configs("--set", "train.curriculum_data_fraction=0.5")
    algorithm.check_supported(train)
    assert algorithm.copy_curriculum(train, 10_000, 64) == {"start_fraction": 0.5, "ramp_fraction": 0.2,
                                                            "budget_steps": 157}
    assert algorithm.copy_curriculum(train.replace(curriculum_data_fraction=1.0), 10_000, 64) is None


def test_one_set_of_resume_rules_for_both_backends(tmp_path, capsys):
    for backend in ("native", "rllib"):
        with pytest.raises(SystemExit):
            uav_marl_main(["train", "--backend", backend, "--resume", "--out", str(tmp_path / "typo")])
        assert "--resume: no " in capsys.readouterr().err
        with pytest.raises(SystemExit):
            uav_marl_main(["train", "--backend", backend, "--resume", "--out", str(tmp_path), "--seed", "3"])
        assert "--resume continues the run with its own configuration; drop --seed" in capsys.readouterr().err


@pytest.mark.parametrize("flag", [["--tune"], ["--num-env-runners", "2"], ["--address", "auto"]])
def test_rllib_flags_are_refused_by_the_native_backend(flag, capsys):
    with pytest.raises(SystemExit):
        uav_marl_main(["train", *flag, "--steps", "10"])
    assert f"{flag[0]}: only with --backend rllib" in capsys.readouterr().err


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
