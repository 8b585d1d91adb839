"""TrainConfig: schema, YAML files under configs/train, budgets, unknown keys."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from trainers.config import TrainConfig, build_configs, load_train_yaml, to_yaml
from uav_marl.config import ConfigError, EnvConfig, as_dict
from uav_marl.configs import CONFIG_DIR

TRAIN_DIR = CONFIG_DIR / "train"


def test_every_field_has_its_own_doc_beside_it_in_the_yaml():
    """Users read the field docs as the comments of configs/train/*.yaml: each field needs a
    description of its own (not empty, not one shared by another field) on its line there."""
    docs = {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(TrainConfig)}
    assert not [name for name, doc in docs.items() if not doc.strip()], "fields without a doc"
    shared = sorted(doc for doc in set(docs.values()) if list(docs.values()).count(doc) > 1)
    assert not shared, f"docs used by more than one field: {shared}"
    lines = {line.split(":")[0]: line for line in (TRAIN_DIR / "hybrid.yaml").read_text().splitlines()
             if line and not line.startswith("#")}
    for name, doc in docs.items():
        assert f"  # {doc}; allowed" in lines[name], name


@pytest.mark.parametrize("name", ["hybrid", "triple", "ep"])
def test_train_yaml_files_are_the_defaults_with_their_layout(name):
    values, env = load_train_yaml(TRAIN_DIR / f"{name}.yaml")
    train, env_config = build_configs(values, env)
    assert train == TrainConfig(layout=name)
    assert env_config == EnvConfig()
    # the comments come from the schema: regenerating the file changes nothing
    header = "\n".join(line[2:] if line.startswith("# ") else line[1:]
                       for line in (TRAIN_DIR / f"{name}.yaml").read_text().splitlines() if line.startswith("#"))
    assert to_yaml(train, header) == (TRAIN_DIR / f"{name}.yaml").read_text()


def test_budgets():
    train, _ = build_configs({"steps": 1000})
    assert train.steps == 1000 and train.episodes is None
    with pytest.raises(ConfigError, match="not both"):
        build_configs({"steps": 1000, "episodes": 10})
    with pytest.raises(ConfigError, match="give one budget"):
        build_configs({"episodes": None})
    with pytest.raises(ConfigError, match="num_minibatches"):
        TrainConfig(num_envs=2, rollout_steps=2, num_minibatches=8)


def test_unknown_and_invalid_values():
    with pytest.raises(ConfigError, match="unknown TrainConfig key"):
        build_configs({"learning_rat": 1e-3})
    with pytest.raises(ConfigError, match="learning_rate"):
        TrainConfig(learning_rate=0.0)
    with pytest.raises(ConfigError, match="activation"):
        TrainConfig(activation="gelu")
    assert TrainConfig(hidden_sizes=[32]).hidden_sizes == (32,)


def test_env_entry_may_be_a_mapping_or_a_file(tmp_path):
    (tmp_path / "env.yaml").write_text("num_users: 4\n")
    (tmp_path / "a.yaml").write_text("seed: 3\nenv: env.yaml\n")
    (tmp_path / "b.yaml").write_text(yaml.safe_dump({"seed": 3, "env": {"num_users": 4}}))
    for name in ("a.yaml", "b.yaml"):
        train, env = build_configs(*load_train_yaml(tmp_path / name))
        assert train.seed == 3 and env.num_users == 4
    (tmp_path / "c.yaml").write_text("env: 3\n")
    with pytest.raises(ConfigError, match="'env' must be"):
        load_train_yaml(tmp_path / "c.yaml")


def test_run_config_yaml_reproduces_the_run(tmp_path):
    from trainers.logger import write_run_config
    train = TrainConfig(seed=7, layout="triple", hidden_sizes=(32, 16))
    env = EnvConfig(num_users=4)
    write_run_config(tmp_path, train, env)
    again = build_configs(*load_train_yaml(tmp_path / "config.yaml"))
    assert again == (train, env)
    assert as_dict(again[0])["hidden_sizes"] == [32, 16]
