"""Compiled step of the batched simulator: the hot path of :meth:`UAVSemComVector.step` in numba.

A step is dozens of numpy calls on arrays of a few dozen numbers, so numpy's per-call cost, not the
arithmetic, sets its speed. These kernels do the same work in one pass over the copies: they map the
normalised actions, compute the NOMA SIC SINR of eq. (8), the rates of eq. (9), the delivery of
eq. (13), the utility of eqs. (2), (11), (12) and (14), the rewards of eqs. (16) and (19), the UAV
move of eq. (18), the episode end, the next slot's CNR of eqs. (3), (4), (6), (7) and the
observations. ``uav_marl.physics`` stays the readable reference of every equation;
``tests/test_kernel.py`` checks that both give the same numbers.

Randomness stays outside: the fading is drawn in blocks by :mod:`uav_marl.fading_draws` (or by
numpy) and the step kernels only read the block. Compiled as :mod:`uav_marl.jit` says.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic, register_jitable

from uav_marl import physics
from uav_marl.config import EnvConfig
from uav_marl.jit import compiled, compiled_inline, compiled_parallel
from uav_marl.layout import PowerSource

# The kernels' parameters, one record (a structured array of one element: numba types it once and
# it is one argument). Floats unless noted; what each is, in kernel_params.
PARAMS_DTYPE = np.dtype(
    [(name, np.float64) for name in (
        "eta_min", "eta_span", "max_power_w", "max_move_m", "area_size_m", "two_over_area", "height_sq_m2",
        "ref_gain", "neg_half_path_loss_exponent", "inv_noise_power", "cnr_db_at_1m", "bandwidth_hz", "slot_s",
        "data_bits", "inv_data_bits", "quality_w1", "quality_w2", "quality_w3", "quality_w4",
        "energy_at_full_scale_j", "quality_weight", "energy_weight", "time_reward", "fail_penalty",
        "out_of_area_penalty", "max_steps", "cnr_obs_scale", "cnr_obs_offset")]
    + [("power_source", np.int64)]
    + [(name, np.bool_) for name in ("per_bit_utility", "observes_positions", "observes_time")])

# What one step returns: per-user (B, N) arrays, then the new UAV position (B, 2), the (B,) episode
# flags (done: terminated or truncated) and rewards, the next slot's CNR (B, N, M), the float32
# observations (B, obs) and how many copies are done (an int).
StepOutputs = namedtuple("StepOutputs", [
    "channel", "power_w", "eta", "rate_bps", "delivered_bits", "remaining_bits", "quality", "energy_j",
    "user_utility", "utility_weight", "uav_xy_m", "out_of_area", "terminated", "truncated", "done",
    "channel_reward", "continuous_reward", "cnr", "obs_channel", "obs_continuous", "num_done"])
INV_LN2 = 1.0 / math.log(2.0)
INV_LN10 = 1.0 / math.log(10.0)
# How many copies ahead observe_copies asks the memory for a copy's next fading slot: consecutive
# copies' slots lie a whole block apart, beyond what the hardware prefetcher follows (the distance
# is chosen in docs/performance.md).
PREFETCH_COPIES_AHEAD = 4
CACHE_LINE_BYTES = 64


def kernel_params(config: EnvConfig, power_source: PowerSource, cnr_obs_scale: float,
                  cnr_obs_offset: float) -> np.ndarray:
    """The kernels' parameter record (PARAMS_DTYPE), each constant computed as the numpy reference
    computes it. cnr_obs_scale, cnr_obs_offset: the observed CNR is scale * 10 log10(Gamma) + offset."""
    cfg = config
    w1, w2, w3, w4 = cfg.quality_weights
    values = {
        "eta_min": cfg.eta_min, "eta_span": 1.0 - cfg.eta_min, "max_power_w": cfg.max_power_w,
        "max_move_m": cfg.max_move_m, "area_size_m": cfg.area_size_m, "two_over_area": 2.0 / cfg.area_size_m,
        "height_sq_m2": float(cfg.uav_height_m) ** 2, "ref_gain": cfg.ref_gain,
        "neg_half_path_loss_exponent": -0.5 * float(cfg.path_loss_exponent),
        "inv_noise_power": 1.0 / cfg.noise_power_w, "cnr_db_at_1m": 10.0 * math.log10(cfg.ref_gain / cfg.noise_power_w),
        "bandwidth_hz": cfg.bandwidth_hz, "slot_s": cfg.slot_s, "data_bits": cfg.data_bits,
        "inv_data_bits": 1.0 / cfg.data_bits, "quality_w1": w1, "quality_w2": w2, "quality_w3": w3, "quality_w4": w4,
        # eq. (12) is E(eta) = E(1) eta^2.
        "energy_at_full_scale_j": physics.computation_energy_j(1.0, *cfg.energy_args),
        "quality_weight": cfg.quality_weight, "energy_weight": 1.0 - cfg.quality_weight,
        "time_reward": -cfg.time_penalty_per_s * cfg.slot_s, "fail_penalty": cfg.fail_penalty,
        "out_of_area_penalty": cfg.out_of_area_penalty, "max_steps": cfg.max_steps,
        "cnr_obs_scale": cnr_obs_scale, "cnr_obs_offset": cnr_obs_offset, "power_source": int(power_source),
        "per_bit_utility": cfg.utility_reward == "per_bit", "observes_positions": cfg.observes_positions,
        "observes_time": cfg.observe_time,
    }
    return np.array([tuple(values[name] for name in PARAMS_DTYPE.names)], PARAMS_DTYPE)


@intrinsic
def _prefetch(typingctx, address):
    """LLVM's prefetch hint (read, keep in all cache levels) for the byte at ``address``: no effect
    on any value, and no fault whatever the address."""
    def codegen(context, builder, signature, args):
        byte_pointer = ir.PointerType(ir.IntType(8))
        int32 = ir.IntType(32)
        prefetch = builder.module.declare_intrinsic(
            "llvm.prefetch", fnty=ir.FunctionType(ir.VoidType(), [byte_pointer, int32, int32, int32]))
        builder.call(prefetch, [builder.inttoptr(args[0], byte_pointer), int32(0), int32(3), int32(1)])
        return context.get_dummy_value()
    return types.void(types.uintp), codegen


@compiled_inline
def _prefetch_slot(gains_address, decibels_address, offset_bytes, slot_bytes):
    """Prefetch one slot of a copy's fading block and of its dB block (byte offset into both)."""
    for line in range(0, slot_bytes + CACHE_LINE_BYTES - 1, CACHE_LINE_BYTES):
        _prefetch(gains_address + offset_bytes + line)
        _prefetch(decibels_address + offset_bytes + line)


@compiled_inline
def _decoded_before(power_a: float, received_a: float, power_b: float, received_b: float) -> bool:
    """SIC order of eq. (8): higher transmit power first, then higher received power (then lower index)."""
    return power_a > power_b or (power_a == power_b and received_a > received_b)


@compiled
def _noma_sinr_of_copies(first, end, power_w, received, channel, num_channels, sinr):
    """eq. (8) for copies first..end-1: gamma_n = p_n Gamma_n / (1 + sum of p_i Gamma_i over the users
    i of n's channel decoded after n). Per copy, the users are bucketed by channel (index order kept),
    each bucket is put in SIC order by insertion sort (stable, so ties keep index order as in
    physics.noma_sinr), and the interference is the running sum from the last-decoded user back.
    Unscheduled users (channel 0) have zero received power, hence zero SINR.

    power_w, received, sinr: (B, N) transmit power W, received SNR p Gamma, linear SINR (rows
    first..end-1 written). channel: (B, N) ints 0..M.
    """
    num_users = channel.shape[1]
    order = np.empty(num_users, np.int64)
    bucket_start = np.empty(num_channels + 2, np.int64)
    for b in range(first, end):
        bucket_start[:] = 0
        for n in range(num_users):
            bucket_start[channel[b, n] + 1] += 1
        for c in range(num_channels + 1):
            bucket_start[c + 1] += bucket_start[c]
        for n in range(num_users):  # bucket_start[c] walks from the start of bucket c to its end
            c = channel[b, n]
            order[bucket_start[c]] = n
            bucket_start[c] += 1
        lo = 0
        for c in range(num_channels + 1):
            hi = bucket_start[c]
            for k in range(lo + 1, hi):
                user = order[k]
                j = k - 1
                while j >= lo and _decoded_before(power_w[b, user], received[b, user], power_w[b, order[j]],
                                                  received[b, order[j]]):
                    order[j + 1] = order[j]
                    j -= 1
                order[j + 1] = user
            decoded_later = 0.0
            for k in range(hi - 1, lo - 1, -1):
                user = order[k]
                sinr[b, user] = received[b, user] / (1.0 + decoded_later)
                decoded_later += received[b, user]
            lo = hi


@compiled
def observe_copies(copies, fading, fading_db, fading_pos, uav_xy_m, users_xy_m, remaining_bits, step_count, params,
                   cnr, obs_channel, obs_continuous):
    """The CNR of copies ``copies`` at the UAV's position from the next slot of their fading block,
    and their observation rows (layout in uav_marl.env), written in place; the step's last part, and
    the first observation of a reset copy.

    CNR, eqs. (3), (4), (6), (7): Gamma_{n,m} = beta_0 d_n^(-alpha) |g_{n,m}|^2 / sigma^2 with
    d_n^2 = dx^2 + dy^2 + H^2; d^(-alpha) = exp(-alpha/2 ln d^2), whose logarithm also gives the
    observed CNR in dB as 10 log10(beta_0 / sigma^2) - 5 alpha log10(d^2) + 10 log10 |g|^2 (the last
    term drawn in bulk with the block): one logarithm per user instead of one per (user, channel).
    Observations: U_res / U, the CNR in dB mapped to [-1, 1], the UAV (and user) positions
    2 x / L - 1, and t / T_max; float64 arithmetic rounded to float32.

    copies: (K,) int copy indices, each with a fading slot left.
    fading, fading_db: (B, S, N, M) power gains |g|^2 drawn ahead and 10 log10 of them;
    fading_pos: (B,) next slot (advanced). uav_xy_m: (B, 2), users_xy_m: (B, N, 2), m.
    remaining_bits: (B, N); step_count: (B,). cnr: (B, N, M) 1/W and the observations: rows of
    ``copies`` written.
    """
    num_users, num_channels = cnr.shape[1], cnr.shape[2]
    # Parameters in locals: read through params, each would be loaded again after every store to an
    # output array (which the compiler cannot prove does not alias params).
    p = params[0]
    data_bits, height_sq_m2, ref_gain = p.data_bits, p.height_sq_m2, p.ref_gain
    neg_half_path_loss_exponent, inv_noise_power = p.neg_half_path_loss_exponent, p.inv_noise_power
    cnr_db_at_1m, cnr_obs_scale, cnr_obs_offset = p.cnr_db_at_1m, p.cnr_obs_scale, p.cnr_obs_offset
    slot_bytes = num_users * num_channels * fading.itemsize
    block_bytes = fading.shape[1] * slot_bytes
    gains_address, decibels_address = fading.ctypes.data, fading_db.ctypes.data
    for i in range(min(PREFETCH_COPIES_AHEAD, copies.shape[0])):
        _prefetch_slot(gains_address, decibels_address, copies[i] * block_bytes + fading_pos[copies[i]] * slot_bytes,
                       slot_bytes)
    for i in range(copies.shape[0]):
        if i + PREFETCH_COPIES_AHEAD < copies.shape[0]:
            ahead = copies[i + PREFETCH_COPIES_AHEAD]
            _prefetch_slot(gains_address, decibels_address, ahead * block_bytes + fading_pos[ahead] * slot_bytes,
                           slot_bytes)
        b = copies[i]
        slot = fading_pos[b]
        fading_pos[b] = slot + 1
        k = num_users
        for n in range(num_users):
            residual = remaining_bits[b, n] / data_bits
            obs_channel[b, n] = residual
            obs_continuous[b, n] = residual
            dx = users_xy_m[b, n, 0] - uav_xy_m[b, 0]
            dy = users_xy_m[b, n, 1] - uav_xy_m[b, 1]
            log_distance_sq = math.log((dx * dx + dy * dy) + height_sq_m2)
            beta = ref_gain * math.exp(neg_half_path_loss_exponent * log_distance_sq)
            user_db = cnr_db_at_1m + 10.0 * INV_LN10 * neg_half_path_loss_exponent * log_distance_sq
            for m in range(num_channels):
                cnr[b, n, m] = beta * fading[b, slot, n, m] * inv_noise_power
                value = cnr_obs_scale * (user_db + fading_db[b, slot, n, m]) + cnr_obs_offset
                obs_channel[b, k] = min(max(value, -1.0), 1.0)
                obs_continuous[b, k] = obs_channel[b, k]
                k += 1
    _observe_positions_and_time(copies, uav_xy_m, users_xy_m, step_count, params, num_users * (1 + num_channels),
                                obs_channel, obs_continuous)


@compiled
def _observe_positions_and_time(copies, uav_xy_m, users_xy_m, step_count, params, start, obs_channel,
                                obs_continuous):
    """The observation entries from ``start`` on of copies ``copies``: t / T_max (when observed),
    and the continuous agent's UAV (and user) positions 2 x / L - 1."""
    p = params[0]
    max_steps, two_over_area = p.max_steps, p.two_over_area
    observes_time, observes_positions = p.observes_time, p.observes_positions
    for i in range(copies.shape[0]):
        b = copies[i]
        elapsed = step_count[b] / max_steps
        if observes_time:
            obs_channel[b, start] = elapsed
        for axis in range(2):
            obs_continuous[b, start + axis] = uav_xy_m[b, axis] * two_over_area - 1.0
        k = start + 2
        if observes_positions:
            for n in range(users_xy_m.shape[1]):
                for axis in range(2):
                    obs_continuous[b, k] = users_xy_m[b, n, axis] * two_over_area - 1.0
                    k += 1
        if observes_time:
            obs_continuous[b, k] = elapsed


@compiled
def actions_valid(channel_action, continuous_action, power_action, num_channels):
    """Whether every channel lies in 0..M and every continuous value is finite (what decode_actions
    checks beyond shapes and dtypes); C-contiguous arrays as in step_copies. Branch-free, so that
    the loops run on vector instructions."""
    invalid = 0
    channels = channel_action.reshape(-1)
    for i in range(channels.size):
        invalid |= (channels[i] < 0) | (channels[i] > num_channels)
    for values in (continuous_action.reshape(-1), power_action.reshape(-1)):
        for i in range(values.size):
            invalid |= ~(np.abs(values[i]) < np.inf)  # NaN compares False
    return invalid == 0


@compiled
def _step_buffers(num_copies, num_users, cnr, obs_channel_size, obs_continuous_size):
    """The arrays of one step's outputs, allocated (see step_outputs; channel zeroed: unscheduled
    unless set). The per-user outputs share one array, the rewards one and the flags one: numba
    hands each array it returns to Python at a cost that exceeds a small step's work."""
    return (np.empty((9, num_copies, num_users)), np.empty((2, num_copies)), np.zeros((4, num_copies), np.bool_),
            np.zeros((num_copies, num_users), np.int64), np.empty((num_copies, 2)), np.empty_like(cnr),
            np.empty((num_copies, obs_channel_size), np.float32),
            np.empty((num_copies, obs_continuous_size), np.float32))


@register_jitable
def step_outputs(buffers, num_done):
    """The StepOutputs of a step's buffers (_step_buffers), as views: in the kernels, and in Python
    from what step_copies returns."""
    per_user, rewards, flags, channel, uav_xy_m, cnr, obs_channel, obs_continuous = buffers
    power_w, eta, rate_bps, delivered_bits, remaining_bits, quality, energy_j, user_utility, utility_weight = per_user
    out_of_area, terminated, truncated, done = flags
    channel_reward, continuous_reward = rewards
    # Positional, each local named as its field (keywords cost more in Python than the views).
    return StepOutputs(channel, power_w, eta, rate_bps, delivered_bits, remaining_bits, quality, energy_j, user_utility,
                       utility_weight, uav_xy_m, out_of_area, terminated, truncated, done, channel_reward,
                       continuous_reward, cnr, obs_channel, obs_continuous, num_done)


@compiled
def _step_copy_range(first, end, channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m,
                     remaining_bits, step_count, fading, fading_db, fading_pos, params, outputs, received, sinr):
    """Copies first..end-1 of step_copies, written into ``outputs`` (a StepOutputs); received
    and sinr: (B, N) scratch, rows first..end-1 used. Every copy is computed alone, so splitting the
    copies into ranges changes no number. Each part is a loop over the range, and the parts are
    called once per range, not per copy: a call updates the reference count of each array it is
    passed with atomic instructions, which costs more than a copy's work."""
    _map_actions(first, end, channel_action, continuous_action, power_action, cnr, remaining_bits, params, outputs,
                 received)
    _noma_sinr_of_copies(first, end, outputs.power_w, received, outputs.channel, cnr.shape[2], sinr)
    _deliver_and_reward(first, end, continuous_action, uav_xy_m, remaining_bits, step_count, params, outputs, sinr)
    observe_copies(np.arange(first, end), fading, fading_db, fading_pos, outputs.uav_xy_m, users_xy_m,
                   outputs.remaining_bits, step_count, params, outputs.cnr, outputs.obs_channel, outputs.obs_continuous)


@compiled
def _map_actions(first, end, channel_action, continuous_action, power_action, cnr, remaining_bits, params, outputs,
                 received):
    """Copies first..end-1: the actions in [-1, 1] mapped as decode_actions maps them (eta in
    [eta_min, 1], p in [0, P_max] from the layout's power source), the channel each user transmits
    on, and its received power p Gamma (``received``, (B, N))."""
    used_channel, power_w, eta = outputs.channel, outputs.power_w, outputs.eta
    num_users = channel_action.shape[1]
    # Parameters in locals, as in observe_copies.
    p = params[0]
    power_source, eta_min, eta_span, max_power_w = p.power_source, p.eta_min, p.eta_span, p.max_power_w
    for b in range(first, end):
        for n in range(num_users):
            unit_eta = min(max(continuous_action[b, n], -1.0), 1.0)
            eta[b, n] = eta_min + 0.5 * (unit_eta + 1.0) * eta_span
            if power_source == PowerSource.CONTINUOUS_ACTION:
                unit = min(max(continuous_action[b, num_users + n], -1.0), 1.0)
            elif power_source == PowerSource.POWER_AGENT:
                unit = min(max(power_action[b, n], -1.0), 1.0)
            else:
                unit = 1.0
            power_w[b, n] = 0.5 * (unit + 1.0) * max_power_w
            # Users that have finished no longer transmit (they would only add interference).
            if remaining_bits[b, n] > 0.0:
                used_channel[b, n] = channel_action[b, n]
            c = used_channel[b, n]
            received[b, n] = power_w[b, n] * cnr[b, n, c - 1] if c > 0 else 0.0


@compiled
def _deliver_and_reward(first, end, continuous_action, uav_xy_m, remaining_bits, step_count, params, outputs, sinr):
    """Copies first..end-1, from their SINR ((B, N) ``sinr``): rates, delivery, utility, the UAV move,
    the episode end (step_count incremented) and the rewards, into ``outputs``."""
    rate_bps, delivered_bits, remaining_after = outputs.rate_bps, outputs.delivered_bits, outputs.remaining_bits
    eta, quality, energy_j = outputs.eta, outputs.quality, outputs.energy_j
    user_utility, utility_weight = outputs.user_utility, outputs.utility_weight
    num_users = sinr.shape[1]
    p = params[0]  # parameters in locals, as in observe_copies
    bandwidth_hz, slot_s, inv_data_bits = p.bandwidth_hz, p.slot_s, p.inv_data_bits
    w1, w2, w3, w4 = p.quality_w1, p.quality_w2, p.quality_w3, p.quality_w4
    energy_at_full_scale_j, per_bit_utility = p.energy_at_full_scale_j, p.per_bit_utility
    quality_weight, energy_weight = p.quality_weight, p.energy_weight
    max_move_m, area_size_m, max_steps = p.max_move_m, p.area_size_m, p.max_steps
    time_reward, fail_penalty, out_of_area_penalty = p.time_reward, p.fail_penalty, p.out_of_area_penalty
    for b in range(first, end):
        utility = 0.0
        all_delivered = True
        for n in range(num_users):
            # eq. (9), log2 x = ln x / ln 2 (ln is the cheaper call); unscheduled users have rate 0.
            rate_bps[b, n] = bandwidth_hz * (math.log(1.0 + sinr[b, n]) * INV_LN2) if sinr[b, n] > 0.0 else 0.0
            delivered = min(rate_bps[b, n] * slot_s, remaining_bits[b, n])  # eq. (13)
            delivered_bits[b, n] = delivered
            remaining_after[b, n] = remaining_bits[b, n] - delivered
            all_delivered = all_delivered and remaining_after[b, n] <= 0.0
            scale = eta[b, n]
            quality[b, n] = w1 * math.log(w2 / scale + w3) + w4  # eq. (2)
            energy_j[b, n] = energy_at_full_scale_j * scale * scale  # eq. (12)
            user_utility[b, n] = quality_weight * quality[b, n] - energy_weight * energy_j[b, n]
            # per_bit: eq. (11) spread over the slots by the share of U delivered; per_slot: eq. (14).
            utility_weight[b, n] = delivered * inv_data_bits if per_bit_utility else 1.0
            utility += utility_weight[b, n] * user_utility[b, n]
        # eq. (18): move, clipped to the area; a move that would leave it is penalised (eq. 19).
        leaves = False
        for axis in range(2):
            unit_move = min(max(continuous_action[b, continuous_action.shape[1] - 2 + axis], -1.0), 1.0)
            target = uav_xy_m[b, axis] + unit_move * max_move_m
            leaves = leaves or target < 0.0 or target > area_size_m
            outputs.uav_xy_m[b, axis] = min(max(target, 0.0), area_size_m)
        outputs.out_of_area[b] = leaves
        step_count[b] += 1
        outputs.terminated[b] = all_delivered
        outputs.truncated[b] = not all_delivered and step_count[b] >= max_steps
        outputs.done[b] = all_delivered or outputs.truncated[b]
        # eqs. (16), (19): time cost + utility, r_fail when T_max ends the mission with data left.
        outputs.channel_reward[b] = time_reward + utility + fail_penalty * outputs.truncated[b]
        outputs.continuous_reward[b] = outputs.channel_reward[b] + out_of_area_penalty * leaves


@compiled
def step_copies(channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m, remaining_bits,
                step_count, fading, fading_db, fading_pos, params, obs_channel_size, obs_continuous_size):
    """One slot of every copy (the dynamics of uav_marl.env's spec) for actions that passed actions_valid.

    Args:
        channel_action: (B, N) int64 channels 0..M (0 = not scheduled).
        continuous_action: (B, C) float64 normalised continuous action (clipped to [-1, 1] here).
        power_action: (B, N) float64 power agent action ('triple'), (B, 0) otherwise.
        cnr: (B, N, M) this slot's CNR, 1/W. uav_xy_m: (B, 2), users_xy_m: (B, N, 2), m.
        remaining_bits: (B, N) bits. step_count: (B,) int64 slots so far (incremented in place).
        fading, fading_db: (B, S, N, M) fading power gains and 10 log10 of them; fading_pos: (B,)
            next slot, each < S (advanced).
        params: kernel_params(...). obs_*_size: observation lengths.

    Returns:
        (buffers, number of copies done), of which ``step_outputs`` makes the StepOutputs. Per user
        (B, N): the channel used, power W, eta, rate bit/s, delivered bits, remaining bits, quality,
        energy J, utility lambda Q - (1 - lambda) E and its weight in r_u (delivered / U with per_bit,
        1 with per_slot); the new UAV position (B, 2) m; (B,) out_of_area, terminated, truncated,
        done; (B,) rewards of the channel and of the continuous agent; the next slot's CNR (B, N, M);
        float32 observations of the channel and of the continuous agent. New arrays every step.
    """
    num_copies, num_users = channel_action.shape
    buffers = _step_buffers(num_copies, num_users, cnr, obs_channel_size, obs_continuous_size)
    outputs = step_outputs(buffers, 0)
    _step_copy_range(0, num_copies, channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m,
                     remaining_bits, step_count, fading, fading_db, fading_pos, params, outputs,
                     np.empty(channel_action.shape), np.empty(channel_action.shape))
    return buffers, np.count_nonzero(outputs.done)


@compiled_parallel
def step_copies_threaded(num_ranges, channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m,
                         remaining_bits, step_count, fading, fading_db, fading_pos, params, obs_channel_size,
                         obs_continuous_size):
    """step_copies with the copies split into ``num_ranges`` ranges stepped side by side on numba's
    threads (at most ``num_ranges`` threads work). The same numbers as step_copies: each copy is
    computed alone."""
    num_copies, num_users = channel_action.shape
    buffers = _step_buffers(num_copies, num_users, cnr, obs_channel_size, obs_continuous_size)
    received, sinr = np.empty(channel_action.shape), np.empty(channel_action.shape)  # shared: rows per range
    for part in numba.prange(num_ranges):
        _step_copy_range_of_buffers(part * num_copies // num_ranges, (part + 1) * num_copies // num_ranges,
                                    channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m,
                                    remaining_bits, step_count, fading, fading_db, fading_pos, params, buffers,
                                    received, sinr)
    return buffers, np.count_nonzero(step_outputs(buffers, 0).done)


@compiled
def _step_copy_range_of_buffers(first, end, channel_action, continuous_action, power_action, cnr, uav_xy_m,
                                users_xy_m, remaining_bits, step_count, fading, fading_db, fading_pos, params, buffers,
                                received, sinr):
    """_step_copy_range into the step's buffers: numba's threaded loops do not take a namedtuple
    (the code it generates for them does not see its class), so the StepOutputs are made here."""
    _step_copy_range(first, end, channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m,
                     remaining_bits, step_count, fading, fading_db, fading_pos, params, step_outputs(buffers, 0),
                     received, sinr)
