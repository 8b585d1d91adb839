"""Batched simulator: B copies of the system stepped in one call, with per-copy autoreset.

This class holds the state of every copy (arrays with a leading batch axis), its spaces and its
randomness; the dynamics are written twice, by design: readably in numpy with the functions of
:mod:`uav_marl.physics` (:mod:`uav_marl.reference_engine`) and compiled in :mod:`uav_marl.kernel`,
the default, which tests/test_kernel.py checks against the first. The PettingZoo ``ParallelEnv``
(:mod:`uav_marl.env`) is the B = 1 view of this class, so the two can never drift apart. Trainers
use this class directly: each agent's observations, rewards and actions are arrays of shape
``(B, ...)``.

Randomness: copy ``i`` owns its own ``numpy.random.Generator``; ``reset(seed=s)`` seeds copy ``i``
with ``s + i`` (the Gymnasium vector-env convention), so copy ``i`` of a batch follows exactly the
same episodes as a single env reset with seed ``s + i`` and given the same actions. Fading is drawn
in blocks of :func:`fading_block_slots` slots per copy to amortise generator calls; the draws a copy
sees depend only on its own history.

Engines: ``engine="kernel"`` (the default) steps with the compiled kernels of :mod:`uav_marl.kernel`;
``engine="reference"`` with the numpy functions of :mod:`uav_marl.physics`. Both draw the same random
numbers, so they follow the same episodes (to rounding: within 1e-12 relative, see tests/test_kernel.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from uav_marl import fading_draws, kernel, physics
from uav_marl.action_decoding import ActionDecoding
from uav_marl.actions import CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT
from uav_marl.config import EnvConfig, from_mapping
from uav_marl.curriculum import check_data_fraction
from uav_marl.jit import MAX_THREADS
from uav_marl.layout import LAYOUTS_BY_NAME, layout_named
from uav_marl.reference_engine import ReferenceEngine
from uav_marl.spaces import build_spaces, fixed_user_positions, observation_sizes

# Each layout's agents, by layout name (what the command lines and trainers choose from).
LAYOUTS: dict[str, tuple[str, ...]] = {name: layout.agents for name, layout in LAYOUTS_BY_NAME.items()}

ENGINES = ("kernel", "reference")

# Fading values drawn ahead per copy: 128 slots up to N x M = 128, fewer slots beyond, so that the
# block of a copy stays at 128 KiB whatever N and M.
FADING_BLOCK_VALUES = 128 * 128


def fading_block_slots(num_users: int, num_channels: int) -> int:
    """Slots of fading drawn at once per copy (at least 1)."""
    return max(1, min(128, FADING_BLOCK_VALUES // (num_users * num_channels)))


def _is_integer(value: Any) -> bool:
    """A Python or numpy integer (not a bool, not a float with an integral value)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _checked_arguments(num_envs: Any, config: EnvConfig | Mapping | None, engine: str, num_threads: Any) -> EnvConfig:
    """The simulator's EnvConfig, after checking every argument (ValueError or TypeError naming it)."""
    if not _is_integer(num_envs) or num_envs < 1:
        raise ValueError(f"num_envs: expected an integer in [1, inf), got {num_envs!r}")
    if engine not in ENGINES:
        raise ValueError(f"engine: {engine!r} is not allowed; expected one of {', '.join(ENGINES)}")
    if not _is_integer(num_threads) or not 1 <= num_threads <= MAX_THREADS:
        raise ValueError(f"num_threads: expected an integer in [1, {MAX_THREADS}] (numba's "
                         f"NUMBA_NUM_THREADS), got {num_threads!r}")
    if num_threads > 1 and engine != "kernel":
        raise ValueError(f"num_threads: the {engine!r} engine runs on 1 thread, got {num_threads}; threads "
                         f"need engine='kernel'")
    if isinstance(config, Mapping):  # as the ParallelEnv takes it: EnvConfig fields, validated
        return from_mapping(EnvConfig, config)
    if config is not None and not isinstance(config, EnvConfig):
        raise TypeError(f"config: expected an EnvConfig, a mapping of its fields or None, got "
                        f"{type(config).__name__}")
    return config if config is not None else EnvConfig()


class UAVSemComVector(ActionDecoding, ReferenceEngine):
    """B copies of the UAV semantic-communication system (see :class:`uav_marl.env.UAVSemComEnv`
    for the full spec of agents, actions, observations and rewards).

    Args:
        num_envs: B, number of copies.
        layout: 'hybrid', 'ep' or 'triple' (``layout``; ``layout_spec`` is its
            :class:`~uav_marl.layout.Layout`).
        config: an :class:`EnvConfig` (defaults if None).
        autoreset: reset finished copies inside ``step`` (their last observation is returned in
            ``infos['final_obs']``). With ``autoreset=False`` (the ParallelEnv's B = 1 view, and
            paired evaluation) a finished copy keeps stepping until ``reset`` (it has no data left
            and pays the time penalty); callers mask finished copies out.
        engine: 'kernel' (compiled, the default) or 'reference' (numpy, uav_marl.physics).
        num_threads: threads of the kernel engine's step and fading draws, in [1, numba's
            ``NUMBA_NUM_THREADS``, by default the number of cores]. With more than 1 the copies are
            split into that many ranges stepped side by side on numba's threading layer; each copy is
            still computed alone from its own generator, so every number is the same as with 1. It
            pays from some tens of copies on and costs at B = 1 (docs/performance.md). numba's
            threading layer sets the limits: with its ``omp`` layer (GNU OpenMP, what a pip install
            on Linux uses without TBB) a process forked after a threaded step is terminated by numba
            if it steps threaded (use the spawn start method there, or ``NUMBA_THREADING_LAYER=tbb``;
            ``workqueue`` forks safely, but see docs/performance.md for what it gains).
    """

    def __init__(self, num_envs: int = 1, layout: str = "hybrid", config: EnvConfig | Mapping | None = None,
                 autoreset: bool = True, engine: str = "kernel", num_threads: int = 1) -> None:
        self.config = _checked_arguments(num_envs, config, engine, num_threads)
        self.engine = engine
        self.num_threads = int(num_threads)
        self.full_data_bits = self.config.data_bits  # what data_fraction 1 means (set_data_bits changes config)
        self.layout_spec = layout_named(layout)
        self.layout = layout
        self.num_envs = int(num_envs)
        self.autoreset = autoreset
        self.agents: tuple[str, ...] = self.layout_spec.agents
        self._obs_spaces, self._act_spaces, self.state_space = build_spaces(self.config, self.layout_spec)
        cfg = self.config
        self._n, self._m = cfg.num_users, cfg.num_channels
        self._weights = cfg.quality_weights
        overhead_cnr = cfg.ref_gain * cfg.uav_height_m ** (-cfg.path_loss_exponent) / cfg.noise_power_w
        low_db, high_db = cfg.cnr_obs_range_db
        # obs = a * 10 log10(Gamma) + b maps [low_db, high_db] relative to the overhead LoS CNR to [-1, 1].
        self._cnr_scale = 2.0 / (high_db - low_db)
        self._cnr_offset = -1.0 - self._cnr_scale * (low_db + 10.0 * np.log10(overhead_cnr))
        self._max_steps = cfg.max_steps
        self._kernel_params = kernel.kernel_params(cfg, self.layout_spec.power_source, self._cnr_scale,
                                                  self._cnr_offset)
        sizes = observation_sizes(cfg)
        self._obs_channel_size, self._obs_continuous_size = sizes[CHANNEL_AGENT], sizes[CONTINUOUS_AGENT]
        self._agent_names = frozenset(self.agents)
        self._joint_channel = isinstance(self._act_spaces[CHANNEL_AGENT], spaces.Discrete)
        self._fixed_positions = fixed_user_positions(cfg)
        b, n = self.num_envs, self._n
        self.users_xy_m = np.broadcast_to(self._fixed_positions, (b, n, 2)).copy()
        self.uav_xy_m = np.zeros((b, 2))
        self.remaining_bits = np.zeros((b, n))
        self.step_count = np.zeros(b, dtype=np.int64)
        self.cnr = np.zeros((b, n, self._m))
        self._rngs: list[np.random.Generator] = []
        self._generator_list: Any = None  # fading_draws.generator_list(self._rngs), built by a batched draw
        # The kernel engine draws the fading in numba where numba's normals are numpy's (else with numpy).
        self._compiled_draws = engine == "kernel" and fading_draws.compiled_draws_match_numpy()
        # ... and takes the dB of the blocks there too where numba's log10 is numpy's (else np.log10).
        self._compiled_decibels = self._compiled_draws and fading_draws.compiled_decibels_match_numpy()
        self._fading_slots = fading_block_slots(n, self._m)
        self._fading = np.zeros((b, self._fading_slots, n, self._m))
        self._fading_db = np.zeros_like(self._fading)  # 10 log10 of _fading, for the kernel's observations
        self._fading_pos = np.full(b, self._fading_slots, dtype=np.int64)
        self._los_amplitude, self._scatter_scale = physics.rician_amplitudes(cfg.rician_k)
        self._all = np.arange(b)
        self._no_power_action = np.zeros((b, 0))
        self._needs_reset = True
        self.last_info: dict[str, np.ndarray] = {}

    # Spaces ------------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Space:
        """One copy's observation space of ``agent`` (the same object every call)."""
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """One copy's action space of ``agent`` (the same object every call)."""
        return self._act_spaces[agent]

    def set_data_bits(self, data_bits: float) -> None:
        """Change U, the data each user must upload, for the episodes from now on (a data-size
        curriculum, trainers' ``curriculum_data_fraction``). Running episodes keep their remaining
        bits, capped at the new U, so U_res / U stays in [0, 1]; their observations and utility
        weights use the new U from the next step. ConfigError (naming ``data_bits``) outside its range."""
        self.config = self.config.replace(data_bits=float(data_bits))
        self._kernel_params = kernel.kernel_params(self.config, self.layout_spec.power_source, self._cnr_scale,
                                                   self._cnr_offset)
        self.remaining_bits = np.minimum(self.remaining_bits, self.config.data_bits)

    @property
    def data_fraction(self) -> float:
        """U of the episodes now, as a fraction of the constructor's ``config.data_bits`` (1 = the paper's U)."""
        return self.config.data_bits / self.full_data_bits

    def set_data_fraction(self, fraction: float) -> None:
        """:meth:`set_data_bits` at ``fraction`` (0, 1] of the constructor's U (uav_marl.curriculum)."""
        self.set_data_bits(self.full_data_bits * check_data_fraction(fraction))

    # Episode control ---------------------------------------------------------------------------
    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset every copy. ``seed`` int s seeds copy i with s + i; a sequence gives one seed per copy."""
        if seed is not None or not self._rngs:
            self._seed(seed)
        self._needs_reset = False
        return self._start_copies(self._all), {}

    def reset_copies(self, indices: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """Start new episodes in the copies ``indices`` only, each from its own generator as a single
        env's ``reset()`` without a seed would; the other copies are untouched. For adapters that
        reset finished copies themselves (``autoreset=False``). Returns each agent's (len(indices), obs)
        observations of those copies."""
        self.require_started("reset_copies")
        idx = np.unique(np.asarray(indices, dtype=np.int64).reshape(-1))
        if idx.size and (idx[0] < 0 or idx[-1] >= self.num_envs):
            raise ValueError(f"indices: expected copies in [0, {self.num_envs - 1}], got {np.asarray(indices)!r}")
        self._needs_reset = False
        observations = self._start_copies(idx) if idx.size else self._observations()
        return {agent: obs[idx] for agent, obs in observations.items()}

    def require_started(self, call: str) -> None:
        """RuntimeError unless an episode was started (reset or set_state): before, the state is zeros."""
        if not self._rngs:
            raise RuntimeError(f"call reset() before {call}()")

    def _seed(self, seed: int | Sequence[int] | None) -> None:
        if seed is None:
            root = np.random.SeedSequence()
            self._set_rngs([np.random.default_rng(s) for s in root.spawn(self.num_envs)])
        else:
            given = [seed] if np.isscalar(seed) else list(seed)
            if not all(_is_integer(s) and s >= 0 for s in given):
                raise ValueError(f"seed: expected a non-negative integer (or a sequence of {self.num_envs}, one per "
                                 f"copy), got {seed!r}")
            seeds = [seed + i for i in range(self.num_envs)] if np.isscalar(seed) else given
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: expected {self.num_envs} seeds (num_envs), got {len(seeds)}")
            self._set_rngs([np.random.default_rng(s) for s in seeds])
        self._fading_pos[:] = self._fading_slots

    def _set_rngs(self, rngs: list[np.random.Generator]) -> None:
        self._rngs = rngs
        self._generator_list = None

    def __getstate__(self) -> dict[str, Any]:
        """Pickle and deepcopy without the numba list of the generators (it cannot be pickled; the
        copy builds one of its own generators when it draws)."""
        return {**self.__dict__, "_generator_list": None}

    def _reset_copies(self, idx: np.ndarray) -> None:
        cfg = self.config
        # Replace rather than write in place: the last step's infos hold the previous arrays.
        self.uav_xy_m = self.uav_xy_m.copy()
        self.remaining_bits = self.remaining_bits.copy()
        self.uav_xy_m[idx] = cfg.uav_start_xy_m
        self.remaining_bits[idx] = cfg.data_bits
        self.step_count[idx] = 0
        if cfg.randomize_users:
            for i in idx:
                self.users_xy_m[i] = self._rngs[i].uniform(0.0, cfg.area_size_m, size=(self._n, 2))

    def _start_copies(self, idx: np.ndarray, observations: dict[str, np.ndarray] | None = None
                      ) -> dict[str, np.ndarray]:
        """New episodes for copies ``idx``: their start state and first CNR. Returns the observations:
        new arrays, ``observations``' rows for the other copies (all rows when it is None)."""
        self._reset_copies(idx)
        self._refill_fading(idx)
        if self.engine == "reference":
            self._draw_cnr(idx)
            return self._observations()
        if observations is None:
            b = self.num_envs
            obs_channel = np.empty((b, self._obs_channel_size), np.float32)
            obs_continuous = np.empty((b, self._obs_continuous_size), np.float32)
        else:
            obs_channel, obs_continuous = observations[CHANNEL_AGENT].copy(), observations[CONTINUOUS_AGENT].copy()
        self.cnr = self.cnr.copy()  # the last step's infos hold the previous array
        kernel.observe_copies(idx, self._fading, self._fading_db, self._fading_pos, self.uav_xy_m, self.users_xy_m,
                              self.remaining_bits, self.step_count, self._kernel_params, self.cnr, obs_channel,
                              obs_continuous)
        return self._observation_dict(obs_channel, obs_continuous)

    def _refill_fading(self, idx: np.ndarray) -> None:
        """Draw a new fading block, and its dB, for the copies of ``idx`` that have used up theirs."""
        slots = self._fading_slots
        positions = self._fading_pos if idx is self._all else self._fading_pos[idx]
        if positions.max() >= slots:
            spent = idx[positions >= slots]
            self._draw_fading_blocks(spent)
            self._fading_pos[spent] = 0
            if not self._compiled_decibels:
                self._update_fading_db(spent)

    def _draw_fading_blocks(self, spent: np.ndarray) -> None:
        """New fading blocks for copies ``spent``, each from its own generator: the numbers of
        physics.rician_power_gain, drawn by it or by the compiled draws of uav_marl.fading_draws
        (which write the blocks' dB as well where ``_compiled_decibels``)."""
        amplitudes = self._los_amplitude, self._scatter_scale
        if not self._compiled_draws:
            for i in spent:
                self._fading[i] = physics.rician_power_gain(self._rngs[i], self._fading[i].shape, self.config.rician_k)
        elif len(spent) == 1:  # the ParallelEnv's refill: no numba list needed
            copy = spent[0]
            fading_draws.draw_power_gain_block(self._rngs[copy], *amplitudes, self._fading[copy], self._fading_db[copy],
                                               self._compiled_decibels)
        else:
            if self._generator_list is None:
                self._generator_list = fading_draws.generator_list(self._rngs)
            blocks = self._fading, self._fading_db, self._compiled_decibels
            if self.num_threads > 1:
                fading_draws.draw_power_gain_blocks_threaded(self.num_threads, self._generator_list, spent,
                                                             *amplitudes, *blocks)
            else:
                fading_draws.draw_power_gain_blocks(self._generator_list, spent, 0, len(spent), *amplitudes, *blocks)

    def _update_fading_db(self, idx: np.ndarray) -> None:
        """10 log10 of the fading blocks of copies ``idx``, for the kernel's observations, with numpy's
        log10, whose numbers the reference's observations use (where numba's log10 gives others, and
        after set_state). Block by block, in place: gathering all the blocks at once (15 MiB at
        B = 1024) spills the caches."""
        with np.errstate(divide="ignore"):  # |g|^2 = 0 gives -inf dB, clipped to -1 in the observation
            for i in idx:
                block_db = self._fading_db[i]
                np.log10(self._fading[i], out=block_db)
                np.multiply(block_db, 10.0, out=block_db)

    # Dynamics ----------------------------------------------------------------------------------
    def step(self, actions: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray],
                                                       np.ndarray, np.ndarray, dict[str, Any]]:
        """Advance every copy by one slot.

        Returns (observations, rewards, terminated, truncated, infos): per-agent (B, obs) float32
        and (B,) float64 arrays, (B,) bools shared by all agents, and an info dict of (B, ...) arrays
        (see the env spec). With autoreset, finished copies start a new episode and
        ``infos['final_obs']`` holds their last observation per agent.
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions: expected a mapping of agent name to action, got {type(actions).__name__}")
        slot_cnr = self.cnr
        advance = self._advance_compiled if self.engine == "kernel" else self._advance_reference
        out = advance(actions)
        observations = self._observation_dict(out.obs_channel, out.obs_continuous)
        rewards = {CHANNEL_AGENT: out.channel_reward, CONTINUOUS_AGENT: out.continuous_reward}
        if self.layout_spec.has_power_agent:
            rewards[POWER_AGENT] = out.channel_reward
        terminated, truncated, done = out.terminated, out.truncated, out.done
        info: dict[str, Any] = {
            "rate_bps": out.rate_bps, "delivered_bits": out.delivered_bits, "remaining_bits": out.remaining_bits,
            "cnr": slot_cnr, "channel": out.channel, "power_w": out.power_w, "eta": out.eta,
            "uav_xy_m": out.uav_xy_m, "quality": out.quality, "energy_j": out.energy_j,
            "user_utility": out.user_utility, "utility_weight": out.utility_weight, "out_of_area": out.out_of_area,
            "mission_time_s": self.step_count * self.config.slot_s,
            "success": terminated, "done": done,
        }
        if self.autoreset and out.num_done:
            info["final_obs"] = observations
            observations = self._start_copies(np.flatnonzero(done), observations)
        elif out.num_done == self.num_envs:
            self._needs_reset = True
        self.last_info = info
        return observations, rewards, terminated, truncated, info

    def _advance_compiled(self, actions: Mapping[str, Any]) -> kernel.StepOutputs:
        """One slot with kernel.step_copies: updates the state and returns the slot's outputs."""
        if actions.keys() != self._agent_names:
            self._raise_action_error(actions)
        channel = self._batched(CHANNEL_AGENT, actions[CHANNEL_AGENT], self._act_spaces[CHANNEL_AGENT].shape)
        if self._joint_channel or channel.dtype.kind == "f":
            channel = self._decode_channel(channel)
        # Integer channels are range-checked by kernel.actions_valid; decoded ones keep the input's
        # memory order, which the kernels' single signature does not take.
        channel = self._kernel_input(channel, np.int64)
        continuous = self._kernel_input(self._batched(CONTINUOUS_AGENT, actions[CONTINUOUS_AGENT],
                                                      self._act_spaces[CONTINUOUS_AGENT].shape), np.float64)
        if self.layout_spec.has_power_agent:
            power = self._kernel_input(self._batched(POWER_AGENT, actions[POWER_AGENT],
                                                     self._act_spaces[POWER_AGENT].shape), np.float64)
        else:
            power = self._no_power_action
        if not kernel.actions_valid(channel, continuous, power, self._m):
            self._raise_action_error(actions)
        self._refill_fading(self._all)
        state = (channel, continuous, power, self.cnr, self.uav_xy_m, self.users_xy_m, self.remaining_bits,
                 self.step_count, self._fading, self._fading_db, self._fading_pos, self._kernel_params,
                 self._obs_channel_size, self._obs_continuous_size)
        if self.num_threads > 1:
            out = kernel.step_outputs(*kernel.step_copies_threaded(self.num_threads, *state))
        else:
            out = kernel.step_outputs(*kernel.step_copies(*state))
        self.remaining_bits, self.uav_xy_m, self.cnr = out.remaining_bits, out.uav_xy_m, out.cnr
        return out

    @staticmethod
    def _kernel_input(arr: np.ndarray, dtype: type) -> np.ndarray:
        """``arr`` as a writable C-contiguous array of ``dtype``: numba compiles a kernel anew for every
        other layout, dtype or read-only flag, so every input is brought to the one it was compiled for."""
        out = np.ascontiguousarray(arr, dtype=dtype)
        return out if out.flags.writeable else out.copy()

    def _raise_action_error(self, actions: Mapping[str, Any]) -> None:
        """Raise decode_actions' ValueError (naming the agent and index) for actions the fast path refused."""
        self.decode_actions(actions)
        raise AssertionError("the compiled step refused actions that decode_actions accepts")

    def _observations(self) -> dict[str, np.ndarray]:
        return self._observation_dict(*self._observation_arrays())

    def _observation_dict(self, channel: np.ndarray, continuous: np.ndarray) -> dict[str, np.ndarray]:
        obs = {CHANNEL_AGENT: channel, CONTINUOUS_AGENT: continuous}
        if self.layout_spec.has_power_agent:
            obs[POWER_AGENT] = continuous.copy()
        return obs

    def state(self) -> np.ndarray:
        """(B, state_dim) global state: remaining data, CNR, UAV and user positions, elapsed time."""
        self.require_started("state")
        residual, cnr_obs, uav, users, time = self._features()
        return np.concatenate([residual, cnr_obs, uav, users, time], axis=-1).astype(np.float32)

    # Snapshot (checkpoint / resume) -------------------------------------------------------------
    # Kept as one separate pair so that trainers never read private attributes: a checkpoint taken
    # with get_state() and restored with set_state() continues with exactly the same episodes.
    _STATE_ARRAYS = ("users_xy_m", "uav_xy_m", "remaining_bits", "step_count", "cnr", "_fading", "_fading_pos")

    def get_state(self) -> dict[str, Any]:
        """Everything that determines future steps given future actions: per-copy generator states,
        the fading blocks drawn ahead, and the state arrays. Plain dicts, lists, ints and arrays."""
        state: dict[str, Any] = {name: np.array(getattr(self, name), copy=True) for name in self._STATE_ARRAYS}
        state["rng_states"] = [rng.bit_generator.state for rng in self._rngs]
        state["needs_reset"] = bool(self._needs_reset)
        state["num_envs"] = self.num_envs
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` snapshot taken from a simulator with the same config, layout
        and number of copies; ValueError if it does not fit."""
        if int(state.get("num_envs", -1)) != self.num_envs:
            raise ValueError(f"set_state: snapshot has {state.get('num_envs')} copies; this simulator has "
                             f"{self.num_envs}")
        for name in self._STATE_ARRAYS:
            current = getattr(self, name)
            value = np.asarray(state[name])
            if value.shape != current.shape:
                raise ValueError(f"set_state: {name} has shape {value.shape}; expected {current.shape}")
            # C order: the kernels read each copy's fading block as one contiguous run.
            setattr(self, name, np.array(value, dtype=current.dtype, order="C", copy=True))
        rngs = []
        for rng_state in state["rng_states"]:
            rng = np.random.default_rng()
            rng.bit_generator.state = rng_state
            rngs.append(rng)
        if len(rngs) != self.num_envs:
            raise ValueError(f"set_state: {len(rngs)} generator states for {self.num_envs} copies")
        self._set_rngs(rngs)
        self._needs_reset = bool(state["needs_reset"])
        self._update_fading_db(self._all)
