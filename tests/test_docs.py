"""The README's defaults table and configs/default.yaml must match EnvConfig, the single
source; the README's Python snippets run as written."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from uav_marl.config import EnvConfig, as_dict
from uav_marl.configs import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[1]
README_SNIPPETS = re.findall(r"^```python\n(.*?)^```", (ROOT / "README.md").read_text(), flags=re.M | re.S)
# A snippet with a placeholder such as ``MyDQN(...)`` is an illustration, not a program.
RUNNABLE_SNIPPETS = [code for code in README_SNIPPETS if "(...)" not in code]


def test_readme_has_runnable_snippets():
    assert any("gymnasium.make(" in code for code in RUNNABLE_SNIPPETS)
    assert any("uav_marl.parallel_env(" in code for code in RUNNABLE_SNIPPETS)


@pytest.mark.parametrize("code", RUNNABLE_SNIPPETS, ids=lambda code: code.splitlines()[0])
def test_readme_snippet_runs(code, tmp_path):
    """Each in a fresh interpreter outside the checkout, as a reader would paste it."""
    if "from trainers" in code and importlib.util.find_spec("torch") is None:
        pytest.skip("the trainers need the train extra (torch)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 0, f"README snippet failed:\n{code}\n{result.stderr}"


def test_readme_defaults_table_matches_envconfig():
    rows = dict(re.findall(r"^\| `(\w+)` \| `([^`]*)` \|", (ROOT / "README.md").read_text(), flags=re.M))
    defaults = as_dict(EnvConfig())
    assert set(defaults) <= set(rows), f"fields missing from README: {sorted(set(defaults) - set(rows))}"
    for name, value in defaults.items():
        assert rows[name] == str(value), f"README default of {name}: {rows[name]} != {value}"


def test_readme_states_the_default_training_budget():
    from trainers.config import TrainConfig

    stated = re.search(r"The default budget is ([\d,]+) finished episodes", (ROOT / "README.md").read_text())
    assert stated is not None, "README no longer states the default budget"
    assert int(stated.group(1).replace(",", "")) == TrainConfig().episodes


def test_default_yaml_is_the_envconfig_default():
    assert EnvConfig.from_yaml(CONFIG_DIR / "default.yaml") == EnvConfig()


# `physics.noma_sinr`, `uav_marl.physics.reconstruction_quality`, `EnvConfig.max_move_m`, ...
CODE_REFERENCE = re.compile(r"`(?:uav_marl\.)?((?:physics|vector|evaluation|baselines|planning|actions|EnvConfig"
                            r"|UAVSemComVector)(?:\.\w+)+)`")


def _resolve(dotted: str) -> object:
    import importlib

    import uav_marl

    head, *rest = dotted.split(".")
    # Lower case: a module of the package; capitalised: a class it exports.
    target = importlib.import_module(f"uav_marl.{head}") if head.islower() else getattr(uav_marl, head)
    for name in rest:
        target = getattr(target, name)
    return target


def test_model_doc_code_references_exist_and_cover_physics():
    """Every code name docs/model.md cites resolves to a real object, and the equation table cites every
    public physics function as code (a renamed function would leave the doc pointing nowhere)."""
    from uav_marl import physics

    text = (ROOT / "docs" / "model.md").read_text()
    references = set(CODE_REFERENCE.findall(text))
    broken = []
    for dotted in sorted(references):
        try:
            _resolve(dotted)
        except AttributeError:
            broken.append(dotted)
    assert not broken, f"docs/model.md cites names that do not exist: {broken}"
    cited = {dotted.split(".")[1] for dotted in references if dotted.startswith("physics.")}
    missing = sorted(set(physics.__all__) - cited)
    assert not missing, f"docs/model.md does not cite physics.{missing} as code"


# `tests/test_faults.py::test_name`, a bare `test_name` after it in the same line (the same file), or a
# whole file, `tests/test_validation.py`.
TEST_REFERENCE = re.compile(r"`(tests/\w+\.py)(?:::(\w+))?`|`(test_\w+)`")


def _test_functions(path: Path) -> set[str]:
    import ast

    return {node.name for node in ast.parse(path.read_text()).body
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")}


def test_reliability_doc_names_existing_tests():
    """docs/reliability.md shows each promise by a test: every test it names is a test function of the
    file it names (a renamed or removed test would leave a promise without its proof)."""
    broken, named = [], 0
    for number, line in enumerate((ROOT / "docs" / "reliability.md").read_text().splitlines(), 1):
        file = None
        for path, name, bare in TEST_REFERENCE.findall(line):
            if path:
                file = ROOT / path
                if not file.exists():
                    broken.append(f"line {number}: {path} does not exist")
                    continue
            test = name or bare
            if not test:
                continue
            named += 1
            if file is None or not file.exists():
                broken.append(f"line {number}: {test} follows no test file")
            elif test not in _test_functions(file):
                broken.append(f"line {number}: {file.relative_to(ROOT)} has no {test}")
    assert named >= 20, f"docs/reliability.md names only {named} tests; has its format changed?"
    assert not broken, broken
