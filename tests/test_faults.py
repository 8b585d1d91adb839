"""Faults a careful user runs into (issue 13): extreme configs, damaged input files, bad calls.

docs/reliability.md lists what the package promises and which test here shows each promise.
"""

from __future__ import annotations

import dataclasses
import typing

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trainers.cli import main as cli_main
from uav_marl import CHANNEL_AGENT, ConfigError, EnvConfig, UAVSemComVector
from uav_marl.baselines import greedy, make_random


# Configs that pass validation cannot produce NaN, inf or overflow -----------------------------------
@pytest.mark.parametrize(("overrides", "field"), [
    ({"quality_weights": (1.0, -1.0, 0.0, 0.0)}, "quality_weights"),  # ln of a negative number: NaN rewards
    ({"quality_weights": (0.0, 1.0, -1.0, 0.0)}, "quality_weights"),  # ln(0) at eta = 1, times w1 = 0: NaN
    ({"quality_weights": (1e3, 1e3, 0.0, 0.0), "eta_min": 1e-6}, "quality_weights"),  # |Q| about 2e4
    ({"enc_freq_hz": 1e300}, "enc_freq_hz"), ({"enc_coeff": 1e300}, "enc_coeff"),
    ({"uav_height_m": 1e200}, "uav_height_m"),
    ({"noise_power_w": 5e-324}, "noise_power_w"), ({"data_bits": 5e-324}, "data_bits"),
    ({"area_size_m": 5e-324}, "area_size_m"),
    ({"slot_s": 1e-10, "max_time_s": 1e300}, "slot_s"),
    ({"num_users": float("nan")}, "num_users"), ({"num_users": float("inf")}, "num_users"),
    ({"latent_size": float("inf")}, "latent_size"), ({"area_size_m": 10**400}, "area_size_m"),
    ({"max_time_s": 0.5, "slot_s": 1.0}, "max_time_s"),  # no whole slot: episodes ran past T_max
    ({"cnr_obs_range_db": (0.0, 1e-300)}, "cnr_obs_range_db"),  # 2 / 1e-300 overflows the dB scale
])
def test_configs_that_overflowed_are_refused_naming_the_field(overrides, field):
    with pytest.raises(ConfigError) as err:
        EnvConfig(**overrides)
    assert str(err.value).startswith(f"{field}: "), str(err.value)


@pytest.mark.parametrize(("flag", "text", "expected"), [
    ("--set", "num_users=.nan", "num_users: expected an integer in [1, 64], got nan"),
    ("--set", "num_users=.inf", "num_users: expected an integer in [1, 64], got inf"),
    ("--set", "max_time_s=1e300", "max_time_s: 1e+300 is out of range"),
    ("--set", "num_users=[1,", "--set num_users: '[1,' is not a valid YAML value"),
    ("--set", "num_users=!!python/object/apply:os.system [true]", "could not determine a constructor"),
    ("--config", b"num_users: [1\n", "is not valid YAML: "),
    ("--config", b"num_users: !!python/object/apply:os.system [true]\n", "could not determine a constructor"),
    ("--config", b"num_users: 5 # caf\xe9\n", "is not UTF-8 text: byte 18 is 0xe9"),
    ("--config", b"1: 2\n", "unknown EnvConfig key(s): 1;"),
])
def test_parse_failures_are_one_config_error_line(flag, text, expected, tmp_path, capsys):
    if flag == "--config":
        path = tmp_path / "env.yaml"
        path.write_bytes(text)
        text = str(path)
    assert cli_main(["baseline", "hover", "--episodes", "1", flag, text]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("config error: ") and expected in err, err


def _field_values(f: dataclasses.Field, annotation: typing.Any) -> st.SearchStrategy:
    """Values from a field's declared range, its two edges drawn often (a log-uniform draw covers the
    decades of a wide positive range, which a uniform draw would spend near its top)."""
    meta = f.metadata
    if meta.get("choices") is not None:
        return st.sampled_from(meta["choices"])
    if annotation is bool:
        return st.booleans()
    low, high = meta["low"], meta["high"]
    if annotation is int:
        return st.one_of(st.sampled_from([low, high]), st.integers(low, high))
    values = st.one_of(st.sampled_from([float(low), float(high)]), st.floats(low, high))
    if low > 0:
        values = st.one_of(values, st.floats(np.log(low), np.log(high)).map(lambda v: float(np.clip(np.exp(v), low,
                                                                                                      high))))
    if typing.get_origin(annotation) is tuple:
        return st.tuples(*[values] * meta["length"])
    return values


def _drawn_configs() -> st.SearchStrategy:
    """EnvConfig keyword sets: each field its default or a value from its declared range."""
    hints = typing.get_type_hints(EnvConfig)
    drawn = {f.name: st.one_of(st.just(f.default), _field_values(f, hints[f.name]))
             for f in dataclasses.fields(EnvConfig) if f.name != "user_positions_m"}
    return st.fixed_dictionaries(drawn)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(overrides=_drawn_configs(), layout=st.sampled_from(["hybrid", "ep", "triple"]),
       engine=st.sampled_from(["kernel", "reference"]))
def test_configs_from_the_declared_ranges_are_refused_or_step_finite(overrides, layout, engine):
    try:
        config = EnvConfig(**overrides)
    except ConfigError:
        return
    with np.errstate(over="raise", divide="raise", invalid="raise"):  # an overflow is a failure, not a warning
        _step_and_check_finite(UAVSemComVector(2, layout, config, engine=engine))


def _step_and_check_finite(sim: UAVSemComVector) -> None:
    random_policy = make_random(0)
    obs, _ = sim.reset(seed=0)
    for step in range(4):
        actions = greedy(obs, sim) if step == 0 else random_policy(obs, sim)
        if step == 3:  # the corners of the continuous boxes
            actions = {agent: (np.sign(a) if agent != CHANNEL_AGENT else a) for agent, a in actions.items()}
        obs, rewards, _, _, info = sim.step(actions)
        arrays = {**obs, **{f"reward {agent}": r for agent, r in rewards.items()},
                  **{key: value for key, value in info.items() if key != "final_obs"}, "state": sim.state()}
        for name, value in arrays.items():
            value = np.asarray(value)
            assert value.dtype.kind not in "fc" or np.isfinite(value).all(), (name, sim.config)
