"""A fading-aware planner baseline and a per-episode lower bound on mission time.

The planner is the yardstick every method is judged against: like the greedy baseline it reads the
simulator's true state (remaining data, this slot's CNR of every user on every channel, the UAV and
user positions), which a learner only sees through its observations. Each slot it

1. **assigns channels**: among all assignments of the unfinished users to the M channels, the one
   that maximises the slot's objective (:data:`OBJECTIVES`), found by exact enumeration while
   M^N_active <= ``enumeration_limit`` (all assignments scored in one vectorised call), and above
   that by greedy insertion followed by local search over single-user moves and pairwise swaps;
2. **sets powers and the SIC order**: every user at P_max (the sum rate of a NOMA channel,
   B log2(1 + sum p Gamma), only grows with power), so eq. (8) decodes by received power; with
   ``sic_order='weight'``, in the layouts that choose powers (``hybrid``, ``triple``), each power is
   nudged below P_max by a relative 1e-4 per rank so that the users with the most data left are
   decoded last, free of interference (eq. 8 decodes in descending transmit power);
3. **moves the UAV** (:data:`TRAJECTORIES`): toward the data-weighted centroid of unfinished users
   (greedy's flight, the default), toward the point that maximises the slot's weighted throughput,
   or along the heading that rollouts in copies of the system find best.

docs/model.md measures what each part gains. :func:`episode_lower_bound_s` bounds the mission time
of *every* policy on a given episode (the same fading draws), and :func:`mission_time_lower_bound_s`
its expectation; docs/model.md derives both.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from uav_marl import physics
from uav_marl.actions import normalised_actions
from uav_marl.config import EnvConfig
from uav_marl.vector import CONTINUOUS_AGENT, UAVSemComVector

OBJECTIVES = ("maxweight", "sum_bits")
TRAJECTORIES = ("centroid", "throughput", "rollout")
SIC_ORDERS = ("weight", "received")
POWER_NUDGE = 1e-4  # relative power step per SIC rank: changes the order, costs < 1e-3 of any rate


# ---------------------------------------------------------------------------------------------
# Channel assignment
# ---------------------------------------------------------------------------------------------
@functools.cache
def all_assignments(num_users: int, num_channels: int) -> np.ndarray:
    """(M^k, k) every assignment of k users to channels 1..M (row-major, user 0 slowest)."""
    grid = np.indices((num_channels,) * num_users).reshape(num_users, -1).T + 1
    grid.setflags(write=False)
    return grid


def slot_delivery_bits(power_w: np.ndarray, cnr: np.ndarray, channels: np.ndarray, remaining_bits: np.ndarray,
                       bandwidth_hz: float, slot_s: float) -> np.ndarray:
    """Bits each user delivers this slot under each candidate assignment, eqs. (8), (9), (13).

    Args:
        power_w: (k,) transmit power of the k candidate users, W.
        cnr: (k, M) their CNR on every channel this slot, 1/W.
        channels: (A, k) candidate assignments, entries 0..M (0 = not scheduled).
        remaining_bits: (k,) data each user has left, bits.

    Returns:
        (A, k) delivered bits, min(R t_slot, U_res).
    """
    shape = channels.shape
    sinr = physics.noma_sinr(np.broadcast_to(power_w, shape), np.broadcast_to(cnr, (*shape, cnr.shape[-1])),
                             channels)
    return np.minimum(physics.rate_bps(sinr, bandwidth_hz) * slot_s, remaining_bits)


def _weights(objective: str, remaining_bits: np.ndarray) -> np.ndarray:
    return remaining_bits if objective == "maxweight" else np.ones_like(remaining_bits)


def best_assignment(power_w: np.ndarray, cnr: np.ndarray, remaining_bits: np.ndarray, objective: str,
                    bandwidth_hz: float, slot_s: float, enumeration_limit: int) -> np.ndarray:
    """(k,) channels 1..M for k active users maximising sum_n w_n delivered_n (see OBJECTIVES)."""
    k, m = cnr.shape
    weights = _weights(objective, remaining_bits)
    if m ** k <= enumeration_limit:
        candidates = all_assignments(k, m)
        score = slot_delivery_bits(power_w, cnr, candidates, remaining_bits, bandwidth_hz, slot_s) @ weights
        return candidates[int(np.argmax(score))]
    return local_search_assignment(power_w, cnr, remaining_bits, weights, bandwidth_hz, slot_s)


def local_search_assignment(power_w: np.ndarray, cnr: np.ndarray, remaining_bits: np.ndarray,
                            weights: np.ndarray, bandwidth_hz: float, slot_s: float,
                            max_rounds: int = 50) -> np.ndarray:
    """Greedy insertion by received power, then best-improvement local search over moves and swaps.

    Users are inserted strongest first (largest p max_m Gamma), each into the channel that adds the
    most weighted delivery given those already placed. Then, while some single-user move to another
    channel or swap of two users on different channels improves the objective, the best such change
    is made. Every round scores all its candidates in one vectorised call.
    """
    k, m = cnr.shape

    def score(candidates: np.ndarray) -> np.ndarray:
        return slot_delivery_bits(power_w, cnr, candidates, remaining_bits, bandwidth_hz, slot_s) @ weights

    current = np.zeros(k, dtype=np.int64)
    for user in np.argsort(-(power_w * cnr.max(axis=1)), kind="stable"):
        options = np.repeat(current[None], m, axis=0)
        options[:, user] = np.arange(1, m + 1)
        current = options[int(np.argmax(score(options)))]
    best = float(score(current[None])[0])
    pairs = np.array([(i, j) for i in range(k) for j in range(i + 1, k)], dtype=np.int64).reshape(-1, 2)
    for _ in range(max_rounds):
        moves = np.repeat(current[None], k * m, axis=0)
        moves[np.arange(k * m), np.repeat(np.arange(k), m)] = np.tile(np.arange(1, m + 1), k)
        swappable = pairs[current[pairs[:, 0]] != current[pairs[:, 1]]]
        swaps = np.repeat(current[None], len(swappable), axis=0)
        rows = np.arange(len(swappable))
        swaps[rows, swappable[:, 0]] = current[swappable[:, 1]]
        swaps[rows, swappable[:, 1]] = current[swappable[:, 0]]
        candidates = np.concatenate([moves, swaps])
        scores = score(candidates)
        top = int(np.argmax(scores))
        if scores[top] <= best * (1.0 + 1e-12):
            break
        current, best = candidates[top], float(scores[top])
    return current


def sic_powers(max_power_w: float, remaining_bits: np.ndarray) -> np.ndarray:
    """(k,) powers just below P_max that make eq. (8) decode the users with most data left last.

    The user with the r-th smallest remaining data gets P_max (1 - POWER_NUDGE r): descending power
    is the decode order, so the user with the most data left is decoded last, interference-free.
    """
    rank = np.argsort(np.argsort(remaining_bits, kind="stable"), kind="stable")
    return max_power_w * (1.0 - POWER_NUDGE * rank)


# ---------------------------------------------------------------------------------------------
# The planner policy
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannerConfig:
    """Options of :class:`Planner`.

    objective: 'maxweight' scores an assignment by sum_n U_res,n delivered_n (favours the users with
        most left, which shortens the mission) or 'sum_bits' by sum_n delivered_n.
    sic_order: 'weight' nudges powers so the users with most data left are decoded last (only in
        layouts that choose powers; 'ep' always decodes by received power); 'received' keeps every
        user at exactly P_max.
    trajectory: 'centroid' flies toward the data-weighted centroid of unfinished users (greedy's
        flight); 'throughput' toward the grid point that maximises sum_n U_res,n log2(1 + P_max
        beta_n / sigma^2) (the slot's weighted rate at mean fading), recomputed every slot.
        'rollout' re-plans every ``rollout_every`` slots: each of 8 full-speed headings, hovering and
        the centroid heading is held for ``rollout_every`` slots in ``rollout_samples`` copies of
        the system (fresh fading, drawn by the planner's own generator, never the episode's future),
        each played to the end with the centroid planner, and the heading with the shortest mean
        mission is taken.
    enumeration_limit: largest M^N_active scored exhaustively; above it, local search.
    grid_points: points per axis of the target grid of the 'throughput' trajectory.
    """

    objective: str = "maxweight"
    sic_order: str = "received"
    trajectory: str = "centroid"
    enumeration_limit: int = 8192
    grid_points: int = 41
    rollout_every: int = 5
    rollout_samples: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        for name, allowed in (("objective", OBJECTIVES), ("sic_order", SIC_ORDERS), ("trajectory", TRAJECTORIES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}: {getattr(self, name)!r} is not allowed; expected one of "
                                 f"{', '.join(allowed)}")
        for name, smallest in (("enumeration_limit", 1), ("grid_points", 2), ("rollout_every", 1),
                               ("rollout_samples", 1)):
            if getattr(self, name) < smallest:
                raise ValueError(f"{name}: {getattr(self, name)} is out of range; allowed [{smallest}, inf)")


class Planner:
    """Fading-aware planner baseline: a :data:`uav_marl.baselines.Policy` that reads the true state.

    See the module docstring for what it does each slot. It acts for every layout ('hybrid', 'ep',
    'triple') and both channel forms; eta is the analytic optimum eta*(lambda), as in greedy.
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config if config is not None else PlannerConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self._headings: np.ndarray | None = None

    def __call__(self, observations: dict[str, np.ndarray], sim: UAVSemComVector) -> dict[str, np.ndarray]:
        env_cfg, cfg = sim.config, self.config
        b, n = sim.num_envs, env_cfg.num_users
        chooses_power = sim.layout_spec.chooses_power and cfg.sic_order == "weight"
        channel = np.zeros((b, n), dtype=np.int64)
        power = np.full((b, n), env_cfg.max_power_w)
        for i in range(b):
            active = np.flatnonzero(sim.remaining_bits[i] > 0.0)
            if active.size == 0:
                continue
            remaining = sim.remaining_bits[i, active]
            if chooses_power:
                power[i, active] = sic_powers(env_cfg.max_power_w, remaining)
            channel[i, active] = best_assignment(power[i, active], sim.cnr[i, active], remaining, cfg.objective,
                                                 env_cfg.bandwidth_hz, env_cfg.slot_s, cfg.enumeration_limit)
        move = self._rollout_moves(sim) if cfg.trajectory == "rollout" else self._targets(sim) - sim.uav_xy_m
        return normalised_actions(sim, channel, move, power_w=power if chooses_power else None)

    def _targets(self, sim: UAVSemComVector) -> np.ndarray:
        weights = sim.remaining_bits
        if self.config.trajectory != "throughput":
            total = np.maximum(weights.sum(axis=-1, keepdims=True), 1e-12)
            return np.einsum("bn,bnk->bk", weights, sim.users_xy_m) / total
        cfg = sim.config
        axis = np.linspace(0.0, cfg.area_size_m, self.config.grid_points)
        grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)  # (G, 2)
        dist = physics.distance_m(grid[None, :, :], sim.users_xy_m[:, None, :, :], cfg.uav_height_m)  # (B, G, N)
        snr = cfg.max_power_w * physics.large_scale_gain(dist, cfg.ref_gain, cfg.path_loss_exponent) / cfg.noise_power_w
        score = np.einsum("bgn,bn->bg", np.log2(1.0 + snr), weights)
        return grid[np.argmax(score, axis=-1)]


    def _rollout_moves(self, sim: UAVSemComVector) -> np.ndarray:
        """(B, 2) moves in m: each copy's heading, re-chosen by rollouts every ``rollout_every`` slots."""
        cfg = self.config
        if self._headings is None or self._headings.shape[0] != sim.num_envs:
            self._headings = np.zeros((sim.num_envs, 2))
        for i in np.flatnonzero(sim.step_count % cfg.rollout_every == 0):
            self._headings[i] = self._best_heading(sim, i)
        return self._headings * sim.config.max_move_m

    def _best_heading(self, sim: UAVSemComVector, copy: int) -> np.ndarray:
        env_cfg = sim.config
        if env_cfg.max_move_m == 0.0 or not np.any(sim.remaining_bits[copy] > 0.0):
            return np.zeros(2)
        weights = sim.remaining_bits[copy]
        centroid = weights @ sim.users_xy_m[copy] / weights.sum()
        toward = np.clip((centroid - sim.uav_xy_m[copy]) / env_cfg.max_move_m, -1.0, 1.0)
        headings = np.array([toward, (0.0, 0.0), *((dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy)])
        samples = self.config.rollout_samples
        copies = UAVSemComVector(len(headings) * samples, sim.layout, env_cfg, autoreset=False)
        copies.reset(seed=int(self._rng.integers(2**31)))
        state = copies.get_state()
        for name in ("users_xy_m", "uav_xy_m", "remaining_bits", "step_count", "cnr"):
            state[name] = np.repeat(np.asarray(getattr(sim, name))[copy:copy + 1], copies.num_envs, axis=0)
        copies.set_state(state)
        base = Planner(dataclasses.replace(self.config, trajectory="centroid"))
        held = np.repeat(headings, samples, axis=0)
        mission_time = np.full(copies.num_envs, np.nan)
        obs = {}
        for slot in range(env_cfg.max_steps):
            actions = base(obs, copies)
            if slot < self.config.rollout_every:
                actions[CONTINUOUS_AGENT][:, -2:] = held
            _, _, terminated, truncated, info = copies.step(actions)
            ended = np.isnan(mission_time) & (terminated | truncated)
            mission_time[ended] = info["mission_time_s"][ended]
            if not np.isnan(mission_time).any():
                break
        return headings[int(np.argmin(mission_time.reshape(len(headings), samples).mean(axis=1)))]


def make_planner(seed: int | None = None, **options) -> Planner:
    """The planner with ``options`` (PlannerConfig fields); ``seed`` seeds the rollout flight's
    own fading draws (the other parts are deterministic)."""
    return Planner(PlannerConfig(**options, seed=0 if seed is None else int(seed)))


# ---------------------------------------------------------------------------------------------
# Lower bound on mission time (docs/model.md, "Lower bound on mission time")
# ---------------------------------------------------------------------------------------------
def episode_fading(config: EnvConfig, seed: int, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """User positions and fading power gains of the episodes ``run_episodes(..., seed=seed)`` plays.

    Fading does not depend on actions, so the episodes are replayed with no transmission and no
    move, and |g_{n,m}|^2 is read off each slot's CNR divided by the known large-scale gain.

    Returns:
        users_xy_m: (E, N, 2) user positions, m.
        fading: (E, T, N, M) |g|^2 of slots 0..T-1, T = config.max_steps.
    """
    sim = UAVSemComVector(episodes, "ep", config, autoreset=False)
    sim.reset(seed=seed)
    idle = {agent: np.zeros((episodes, *sim.action_space(agent).shape), dtype=sim.action_space(agent).dtype)
            for agent in sim.agents}
    cnr = [sim.cnr]
    for _ in range(config.max_steps - 1):
        sim.step(idle)
        cnr.append(sim.cnr)
    dist = physics.distance_m(sim.uav_xy_m, sim.users_xy_m, config.uav_height_m)
    scale = physics.large_scale_gain(dist, config.ref_gain, config.path_loss_exponent) / config.noise_power_w
    return sim.users_xy_m.copy(), np.stack(cnr, axis=1) / scale[:, None, :, None]


def max_gain_slope(config: EnvConfig) -> float:
    """L = max_r |d beta / d r| of beta(r) = beta_0 (r^2 + H^2)^(-alpha/2), eqs. (4), (6), per m.

    The maximum is at r^2 = H^2 / (alpha + 1); it bounds how fast any user's gain changes as the UAV
    moves, which turns a grid maximum into a bound on the continuous one.
    """
    h, a = config.uav_height_m, config.path_loss_exponent
    r = h / math.sqrt(a + 1.0)
    return a * config.ref_gain * r * (r * r + h * h) ** (-a / 2.0 - 1.0)


def reachable_boxes(config: EnvConfig) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) lower and upper corners of where the UAV can be in slots 0..T-1 (per-axis speed, eq. 18)."""
    steps = np.arange(config.max_steps)[:, None] * config.max_move_m
    start = np.asarray(config.uav_start_xy_m, dtype=np.float64)
    return np.maximum(start - steps, 0.0), np.minimum(start + steps, config.area_size_m)


def _slots_to_deliver(capacity_bits: np.ndarray, need_bits: float | np.ndarray) -> np.ndarray:
    """Slots until the cumulative capacity over the slot axis (-1) first reaches ``need_bits``
    (T + 1 where it never does)."""
    reached = np.cumsum(capacity_bits, axis=-1) >= need_bits
    return np.where(reached.any(axis=-1), np.argmax(reached, axis=-1) + 1, capacity_bits.shape[-1] + 1)


def episode_lower_bound_s(config: EnvConfig, users_xy_m: np.ndarray, fading: np.ndarray,
                          grid_step_m: float = 2.5, chunk: int = 16) -> np.ndarray:
    """(E,) a lower bound on the mission time of *any* policy in each of E episodes, s.

    Holds realisation by realisation (derivation in docs/model.md): in slot t the UAV lies in the box
    reachable from the start by then; whatever the assignment and powers <= P_max, the slot delivers
    at most t_slot k B log2(1 + P_max S_t / (k sigma^2)) bits in all, k = min(N, M), with
    S_t = max over the box of sum_n beta_n max_m |g_{n,m}[t]|^2 (eqs. 4, 6, 8, 9), and user n alone at
    most t_slot B log2(1 + P_max beta_n^max(t) max_m |g_{n,m}[t]|^2 / sigma^2). The mission needs N U
    bits in all and U per user; the bound is the later of the two slot counts, capped at T_max.

    Args:
        users_xy_m: (E, N, 2) user positions, m.
        fading: (E, T, N, M) |g|^2 of slots 0..T-1 (from :func:`episode_fading`).
        grid_step_m: spacing of the grid on which S_t is maximised; the grid maximum is raised by the
            largest change of S_t within half a cell (:func:`max_gain_slope`), so the bound stays valid.
    """
    cfg = config
    n, m = cfg.num_users, cfg.num_channels
    slots = fading.shape[1]
    best_fading = fading.max(axis=-1)  # (E, T, N)
    lo, hi = (corner[:slots] for corner in reachable_boxes(cfg))
    snr_per_gain = cfg.max_power_w / cfg.noise_power_w

    # One user alone, at its closest reachable point, on its best channel.
    nearest = np.clip(users_xy_m[:, None, :, :], lo[None, :, None, :], hi[None, :, None, :])  # (E, T, N, 2)
    horizontal = np.linalg.norm(nearest - users_xy_m[:, None, :, :], axis=-1)
    closest_gain = physics.large_scale_gain(np.sqrt(horizontal ** 2 + cfg.uav_height_m ** 2), cfg.ref_gain,
                                            cfg.path_loss_exponent)
    single_bits = cfg.slot_s * physics.rate_bps(snr_per_gain * closest_gain * best_fading, cfg.bandwidth_hz)
    user_slots = _slots_to_deliver(np.moveaxis(single_bits, 1, -1), cfg.data_bits).max(axis=-1)  # (E,)

    # All users together, the UAV at the best reachable point of each slot.
    axis = np.append(np.arange(0.0, cfg.area_size_m, grid_step_m), cfg.area_size_m)
    grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)  # (G, 2)
    half = 0.5 * grid_step_m
    inside = np.all((grid[None] >= lo[:, None] - half) & (grid[None] <= hi[:, None] + half), axis=-1)  # (T, G)
    margin = (math.sqrt(2.0) * half * max_gain_slope(cfg)) * best_fading.sum(axis=-1)  # (E, T)
    best_sum = np.empty(best_fading.shape[:2])
    for start in range(0, users_xy_m.shape[0], chunk):
        part = slice(start, start + chunk)
        gain = physics.large_scale_gain(physics.distance_m(grid[None], users_xy_m[part, None], cfg.uav_height_m),
                                        cfg.ref_gain, cfg.path_loss_exponent)  # (e, G, N)
        total = np.einsum("egn,etn->etg", gain, best_fading[part])
        best_sum[part] = np.max(np.where(inside[None], total, -np.inf), axis=-1)
    k = min(n, m)
    sum_bits = cfg.slot_s * k * physics.rate_bps(snr_per_gain * (best_sum + margin) / k, cfg.bandwidth_hz)
    total_slots = _slots_to_deliver(sum_bits, n * cfg.data_bits)
    return np.minimum(np.maximum(user_slots, total_slots), cfg.max_steps) * cfg.slot_s


def episode_lower_bounds_for(config: EnvConfig, episodes: int = 100, seed: int = 0) -> np.ndarray:
    """(E,) per-episode lower bounds for the episodes that ``run_episodes(..., episodes, seed)`` plays."""
    users, fading = episode_fading(config, seed, episodes)
    return episode_lower_bound_s(config, users, fading)


LOWER_BOUND_SEED = 1 << 30  # the expected bound's fading episodes, apart from the evaluation seeds 0, 1, ...


@functools.lru_cache(maxsize=128)
def mission_time_lower_bound_s(config: EnvConfig, episodes: int = 200, seed: int = LOWER_BOUND_SEED) -> float:
    """A lower bound on the expected mission time of any policy, s (docs/model.md).

    The mean of :func:`episode_lower_bound_s` over ``episodes`` fading draws estimates E[bound], which
    no policy's expected mission time is below; the lower end of its 95% confidence interval is
    returned, so the Monte Carlo error does not make the bound optimistic.
    """
    bounds = episode_lower_bounds_for(config, episodes, seed)
    return float(bounds.mean() - 1.96 * bounds.std(ddof=1) / math.sqrt(episodes)) if episodes > 1 else float(bounds[0])
