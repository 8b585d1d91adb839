"""Faults a careful user runs into (issue 13): extreme configs, damaged input files, bad calls.

docs/reliability.md lists what the package promises and which test here shows each promise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import os
import re
import shutil
import signal
import stat
import struct
import subprocess
import sys
import tracemalloc
import typing
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import uav_marl
from trainers.cli import main as cli_main
from trainers.experiments.store import RUN_FIELDS
from uav_marl import CHANNEL_AGENT, CONTINUOUS_AGENT, ConfigError, EnvConfig, UAVSemComVector
from uav_marl.baselines import greedy, hover, make_random
from uav_marl.config import JOINT_CHANNEL_CODES_MAX
from uav_marl.evaluation import evaluate, run_episodes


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


@pytest.mark.parametrize(("field", "value", "message"), [
    ("reward_scale", 1e300, "reward_scale: 1e+300 is out of range; allowed (0, 1000]"),  # NaN inside torch
    ("hidden_sizes", [100000000], "hidden_sizes[0]: 100000000 is out of range; allowed [1, 1024]"),  # hung
    ("hidden_sizes", [8] * 9, "hidden_sizes: 9 hidden layers; allowed 1 to 8"),
    ("adam_eps", 1e-300, "adam_eps: 1e-300 is out of range; allowed [1e-12, 1]"),  # 0 in float32: 0 / 0
    ("adam_eps", 1e300, "adam_eps: 1e+300 is out of range; allowed [1e-12, 1]"),
    ("clip_coef", 1e300, "clip_coef: 1e+300 is out of range; allowed (0, 1]"),
    ("ent_coef", 1e300, "ent_coef: 1e+300 is out of range; allowed [0, 1]"),
    ("vf_coef", 1e300, "vf_coef: 1e+300 is out of range; allowed [0, 10]"),
    ("max_grad_norm", 1e300, "max_grad_norm: 1e+300 is out of range; allowed (0, 1e+06]"),
    ("target_kl", 1e300, "target_kl: 1e+300 is out of range; allowed (0, 1]"),
    ("potential_shaping", 1e300, "potential_shaping: 1e+300 is out of range; allowed [0, 1e+06]"),
    ("checkpoint_every", 10**30, "checkpoint_every: 1000000000000000000000000000000 is out of range; "
                                 "allowed [1, 1000000]"),
    ("seed", 2**64, "seed: 18446744073709551616 is out of range; allowed [0, 9223372036854775807]"),  # a traceback
])
def test_train_config_extremes_are_refused_naming_the_field_and_range(field, value, message):
    from trainers.config import build_configs

    with pytest.raises(ConfigError) as err:
        build_configs({field: value})
    assert str(err.value) == message


def test_an_extreme_train_value_from_the_command_line_is_one_config_error_line(tmp_path, capsys):
    assert cli_main(["train", "--out", str(tmp_path / "run"), "--steps", "8", "--set",
                     "train.reward_scale=1e300"]) == 2
    assert capsys.readouterr().err == "config error: reward_scale: 1e+300 is out of range; allowed (0, 1000]\n"
    assert not (tmp_path / "run").exists()


def test_training_at_the_edges_of_the_train_ranges_stays_finite():
    """The bounded TrainConfig fields at their tops (adam_eps at its bottom; target_kl null, so that every
    epoch runs), learning_rate 1 without annealing and an entropy bonus pushing every log std up (clamped
    to log_std_init's range, or exp overflows within 10 updates), on an env whose rewards are at the top
    of theirs too (about -3e9 per slot): every weight and every loss stays finite over 12 updates."""
    import torch

    from trainers.config import TrainConfig
    from trainers.loop import train

    config = TrainConfig(num_envs=2, rollout_steps=4, steps=96, episodes=None, layout="triple",
                         hidden_sizes=(1024, 1, 1, 1, 1, 1, 1, 1), reward_scale=1e3, potential_shaping=1e6,
                         adam_eps=1e-12, clip_coef=1.0, ent_coef=1.0, vf_coef=10.0, max_grad_norm=1e6,
                         learning_rate=1.0, anneal_lr=False, clip_vloss=True)
    env = EnvConfig(slot_s=1e3, max_time_s=3e3, time_penalty_per_s=1e6, fail_penalty=-1e9,
                    out_of_area_penalty=-1e9)
    result = train(config, env)
    for agent, learner in result.learners.items():
        for name, tensor in learner.state_dict().items():
            if isinstance(tensor, torch.Tensor) and tensor.is_floating_point():
                assert torch.isfinite(tensor).all(), (agent, name)
    assert len(result.updates) == 12
    for row in result.updates:  # explained_variance is NaN by definition when the returns do not vary
        losses = {key: value for key, value in row.items()
                  if key.startswith("losses/") and not key.endswith("/explained_variance")}
        assert all(math.isfinite(value) for value in losses.values()), (row["update"], losses)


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


def _unit_fraction() -> st.SearchStrategy:
    return st.one_of(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0))


def _quality_weights() -> st.SearchStrategy:
    """Weights whose Q(eta) passes the curve check for every eta_min: w2 >= 0 and w3 >= 1e-6 keep the log's
    argument in [1e-6, 1e9], so |w1| <= 20 and |w4| <= 500 keep |Q| below 1000; and the declared edges
    w1 = +-1e3, w4 = +-1e3, where the log's argument is 1 and Q is w4."""
    def edged(low: float, high: float) -> st.SearchStrategy:
        return st.one_of(st.sampled_from([low, high]), st.floats(low, high))

    drawn = st.tuples(edged(-20.0, 20.0), edged(0.0, 1e3), edged(1e-6, 1e3), edged(-500.0, 500.0))
    edges = st.sampled_from([(1e3, 0.0, 1.0, 0.0), (-1e3, 0.0, 1.0, 0.0), (0.0, 0.0, 1.0, 1e3), (0.0, 0.0, 1.0, -1e3)])
    return st.one_of(drawn, edges)


def _joint_users_max(num_channels: int) -> int:
    """The most users whose joint channel code space, (M + 1)^N, EnvConfig accepts."""
    users = 1
    while (num_channels + 1) ** (users + 1) <= JOINT_CHANNEL_CODES_MAX:
        users += 1
    return users


@st.composite
def _drawn_configs(draw: st.DrawFn) -> dict:
    """EnvConfig keyword sets: each field its default or a value from its declared range, edges included.
    The fields that EnvConfig's cross-field conditions tie together are then drawn, group by group, to
    meet them (a start inside the area, T_max a whole number of slots, at most 1000, an ordered CNR window
    at least 1 dB wide, a bounded Q(eta)), except that each group keeps an independent draw one time in
    eight (T_max: less than one slot), so that about one config in five is refused, with a ConfigError."""
    hints = typing.get_type_hints(EnvConfig)
    values = {f.name: draw(st.one_of(st.just(f.default), _field_values(f, hints[f.name])))
              for f in dataclasses.fields(EnvConfig) if f.name != "user_positions_m"}

    def consistent() -> bool:  # sampled_from, not integers(), which favours its edges
        return draw(st.sampled_from([True] * 7 + [False]))

    if consistent():
        area = values["area_size_m"]
        values["uav_start_xy_m"] = (draw(_unit_fraction()) * area, draw(_unit_fraction()) * area)  # f * L <= L
    if not consistent():
        values["max_time_s"] = values["slot_s"] * draw(st.floats(0.0, 1.0, exclude_max=True))
    else:
        slots = draw(st.sampled_from([*range(1, 13), None]))
        if slots is None:  # both at the top of their ranges: 1000 slots of 1000 s
            values["slot_s"], values["max_time_s"] = 1e3, 1e6
        else:
            values["max_time_s"] = values["slot_s"] * slots
    if consistent():
        low_db = draw(st.one_of(st.sampled_from([-300.0, 299.0]), st.floats(-300.0, 299.0)))
        width_db = draw(st.one_of(st.sampled_from([1.0, 600.0]), st.floats(1.0, 600.0)))
        values["cnr_obs_range_db"] = (low_db, min(low_db + width_db, 300.0))
    if consistent():
        values["quality_weights"] = draw(st.one_of(st.just(EnvConfig().quality_weights), _quality_weights()))
    if values["channel_action"] == "joint":  # the largest code space that fits, not a refusal
        values["num_users"] = min(values["num_users"], _joint_users_max(values["num_channels"]))
    return values


# Sized for a 2-core machine: about 3 s (a stepped config runs until every copy has ended an episode).
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(overrides=_drawn_configs(), layout=st.sampled_from(["hybrid", "ep", "triple"]),
       engine=st.sampled_from(["kernel", "reference"]))
def test_configs_from_the_declared_ranges_are_refused_or_step_finite(overrides, layout, engine):
    try:
        config = EnvConfig(**overrides)
    except ConfigError:
        event("refused with ConfigError")
        return
    event("stepped")
    with np.errstate(over="raise", divide="raise", invalid="raise"):  # an overflow is a failure, not a warning
        _step_until_every_episode_ended(UAVSemComVector(2, layout, config, engine=engine))


def _step_until_every_episode_ended(sim: UAVSemComVector) -> None:
    """Greedy first, then random actions (every third step at the corners of the continuous boxes) until
    each copy has ended an episode, which T_max bounds by max_steps slots."""
    random_policy = make_random(0)
    obs, _ = sim.reset(seed=0)
    _check_in_spaces(sim, obs, "reset")
    ended = np.zeros(sim.num_envs, dtype=bool)
    for step in range(sim.config.max_steps):
        actions = greedy(obs, sim) if step == 0 else random_policy(obs, sim)
        if step % 3 == 2:
            actions = {agent: (np.sign(a) if agent != CHANNEL_AGENT else a) for agent, a in actions.items()}
        obs, rewards, terminated, truncated, info = sim.step(actions)
        ended |= terminated | truncated
        state = sim.state()
        arrays = {**{f"reward {agent}": r for agent, r in rewards.items()},
                  **{key: value for key, value in info.items() if key != "final_obs"}, "state": state}
        for name, value in arrays.items():
            value = np.asarray(value)
            assert value.dtype.kind not in "fc" or np.isfinite(value).all(), (name, step, sim.config)
        assert all(sim.state_space.contains(row) for row in state), (step, state, sim.config)
        _check_in_spaces(sim, obs, f"step {step}")
        if "final_obs" in info:
            _check_in_spaces(sim, info["final_obs"], f"final_obs of step {step}")
        if ended.all():
            return
    raise AssertionError(f"copies {np.flatnonzero(~ended)} still running after max_steps = {sim.config.max_steps}")


def _check_in_spaces(sim: UAVSemComVector, obs: dict[str, np.ndarray], when: str) -> None:
    """Every copy's observation of every agent finite and inside the agent's observation space."""
    for agent in sim.agents:
        space = sim.observation_space(agent)
        for copy, row in enumerate(obs[agent]):
            assert np.isfinite(row).all() and space.contains(row), (when, agent, copy, row, sim.config)


# Evaluation in bounded chunks; paths checked before it runs ----------------------------------------
def _evaluation_peak_bytes(episodes: int, chunk_episodes: int) -> int:
    config = EnvConfig(num_users=2, max_time_s=3.0)
    tracemalloc.start()
    try:
        evaluate(hover, config, "hybrid", episodes, 0, references={"greedy": greedy}, chunk_episodes=chunk_episodes)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_evaluation_memory_is_flat_in_the_number_of_episodes():
    _evaluation_peak_bytes(8, 8)  # first calls allocate caches
    base = _evaluation_peak_bytes(8, 8)
    chunked_growth = _evaluation_peak_bytes(64, 8) - base
    one_batch_growth = _evaluation_peak_bytes(64, 64) - base  # what 8x the episodes cost in one batch
    assert chunked_growth < one_batch_growth / 10, (chunked_growth, one_batch_growth)


def test_chunked_evaluation_is_the_one_batch_evaluation():
    config = EnvConfig(num_users=2, max_time_s=30.0, data_bits=30e6)  # missions of about 10 s, not all equal
    references = {"hover": hover}
    one_batch = evaluate(greedy, config, "hybrid", 39, 4, references, chunk_episodes=39)
    chunked = evaluate(greedy, config, "hybrid", 39, 4, references, chunk_episodes=8)  # 4 chunks of 8, one of 7
    assert _close(chunked, one_batch), (chunked, one_batch)
    runs = run_episodes(greedy, config, "hybrid", 39, 4)["mission_time_s"]
    assert chunked["policy"]["mission_time_s"]["median"] == np.median(runs)
    even = evaluate(greedy, config, "hybrid", 38, 4, references, chunk_episodes=8)
    assert even["policy"]["mission_time_s"]["median"] == np.median(runs[:38])


def _close(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return all(_close(x, y) for x, y in zip(a, b, strict=True))
    return a == pytest.approx(b, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize(("flags", "message"), [
    (["--output", "{tmp}"], "--output: {tmp} is a directory"),
    (["--output", "{tmp}/file.txt/evaluation.json"], "cannot be created: {tmp}/file.txt is a file, not a folder"),
    (["--render", "{tmp}/file.txt/episode.png"], "cannot be created: {tmp}/file.txt is a file, not a folder"),
    (["--render", "{tmp}/episode.xyz"], "--render: {tmp}/episode.xyz needs one of the suffixes"),
    (["--output", "{tmp}/e.png", "--render", "{tmp}/e.png"], "is also the --output JSON file"),
])
def test_evaluate_checks_its_output_paths_before_loading_or_evaluating(flags, message, tmp_path, capsys):
    (tmp_path / "file.txt").write_text("not a folder")
    flags = [flag.format(tmp=tmp_path) for flag in flags]
    # The run directory does not exist: it is never opened. The message comes alone, without the usage text.
    assert cli_main(["evaluate", str(tmp_path / "no-such-run"), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("uav-marl evaluate: ") and err.count("\n") == 1 and message.format(tmp=tmp_path) in err


# Bad calls to the env get its usual clear errors ---------------------------------------------------
def _stepped_env(**config):
    env = uav_marl.parallel_env(**config)
    env.reset(seed=0)
    return env


def _step_with(env, agent, action):
    actions = {a: env.action_space(a).sample() for a in env.agents}
    actions[agent] = action
    env.step(actions)


@pytest.mark.parametrize(("call", "error", "message"), [
    (lambda: _step_with(_stepped_env(), CHANNEL_AGENT, np.array([1e30, 0, 0, 0, 0])), ValueError,
     "channel_agent: action index 0 is 1e+30; allowed channels are 0..3"),
    (lambda: _step_with(_stepped_env(), CHANNEL_AGENT, np.array([2**64 - 1, 0, 0, 0, 0], dtype=np.uint64)),
     ValueError, "channel_agent: action index 0 is 1.84467e+19"),
    (lambda: _step_with(_stepped_env(channel_action="joint"), CHANNEL_AGENT, 1e30), ValueError,
     "channel_agent: joint channel code must lie in [0, 1023]"),
    (lambda: _step_with(_stepped_env(), CHANNEL_AGENT, [[1, 2], [3]]), ValueError,
     "channel_agent: action is a ragged sequence; expected an array of shape (5,)"),
    (lambda: _step_with(_stepped_env(), CONTINUOUS_AGENT, [0.0] * 11 + [[0.0, 1.0]]), ValueError,
     "continuous_agent: action is a ragged sequence"),
    (lambda: _step_with(_stepped_env(), CONTINUOUS_AGENT, None), ValueError, "continuous_agent: action is None"),
    (lambda: _stepped_env().step(None), ValueError, "actions: expected a mapping of agent name to action"),
    (lambda: uav_marl.parallel_env().reset(seed=1.5), ValueError, "seed: expected a non-negative integer"),
    (lambda: UAVSemComVector(2).reset(seed=[0, 1.5]), ValueError, "seed: expected a non-negative integer"),
    (lambda: UAVSemComVector(2.7), ValueError, "num_envs: expected an integer in [1, inf), got 2.7"),
    (lambda: UAVSemComVector(True), ValueError, "num_envs: expected an integer in [1, inf), got True"),
    (lambda: UAVSemComVector(config=dict), TypeError, "config: expected an EnvConfig, a mapping of its fields"),
    (lambda: UAVSemComVector(config={"num_users": 99}), ConfigError, "num_users: 99 is out of range"),
    (lambda: uav_marl.parallel_env().state(), RuntimeError, "call reset() before state()"),
    (lambda: UAVSemComVector(2).state(), RuntimeError, "call reset() before state()"),
    (lambda: uav_marl.parallel_env(render_mode="ansi").render(), RuntimeError, "call reset() before render()"),
])
def test_bad_env_calls_raise_the_envs_clear_errors(call, error, message):
    with pytest.raises(error) as err:
        call()
    assert message in str(err.value), str(err.value)


def test_a_mapping_config_and_numpy_integers_are_accepted():
    sim = UAVSemComVector(np.int64(2), config={"num_users": 3})
    sim.reset(seed=np.int64(4))
    assert sim.config == EnvConfig(num_users=3) and sim.state().shape[0] == 2


def test_steps_per_second_after_resume_counts_this_calls_steps(tmp_path, capsys):
    from trainers.config import TrainConfig
    from trainers.loop import train

    train(TrainConfig(num_envs=2, rollout_steps=4, steps=8, episodes=None, hidden_sizes=(8,)),
          EnvConfig(ref_gain_db=-30.0), out_dir=tmp_path)
    assert cli_main(["train", "--resume", "--out", str(tmp_path), "--steps", "24", "--quiet"]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    found = re.search(r", (\d+) env steps \(from step 8 to 24\) in ([\d.]+) s \((\d+) steps/s\)", line)
    assert found, line
    steps, wall, rate = int(found[1]), float(found[2]), int(found[3])
    assert steps == 16
    assert steps / (wall + 0.05) - 1 <= rate <= steps / max(wall - 0.05, 1e-9) + 1  # wall is printed to 0.1 s


# Checkpoints that are verified -------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A tiny native run directory (2 updates); tests work on copies of it."""
    from trainers.config import TrainConfig
    from trainers.loop import train

    out = tmp_path_factory.mktemp("run")
    train(TrainConfig(num_envs=2, rollout_steps=4, steps=16, episodes=None, hidden_sizes=(8,)),
          EnvConfig(ref_gain_db=-30.0, max_time_s=3.0), out_dir=out)
    return out


@pytest.fixture
def run_copy(trained_run, tmp_path):
    return Path(shutil.copytree(trained_run, tmp_path / "run"))


def _refused_in_one_line(run: Path, capsys) -> str:
    """The one stderr line of ``uav-marl evaluate`` on a damaged run (exit status 2)."""
    assert cli_main(["evaluate", str(run), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("checkpoint error: "), err
    return err


def _resaved(run: Path, change) -> None:
    """Apply ``change`` to the checkpoint's payload and save it with a fresh digest (a consistent file)."""
    import torch

    from trainers.checkpoint import save_checkpoint

    payload = torch.load(run / "checkpoint.pt", weights_only=True)
    payload.pop("sha256")
    change(payload)
    save_checkpoint(payload, run / "checkpoint.pt")


def test_a_flipped_bit_in_a_weight_is_refused(run_copy, capsys):
    path = run_copy / "checkpoint.pt"
    with zipfile.ZipFile(path) as archive:  # the largest stored tensor: a weight matrix or its Adam moment
        entry = max((i for i in archive.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    data = bytearray(path.read_bytes())
    # A stored (uncompressed) entry: 30 header bytes, the name and the extra field, then the tensor bytes.
    name_length, extra_length = struct.unpack("<HH", data[entry.header_offset + 26:entry.header_offset + 30])
    data[entry.header_offset + 30 + name_length + extra_length + entry.file_size // 2] ^= 0x10
    path.write_bytes(bytes(data))
    err = _refused_in_one_line(run_copy, capsys)
    assert f"checkpoint error: {path}: sha256 mismatch" in err


def test_nan_weights_are_refused_naming_the_tensor(run_copy, capsys):
    def poison(payload):
        agent = payload["agents"][0]
        name = next(k for k, v in payload["learners"][agent]["actor"].items() if v.is_floating_point())
        payload["learners"][agent]["actor"][name].view(-1)[0] = float("nan")
        poison.name = f"learners.{agent}.actor.{name}"

    _resaved(run_copy, poison)
    err = _refused_in_one_line(run_copy, capsys)
    assert f"{run_copy / 'checkpoint.pt'}: {poison.name} holds NaN or inf" in err


@pytest.mark.parametrize(("counters", "message"), [
    ({"update": -1}, "loop counter update = -1 is not a non-negative integer"),
    ({"global_step": 10**12}, "global_step = 1000000000000 is not update x num_envs x rollout_steps = 2 x 8"),
    ({"episodes": 17}, "episodes = 17 exceeds global_step = 16"),
    ({"wall_time_s": float("inf")}, "wall_time_s = inf is not a finite non-negative number"),
])
def test_an_out_of_range_loop_counter_is_refused(run_copy, capsys, counters, message):
    _resaved(run_copy, lambda payload: payload["loop"].update(counters))
    assert message in _refused_in_one_line(run_copy, capsys)


def test_a_refused_pickle_keeps_torchs_warning(tmp_path, capsys):
    import torch

    from trainers.checkpoint import FORMAT, VERSION

    torch.save({"format": FORMAT, "version": VERSION, "code": _RunsCode()}, tmp_path / "checkpoint.pt")
    err = _refused_in_one_line(tmp_path, capsys)
    assert "it holds Python objects (GLOBAL print), not only tensors and plain containers, and was refused" in err
    assert "`weights_only` set to `False` will likely succeed, but it can result in arbitrary code execution" in err


class _RunsCode:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_checkpoints_hold_no_history_and_resume_reads_it_from_the_csvs(run_copy):
    import torch

    from trainers.config import TrainConfig
    from trainers.loop import train

    before = (run_copy / "checkpoint.pt").stat().st_size
    payload = torch.load(run_copy / "checkpoint.pt", weights_only=True)
    assert not {"history", "updates"} & set(payload["loop"])
    config = TrainConfig(num_envs=2, rollout_steps=4, steps=64, episodes=None, hidden_sizes=(8,))
    result = train(config, EnvConfig(ref_gain_db=-30.0, max_time_s=3.0), out_dir=run_copy, resume=True)
    assert abs((run_copy / "checkpoint.pt").stat().st_size - before) < 100  # 4x the episodes, the same size
    logged = np.loadtxt(run_copy / "episodes.csv", delimiter=",", skiprows=1, usecols=2)
    assert np.array_equal(result.history["mission_time_s"], logged) and len(result.updates) == 8


@pytest.mark.parametrize(("damage", "message"), [
    (lambda text: text.replace("3.0", "abc", 1), "episodes.csv: line 2: could not convert string to float: 'abc'"),
    (lambda text: text.splitlines()[0] + "\n", "episodes.csv: 0 rows, but the checkpoint counts"),
])
def test_resume_refuses_logs_that_do_not_fit_the_checkpoint(run_copy, capsys, damage, message):
    episodes = run_copy / "episodes.csv"
    episodes.write_text(damage(episodes.read_text()))
    assert cli_main(["train", "--resume", "--out", str(run_copy), "--steps", "32", "--quiet"]) == 2
    err = capsys.readouterr().err.splitlines()[-1]  # after the "resuming ..." line
    assert err.startswith("checkpoint error: ") and message in err, err


# Run directories: one writer, no litter, no silent loss -------------------------------------------
TINY_TRAIN = ["--set", "train.num_envs=2", "--set", "train.rollout_steps=4", "--set", "train.hidden_sizes=[8]",
              "--set", "ref_gain_db=-30", "--set", "max_time_s=3", "--quiet"]
HOLDER = """
import sys
from pathlib import Path
from trainers.rundir import hold_directory
with hold_directory(sys.argv[1], sys.argv[2]):
    (Path(sys.argv[1]) / "checkpoint.pt").write_bytes(b"the first run's checkpoint")
    print("held", flush=True)
    sys.stdin.read()  # until the test closes stdin
"""


@contextlib.contextmanager
def _held_by_another_process(directory: Path, what: str = "run directory"):
    """A second Python process holding ``directory`` (and writing into it) for the block; yields its PID."""
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(directory), what], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
    try:
        assert holder.stdout.readline() == "held\n"
        yield holder.pid
    finally:
        holder.stdin.close()
        assert holder.wait(timeout=30) == 0


def _contents(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def test_a_second_process_on_a_run_directory_is_refused_and_the_first_files_intact(tmp_path, capsys):
    from trainers.config import TrainConfig
    from trainers.loop import train
    from trainers.rundir import DirectoryInUse

    run = tmp_path / "run"
    with _held_by_another_process(run) as pid:
        before = _contents(run)
        for flags in ([*TINY_TRAIN, "--steps", "8"], ["--resume", "--steps", "8"], [*TINY_TRAIN, "--force"]):
            assert cli_main(["train", "--out", str(run), *flags]) == 2
            err = capsys.readouterr().err
            assert err == (f"uav-marl train: run directory {run} is in use by another uav-marl process (PID {pid}); "
                           f"wait for it to finish or choose another directory\n"), err
        with pytest.raises(DirectoryInUse, match=f"PID {pid}"):
            train(TrainConfig(num_envs=2, rollout_steps=4, steps=8, episodes=None), out_dir=run)
        assert _contents(run) == before


def test_a_second_sweep_on_a_results_folder_is_refused(tmp_path, capsys):
    with _held_by_another_process(tmp_path / "users", "results folder") as pid:
        assert cli_main(["experiment", "users", "--out", str(tmp_path)]) == 2
        assert f"results folder {tmp_path / 'users'} is in use by another uav-marl process (PID {pid})" in \
            capsys.readouterr().err
        assert not (tmp_path / "users" / "runs.csv").exists()


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    from trainers.rundir import lock_holder

    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path), "run directory"], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1])
    assert holder.stdout.readline() == "held\n" and lock_holder(tmp_path) == holder.pid
    holder.kill()
    holder.wait(timeout=30)
    assert lock_holder(tmp_path) is None


def test_train_into_a_non_empty_directory_needs_resume_or_force(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("someone's notes")
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["train", "--out", str(tmp_path), *TINY_TRAIN, "--steps", "8"])
    assert exit_info.value.code == 2
    assert f"--out: {tmp_path} is not empty (notes.txt); choose an empty or new directory, or pass --force" in \
        capsys.readouterr().err
    assert not (tmp_path / "checkpoint.pt").exists()
    assert cli_main(["train", "--out", str(tmp_path), *TINY_TRAIN, "--steps", "8", "--force"]) == 0
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "notes.txt").read_text() == "someone's notes"


@pytest.fixture(scope="module")
def later_run(trained_run, tmp_path_factory):
    """trained_run continued to update 4 in another directory: what another process could have written."""
    from trainers.config import TrainConfig
    from trainers.loop import train

    out = Path(shutil.copytree(trained_run, tmp_path_factory.mktemp("later") / "run"))
    train(TrainConfig(num_envs=2, rollout_steps=4, steps=32, episodes=None, hidden_sizes=(8,)),
          EnvConfig(ref_gain_db=-30.0, max_time_s=3.0), out_dir=out, resume=True)
    return out


def _written_just_before_the_lock(monkeypatch, module, source: Path) -> None:
    """``module.hold_directory`` with another run writing ``source``'s files into the directory just
    before the lock is taken: after the checks and reads that happened before the lock (the race)."""
    real = module.hold_directory

    def hold(directory, *args, **kwargs):
        shutil.copytree(source, directory, dirs_exist_ok=True, ignore=shutil.ignore_patterns(".lock"))
        return real(directory, *args, **kwargs)

    monkeypatch.setattr(module, "hold_directory", hold)


def test_a_run_that_starts_in_a_directory_before_it_is_held_is_seen(trained_run, tmp_path, monkeypatch, capsys):
    import trainers.cli

    run = tmp_path / "run"
    _written_just_before_the_lock(monkeypatch, trainers.cli, trained_run)
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["train", "--out", str(run), *TINY_TRAIN, "--steps", "8"])
    assert exit_info.value.code == 2 and f"{run} already holds a run" in capsys.readouterr().err
    assert (run / "checkpoint.pt").read_bytes() == (trained_run / "checkpoint.pt").read_bytes()


@pytest.mark.parametrize("caller", ["uav-marl train --resume", "trainers.loop.train"])
def test_the_checkpoint_to_resume_is_read_with_the_directory_held(caller, run_copy, later_run, monkeypatch,
                                                                   capsys):
    import trainers.cli
    import trainers.loop
    from trainers.config import TrainConfig

    _written_just_before_the_lock(monkeypatch, trainers.cli if caller.startswith("uav-marl") else trainers.loop,
                                  later_run)  # update 4 replaces update 2 after the resume rules were checked
    if caller.startswith("uav-marl"):
        assert cli_main(["train", "--resume", "--out", str(run_copy), "--steps", "48", "--quiet"]) == 0
        assert "from update 4 " in capsys.readouterr().err
    else:
        result = trainers.loop.train(TrainConfig(num_envs=2, rollout_steps=4, steps=48, episodes=None,
                                                 hidden_sizes=(8,)),
                                     EnvConfig(ref_gain_db=-30.0, max_time_s=3.0), out_dir=run_copy, resume=True)
        assert result.start_step == 32


def test_a_refused_directory_is_left_as_it_was(tmp_path):
    (tmp_path / "notes.txt").write_text("someone's notes")
    (tmp_path / "draft.tmp").write_text("someone's draft")
    with pytest.raises(SystemExit):
        cli_main(["train", "--out", str(tmp_path), *TINY_TRAIN, "--steps", "8"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["draft.tmp", "notes.txt"]  # no lock file either


def _trained_once(out: Path) -> int:
    """A tiny run in ``out`` (one update); returns the update its checkpoint holds."""
    from trainers.checkpoint import load_checkpoint

    assert cli_main(["train", "--out", str(out), *TINY_TRAIN, "--steps", "8", "--set",
                     "train.checkpoint_every=1"]) == 0
    return load_checkpoint(out)["loop"]["update"]


def _fsync_of_checkpoint(action):
    """os.fsync that runs ``action`` when the file synced is a checkpoint being written."""
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        if "checkpoint.pt" in os.readlink(f"/proc/self/fd/{fd}"):
            action()
        real_fsync(fd)

    return fsync


def test_sigterm_during_a_checkpoint_write_removes_tmp_files_and_keeps_the_previous(tmp_path, monkeypatch):
    from trainers.checkpoint import load_checkpoint

    update = _trained_once(tmp_path)
    (tmp_path / "config.yaml.left-by-a-kill.tmp").write_text("half")
    monkeypatch.setattr(os, "fsync", _fsync_of_checkpoint(lambda: os.kill(os.getpid(), signal.SIGTERM)))
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["train", "--resume", "--out", str(tmp_path), "--steps", "32"])
    assert exit_info.value.code == 128 + signal.SIGTERM
    assert not list(tmp_path.glob("*.tmp"))
    assert load_checkpoint(tmp_path)["loop"]["update"] == update
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is the run's only


def test_sigterm_while_a_history_is_written_removes_its_tmp_file(tmp_path, monkeypatch):
    """A sweep ended by SIGTERM while a job's history is renamed into histories/: its NAME.csv.gz.tmp goes
    (as the results folder's own *.tmp files); a job run directory, with a lock of its own, is its job's."""
    from trainers.experiments.store import HISTORIES

    users = tmp_path / "users"
    job_dir = users / "runs" / "a-job"
    job_dir.mkdir(parents=True)
    (job_dir / ".lock").touch()
    (job_dir / "checkpoint.pt.x1.tmp").write_text("the job's own, for its holder to remove")
    real_replace = Path.replace

    def sigterm_before_renaming_a_history(self, target):
        if self.name.endswith(".csv.gz.tmp"):
            os.kill(os.getpid(), signal.SIGTERM)
        return real_replace(self, target)

    monkeypatch.setattr(Path, "replace", sigterm_before_renaming_a_history)
    assert cli_main(["experiment", "users", "--quick", "--out", str(tmp_path), "--no-progress"]) == 130
    assert list((users / HISTORIES).iterdir()) == [] and not list(users.glob("*.tmp"))
    assert (job_dir / "checkpoint.pt.x1.tmp").exists()


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_atomic_writes_get_the_mode_the_umask_gives(tmp_path, umask):
    """As a file opened for writing would (mkstemp alone makes 0600)."""
    from trainers.checkpoint import atomic_write_text

    previous = os.umask(umask)
    try:
        atomic_write_text(tmp_path / "config.yaml", "seed: 0\n")
        (tmp_path / "opened.txt").write_text("for comparison")
    finally:
        os.umask(previous)
    modes = {name: stat.S_IMODE((tmp_path / name).stat().st_mode) for name in ("config.yaml", "opened.txt")}
    assert modes == {"config.yaml": 0o666 & ~umask, "opened.txt": 0o666 & ~umask}, modes


def test_a_full_disk_is_one_line_naming_enospc_and_the_previous_checkpoint_stays(tmp_path, monkeypatch, capsys):
    from trainers.checkpoint import load_checkpoint

    update = _trained_once(tmp_path)
    previous = (tmp_path / "checkpoint.pt").read_bytes()

    def disk_full() -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", _fsync_of_checkpoint(disk_full))
    capsys.readouterr()
    assert cli_main(["train", "--resume", "--out", str(tmp_path), "--steps", "32"]) == 1
    err = capsys.readouterr().err.splitlines()[-1]  # after the "resuming ..." line
    assert err == (f"uav-marl train: cannot write {tmp_path / 'checkpoint.pt'}: No space left on device (ENOSPC); "
                   f"the previous checkpoint.pt is intact"), err
    assert (tmp_path / "checkpoint.pt").read_bytes() == previous and not list(tmp_path.glob("*.tmp"))
    assert load_checkpoint(tmp_path)["loop"]["update"] == update


def test_holding_a_directory_keeps_a_sigterm_handler_the_program_set(tmp_path, monkeypatch):
    from trainers.rundir import hold_directory

    def program_handler(signum, frame):
        raise KeyboardInterrupt

    monkeypatch.setattr(signal, "getsignal", lambda signum: program_handler)  # as uav-marl experiment sets it
    installed = []
    monkeypatch.setattr(signal, "signal", lambda signum, handler: installed.append(handler))
    with hold_directory(tmp_path):
        pass
    assert installed == []



def test_a_directory_is_held_once_and_a_refusing_check_leaves_it_as_it_was(tmp_path):
    """No re-entry: a second hold in the same process is refused like another process's. The check runs
    with the lock taken; when it refuses, no lock file, no new directory, the *.tmp files kept."""
    from trainers.rundir import LOCK_NAME, DirectoryInUse, hold_directory

    def refuse(directory):
        assert (directory / LOCK_NAME).exists()  # held while it checks
        raise ValueError("refused")

    run = tmp_path / "run"
    with hold_directory(run):
        with pytest.raises(DirectoryInUse, match=f"PID {os.getpid()}"), hold_directory(run):
            pass
    with pytest.raises(ValueError, match="refused"), hold_directory(tmp_path / "new", check=refuse):
        pass
    assert not (tmp_path / "new").exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "draft.tmp").write_text("someone's draft")
    with pytest.raises(ValueError, match="refused"), hold_directory(kept, check=refuse):
        pass
    assert [p.name for p in kept.iterdir()] == ["draft.tmp"]
    with hold_directory(kept, check=lambda directory: None):
        pass
    assert [p.name for p in kept.iterdir()] == []  # an accepted hold cleans up as before

# The sweep store survives damage -----------------------------------------------------------------
@pytest.fixture
def users_runs(tmp_path):
    """A results folder whose runs.csv holds a row for every job of the quick 'users' experiment."""
    from trainers.experiments import jobs, spec, store

    experiment = spec.load_experiment("users", quick=True)
    runs = tmp_path / "users" / "runs.csv"
    runs.parent.mkdir()
    for job in jobs.make_jobs(experiment):
        store.append_run(runs, _run_row(method=job.method, x=store.fmt_x(job.x), seed=job.seed,
                                        config_hash=job.config_hash, mission_time_s=30.0 + job.seed))
    return experiment, runs


def _run_row(**cells) -> dict:
    """A complete runs.csv row of the 'users' experiment, with ``cells`` changed."""
    return {"experiment": "users", "method": "hybrid", "x": "4", "seed": 0, "config_hash": "0123456789abcdef",
            "mission_time_s": 30.0, "mission_time_std": 1.0, "mission_time_ci95": 0.5, "success_rate": 1.0,
            "eta": 0.5, "quality": 0.85, "energy_j": 0.05, "train_episodes": 0, "eval_episodes": 4, "wall_s": 0.1,
            "finished_at": "2026-12-14T00:00:00+00:00", **cells}


def _damage_cell(runs: Path, line: int, column: str, text: str) -> str:
    """Set one cell of runs.csv (line numbers as an editor shows them); returns the row's job hash."""
    lines = runs.read_text().splitlines(keepends=True)
    cells = lines[line - 1].split(",")
    job = cells[RUN_FIELDS.index("config_hash")]
    cells[RUN_FIELDS.index(column)] = text
    lines[line - 1] = ",".join(cells)
    runs.write_text("".join(lines))
    return job


@pytest.mark.parametrize(("column", "text", "problem"), [
    ("mission_time_s", "abc", "mission_time_s = 'abc' is not a number"),
    ("mission_time_s", "inf", "mission_time_s = 'inf' is not finite"),
    ("eta", "nan", "eta = 'nan' is not finite"),
    ("seed", "1.5", "seed = '1.5' is not an integer"),
    ("config_hash", "", "config_hash is empty"),
])
def test_a_bad_runs_row_is_skipped_with_a_warning_naming_file_and_line(users_runs, column, text, problem, capsys):
    from trainers.experiments import jobs
    from trainers.experiments.store import RunsFileWarning, read_runs

    experiment, runs = users_runs
    job = _damage_cell(runs, 3, column, text)
    with pytest.warns(RunsFileWarning, match=re.escape(f"{runs}:3: row skipped: {problem}")):
        rows = read_runs(runs)
    assert len(rows) == len(runs.read_text().splitlines()) - 2 and job not in {r["config_hash"] for r in rows}
    with pytest.warns(RunsFileWarning):  # the sweep goes on with the other rows
        assert cli_main(["experiment", "users", "--quick", "--out", str(runs.parents[1]), "--dry-run"]) == 0
    assert f"pending {next(j.label for j in jobs.make_jobs(experiment) if j.config_hash == job)} " in \
        capsys.readouterr().out  # the damaged row's job runs again, the others are done


def test_a_damaged_runs_header_stops_the_sweep_saying_how_to_repair(users_runs, capsys):
    experiment, runs = users_runs
    runs.write_text(runs.read_text().replace("mission_time_s,", "mission_time,", 1))
    before = runs.read_text()
    assert cli_main(["experiment", "users", "--quick", "--out", str(runs.parents[1]), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and f"uav-marl experiment: {runs}: damaged header" in err
    assert "Repair it by making that the first line" in err and runs.read_text() == before  # no job ran


def test_a_duplicated_runs_row_counts_once(users_runs):
    from trainers.experiments.store import RunsFileWarning, read_runs
    from trainers.experiments.summary import summarise_experiment

    experiment, runs = users_runs
    lines = runs.read_text().splitlines(keepends=True)
    expected = summarise_experiment(experiment, runs.parent)
    runs.write_text("".join([*lines, lines[1]]))  # the first job appended a second time
    with pytest.warns(RunsFileWarning, match=f"{runs}:{len(lines) + 1}: row skipped: job .* is already on line 2"):
        assert len(read_runs(runs)) == len(lines) - 1
        assert summarise_experiment(experiment, runs.parent) == expected


@pytest.mark.parametrize(("column", "value", "problem"), [
    ("mission_time_s", float("inf"), "mission_time_s = 'inf' is not finite"),
    ("mission_time_s", np.float32("inf"), "mission_time_s = 'inf' is not finite"),  # no subclass of float
    ("energy_j", np.float64("-inf"), "energy_j = '-inf' is not finite"),
    ("eta", "nan", "eta = 'nan' is not finite"),  # a string: not the missing value a float NaN is written as
    ("quality", "inf", "quality = 'inf' is not finite"),
    ("wall_s", "abc", "wall_s = 'abc' is not a number"),
    ("train_episodes", np.inf, "train_episodes = 'inf' is not an integer"),
    ("seed", None, "seed = '' is not an integer"),
])
def test_a_non_finite_result_is_not_written(tmp_path, column, value, problem):
    """What read_runs would skip is refused at write, naming the column; nothing is written."""
    from trainers.experiments.store import append_run

    with pytest.raises(ValueError) as err:
        append_run(tmp_path / "runs.csv", _run_row(**{column: value}))
    assert str(err.value) == f"{tmp_path / 'runs.csv'}: {problem}; the row of job 0123456789abcdef is not written"
    assert not (tmp_path / "runs.csv").exists()


def test_numpy_results_are_written_as_the_numbers_they_hold(tmp_path):
    from trainers.experiments.store import append_run, read_runs

    runs = tmp_path / "runs.csv"
    append_run(runs, _run_row(mission_time_s=np.float64(31.5), eta=np.float32("nan"), seed=np.int64(3)))
    (row,) = read_runs(runs)
    assert (row["mission_time_s"], row["eta"], row["seed"]) == ("31.5", "", "3")  # NaN: a missing value


def test_the_experiment_entry_refuses_a_held_results_folder_in_one_line(tmp_path, capsys):
    """``python -m trainers.experiments.cli`` as ``uav-marl experiment``: exit status 2, one line; and
    --plot-only, which rewrites summary.csv and figure.png, takes the lock too."""
    from trainers.experiments.cli import main as experiment_main

    users = tmp_path / "users"
    with _held_by_another_process(users, "results folder") as pid:
        for flags in ([], ["--plot-only"]):
            assert experiment_main(["users", "--quick", "--out", str(tmp_path), "--no-progress", *flags]) == 2
            assert capsys.readouterr().err == (
                f"uav-marl experiment: results folder {users} is in use by another uav-marl process (PID {pid}); "
                f"wait for it to finish or choose another directory\n"), flags
        assert sorted(p.name for p in users.iterdir()) == [".lock", "checkpoint.pt"]  # the holder's only


def test_a_full_disk_while_flushing_the_csv_logs_is_one_line_naming_the_file(tmp_path):
    from trainers.checkpoint import WriteError
    from trainers.logger import RunLogger

    logger = RunLogger(tmp_path, ("channel_agent",), None, 0)
    real = logger._episodes_fh

    class FullDisk:  # the episodes.csv handle of a disk that has filled up
        name = real.name

        def flush(self):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    logger._episodes_fh = FullDisk()
    try:
        with pytest.raises(WriteError) as err:
            logger.flush()
        assert str(err.value) == f"cannot write {tmp_path / 'episodes.csv'}: No space left on device (ENOSPC)"
    finally:
        logger._episodes_fh = real
        logger.close()
