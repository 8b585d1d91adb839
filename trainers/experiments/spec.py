"""What an experiment is: :class:`ExperimentSpec` (validated like every config of the project), its
values from ``configs/experiments/NAME.yaml`` with the quick profile and overrides, and the
learners' TrainConfig values it implies."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from uav_marl.baselines import BASELINES
from uav_marl.config import ConfigError, EnvConfig, from_mapping, load_yaml, spec, validate
from uav_marl.configs import CONFIG_DIR
from uav_marl.vector import LAYOUTS

EXPERIMENT_DIR = CONFIG_DIR / "experiments"
EXPERIMENTS = ("users", "datasize", "lambda", "training")

# One learner method per agent layout (the method is trained on the layout of its name, with the
# spec's train_episodes), and one more per layout with the suffix LONG_SUFFIX, trained with the
# spec's long_train_episodes (by default TrainConfig's budget): the paper's budget and "converged".
LONG_SUFFIX = "_long"
PAPER_BUDGET_METHODS = tuple(LAYOUTS)
LONG_BUDGET_METHODS = tuple(f"{layout}{LONG_SUFFIX}" for layout in LAYOUTS)
RL_METHODS = PAPER_BUDGET_METHODS + LONG_BUDGET_METHODS
BASELINE_METHODS = tuple(sorted(BASELINES))
REFERENCE_METHODS = ("lower_bound", "analytic")
METHODS = RL_METHODS + BASELINE_METHODS + REFERENCE_METHODS
LABELS = {
    "hybrid": "Hybrid Action", "ep": "EP", "triple": "Triple PPO", "greedy": "Greedy (centroid)", "planner": "Planner",
    "hover": "Hover", "random": "Random", "lower_bound": "Lower bound", "analytic": "Analytic optimum",
    "hybrid_long": "Hybrid Action (default budget)", "ep_long": "EP (default budget)",
    "triple_long": "Triple PPO (default budget)",
}


def layout_of(method: str) -> str:
    """The agent layout a learner method trains ('hybrid_long' trains 'hybrid')."""
    return method.removesuffix(LONG_SUFFIX)


@dataclass(frozen=True)
class ExperimentSpec:
    """What one experiment runs; every key of ``experiments/NAME.yaml`` but env/train/quick."""

    name: str = spec("users", "experiment name (the YAML file's stem)", choices=EXPERIMENTS)
    figure: str = spec("", "the paper's figure this regenerates, e.g. 'Fig. 4'")
    title: str = spec("", "figure title")
    kind: str = spec("sweep", "'sweep': a metric vs one env field; 'lambda': eta, Q and energy vs "
                     "lambda; 'training': training curves at one setting",
                     choices=("sweep", "lambda", "training"))
    sweep_field: str = spec("", "EnvConfig field swept ('' for one setting)")
    sweep_values: tuple[float, ...] = spec((), "values on the x axis, in display units")
    sweep_scale: float = spec(1.0, "field value = display value * sweep_scale (1e6: Mb to bits)",
                              low=0, low_open=True)
    sweep_label: str = spec("", "x axis label")
    methods: tuple[str, ...] = spec(("greedy",), "methods compared", choices=METHODS)
    seeds: int = spec(3, "seeds per (method, setting); reference methods need only one", low=1, high=1000)
    train_episodes: int = spec(1000, "training budget of each learner, in episodes", low=1)
    long_train_episodes: int = spec(0, "training budget of the *_long learners, in episodes; 0: the "
                                    "TrainConfig default (`uav-marl train` with no flags)", low=0)
    long_values: tuple[float, ...] = spec((), "sweeps: the settings at which the *_long learners run "
                                          "(values not in sweep_values are skipped, so an override of "
                                          "sweep_values keeps the spec valid); [] for all", length=None)
    eval_episodes: int = spec(100, "evaluation episodes per job", low=1)
    env_config: str = spec("default.yaml", "EnvConfig YAML (relative to the packaged configs/, or "
                           "absolute) that the env overrides apply to; '' for the defaults")
    train_config: str = spec("train/{method}.yaml", "TrainConfig YAML of each learner (relative to "
                             "configs/, or absolute; '{method}' replaced by the method; its env entry is "
                             "ignored: the experiment's env rules); a missing file or '' means the "
                             "TrainConfig defaults")
    zoom_x: tuple[float, ...] = spec((), "sweeps: [low, high] x range of a zoomed-in inset (as in the "
                                     "paper's Fig. 4); [] for none", length=None)
    curve_bin_episodes: int = spec(50, "training curves: episodes averaged per plotted point", low=1)

    def __post_init__(self) -> None:
        validate(self)
        if self.kind == "training":
            if self.sweep_field or self.sweep_values:
                raise ConfigError("sweep_field/sweep_values: a 'training' experiment has one setting")
        else:
            if self.sweep_field not in {f.name for f in dataclasses.fields(EnvConfig)}:
                raise ConfigError(f"sweep_field: {self.sweep_field!r} is not an EnvConfig field")
            if not self.sweep_values:
                raise ConfigError("sweep_values: a sweep needs at least one value")
        if self.zoom_x and (len(self.zoom_x) != 2 or self.zoom_x[0] >= self.zoom_x[1]):
            raise ConfigError(f"zoom_x: {self.zoom_x} must be [low, high] with low < high")
        if len(set(self.methods)) != len(self.methods):
            raise ConfigError(f"methods: {self.methods} lists a method twice")


@dataclass(frozen=True)
class Experiment:
    """A loaded experiment: its spec, the base EnvConfig and the TrainConfig overrides (``train`` for
    every learner; ``train_at`` for the paper-budget learners at single settings, see
    :meth:`train_values`)."""

    spec: ExperimentSpec
    env: EnvConfig
    train: dict[str, Any]
    train_at: dict[float, dict[str, Any]] = dataclasses.field(default_factory=dict)

    def env_at(self, x: float | None) -> EnvConfig:
        """The EnvConfig of one setting (the base env with the swept field set)."""
        if x is None:
            return self.env
        value: Any = x * self.spec.sweep_scale
        if isinstance(getattr(self.env, self.spec.sweep_field), int):
            if abs(value - round(value)) > 1e-9:
                raise ConfigError(f"sweep_values: {x!r} does not give an integer {self.spec.sweep_field}")
            value = int(round(value))
        return self.env.replace(**{self.spec.sweep_field: value})

    def train_values(self, method: str, x: float | None = None) -> dict[str, Any]:
        """TrainConfig values of one learner at setting ``x``: its train_config file, then the spec's
        ``train`` overrides, then, for a learner of the paper's budget (``train_episodes``, not a
        ``*_long`` one), the spec's ``train_at`` overrides of that setting, if any."""
        values: dict[str, Any] = {}
        if self.spec.train_config:
            path = CONFIG_DIR / self.spec.train_config.format(method=layout_of(method))
            if path.exists():
                from trainers.config import load_train_yaml

                values, _ = load_train_yaml(path)
                values.pop("layout", None)
                values.pop("seed", None)
        values.update(self.train)
        if method in PAPER_BUDGET_METHODS and x is not None:
            values.update(self.train_at.get(float(x), {}))
        return values

    def settings(self) -> list[float | None]:
        return list(self.spec.sweep_values) if self.spec.kind != "training" else [None]

    def method_settings(self, method: str) -> list[float | None]:
        """The settings at which ``method`` runs (the *_long learners: long_values if given)."""
        if method in LONG_BUDGET_METHODS and self.spec.long_values:
            return [x for x in self.settings() if x in self.spec.long_values]
        return self.settings()

    def train_episodes(self, method: str) -> int:
        """A learner's training budget: train_episodes, or long_train_episodes for *_long methods."""
        if method not in LONG_BUDGET_METHODS:
            return self.spec.train_episodes
        if self.spec.long_train_episodes:
            return self.spec.long_train_episodes
        return train_config_class().episodes


def _merge(base: dict, profile: dict) -> dict:
    """``base`` with ``profile``'s keys replacing it; nested env/train mappings merge key by key
    (a ``train_at`` in the profile replaces the base's whole)."""
    out = dict(base)
    for key, value in profile.items():
        if key in ("env", "train") and isinstance(value, dict):
            out[key] = {**(out.get(key) or {}), **value}
        else:
            out[key] = value
    return out


def load_experiment(name_or_path: str | Path, *, quick: bool = False, **overrides: Any) -> Experiment:
    """Load the packaged ``experiments/NAME.yaml`` (or a path), apply the quick profile and overrides.

    ``overrides`` are ExperimentSpec fields (``seeds``, ``train_episodes``, ``eval_episodes``, ...);
    ``None`` values are ignored. Unknown keys anywhere are ConfigErrors.
    """
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = EXPERIMENT_DIR / f"{name_or_path}.yaml"
    data = load_yaml(path)
    data.setdefault("name", path.stem)
    profile = data.pop("quick", None) or {}
    if not isinstance(profile, dict):
        raise ConfigError(f"{path}: 'quick' must be a mapping of experiment keys")
    if "quick" in profile:
        raise ConfigError(f"{path}: 'quick' cannot be nested")
    if quick:
        data = _merge(data, profile)
    data = _merge(data, {k: v for k, v in overrides.items() if v is not None})
    env_values = data.pop("env", None) or {}
    train_values = data.pop("train", None) or {}
    train_at = _train_at(path, data.pop("train_at", None) or {})
    for key, value in (("env", env_values), ("train", train_values)):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: '{key}' must be a mapping")
    try:
        experiment_spec = from_mapping(ExperimentSpec, data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    base = load_yaml(CONFIG_DIR / experiment_spec.env_config) if experiment_spec.env_config else {}
    try:
        env = from_mapping(EnvConfig, {**base, **env_values})
    except ConfigError as err:
        raise ConfigError(f"{path}: env: {err}") from None
    if train_at and experiment_spec.kind == "training":
        raise ConfigError(f"{path}: train_at: a 'training' experiment has one setting; use train")
    # Settings not in sweep_values are skipped (as long_values'), so an override of sweep_values keeps the spec valid.
    train_at = {x: values for x, values in train_at.items() if x in experiment_spec.sweep_values}
    experiment = Experiment(experiment_spec, env, dict(train_values), train_at)
    for x in experiment.settings():
        experiment.env_at(x)  # every setting must be a valid EnvConfig
    for method in experiment_spec.methods:
        if method in RL_METHODS:
            _check_train_values(experiment.train, experiment.train_values(method), "train")
            for x in experiment.method_settings(method) if method in PAPER_BUDGET_METHODS else ():
                if x in train_at:
                    try:
                        _check_train_values(train_at[x], experiment.train_values(method, x), f"train_at: {x:g}")
                    except ConfigError as err:
                        raise ConfigError(f"{path}: {err}") from None
    return experiment


def _train_at(path: Path, train_at: Any) -> dict[float, dict[str, Any]]:
    """The spec's ``train_at`` mapping (sweep value, in display units -> TrainConfig values) with float keys."""
    if not isinstance(train_at, dict):
        raise ConfigError(f"{path}: 'train_at' must be a mapping of sweep values to TrainConfig values")
    out: dict[float, dict[str, Any]] = {}
    for x, values in train_at.items():
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ConfigError(f"{path}: train_at: {x!r} is not a sweep value (a number in display units)")
        if not isinstance(values, dict):
            raise ConfigError(f"{path}: train_at: {x:g}: expected a mapping of TrainConfig values, got {values!r}")
        out[float(x)] = dict(values)
    return out


def train_config_class() -> type:
    try:
        from trainers.config import TrainConfig
    except ImportError as err:
        raise ConfigError(f"the RL methods need trainers.config.TrainConfig, which is not available ({err})") \
            from None
    return TrainConfig


def _check_train_values(train: dict[str, Any], values: dict[str, Any], where: str) -> None:
    """Reject unknown or invalid TrainConfig values at load time, when the trainer exists: ``train`` the
    overrides given under ``where`` (a spec key), ``values`` the TrainConfig values they end in."""
    try:
        cls = train_config_class()
    except ConfigError:
        return  # reported when a learner job runs
    reserved = {"layout", "seed", "episodes"} & set(train)
    if reserved:
        raise ConfigError(f"{where}: {', '.join(sorted(reserved))} are set per job (methods, seeds, "
                          f"train_episodes), not in the {where} mapping")
    try:
        from_mapping(cls, {**values, "episodes": 1, "steps": None})
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None
