"""The wheel ships every config file the code reads (the full install check is .ci/installed); the
modules import each other without cycles, uav_marl never imports trainers, and no function in trainers/
is over 80 lines."""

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


def test_the_package_list_names_every_package_of_the_checkout():
    """pyproject lists the packages by hand (configs/ is mapped to uav_marl.configs), so a new
    subpackage that is not added there would be missing from the wheel."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {".".join(init.parent.relative_to(ROOT).parts) for top in ("uav_marl", "trainers")
               for init in (ROOT / top).rglob("__init__.py")}
    mapped = {name for name, folder in setuptools["package-dir"].items()
              if (ROOT / folder / "__init__.py").is_file()}
    assert set(setuptools["packages"]) == on_disk | mapped
    assert CONFIG_DIR == (ROOT / setuptools["package-dir"]["uav_marl.configs"]).resolve()


def test_experiment_specs_find_their_packaged_train_configs():
    """A missing train_config file silently means the TrainConfig defaults, so check each exists."""
    from trainers.experiments.spec import EXPERIMENTS, RL_METHODS, layout_of, load_experiment

    for name in EXPERIMENTS:
        spec = load_experiment(name).spec
        assert (CONFIG_DIR / spec.env_config).is_file(), name
        for method in set(spec.methods) & set(RL_METHODS):
            assert (CONFIG_DIR / spec.train_config.format(method=layout_of(method))).is_file(), (name, method)


def _module_imports() -> dict[str, set[str]]:
    """Project module -> the project modules it imports, at module level or inside functions (not
    those imported for type annotations only)."""
    import ast

    modules = {}
    for package in ("uav_marl", "trainers"):
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        # Imports under `if TYPE_CHECKING:` never run: annotations only.
        typing_only = {id(inner) for node in ast.walk(tree) if isinstance(node, ast.If)
                       and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"
                       for inner in ast.walk(node)}
        targets = set()
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets |= {node.module} | {f"{node.module}.{alias.name}" for alias in node.names}
        graph[name] = {target for target in targets if target in modules and target != name}
    return graph


def test_uav_marl_never_imports_trainers():
    offenders = {name: sorted(t for t in targets if t.startswith("trainers"))
                 for name, targets in _module_imports().items() if name.startswith("uav_marl")}
    offenders = {name: targets for name, targets in offenders.items() if targets}
    assert not offenders, f"uav_marl modules importing trainers: {offenders}"


def test_no_import_cycles():
    graph = _module_imports()
    # A package's __init__ importing its own submodules is how a package exposes them, not a cycle.
    edges = {name: {t for t in targets if not name or not t.startswith(name + ".")} for name, targets in graph.items()}
    state: dict[str, int] = {}

    def visit(name: str, path: list[str]) -> None:
        state[name] = 1
        for target in sorted(edges[name]):
            if state.get(target) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path[path.index(target):], target]))
            if target not in state:
                visit(target, [*path, target])
        state[name] = 2

    for name in sorted(edges):
        if name not in state:
            visit(name, [name])


MAX_FUNCTION_LINES = 60
MAX_FILE_LINES = 500


def test_no_function_over_60_lines_and_no_file_over_500_lines():
    import ast

    too_long = []
    for path in sorted([*(ROOT / "uav_marl").rglob("*.py"), *(ROOT / "trainers").rglob("*.py")]):
        text = path.read_text()
        if text.count("\n") > MAX_FILE_LINES:
            too_long.append(f"{path.relative_to(ROOT)} ({text.count(chr(10))} lines)")
        for node in ast.walk(ast.parse(text)):
            lines = getattr(node, "end_lineno", 0) - getattr(node, "lineno", 0) + 1
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and lines > MAX_FUNCTION_LINES:
                too_long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({lines} lines)")
    assert not too_long, f"over {MAX_FUNCTION_LINES} lines a function or {MAX_FILE_LINES} a file: {too_long}"
