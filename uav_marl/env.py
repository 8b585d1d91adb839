"""PettingZoo ``ParallelEnv`` of the paper's system: the B = 1 view of :mod:`uav_marl.vector`."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils import parallel_to_aec

from uav_marl import render as rendering
from uav_marl.config import EnvConfig, from_mapping
from uav_marl.layout import layout_named
from uav_marl.vector import UAVSemComVector

ENV_NAME = "uav_semcom_v0"
# Info arrays of every step (out_of_area is added as a bool; mission_time_s and success at the last step).
STEP_INFO_ARRAYS = ("rate_bps", "delivered_bits", "remaining_bits", "cnr", "channel", "power_w", "eta", "uav_xy_m",
                    "quality", "energy_j", "user_utility", "utility_weight")


def make_config(config: EnvConfig | dict | None = None, max_cycles: int | None = None, **overrides: Any) -> EnvConfig:
    """The EnvConfig of ``config`` (an EnvConfig, a mapping of its fields or None) with keyword
    ``overrides`` of its fields; ``max_cycles`` sets T_max = max_cycles * t_slot."""
    base = config if isinstance(config, EnvConfig) else from_mapping(EnvConfig, config)
    if max_cycles is not None:
        overrides["max_time_s"] = int(max_cycles) * base.slot_s
    return base.replace(**overrides) if overrides else base


class UAVSemComEnv(ParallelEnv):
    """UAV-assisted semantic data collection with hybrid actions (Si et al., GLOBECOM 2023).

    N ground users each upload U bits to a UAV flying at height H over an L x L area, through M
    orthogonal channels shared by uplink NOMA with SIC, under path loss and Rician fading. Each user
    also chooses a semantic model scale eta, trading reconstruction quality Q(eta) against computing
    energy E(eta). The mission ends when every user has uploaded its data (or at T_max).

    ## Agents

    | layout   | agents                                               | paper                  |
    |----------|------------------------------------------------------|------------------------|
    | `hybrid` | `channel_agent`, `continuous_agent`                  | Hybrid Action (Sec. IV)|
    | `ep`     | `channel_agent`, `continuous_agent` (no power part)  | Equal Power benchmark  |
    | `triple` | `channel_agent`, `continuous_agent`, `power_agent`   | Triple PPO benchmark   |

    ## Action spaces (normalised; the env maps them to physical values)

    `channel_agent`: `MultiDiscrete([M+1] * N)`; entry n is user n's channel I_n in 0..M, 0 = not
    scheduled. With `channel_action="joint"`: `Discrete((M+1)^N)`, code = sum_n I_n (M+1)^(n-1).

    `continuous_agent`: `Box(-1, 1, (2N+2,), float32)` in `hybrid`, `Box(-1, 1, (N+2,))` in `ep`/`triple`:

    | index          | meaning                  | maps to            | unit |
    |----------------|--------------------------|--------------------|------|
    | 0 .. N-1       | model scale eta_n        | [eta_min, 1]       | -    |
    | N .. 2N-1      | transmit power p_n (hybrid only) | [0, P_max] | W    |
    | last two       | UAV move dx, dy          | [-V_max t_slot, V_max t_slot] | m |

    `power_agent` (`triple`): `Box(-1, 1, (N,), float32)`, power p_n mapped to [0, P_max] W.
    In `ep` every user transmits at P_max.

    Out-of-range continuous values are clipped to [-1, 1]. NaN or inf, a wrong shape, a missing
    agent, or a channel index outside 0..M raises ValueError naming the agent and index.

    ## Observation spaces (all `Box(-1, 1, float32)`)

    | block        | size  | meaning                                         | normalisation                  |
    |--------------|-------|-------------------------------------------------|--------------------------------|
    | U_res        | N     | remaining data per user                         | U_res / U, in [0, 1]           |
    | h            | N * M | CNR Gamma_{n,m} of this slot (row-major n, m)   | dB relative to the overhead LoS CNR beta_0 H^-alpha / sigma^2, range `cnr_obs_range_db` (default [-40, 10] dB) mapped to [-1, 1], clipped |
    | x_uav, y_uav | 2     | UAV position (continuous and power agents)      | 2 x / L - 1                    |
    | users        | 2N    | user positions, if `observe_user_positions` or `randomize_users` (continuous and power agents) | 2 x / L - 1 |
    | time         | 1     | elapsed t / T_max, if `observe_time`            | [0, 1]                         |

    `channel_agent` sees {U_res, h}; `continuous_agent` and `power_agent` see {U_res, h, x_uav, y_uav}
    (eq. states of Sec. IV). `state()` is the global state {U_res, h, x_uav, y_uav, users, time}.

    ## Rewards (per slot)

    - r_time = -time_penalty_per_s * t_slot.
    - r_u = sum_n (delivered_bits_n / U) (lambda Q(eta_n) - (1 - lambda) E(eta_n)); over an episode
      this sums to U-hat of eq. (11), so the return is the objective U-hat - T of eq. (10).
      `utility_reward="per_slot"` pays the literal eq. (14) every slot instead.
    - `channel_agent` (eq. 16) and `power_agent`: r_time + r_u, plus `fail_penalty` on the
      truncating step when data remains.
    - `continuous_agent` (eq. 19): the same plus `out_of_area_penalty` in a slot whose move would
      leave [0, L]^2 (the UAV is clipped to the boundary).

    ## Dynamics and episode end

    In slot t the users transmit with the observed CNR at the UAV's current position; user n sends
    min(R_n t_slot, U_res,n) bits (eqs. 8, 9, 13); finished users stop transmitting. Then the UAV
    moves and new Rician fading is drawn for the next slot. All data delivered: every agent is
    terminated, ``infos[agent]['mission_time_s']`` is T and ``success`` is True. T_max reached first:
    every agent is truncated (``success`` False). The agents list is then empty.

    ## Infos (every step, every agent)

    `rate_bps` (N,), `delivered_bits` (N,), `remaining_bits` (N,), `cnr` (N, M), `channel` (N,)
    ints 0..M (0 for finished users), `power_w` (N,), `eta` (N,), `uav_xy_m` (2,), `quality` (N,),
    `energy_j` (N,) in J, `user_utility` (N,) = lambda Q - (1 - lambda) E per user, `utility_weight` (N,)
    (delivered_bits / U with `per_bit`, 1 with `per_slot`: r_u = sum_n utility_weight_n user_utility_n),
    `out_of_area` (bool); at the last step also `mission_time_s`, `success`.

    ## Arguments

    `layout` ('hybrid' | 'ep' | 'triple'), `render_mode` (None | 'human' | 'rgb_array' | 'ansi'),
    `config` (an :class:`EnvConfig`, a mapping or None), `max_cycles` (sets T_max = max_cycles *
    t_slot, for PettingZoo tooling), `engine` ('kernel', compiled, the default, or 'reference',
    numpy; the same episodes to rounding), and any :class:`EnvConfig` field as a keyword override.

    ## Version history

    - v0: first release. Later, without changing any episode: the EnvConfig field `layout_seed`
      became `placement_seed` ("layout" names the agents only); `observation_spaces` /
      `action_spaces` dicts and a runtime `set_data_fraction` (the data curriculum, default 1) added.
    """

    metadata = {"render_modes": ["human", "rgb_array", "ansi"], "name": ENV_NAME,
                "is_parallelizable": True, "render_fps": 4}

    def __init__(self, layout: str = "hybrid", render_mode: str | None = None,
                 config: EnvConfig | dict | None = None, max_cycles: int | None = None,
                 engine: str = "kernel", **overrides: Any) -> None:
        super().__init__()
        agents = layout_named(layout).agents
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not allowed; expected None or one of "
                             f"{self.metadata['render_modes']}")
        self.config = make_config(config, max_cycles, **overrides)
        self.layout = layout
        self.render_mode = render_mode
        self.core = UAVSemComVector(1, layout, self.config, autoreset=False, engine=engine)
        self.possible_agents = list(agents)
        self.agents: list[str] = []
        self.state_space = self.core.state_space
        # PettingZoo's attribute form of the spaces, for libraries that read the dicts.
        self.observation_spaces = {a: self.core.observation_space(a) for a in self.possible_agents}
        self.action_spaces = {a: self.core.action_space(a) for a in self.possible_agents}
        self._trail: list[np.ndarray] = []
        self._last_info: dict[str, Any] | None = None
        self._renderer: rendering.HumanWindow | None = None

    def observation_space(self, agent: str) -> spaces.Space:
        """The same space object on every call (built once by the core)."""
        return self.core.observation_space(agent)

    def action_space(self, agent: str) -> spaces.Space:
        """The same space object on every call (built once by the core)."""
        return self.core.action_space(agent)

    @property
    def data_fraction(self) -> float:
        """U of the episodes now as a fraction of ``config.data_bits`` (1, the paper's, by default)."""
        return self.core.data_fraction

    def set_data_fraction(self, fraction: float) -> None:
        """Set U to ``fraction`` (0, 1] of ``config.data_bits`` from now on: the data curriculum of
        :mod:`uav_marl.curriculum` (a running episode keeps its remaining data, capped at the new U)."""
        self.core.set_data_fraction(fraction)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, _ = self.core.reset(seed=seed)
        self.agents = list(self.possible_agents)
        self._trail = [self.core.uav_xy_m[0].copy()]
        self._last_info = None
        if self.render_mode == "human":
            self.render()
        return {a: obs[a][0] for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        obs, rewards, terminated, truncated, info = self.core.step(actions)
        single = {key: info[key][0] for key in STEP_INFO_ARRAYS}
        single["out_of_area"] = bool(info["out_of_area"][0])
        term, trunc = bool(terminated[0]), bool(truncated[0])
        if term or trunc:
            single["mission_time_s"] = float(info["mission_time_s"][0])
            single["success"] = term
        agents = self.agents
        self._last_info = single
        if self.render_mode is not None:  # the trail is drawn by render() only
            self._trail.append(self.core.uav_xy_m[0].copy())
        observations = {a: obs[a][0] for a in agents}
        reward_dict = {a: float(rewards[a][0]) for a in agents}
        terminations = dict.fromkeys(agents, term)
        truncations = dict.fromkeys(agents, trunc)
        infos = {a: dict(single) for a in agents}
        if term or trunc:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, reward_dict, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return self.core.state()[0]

    def render(self) -> np.ndarray | str | None:
        if self.render_mode is None:
            return None
        self.core.require_started("render")
        snapshot = rendering.Snapshot.from_core(self.core, 0, self._trail, self._last_info)
        if self.render_mode == "ansi":
            return rendering.ansi_table(snapshot)
        if self.render_mode == "rgb_array":
            return rendering.rgb_array(snapshot)
        if self._renderer is None:
            self._renderer = rendering.HumanWindow()
        self._renderer.show(snapshot)
        return None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def parallel_env(layout: str = "hybrid", render_mode: str | None = None, config: EnvConfig | dict | None = None,
                 **overrides: Any) -> UAVSemComEnv:
    """The ParallelEnv; ``overrides`` are EnvConfig field names (or ``max_cycles``)."""
    return UAVSemComEnv(layout=layout, render_mode=render_mode, config=config, **overrides)


def env(layout: str = "hybrid", render_mode: str | None = None, config: EnvConfig | dict | None = None,
        **overrides: Any):
    """The AEC form: PettingZoo's ``parallel_to_aec`` conversion, which adds its order-enforcing
    wrapper. The bounds-checking wrappers are not added: the env itself validates actions."""
    return parallel_to_aec(parallel_env(layout, render_mode, config, **overrides))
