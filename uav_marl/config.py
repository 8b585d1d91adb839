"""Typed, validated configuration: schema in code, values in YAML (``configs/``).

Every field of :class:`EnvConfig` carries its unit in its name, a docstring-like ``doc`` and the
allowed range in its dataclass metadata. :func:`validate` checks a dataclass instance against that
metadata, and :func:`from_mapping` / :func:`load_yaml` build one from a mapping, rejecting unknown
keys and values of the wrong type. The same machinery serves the trainers' ``TrainConfig``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml

from uav_marl.bounded_input import InputLimitError, parse_yaml, read_config_text, shown

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of its allowed range."""


def spec(default: Any, doc: str, *, low: float | None = None, high: float | None = None,
         low_open: bool = False, high_open: bool = False, choices: tuple | None = None,
         length: int | None = None) -> Any:
    """A dataclass field with its documentation and allowed range kept beside its default."""
    meta = {"doc": doc, "low": low, "high": high, "low_open": low_open, "high_open": high_open,
            "choices": choices, "length": length}
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults so configs stay hashable")
    return field(default=default, metadata=meta)


def describe_range(meta: dict) -> str:
    """Human-readable allowed range of a field, used in error messages and docs."""
    if meta.get("choices") is not None:
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    low, high = meta.get("low"), meta.get("high")
    if low is None and high is None:
        return "any value"
    left = "(" if meta.get("low_open") else "["
    right = ")" if meta.get("high_open") else "]"
    lo = "-inf" if low is None else _bound_text(low)
    hi = "inf" if high is None else _bound_text(high)
    if low is None:
        left = "("
    if high is None:
        right = ")"
    return f"{left}{lo}, {hi}{right}"


def _bound_text(bound: float) -> str:
    """An integer bound exactly (a seed limit of 4294967295, not 4.29497e+09), a float one short."""
    return str(bound) if isinstance(bound, int) else f"{bound:g}"


def _in_range(value: float, meta: dict) -> bool:
    """Python ints compare exactly, so an int too large for a float is out of range, not an OverflowError."""
    low, high = meta.get("low"), meta.get("high")
    if isinstance(value, float) and not math.isfinite(value):
        return False
    if low is not None and (value < low or (meta.get("low_open") and value == low)):
        return False
    if high is not None and (value > high or (meta.get("high_open") and value == high)):
        return False
    return True


def _coerce(name: str, value: Any, annotation: Any, meta: dict) -> Any:
    """Convert a YAML/CLI value to the field's type, or raise a ConfigError naming the field."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Union or origin is types.UnionType:
        non_none = [a for a in args if a is not type(None)]
        if value is None and type(None) in args:
            return None
        return _coerce(name, value, non_none[0], meta)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {shown(value)}")
        return value
    if isinstance(value, (np.integer, np.floating)):
        value = value.item()  # numpy scalars (e.g. from np.arange sweeps) become Python numbers
    if annotation is int:
        # is_integer() is False for nan and inf, which int() would turn into a ValueError/OverflowError.
        integral = isinstance(value, int) or (isinstance(value, float) and value.is_integer())
        if isinstance(value, bool) or not integral:
            raise ConfigError(f"{name}: expected an integer in {describe_range(meta)}, got {shown(value)}")
        return int(value)
    if annotation is float:
        # A string is no number, even one float() reads (' 200 ', fullwidth or Arabic-Indic digits): the YAML
        # loader reads every number, 1e6 included, as one.
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number in {describe_range(meta)}, got {shown(value)}")
        try:
            return float(value)
        except OverflowError:  # an int beyond the largest float
            raise ConfigError(f"{name}: {shown(value)} is out of range; allowed {describe_range(meta)}") from None
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string ({describe_range(meta)}), got {shown(value)}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name}: expected a list, got {shown(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{name}[{i}]", v, args[0], meta) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{name}: expected a list of {len(args)} values, got {len(value)}")
        return tuple(_coerce(f"{name}[{i}]", v, a, meta) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    raise TypeError(f"unsupported config annotation {annotation!r} for {name}")


def _check_value(name: str, value: Any, meta: dict) -> None:
    if value is None:
        return
    if isinstance(value, tuple):
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ConfigError(f"{name}: expected {meta['length']} values, got {len(value)}")
        for i, item in enumerate(value):
            _check_value(f"{name}[{i}]", item, meta)
        return
    if meta.get("choices") is not None:
        if value not in meta["choices"]:
            raise ConfigError(f"{name}: {shown(value)} is not allowed; expected {describe_range(meta)}")
        return
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if not _in_range(value, meta):
            raise ConfigError(f"{name}: {shown(value)} is out of range; allowed {describe_range(meta)}")


def validate(config: Any) -> None:
    """Check every field of a dataclass instance against its type and range metadata."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        coerced = _coerce(f.name, value, hints[f.name], f.metadata)
        if coerced != value or type(coerced) is not type(value):
            object.__setattr__(config, f.name, coerced)
        _check_value(f.name, coerced, f.metadata)


def _key_text(key: Any) -> str:
    """A key for an error message: as written if it is a short string, else bounded."""
    return key if isinstance(key, str) and len(key) <= 80 else shown(key)


def _with_suggestion(key: str, names: set[str]) -> str:
    """``key`` followed by the closest allowed name, if one is close: a typo names its fix."""
    if not isinstance(key, str) or len(key) > 80:
        return _key_text(key)
    close = difflib.get_close_matches(key, sorted(names), n=1)
    return f"{key} (did you mean {close[0]}?)" if close else key


def from_mapping(cls: type[T], mapping: dict | None, **overrides: Any) -> T:
    """Build ``cls`` from a mapping plus keyword overrides; unknown keys raise ConfigError."""
    values = dict(mapping or {})
    values.update(overrides)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names, key=str)  # a YAML key may be a number
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} key(s): {', '.join(_with_suggestion(k, names) for k in unknown)}; "
                          f"allowed keys: {', '.join(sorted(names))}")
    return cls(**values)


def _yaml_problem(err: yaml.YAMLError) -> str:
    """One line for a YAML error (PyYAML's own message spans several, with a source excerpt)."""
    mark = getattr(err, "problem_mark", None)
    where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
    problem = getattr(err, "problem", None) or str(err)
    return " ".join(f"{problem}{where}".split())


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping; an empty file is an empty mapping. Python tags are refused (safe_load), and
    so is a file or document beyond the bounds of :mod:`uav_marl.bounded_input`."""
    path = Path(path)
    try:
        data = parse_yaml(read_config_text(path))
    except OSError as err:
        raise ConfigError(f"cannot read config file {path}: {err}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"config file {path} is not UTF-8 text: byte {err.start} is "
                          f"{err.object[err.start]:#04x}") from None
    except InputLimitError as err:
        raise ConfigError(f"config file {path} is refused: {err}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {path} is not valid YAML: {_yaml_problem(err)}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of keys to values")
    return data


def parse_set_option(assignment: str) -> tuple[str, Any]:
    """Parse a CLI ``--set key=value`` into (key, YAML-typed value)."""
    if "=" not in assignment:
        raise ConfigError(f"--set expects key=value, got {shown(assignment)}")
    key, raw = assignment.split("=", 1)
    try:
        return key.strip(), parse_yaml(raw)
    except InputLimitError as err:
        raise ConfigError(f"--set {_key_text(key.strip())}: the value is refused: {err}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"--set {_key_text(key.strip())}: {shown(raw)} is not a valid YAML value: "
                          f"{_yaml_problem(err)}") from None


def as_dict(config: Any) -> dict:
    """A plain, YAML-serialisable dict of a config (tuples become lists)."""
    def plain(v: Any) -> Any:
        return [plain(x) for x in v] if isinstance(v, tuple) else v
    return {f.name: plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


# Smallest argument of Q's logarithm on [eta_min, 1]: above the rounding error of w2/eta + w3 (at most
# 1e3/1e-6 * 2.2e-16 = 2.2e-7 with the weights' and eta_min's ranges), so Q is finite between the checked ends.
QUALITY_LOG_ARGUMENT_MIN = 1e-6
# Largest |Q(eta)|: a quality score (about 0.65..0.9 with the paper's weights), kept at the reward's scale.
QUALITY_LIMIT = 1e3
# Narrowest CNR observation window: a narrower one scales dB by more than 2 per dB, toward inf - inf offsets.
CNR_OBS_SPAN_MIN_DB = 1.0

# Largest joint channel code space: beyond it one sample's float32 logits alone take 8 GiB.
JOINT_CHANNEL_CODES_MAX = 2**31 - 1


@dataclass(frozen=True)
class EnvConfig:
    """Parameters of the UAV semantic-communication system (Table I of the paper and Sec. II-IV).

    Values not given by the paper are documented choices; ``docs/model.md`` gives the reasons.
    Derived constants (linear gains, number of slots) are properties, never separate fields.
    """

    num_users: int = spec(5, "N, ground users", low=1, high=64)
    num_channels: int = spec(3, "M, orthogonal channels shared by NOMA", low=1, high=16)
    area_size_m: float = spec(200.0, "L, side of the square area [0, L] x [0, L]", low=1, high=1e5)
    uav_height_m: float = spec(100.0, "H, fixed UAV altitude (at least d_0 = 1 m)", low=1, high=1e4)
    uav_start_xy_m: tuple[float, float] = spec((0.0, 0.0), "UAV start (base station), inside the area",
                                               low=0, high=1e5, length=2)
    max_speed_mps: float = spec(10.0, "V_max, UAV horizontal speed limit", low=0, high=1e3)
    slot_s: float = spec(1.0, "t_slot, length of one time slot", low=1e-3, high=1e3)
    max_time_s: float = spec(100.0, "T_max, mission time limit (truncation; at least one slot)", low=1e-3, high=1e6)
    bandwidth_hz: float = spec(5e6, "B, bandwidth of each channel", low=1, high=1e10)
    max_power_w: float = spec(5.0, "P_max, user transmit power limit", low=1e-6, high=1e3)
    ref_gain_db: float = spec(-40.0, "beta_0, channel power gain at d_0 = 1 m", low=-200, high=0)
    path_loss_exponent: float = spec(2.0, "alpha, path-loss exponent (paper: 2..6)", low=2, high=6)
    rician_k: float = spec(10.0, "K, Rician factor (linear)", low=0, high=1e12)
    noise_power_w: float = spec(5e-8, "sigma^2, total noise power per channel", low=1e-20, high=1)
    data_bits: float = spec(100e6, "U, data each user must upload", low=1, high=1e15)
    quality_weights: tuple[float, float, float, float] = spec(
        (-0.0815, 10.7192, -0.7957, 1.0918),
        "omega_1..omega_4 of Q(eta), eq. (2); Q must be finite, |Q| <= 1000, on [eta_min, 1]",
        low=-1e3, high=1e3, length=4)
    enc_cycles: float = spec(0.65e6, "W_e, encoder workload in CPU cycles", low=0, high=1e12)
    dec_cycles: float = spec(3.25e6, "W_d, decoder workload in CPU cycles", low=0, high=1e12)
    enc_coeff: float = spec(1e-26, "epsilon_e, encoder energy coefficient (J/(cycle Hz^2))", low=0, high=1e-20)
    dec_coeff: float = spec(1e-26, "epsilon_d, decoder energy coefficient (J/(cycle Hz^2))", low=0, high=1e-20)
    latent_size: int = spec(512, "K (script), size of the latent space", low=1, high=10**6)
    enc_freq_hz: float = spec(1e8, "f_e, encoder computing frequency", low=0, high=1e11)
    dec_freq_hz: float = spec(1e8, "f_d, decoder computing frequency", low=0, high=1e11)
    eta_min: float = spec(0.05, "smallest model scale the action maps to (eta in [eta_min, 1])",
                          low=1e-6, high=1)
    quality_weight: float = spec(0.5, "lambda, importance of Q against energy, eq. (11)", low=0, high=1)
    time_penalty_per_s: float = spec(1.0, "r_time per second of mission", low=0, high=1e6)
    fail_penalty: float = spec(-100.0, "r_fail when T_max is reached with data left, eq. (16)", low=-1e9, high=0)
    out_of_area_penalty: float = spec(-10.0, "r_penalty when a move would leave the area, eq. (19)", low=-1e9, high=0)
    placement_seed: int = spec(0, "seed of the fixed user placement (when user_positions_m is not given)", low=0,
                               high=2**63 - 1)
    user_positions_m: tuple[tuple[float, float], ...] | None = spec(
        None, "explicit user positions [[x, y], ...] inside the area; None draws them from placement_seed",
        low=0, high=1e5)
    randomize_users: bool = spec(False, "re-draw user positions at every reset (adds them to observations)")
    observe_user_positions: bool = spec(False, "add user positions x/L, y/L to the continuous observations")
    observe_time: bool = spec(False, "add elapsed time t/T_max to every observation")
    channel_action: str = spec("multidiscrete", "channel agent action form",
                               choices=("multidiscrete", "joint"))
    utility_reward: str = spec("per_bit", "r_u form: 'per_bit' (sums to U-hat) or 'per_slot' (literal eq. 14)",
                               choices=("per_bit", "per_slot"))
    cnr_obs_range_db: tuple[float, float] = spec((-40.0, 10.0), "CNR relative to the overhead LoS "
                                                 "CNR, in dB, that maps to observation [-1, 1] (high - low >= 1 dB)",
                                                 low=-300, high=300, length=2)

    def __post_init__(self) -> None:
        validate(self)
        L = self.area_size_m
        if not all(0 <= v <= L for v in self.uav_start_xy_m):
            raise ConfigError(f"uav_start_xy_m: {self.uav_start_xy_m} must lie in [0, {L:g}] x [0, {L:g}]")
        if self.user_positions_m is not None:
            if len(self.user_positions_m) != self.num_users:
                raise ConfigError(f"user_positions_m: expected {self.num_users} positions (num_users), "
                                  f"got {len(self.user_positions_m)}")
            for i, (x, y) in enumerate(self.user_positions_m):
                if not (0 <= x <= L and 0 <= y <= L):
                    raise ConfigError(f"user_positions_m[{i}]: ({x:g}, {y:g}) must lie in "
                                      f"[0, {L:g}] x [0, {L:g}]")
            if self.randomize_users:
                raise ConfigError("randomize_users: cannot be true when user_positions_m is given")
        if self.max_time_s < self.slot_s:
            raise ConfigError(f"max_time_s: {self.max_time_s:g} is shorter than one slot (slot_s = {self.slot_s:g}); "
                              f"an episode needs max_time_s >= slot_s")
        low_db, high_db = self.cnr_obs_range_db
        if not high_db - low_db >= CNR_OBS_SPAN_MIN_DB:
            raise ConfigError(f"cnr_obs_range_db: low {low_db:g} must be at least {CNR_OBS_SPAN_MIN_DB:g} dB "
                              f"below high {high_db:g}")
        self._check_quality_curve()
        codes = (self.num_channels + 1) ** self.num_users
        if self.channel_action == "joint" and codes > JOINT_CHANNEL_CODES_MAX:
            beyond_int64 = ", more codes than int64 can number" if codes > np.iinfo(np.int64).max else ""
            raise ConfigError(
                f"channel_action: 'joint' at num_users={self.num_users}, num_channels={self.num_channels} is "
                f"Discrete({self.num_channels + 1}^{self.num_users}) = Discrete({float(codes):.4g}){beyond_int64}; "
                f"a Categorical over more than 2^31 - 1 codes does not fit in memory (8 GiB of float32 logits "
                f"per sample). Use channel_action='multidiscrete', the factorised form "
                f"MultiDiscrete([{self.num_channels + 1}] * {self.num_users}): one channel choice per user")

    def _check_quality_curve(self) -> None:
        """Q(eta) = w1 ln(w2/eta + w3) + w4 finite and bounded on [eta_min, 1]. The log's argument is
        monotone in eta, so Q is too and both are checked at the two ends of the interval."""
        w1, w2, w3, w4 = self.quality_weights
        for eta in (self.eta_min, 1.0):
            argument = w2 / eta + w3
            if not argument >= QUALITY_LOG_ARGUMENT_MIN:
                raise ConfigError(f"quality_weights: w2/eta + w3 = {argument:g} at eta = {eta:g}; Q(eta) = "
                                  f"w1 ln(w2/eta + w3) + w4 needs w2/eta + w3 >= {QUALITY_LOG_ARGUMENT_MIN:g} "
                                  f"for every eta in [eta_min, 1] = [{self.eta_min:g}, 1]")
            quality = w1 * math.log(argument) + w4
            if not abs(quality) <= QUALITY_LIMIT:
                raise ConfigError(f"quality_weights: Q({eta:g}) = {quality:g}; Q must lie in "
                                  f"[-{QUALITY_LIMIT:g}, {QUALITY_LIMIT:g}] for every eta in [eta_min, 1]")

    # Derived constants -------------------------------------------------------------------------
    @property
    def ref_gain(self) -> float:
        """beta_0 as a linear power ratio."""
        return 10.0 ** (self.ref_gain_db / 10.0)

    @property
    def max_steps(self) -> int:
        """Number of whole slots that fit in T_max (at least 1): an episode never runs past T_max."""
        return max(1, int(math.floor(self.max_time_s / self.slot_s + 1e-9)))

    @property
    def max_move_m(self) -> float:
        """Largest displacement per axis in one slot, V_max * t_slot (eq. 18)."""
        return self.max_speed_mps * self.slot_s

    @property
    def energy_args(self) -> tuple[float, ...]:
        """The computing-energy constants of eq. (12) in the order ``physics.computation_energy_j``
        takes them after eta: (K, epsilon_e, f_e, W_e, epsilon_d, f_d, W_d)."""
        return (self.latent_size, self.enc_coeff, self.enc_freq_hz, self.enc_cycles, self.dec_coeff,
                self.dec_freq_hz, self.dec_cycles)

    @property
    def observes_positions(self) -> bool:
        return self.observe_user_positions or self.randomize_users

    def replace(self, **changes: Any) -> EnvConfig:
        """A copy with some fields changed (validated); unknown names raise ConfigError."""
        return from_mapping(EnvConfig, as_dict(self), **changes)

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides: Any) -> EnvConfig:
        """Load and validate a YAML file of EnvConfig fields; unknown keys are errors."""
        return from_mapping(cls, load_yaml(path), **overrides)


def field_docs(cls: type) -> list[tuple[str, Any, str, str]]:
    """(name, default, doc, allowed range) per field: the README's defaults table is made from this."""
    return [(f.name, f.default, f.metadata.get("doc", ""), describe_range(f.metadata))
            for f in dataclasses.fields(cls)]
