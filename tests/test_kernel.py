"""The compiled kernel (uav_marl.kernel, the default engine) against the numpy reference
(engine='reference', the functions of uav_marl.physics): the same slot from the same state gives the
same numbers within 1e-12 relative, for every layout, N in {1, 4, 8, 16, 64} and M in {1, 3, 8, 16};
and the kernels still run where no cache directory can be written."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uav_marl import EnvConfig, UAVSemComVector

ROOT = Path(__file__).resolve().parents[1]
RTOL = 1e-12
# Observations are float64 values rounded to float32: 1e-15 apart before rounding, they can land
# on neighbouring float32 values (at most one float32 step apart for values in [-1, 1]).
FLOAT32_STEP = float(np.finfo(np.float32).eps)
NUM_COPIES, NUM_SLOTS = 3, 6

# Options cycled through the cases so that each is met at several N and M.
OPTIONS = (
    {},
    {"randomize_users": True, "observe_time": True, "utility_reward": "per_slot"},
    {"observe_user_positions": True, "rician_k": 0.0, "path_loss_exponent": 3.0, "quality_weight": 0.1},
)


def scramble_state(state: dict, rng: np.random.Generator, cfg: EnvConfig) -> dict:
    """A random state: finished users, nearly finished and untouched ones, the UAV anywhere, any slot
    of the episode, and users 0 and 1 with the same CNR (a tie of received power under equal power)."""
    remaining = state["remaining_bits"]
    kind = rng.integers(0, 3, remaining.shape)
    remaining[:] = np.where(kind == 0, 0.0, np.where(kind == 1, rng.uniform(0.0, 2e6, remaining.shape), cfg.data_bits))
    state["uav_xy_m"][:] = rng.uniform(0.0, cfg.area_size_m, state["uav_xy_m"].shape)
    state["step_count"][:] = rng.integers(0, cfg.max_steps, state["step_count"].shape)
    if cfg.num_users > 1:
        state["cnr"][:, 1] = state["cnr"][:, 0]
    return state


def random_actions(sim: UAVSemComVector, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Channels 0..M and continuous values partly outside [-1, 1], half of them on -1, 0 or 1 (equal
    powers, the SIC tie-break)."""
    actions = {}
    for agent in sim.agents:
        space = sim.action_space(agent)
        if hasattr(space, "nvec"):
            actions[agent] = rng.integers(0, space.nvec, (sim.num_envs, len(space.nvec)))
        else:
            values = rng.uniform(-1.3, 1.3, (sim.num_envs, *space.shape))
            actions[agent] = np.where(rng.random(values.shape) < 0.5, np.round(values), values).astype(np.float32)
    return actions


def assert_same_slot(reference: tuple, compiled: tuple, where: str) -> None:
    ref_obs, ref_rewards, ref_terminated, ref_truncated, ref_info = reference
    obs, rewards, terminated, truncated, info = compiled
    np.testing.assert_array_equal(terminated, ref_terminated, err_msg=where)
    np.testing.assert_array_equal(truncated, ref_truncated, err_msg=where)
    for agent, value in ref_rewards.items():
        np.testing.assert_allclose(rewards[agent], value, rtol=RTOL, atol=0, err_msg=f"{where}: reward {agent}")
    assert info.keys() == ref_info.keys(), where
    observation_sets = [(obs, ref_obs, "obs")]
    if "final_obs" in ref_info:
        observation_sets.append((info["final_obs"], ref_info["final_obs"], "final_obs"))
    for got, expected, name in observation_sets:
        assert got.keys() == expected.keys()
        for agent, value in expected.items():
            assert got[agent].dtype == np.float32
            np.testing.assert_allclose(got[agent], value, rtol=0, atol=FLOAT32_STEP, err_msg=f"{where}: {name} {agent}")
    for key, value in ref_info.items():
        if key == "final_obs":
            continue
        assert info[key].dtype == value.dtype, f"{where}: {key}"
        if value.dtype.kind == "f":
            np.testing.assert_allclose(info[key], value, rtol=RTOL, atol=0, err_msg=f"{where}: {key}")
        else:
            np.testing.assert_array_equal(info[key], value, err_msg=f"{where}: {key}")


@pytest.mark.parametrize("layout", ["hybrid", "ep", "triple"])
@pytest.mark.parametrize("num_users", [1, 4, 8, 16, 64])
@pytest.mark.parametrize("num_channels", [1, 3, 8, 16])
def test_kernel_matches_reference(layout, num_users, num_channels):
    """Each slot starts both engines from the same random state (the reference's, copied into the
    kernel's simulator) and compares every output; short episodes so that autoreset, termination
    and truncation all occur."""
    options = OPTIONS[(num_users + num_channels) % len(OPTIONS)]
    cfg = EnvConfig(num_users=num_users, num_channels=num_channels, ref_gain_db=-30.0, data_bits=20e6,
                    max_time_s=5.0, **options)
    reference = UAVSemComVector(NUM_COPIES, layout, cfg, engine="reference")
    compiled = UAVSemComVector(NUM_COPIES, layout, cfg, engine="kernel")
    seed = 1000 * num_users + num_channels
    rng = np.random.default_rng(seed)
    ref_obs, _ = reference.reset(seed=seed)
    obs, _ = compiled.reset(seed=seed)
    for agent, value in ref_obs.items():
        np.testing.assert_allclose(obs[agent], value, rtol=0, atol=FLOAT32_STEP, err_msg=f"reset {agent}")
    for slot in range(NUM_SLOTS):
        reference.set_state(scramble_state(reference.get_state(), rng, cfg) if slot % 2 == 0 else reference.get_state())
        compiled.set_state(reference.get_state())
        actions = random_actions(reference, rng)
        assert_same_slot(reference.step(actions), compiled.step(actions), f"slot {slot}")
        np.testing.assert_allclose(compiled.cnr, reference.cnr, rtol=RTOL, atol=0)


@pytest.mark.parametrize("k_factor", [0.0, 10.0, 1e4])
def test_fading_blocks_are_the_references_draw(k_factor):
    """fading_draws.draw_power_gain_blocks takes from each copy's generator exactly what
    physics.rician_power_gain takes and gives the same |g|^2 bit for bit: 0.73M normals per K, so that
    the ziggurat's rare branches (the wedge and the tail, which call exp and log) are met too. Three of
    four copies are drawn; the fourth's block and generator are left as they were."""
    from uav_marl import fading_draws, physics

    los, scatter = physics.rician_amplitudes(k_factor)
    drawn_copies = np.array([2, 0, 3])
    for seed, shape in enumerate([(128, 5, 3), (16, 64, 16), (1, 1, 1), (128, 1, 16)]):
        drawn = [np.random.default_rng([seed, copy]) for copy in range(4)]
        expected = [np.random.default_rng([seed, copy]) for copy in range(4)]
        rngs = fading_draws.generator_list(drawn)
        fading, fading_db = np.full((4, *shape), -1.0), np.full((4, *shape), -1.0)
        for _ in range(6):
            fading_draws.draw_power_gain_blocks(rngs, drawn_copies, 0, 3, los, scatter, fading, fading_db, True)
            for copy in drawn_copies:
                np.testing.assert_array_equal(fading[copy], physics.rician_power_gain(expected[copy], shape, k_factor))
                if fading_draws.compiled_decibels_match_numpy():
                    np.testing.assert_array_equal(fading_db[copy], 10.0 * np.log10(fading[copy]))
        assert np.all(fading[1] == -1.0) and np.all(fading_db[1] == -1.0)
        assert [rng.bit_generator.state for rng in drawn] == [rng.bit_generator.state for rng in expected]


def test_the_draw_check_holds_here_and_can_fail(monkeypatch):
    """The compiled draws are in use on this numpy and numba (else the tests above would test the
    fallback only), and the check fails when the reference gives other numbers or takes other draws."""
    from uav_marl import fading_draws, physics

    assert fading_draws.compiled_draws_match_numpy()
    assert UAVSemComVector(2, "hybrid")._compiled_draws
    reference = physics.rician_power_gain
    monkeypatch.setattr(physics, "rician_power_gain", lambda rng, *shape_k: np.nextafter(reference(rng, *shape_k), 2))
    assert not fading_draws.draws_match_reference(fading_draws.DRAW_PROBES[:1])
    monkeypatch.setattr(physics, "rician_power_gain", lambda rng, *shape_k: reference(rng, *shape_k) + 0 * rng.random())
    assert not fading_draws.draws_match_reference(fading_draws.DRAW_PROBES[:1])
    monkeypatch.setattr(physics, "rician_power_gain", reference)
    assert fading_draws.draws_match_reference(fading_draws.DRAW_PROBES[:1])


def test_the_decibels_check_fails_where_numpys_log10_differs(monkeypatch):
    """The dB check compares the compiled log10 with np.log10 bit for bit: one last bit off in
    numpy's (as numpy's SIMD log10 gives on some processors) makes it fail."""
    from uav_marl import fading_draws

    values = np.array([0.0, 1e-300, 0.3, 1.0, 7.5, np.inf])
    assert fading_draws.decibels_match_reference(values) == fading_draws.compiled_decibels_match_numpy()
    numpy_log10 = np.log10
    monkeypatch.setattr(np, "log10", lambda x: numpy_log10(x) * (1.0 + 2.0 ** -52))
    assert not fading_draws.decibels_match_reference(values)


@pytest.mark.parametrize("duplicate", ["deepcopy", "pickle"])
def test_a_copied_simulator_draws_from_its_own_generators(duplicate):
    """The fading draws advance generators through their addresses: a deep or pickled copy takes
    those of its own generators. The original's 40 slots (blocks of 16 slots at N = 64, M = 16:
    refills) leave the copy's generators as they were, and the copy then steps as the original did."""
    import copy
    import pickle

    sim = UAVSemComVector(3, "hybrid", EnvConfig(num_users=64, num_channels=16))
    sim.reset(seed=4)
    twin = copy.deepcopy(sim) if duplicate == "deepcopy" else pickle.loads(pickle.dumps(sim))
    twin_start = [rng.bit_generator.state for rng in twin._rngs]
    rng = np.random.default_rng(1)
    slots = [random_actions(sim, rng) for _ in range(40)]
    steps = [sim.step(actions) for actions in slots]
    assert [rng.bit_generator.state for rng in twin._rngs] == twin_start
    assert [rng.bit_generator.state for rng in sim._rngs] != twin_start
    for slot, (actions, expected) in enumerate(zip(slots, steps, strict=True)):
        assert_same_slot(expected, twin.step(actions), f"slot {slot}")
    assert [rng.bit_generator.state for rng in twin._rngs] == [rng.bit_generator.state for rng in sim._rngs]


@pytest.mark.parametrize("num_users, num_channels", [(64, 16), (3, 2)])
def test_engines_draw_the_same_random_numbers(num_users, num_channels):
    """Over many slots (fading blocks refilled several times at N = 64, M = 16: 16 slots a block),
    with autoreset and random user positions drawn from the same generators, both engines hold the
    same fading blocks, user positions and generator states, bit for bit."""
    cfg = EnvConfig(num_users=num_users, num_channels=num_channels, randomize_users=True, max_time_s=3.0)
    reference = UAVSemComVector(2, "hybrid", cfg, engine="reference")
    compiled = UAVSemComVector(2, "hybrid", cfg, engine="kernel")
    reference.reset(seed=3)
    compiled.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(140):
        actions = random_actions(reference, rng)
        reference.step(actions)
        compiled.step(actions)
    ref_state, state = reference.get_state(), compiled.get_state()
    for name in ("_fading", "_fading_pos", "users_xy_m", "step_count"):
        np.testing.assert_array_equal(state[name], ref_state[name], err_msg=name)
    assert state["rng_states"] == ref_state["rng_states"]
    np.testing.assert_array_equal(compiled._fading_db, 10.0 * np.log10(ref_state["_fading"]))


def test_actions_of_any_layout_and_dtype_use_the_compiled_signature():
    """Strided, float32, int8 and read-only actions are converted before the kernel, so each kernel
    keeps the one signature it was compiled for (another would cost a compilation, ~3 s)."""
    from uav_marl import kernel

    sim = UAVSemComVector(4, "triple", EnvConfig())
    sim.reset(seed=0)
    wide = np.random.default_rng(0).uniform(-1, 1, (4, 20))
    channel = np.arange(20, dtype=np.int8).reshape(4, 5) % 4
    channel.setflags(write=False)
    sim.step({"channel_agent": channel, "continuous_agent": wide[:, ::3][:, :7].astype(np.float32),
              "power_agent": np.asfortranarray(wide[:, :5])})
    sim.step({"channel_agent": channel.astype(np.float64), "continuous_agent": wide[:, 1:8],
              "power_agent": np.broadcast_to(wide[0, :5], (4, 5))})
    for fortran_channel in (np.asfortranarray(channel, np.float32), np.asfortranarray(channel, np.int64)):
        sim.step({"channel_agent": fortran_channel, "continuous_agent": np.asfortranarray(wide[:, :7]),
                  "power_agent": wide[:, :5]})
    assert len(kernel.step_copies.signatures) == 1 and len(kernel.actions_valid.signatures) == 1


def test_a_snapshot_in_fortran_order_restores_the_same_episodes():
    """set_state copies the arrays into C order (the kernels read a copy's fading block as one run):
    a snapshot whose arrays are Fortran-ordered continues exactly as the original, past a refill."""
    cfg = EnvConfig(num_users=64, num_channels=16)  # 16 slots a fading block
    original, restored = UAVSemComVector(3, "hybrid", cfg), UAVSemComVector(3, "hybrid", cfg)
    original.reset(seed=5)
    restored.reset(seed=9)
    state = original.get_state()
    restored.set_state({key: np.asfortranarray(value) if isinstance(value, np.ndarray) else value
                        for key, value in state.items()})
    rng = np.random.default_rng(1)
    for _ in range(40):
        actions = random_actions(original, rng)
        np.testing.assert_array_equal(restored.step(actions)[4]["cnr"], original.step(actions)[4]["cnr"])


def test_engine_is_checked():
    with pytest.raises(ValueError, match="engine"):
        UAVSemComVector(1, "hybrid", engine="numba")


STEP_SCRIPT = """
import uav_marl
from uav_marl import kernel
env = uav_marl.parallel_env("hybrid")
env.reset(seed=0)
env.step({a: env.action_space(a).sample() for a in env.agents})
print(uav_marl.__file__, type(kernel.step_copies._cache).__name__, sum(kernel.step_copies.stats.cache_hits.values()))
"""


def run_step_script(site: Path, cache_home: str) -> str:
    env = {key: value for key, value in os.environ.items() if key != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(site), XDG_CACHE_HOME=cache_home)
    done = subprocess.run([sys.executable, "-c", STEP_SCRIPT], capture_output=True, text=True, timeout=300,
                          env=env, cwd=site)
    assert done.returncode == 0, done.stderr
    module_file, cache_type, hits = done.stdout.split()
    assert Path(module_file).is_relative_to(site)
    return [cache_type, hits]


def test_kernels_run_from_a_read_only_install(tmp_path):
    """No writable __pycache__ beside the sources (a read-only site-packages): the kernels are cached in
    the user cache directory and loaded from there by the next process; with no writable location at
    all they are compiled in the process and the env still steps."""
    site = tmp_path / "site"
    shutil.copytree(ROOT / "uav_marl", site / "uav_marl", ignore=shutil.ignore_patterns("__pycache__"))
    (site / "uav_marl" / "__pycache__").write_text("")  # a file: no cache directory can be made there
    assert run_step_script(site, "/proc/no-cache-here") == ["NullCache", "0"]
    cache_home = tmp_path / "cache"
    assert run_step_script(site, str(cache_home))[0] == "FunctionCache"
    assert any((cache_home / "numba").rglob("*.nbi"))
    cache_type, hits = run_step_script(site, str(cache_home))
    assert cache_type == "FunctionCache" and int(hits) > 0


def parallel_env_run(cfg: EnvConfig, steps: int) -> list:
    """Observations and rewards of ``steps`` steps of a seeded 'triple' ParallelEnv (reset at episode ends)."""
    import uav_marl

    env = uav_marl.parallel_env("triple", config=cfg)
    env.reset(seed=4)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(i)
    run = []
    for _ in range(steps):
        observations, rewards, *_ = env.step({agent: env.action_space(agent).sample() for agent in env.agents})
        run.append((observations, rewards))
        if not env.agents:
            env.reset()
    return run


@pytest.mark.parametrize("check", ["compiled_draws_match_numpy", "compiled_decibels_match_numpy"])
def test_where_numbas_normals_differ_the_simulator_draws_with_numpy(monkeypatch, check):
    """With the draw check failing (fading_draws.compiled_draws_match_numpy False), the kernel engine draws
    the fading with numpy in Python; with the dB check failing, it takes the dB with np.log10. Either
    way: the same observations, rewards, infos, fading blocks and generator states as the compiled
    draws, over refills (16 slots a block) and autoresets, for the batched simulator and the ParallelEnv."""
    from uav_marl import fading_draws

    cfg = EnvConfig(num_users=64, num_channels=16, max_time_s=3.0)
    compiled = UAVSemComVector(3, "hybrid", cfg)
    rng = np.random.default_rng(2)
    slots = [random_actions(compiled, rng) for _ in range(40)]
    expected_reset, expected = compiled.reset(seed=9), [compiled.step(actions) for actions in slots]
    expected_single = parallel_env_run(cfg, 40)
    monkeypatch.setattr(fading_draws, check, lambda: False)
    in_python = UAVSemComVector(3, "hybrid", cfg)
    assert not in_python._compiled_decibels
    assert in_python._compiled_draws == (check == "compiled_decibels_match_numpy")
    reset = in_python.reset(seed=9)
    for agent, value in expected_reset[0].items():
        np.testing.assert_array_equal(reset[0][agent], value)
    for slot, (actions, want) in enumerate(zip(slots, expected, strict=True)):
        have = in_python.step(actions)
        assert_same_slot(want, have, f"slot {slot}")
        for agent, value in want[0].items():
            np.testing.assert_array_equal(have[0][agent], value, err_msg=f"slot {slot} {agent}")
    state, expected_state = in_python.get_state(), compiled.get_state()
    np.testing.assert_array_equal(state["_fading"], expected_state["_fading"])
    assert state["rng_states"] == expected_state["rng_states"]
    np.testing.assert_array_equal(in_python._fading_db, compiled._fading_db)
    for (observations, rewards), (want_observations, want_rewards) in zip(parallel_env_run(cfg, 40), expected_single,
                                                                          strict=True):
        assert rewards == want_rewards
        for agent, value in want_observations.items():
            np.testing.assert_array_equal(observations[agent], value)


def test_uav_marl_train_gives_the_same_run_with_the_draws_in_python(tmp_path, monkeypatch):
    """`uav-marl train` with the draw check failing: the same metrics and episodes as with the compiled draws."""
    from trainers.cli import main as cli_main
    from uav_marl import fading_draws

    tiny = ["--steps", "48", "--set", "train.num_envs=3", "--set", "train.rollout_steps=16", "--set",
            "train.hidden_sizes=[8]", "--set", "max_time_s=2", "--quiet"]
    assert cli_main(["train", "--out", str(tmp_path / "compiled"), *tiny]) == 0
    monkeypatch.setattr(fading_draws, "compiled_draws_match_numpy", lambda: False)
    assert cli_main(["train", "--out", str(tmp_path / "numpy"), *tiny]) == 0
    for name in ("episodes.csv", "metrics.csv"):
        header, *rows = (tmp_path / "compiled" / name).read_text().splitlines()
        got_header, *got_rows = (tmp_path / "numpy" / name).read_text().splitlines()
        assert got_header == header and len(rows) > 0
        keep = [i for i, column in enumerate(header.split(",")) if column not in ("wall_time_s", "steps_per_s")]
        assert [[row.split(",")[i] for i in keep] for row in got_rows] == [[row.split(",")[i] for i in keep]
                                                                          for row in rows], name
