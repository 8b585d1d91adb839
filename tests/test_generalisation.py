"""Policies on configs they were not trained on: ``uav-marl evaluate --config/--set``, the checks of
what a policy can act on (trainers.policy_scope) and the per-user network that acts at any N."""

from __future__ import annotations

import json

import pytest

from trainers.cli import main as uav_main
from trainers.config import TrainConfig
from trainers.loop import train
from uav_marl.config import EnvConfig

TINY = dict(num_envs=2, rollout_steps=4, steps=8, episodes=None, hidden_sizes=(8,))


@pytest.fixture(scope="module")
def mlp_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mlp")
    train(TrainConfig(**TINY), EnvConfig(ref_gain_db=-30.0), out_dir=out)
    return out


def test_evaluate_on_another_placement_and_data_size(mlp_run, tmp_path, capsys):
    config = tmp_path / "eval.yaml"
    config.write_text("data_bits: 50.0e+6\n")
    report_path = tmp_path / "report.json"
    assert uav_main(["evaluate", str(mlp_run), "--episodes", "3", "--config", str(config), "--set",
                     "placement_seed=7", "--output", str(report_path), "--json"]) == 0
    report = json.loads(report_path.read_text())
    assert report["env_config"]["placement_seed"] == 7 and report["env_config"]["data_bits"] == 50e6
    assert report["env_config"]["ref_gain_db"] == -30.0  # the run's own value, where nothing replaced it
    assert report["changed_from_run"] == {"placement_seed": 7, "data_bits": 50e6}
    assert {"greedy", "planner"} <= set(report) and "ratio_to_planner" in report


def test_an_incompatible_config_is_one_error_naming_what_differs(mlp_run, capsys):
    assert uav_main(["evaluate", str(mlp_run), "--episodes", "2", "--set", "num_users=8", "--set", "num_channels=2",
                     "--set", "randomize_users=true"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("config error: the policy of")
    for part in ("num_users 8", "num_channels 2", "user positions", "the config's observation has them"):
        assert part in err, part
    assert "mat1" not in err and "Traceback" not in err
    assert uav_main(["evaluate", str(mlp_run), "--set", "train.seed=3"]) == 2
    assert "EnvConfig fields only" in capsys.readouterr().err
