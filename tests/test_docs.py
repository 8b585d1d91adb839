"""The README's defaults table and configs/default.yaml must match EnvConfig, the single source."""

from __future__ import annotations

import re
from pathlib import Path

from uav_marl.config import EnvConfig, as_dict

ROOT = Path(__file__).resolve().parents[1]


def test_readme_defaults_table_matches_envconfig():
    rows = dict(re.findall(r"^\| `(\w+)` \| `([^`]*)` \|", (ROOT / "README.md").read_text(), flags=re.M))
    defaults = as_dict(EnvConfig())
    assert set(defaults) <= set(rows), f"fields missing from README: {sorted(set(defaults) - set(rows))}"
    for name, value in defaults.items():
        assert rows[name] == str(value), f"README default of {name}: {rows[name]} != {value}"


def test_default_yaml_is_the_envconfig_default():
    assert EnvConfig.from_yaml(ROOT / "configs" / "default.yaml") == EnvConfig()


def test_model_doc_names_every_physics_function():
    from uav_marl import physics

    text = (ROOT / "docs" / "model.md").read_text()
    missing = [name for name in physics.__all__ if name not in text]
    assert not missing, f"docs/model.md does not mention {missing}"
