"""The wheel ships every config file the code reads (the full install check is .ci/installed)."""

from __future__ import annotations

from pathlib import Path

import pytest

from uav_marl.configs import CONFIG_DIR

tomllib = pytest.importorskip("tomllib")
ROOT = Path(__file__).resolve().parents[1]


def test_package_data_globs_cover_every_config_file():
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    shipped = {path for pattern in package_data["uav_marl.configs"] for path in CONFIG_DIR.glob(pattern)}
    present = set(CONFIG_DIR.rglob("*.yaml"))
    assert present, f"no YAML files under {CONFIG_DIR}"
    assert present == shipped, f"not in the wheel: {sorted(str(p.relative_to(CONFIG_DIR)) for p in present - shipped)}"


def test_experiment_specs_find_their_packaged_train_configs():
    """A missing train_config file silently means the TrainConfig defaults, so check each exists."""
    from trainers.experiments.spec import EXPERIMENTS, RL_METHODS, load_experiment

    for name in EXPERIMENTS:
        spec = load_experiment(name).spec
        assert (CONFIG_DIR / spec.env_config).is_file(), name
        for method in set(spec.methods) & set(RL_METHODS):
            assert (CONFIG_DIR / spec.train_config.format(method=method)).is_file(), (name, method)
