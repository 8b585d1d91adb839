"""Compiled step of the batched simulator: the hot path of :meth:`UAVSemComVector.step` in numba.

A step is dozens of numpy calls on arrays of a few dozen numbers, so numpy's per-call cost, not the
arithmetic, sets its speed. These kernels do the same work in one pass over the copies: they map the
normalised actions, compute the NOMA SIC SINR of eq. (8), the rates of eq. (9), the delivery of
eq. (13), the utility of eqs. (2), (11), (12) and (14), the rewards of eqs. (16) and (19), the UAV
move of eq. (18), the episode end, the next slot's CNR of eqs. (3), (4), (6), (7) and the
observations. ``uav_marl.physics`` stays the readable reference of every equation;
``tests/test_kernel.py`` checks that both give the same numbers.

Randomness: each copy's Rician fading is drawn in blocks (``UAVSemComVector._refill_fading``) from
the copy's own numpy generator by :func:`draw_power_gain_blocks`, which runs numpy's PCG64 and its
standard-normal ziggurat compiled here on the generator's own state: the same normals, in the same
order, as ``physics.rician_power_gain`` takes, hence the same numbers and generator states; the step
kernels only read the block.

Kernels are compiled on first use and cached on disk: in ``NUMBA_CACHE_DIR`` when it is set, else
next to this file, else (read-only install) in numba's per-user cache directory; where no location
is writable they are compiled again in every process.
"""

from __future__ import annotations

import ctypes
import math

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic
from numba.np.random import _constants as ziggurat  # numpy's ziggurat tables (private; numba pinned to 0.68)

from uav_marl import physics
from uav_marl.config import EnvConfig

# Where the transmit powers come from, by layout.
POWER_FROM_CONTINUOUS = 0  # 'hybrid': indices N..2N-1 of the continuous action
POWER_AT_MAXIMUM = 1  # 'ep': every user at P_max
POWER_FROM_POWER_AGENT = 2  # 'triple': the power agent's action

# Positions in the parameter vector the kernels read (one float64 array: one argument to pass).
(ETA_MIN, ETA_SPAN, MAX_POWER_W, MAX_MOVE_M, AREA_SIZE_M, TWO_OVER_AREA, HEIGHT_SQ_M2, REF_GAIN,
 NEG_HALF_PATH_LOSS_EXPONENT, INV_NOISE_POWER, CNR_DB_AT_1M, BANDWIDTH_HZ, SLOT_S, DATA_BITS, INV_DATA_BITS,
 W1, W2, W3, W4, ENERGY_AT_FULL_SCALE_J, QUALITY_WEIGHT, ENERGY_WEIGHT, TIME_REWARD, FAIL_PENALTY, OUT_OF_AREA_PENALTY,
 MAX_STEPS, PER_BIT_UTILITY, POWER_SOURCE, CNR_OBS_SCALE, CNR_OBS_OFFSET, OBSERVES_POSITIONS,
 OBSERVES_TIME, NUM_PARAMS) = range(33)
INV_LN2 = 1.0 / math.log(2.0)
INV_LN10 = 1.0 / math.log(10.0)
# Copies whose fading slot observe_copies asks the memory for ahead of use: the slots of 1024 copies
# lie a block apart (15 KiB at N = 5, M = 3), beyond what the hardware prefetcher follows, and
# waiting on them took a fifth of the step. 4 was the best of 2, 4 and 8 (benchmarked).
PREFETCH_COPIES_AHEAD = 4
CACHE_LINE_BYTES = 64
MAX_THREADS = numba.config.NUMBA_NUM_THREADS  # the size of numba's thread pool


def _compiled(function, **options):
    """numba.njit with the on-disk cache, or without it where numba finds no writable cache location."""
    try:
        return numba.njit(cache=True, **options)(function)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(**options)(function)


def _compiled_parallel(function):
    """For the kernels whose numba.prange loops run on numba's threads."""
    return _compiled(function, parallel=True)


def _compiled_inline(function):
    """For the small scalar helpers called inside the per-copy loops, inlined there by numba so that
    no call is made per copy or per user. (Helpers that take arrays are called once per range of
    copies instead: a call updates the reference count of every array it is passed, atomically.)"""
    return _compiled(function, inline="always")


def kernel_params(config: EnvConfig, power_source: int, cnr_obs_scale: float, cnr_obs_offset: float) -> np.ndarray:
    """The kernels' float64 parameter vector, each constant computed as the numpy reference computes it."""
    cfg = config
    params = np.zeros(NUM_PARAMS)
    params[ETA_MIN] = cfg.eta_min
    params[ETA_SPAN] = 1.0 - cfg.eta_min
    params[MAX_POWER_W] = cfg.max_power_w
    params[MAX_MOVE_M] = cfg.max_move_m
    params[AREA_SIZE_M] = cfg.area_size_m
    params[TWO_OVER_AREA] = 2.0 / cfg.area_size_m
    params[HEIGHT_SQ_M2] = float(cfg.uav_height_m) ** 2
    params[REF_GAIN] = cfg.ref_gain
    params[NEG_HALF_PATH_LOSS_EXPONENT] = -0.5 * float(cfg.path_loss_exponent)
    params[INV_NOISE_POWER] = 1.0 / cfg.noise_power_w
    params[CNR_DB_AT_1M] = 10.0 * math.log10(cfg.ref_gain / cfg.noise_power_w)
    params[BANDWIDTH_HZ] = cfg.bandwidth_hz
    params[SLOT_S] = cfg.slot_s
    params[DATA_BITS] = cfg.data_bits
    params[INV_DATA_BITS] = 1.0 / cfg.data_bits
    params[W1:W4 + 1] = cfg.quality_weights
    # eq. (12) is E(eta) = E(1) eta^2.
    params[ENERGY_AT_FULL_SCALE_J] = physics.computation_energy_j(1.0, *cfg.energy_args)
    params[QUALITY_WEIGHT] = cfg.quality_weight
    params[ENERGY_WEIGHT] = 1.0 - cfg.quality_weight
    params[TIME_REWARD] = -cfg.time_penalty_per_s * cfg.slot_s
    params[FAIL_PENALTY] = cfg.fail_penalty
    params[OUT_OF_AREA_PENALTY] = cfg.out_of_area_penalty
    params[MAX_STEPS] = cfg.max_steps
    params[PER_BIT_UTILITY] = cfg.utility_reward == "per_bit"
    params[POWER_SOURCE] = power_source
    params[CNR_OBS_SCALE] = cnr_obs_scale
    params[CNR_OBS_OFFSET] = cnr_obs_offset
    params[OBSERVES_POSITIONS] = cfg.observes_positions
    params[OBSERVES_TIME] = cfg.observe_time
    return params


def pcg64_state_address(rng: np.random.Generator) -> int:
    """The address of ``rng``'s PCG64 state (the 128-bit state and increment, in numpy's memory),
    which the fading draws read and advance in place. The generator must outlive every use.

    TypeError for a generator on another bit generator; RuntimeError where numpy's PCG64 keeps its
    state in a layout this module does not know (``engine="reference"`` works there).
    """
    if type(rng.bit_generator) is not np.random.PCG64:
        raise TypeError(f"fading draws: expected a Generator on numpy's PCG64 (np.random.default_rng), got "
                        f"{type(rng.bit_generator).__name__}")
    pointer = _pcg64_state_pointer(rng.bit_generator)
    if _PCG64_LOW_WORD is None or pointer is None:
        raise RuntimeError("fading draws: numpy's PCG64 state is in a layout the kernel engine does not know; "
                           "use engine='reference'")
    return pointer


def _pcg64_state_pointer(bit_generator: np.random.PCG64) -> int | None:
    """The address of the 128-bit state and increment of ``bit_generator``: the first field of the
    struct at ``bit_generator.ctypes.state_address`` (numpy's pcg64_state). numpy keeps both inside
    the generator object; None where either address lies outside it, so that nothing else is read."""
    start, end = id(bit_generator), id(bit_generator) + type(bit_generator).__basicsize__
    state_address = bit_generator.ctypes.state_address
    if not start <= state_address <= end - ctypes.sizeof(ctypes.c_void_p):
        return None
    pointer = ctypes.c_void_p.from_address(state_address).value
    return pointer if pointer is not None and start <= pointer <= end - 4 * ctypes.sizeof(ctypes.c_uint64) else None


def _pcg64_low_word() -> int | None:
    """Which 64-bit word of each 128-bit number in numpy's PCG64 state is the low one: 0 where numpy
    uses the compiler's 128-bit integer (GCC, Clang: low word first), 1 where it uses its own
    {high, low} struct (MSVC); None where the memory matches neither."""
    probe = np.random.PCG64(2023)
    pointer = _pcg64_state_pointer(probe)
    if pointer is None:
        return None
    words = list((ctypes.c_uint64 * 4).from_address(pointer))
    numbers = probe.state["state"]
    halves = [(value & (2**64 - 1), value >> 64) for value in (numbers["state"], numbers["inc"])]
    for low_word in (0, 1):
        if all(words[2 * k + low_word] == low and words[2 * k + 1 - low_word] == high
               for k, (low, high) in enumerate(halves)):
            return low_word
    return None


_PCG64_LOW_WORD = _pcg64_low_word()
_PCG64_HIGH_WORD = None if _PCG64_LOW_WORD is None else 1 - _PCG64_LOW_WORD
# PCG64's 128-bit LCG multiplier (numpy's pcg64.h, the PCG family's default).
PCG64_MULTIPLIER = (2549297995355413924 << 64) + 4865540595714422341


class _UfuncHead(ctypes.Structure):
    """The first fields of numpy's PyUFuncObject after the object header (numpy/ufuncobject.h,
    unchanged since numpy 1.x)."""
    _fields_ = [("nin", ctypes.c_int), ("nout", ctypes.c_int), ("nargs", ctypes.c_int), ("identity", ctypes.c_int),
                ("functions", ctypes.c_void_p), ("data", ctypes.c_void_p), ("ntypes", ctypes.c_int),
                ("reserved1", ctypes.c_int), ("name", ctypes.c_char_p), ("types", ctypes.c_void_p)]


_UFUNC_LOOP = ctypes.CFUNCTYPE(None, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_ssize_t),
                               ctypes.POINTER(ctypes.c_ssize_t), ctypes.c_void_p)


def _numpy_log10_loop() -> tuple[int, int]:
    """The address of numpy's own float64 inner loop of ``np.log10`` and of its data, so that the
    compiled draws can take each block's dB with numpy's log10 (SIMD, and the numbers np.log10
    gives: numba's log10 differs in the last bit for about 1 value in 5, and is slower).

    numpy has no API for its loops, so they are read from the ufunc's C struct. Before use, the
    struct's fields are checked against what ``np.log10`` says of itself (nin, nout, nargs, name, the
    type signatures), and the loop against ``np.log10`` on probe values; (0, 0) where a check fails,
    and the dB is then taken by ``np.log10`` in Python (``UAVSemComVector._update_fading_db``).
    Read once, at import: a library that replaces numpy's loops later (mkl_umath) is not followed.
    """
    ufunc = np.log10
    if not isinstance(ufunc, np.ufunc) or "d->d" not in ufunc.types:
        return 0, 0
    # The header is object.__basicsize__ long (16 bytes, 32 on free-threaded builds); the integer
    # fields are compared before any pointer among them is followed.
    head = _UfuncHead.from_address(id(ufunc) + object.__basicsize__)
    if ((head.nin, head.nout, head.nargs, head.ntypes) != (ufunc.nin, ufunc.nout, ufunc.nargs, ufunc.ntypes)
            or not head.name or not head.functions or not head.types or head.name != b"log10"):
        return 0, 0
    codes = bytes((ctypes.c_char * (2 * head.ntypes)).from_address(head.types))
    expected_codes = bytes(np.dtype(char).num for signature in ufunc.types for char in signature.split("->"))
    if codes != expected_codes:
        return 0, 0
    index = ufunc.types.index("d->d")
    loop = ctypes.c_void_p.from_address(head.functions + ctypes.sizeof(ctypes.c_void_p) * index).value
    data = ctypes.c_void_p.from_address(head.data + ctypes.sizeof(ctypes.c_void_p) * index).value if head.data else None
    probe = np.concatenate([[0.0, 5e-324, 1e-310, 1.0, 10.0, 1e300, np.inf],
                            np.random.default_rng(0).lognormal(0.0, 3.0, 4096)])
    result = np.empty_like(probe)
    _UFUNC_LOOP(loop)((ctypes.c_void_p * 2)(probe.ctypes.data, result.ctypes.data), (ctypes.c_ssize_t * 1)(probe.size),
                      (ctypes.c_ssize_t * 2)(probe.itemsize, result.itemsize), data)
    with np.errstate(divide="ignore"):
        if not np.array_equal(result, np.log10(probe)):
            return 0, 0
    return loop, data or 0


# (loop, data) addresses, passed to the draws at each call (never compiled in: they change per process).
NUMPY_LOG10_LOOP = _numpy_log10_loop()


@intrinsic
def _call_unary_loop(typingctx, loop, data, source, target, count):
    """Call the numpy ufunc inner loop at ``loop`` (``void loop(char **args, npy_intp const *dimensions,
    npy_intp const *steps, void *data)``) on ``count`` contiguous float64 at ``source``, into ``target``."""
    def codegen(context, builder, signature, args):
        loop_address, data_address, source_address, target_address, count_value = args
        byte_pointer, int64 = ir.IntType(8).as_pointer(), ir.IntType(64)
        operands = cgutils.alloca_once(builder, byte_pointer, size=2)
        builder.store(builder.inttoptr(source_address, byte_pointer), operands)
        builder.store(builder.inttoptr(target_address, byte_pointer), builder.gep(operands, [int64(1)]))
        dimensions = cgutils.alloca_once_value(builder, count_value)
        steps = cgutils.alloca_once(builder, int64, size=2)
        builder.store(int64(8), steps)
        builder.store(int64(8), builder.gep(steps, [int64(1)]))
        loop_type = ir.FunctionType(ir.VoidType(), [byte_pointer.as_pointer(), int64.as_pointer(), int64.as_pointer(),
                                                    byte_pointer])
        builder.call(builder.inttoptr(loop_address, loop_type.as_pointer()),
                     [operands, dimensions, steps, builder.inttoptr(data_address, byte_pointer)])
        return context.get_dummy_value()
    return types.void(types.uint64, types.uint64, types.uint64, types.uint64, types.int64), codegen


@_compiled_inline
def _decibels(log10_loop, log10_data, values, decibels):
    """decibels = 10 log10(values), with numpy's log10 loop (contiguous float64 arrays of one size)."""
    _call_unary_loop(log10_loop, log10_data, values.ctypes.data, decibels.ctypes.data, values.size)
    for j in range(decibels.size):
        decibels[j] = decibels[j] * 10.0


@intrinsic
def _load_word(typingctx, address, index):
    """The uint64 at ``address`` + 8 ``index`` bytes."""
    def codegen(context, builder, signature, args):
        word_pointer = builder.inttoptr(args[0], ir.IntType(64).as_pointer())
        return builder.load(builder.gep(word_pointer, [args[1]]))
    return types.uint64(types.uint64, types.int64), codegen


@intrinsic
def _store_word(typingctx, address, index, value):
    """Write the uint64 ``value`` at ``address`` + 8 ``index`` bytes."""
    def codegen(context, builder, signature, args):
        word_pointer = builder.inttoptr(args[0], ir.IntType(64).as_pointer())
        builder.store(args[2], builder.gep(word_pointer, [args[1]]))
        return context.get_dummy_value()
    return types.void(types.uint64, types.int64, types.uint64), codegen


@intrinsic
def _pcg64_next(typingctx, low, high, increment_low, increment_high):
    """One output of numpy's PCG64 from a state held in registers: state <- state * multiplier + inc
    (mod 2^128), output XSL-RR of the new state (the high and low halves xor-ed, rotated right by the
    top 6 bits). Returns (new low, new high, output)."""
    def codegen(context, builder, signature, args):
        int128, int64 = ir.IntType(128), ir.IntType(64)

        def join(low_half, high_half):
            return builder.or_(builder.zext(low_half, int128), builder.shl(builder.zext(high_half, int128), int128(64)))

        state = builder.add(builder.mul(join(args[0], args[1]), int128(PCG64_MULTIPLIER)), join(args[2], args[3]))
        new_low = builder.trunc(state, int64)
        new_high = builder.trunc(builder.lshr(state, int128(64)), int64)
        rotation = builder.trunc(builder.lshr(state, int128(122)), int64)
        mixed = builder.xor(new_high, new_low)
        rotated = builder.or_(builder.lshr(mixed, rotation), builder.shl(mixed, builder.and_(builder.neg(rotation),
                                                                                              int64(63))))
        return context.make_tuple(builder, signature.return_type, [new_low, new_high, rotated])
    return types.UniTuple(types.uint64, 3)(types.uint64, types.uint64, types.uint64, types.uint64), codegen


@_compiled_inline
def _load_pcg64_state(address):
    """The PCG64 state at ``address`` (``pcg64_state_address``) as (low, high, increment low,
    increment high) 64-bit words, whichever order numpy keeps them in."""
    return (_load_word(address, _PCG64_LOW_WORD), _load_word(address, _PCG64_HIGH_WORD),
            _load_word(address, 2 + _PCG64_LOW_WORD), _load_word(address, 2 + _PCG64_HIGH_WORD))


@_compiled_inline
def _store_pcg64_state(address, low, high):
    """Write the advanced state (its low and high words) back to the PCG64 at ``address``; the
    increment does not change."""
    _store_word(address, _PCG64_LOW_WORD, low)
    _store_word(address, _PCG64_HIGH_WORD, high)


@_compiled_inline
def _pcg64_next_double(low, high, increment_low, increment_high):
    """numpy's PCG64 double in [0, 1): the top 53 bits of an output. Returns (new low, new high, u)."""
    low, high, bits = _pcg64_next(low, high, increment_low, increment_high)
    return low, high, (bits >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@_compiled_inline
def _standard_normal(low, high, increment_low, increment_high):
    """numpy's Generator.standard_normal on PCG64 (its ziggurat, with numpy's tables as numba keeps
    them, and the same wedge and tail tests): the same value and the same outputs taken. The state
    stays in registers, where numba's Generator calls numpy's bit generator through a pointer and
    keeps the state in memory. Returns (new low, new high, x)."""
    while True:
        low, high, bits = _pcg64_next(low, high, increment_low, increment_high)
        layer = bits & 0xff
        bits >>= 8
        magnitude = (bits >> 1) & 0x000fffffffffffff
        x = magnitude * ziggurat.wi_double[layer]
        if bits & 0x1:
            x = -x
        if magnitude < ziggurat.ki_double[layer]:
            return low, high, x
        if layer == 0:  # the tail beyond r, by Marsaglia's exponential rejection
            while True:
                low, high, u = _pcg64_next_double(low, high, increment_low, increment_high)
                xx = -ziggurat.ziggurat_nor_inv_r * np.log1p(-u)
                low, high, u = _pcg64_next_double(low, high, increment_low, increment_high)
                yy = -np.log1p(-u)
                if yy + yy > xx * xx:
                    tail = ziggurat.ziggurat_nor_r + xx
                    return low, high, (-tail if (magnitude >> 8) & 0x1 else tail)
        else:  # the wedge of the layer, against the density
            low, high, u = _pcg64_next_double(low, high, increment_low, increment_high)
            if ((ziggurat.fi_double[layer - 1] - ziggurat.fi_double[layer]) * u + ziggurat.fi_double[layer]
                    < np.exp(-0.5 * x * x)):
                return low, high, x


@_compiled_inline
def _draw_block_pair(address_a, values_a, address_b, values_b, paired, los_amplitude, scatter_scale):
    """|g|^2 of eq. (5) into ``values_a`` from the generator at ``address_a`` and, when ``paired``, into
    ``values_b`` from the one at ``address_b``, side by side: one generator's steps wait on each other
    (a 128-bit multiply each), two interleave. Per generator, 2 normals a value, all the x's of the
    block before all its y's, as physics.rician_power_gain takes them."""
    low_a, high_a, inc_low_a, inc_high_a = _load_pcg64_state(address_a)
    low_b, high_b, inc_low_b, inc_high_b = _load_pcg64_state(address_b)
    for j in range(values_a.size):
        low_a, high_a, normal = _standard_normal(low_a, high_a, inc_low_a, inc_high_a)
        x = normal * scatter_scale + los_amplitude
        values_a[j] = x * x
        if paired:
            low_b, high_b, normal = _standard_normal(low_b, high_b, inc_low_b, inc_high_b)
            x = normal * scatter_scale + los_amplitude
            values_b[j] = x * x
    for j in range(values_a.size):
        low_a, high_a, normal = _standard_normal(low_a, high_a, inc_low_a, inc_high_a)
        y = normal * scatter_scale
        values_a[j] = values_a[j] + y * y
        if paired:
            low_b, high_b, normal = _standard_normal(low_b, high_b, inc_low_b, inc_high_b)
            y = normal * scatter_scale
            values_b[j] = values_b[j] + y * y
    _store_pcg64_state(address_a, low_a, high_a)
    if paired:
        _store_pcg64_state(address_b, low_b, high_b)


@_compiled
def draw_power_gain_blocks(state_addresses, copies, first, end, los_amplitude, scatter_scale, fading, fading_db,
                           log10_loop, log10_data):
    """A new fading block for copies ``copies[first:end]``: ``fading[c]`` filled with |g|^2 of eq. (5)
    drawn from copy c's generator, the numbers and the generator state after of
    ``physics.rician_power_gain(rng, fading[c].shape, K)``, in about 3 ns per normal (numpy's
    ``standard_normal`` takes 11-13 ns). Two copies are drawn side by side; their dB follows while
    the blocks are in the cache.

    state_addresses: (B,) uint64 ``pcg64_state_address`` of each copy's generator (advanced).
    copies: (K,) distinct int copy indices. los_amplitude, scatter_scale: ``physics.rician_amplitudes(K)``.
    fading, fading_db: (B, S, N, M) C-contiguous blocks and their 10 log10 (rows of ``copies[first:end]``
    written; fading_db only where log10_loop is not 0). log10_loop, log10_data: ``NUMPY_LOG10_LOOP``.
    """
    for j in range(first, end, 2):
        paired = j + 1 < end
        copy, partner = copies[j], copies[j + 1] if paired else copies[j]
        _draw_block_pair(state_addresses[copy], fading[copy].reshape(-1), state_addresses[partner],
                         fading[partner].reshape(-1), paired, los_amplitude, scatter_scale)
        if log10_loop:
            _decibels(log10_loop, log10_data, fading[copy].reshape(-1), fading_db[copy].reshape(-1))
            if paired:
                _decibels(log10_loop, log10_data, fading[partner].reshape(-1), fading_db[partner].reshape(-1))


@_compiled_parallel
def draw_power_gain_blocks_threaded(num_ranges, state_addresses, copies, los_amplitude, scatter_scale, fading,
                                    fading_db, log10_loop, log10_data):
    """draw_power_gain_blocks for all of ``copies``, split into ``num_ranges`` ranges drawn side by
    side on numba's threads; each copy from its own generator, so the numbers are those of one thread."""
    count = copies.shape[0]
    for part in numba.prange(num_ranges):
        draw_power_gain_blocks(state_addresses, copies, part * count // num_ranges, (part + 1) * count // num_ranges,
                               los_amplitude, scatter_scale, fading, fading_db, log10_loop, log10_data)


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


@_compiled_inline
def _prefetch_slot(gains_address, decibels_address, offset_bytes, slot_bytes):
    """Prefetch one slot of a copy's fading block and of its dB block (byte offset into both)."""
    for line in range(0, slot_bytes + CACHE_LINE_BYTES - 1, CACHE_LINE_BYTES):
        _prefetch(gains_address + offset_bytes + line)
        _prefetch(decibels_address + offset_bytes + line)


@_compiled_inline
def _decoded_before(power_a: float, received_a: float, power_b: float, received_b: float) -> bool:
    """SIC order of eq. (8): higher transmit power first, then higher received power (then lower index)."""
    return power_a > power_b or (power_a == power_b and received_a > received_b)


@_compiled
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


@_compiled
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
    # output array (which the compiler cannot prove does not alias params); about 4% of the kernel.
    data_bits, height_sq_m2, ref_gain = params[DATA_BITS], params[HEIGHT_SQ_M2], params[REF_GAIN]
    neg_half_path_loss_exponent, inv_noise_power = params[NEG_HALF_PATH_LOSS_EXPONENT], params[INV_NOISE_POWER]
    cnr_db_at_1m, cnr_obs_scale, cnr_obs_offset = params[CNR_DB_AT_1M], params[CNR_OBS_SCALE], params[CNR_OBS_OFFSET]
    max_steps, two_over_area = params[MAX_STEPS], params[TWO_OVER_AREA]
    observes_time, observes_positions = params[OBSERVES_TIME], params[OBSERVES_POSITIONS]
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
        elapsed = step_count[b] / max_steps
        if observes_time:
            obs_channel[b, k] = elapsed
        for axis in range(2):
            obs_continuous[b, k + axis] = uav_xy_m[b, axis] * two_over_area - 1.0
        k += 2
        if observes_positions:
            for n in range(num_users):
                for axis in range(2):
                    obs_continuous[b, k] = users_xy_m[b, n, axis] * two_over_area - 1.0
                    k += 1
        if observes_time:
            obs_continuous[b, k] = elapsed


@_compiled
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


@_compiled
def _step_outputs(num_copies, num_users, cnr, obs_channel_size, obs_continuous_size):
    """The arrays step_copies returns, allocated (used_channel zeroed: unscheduled unless set)."""
    shape = (num_copies, num_users)
    return (np.zeros(shape, np.int64), np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape),
            np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape), np.empty(shape),
            np.empty((num_copies, 2)), np.zeros(num_copies, np.bool_), np.zeros(num_copies, np.bool_),
            np.zeros(num_copies, np.bool_), np.empty(num_copies), np.empty(num_copies), np.empty_like(cnr),
            np.empty((num_copies, obs_channel_size), np.float32),
            np.empty((num_copies, obs_continuous_size), np.float32))


@_compiled
def _step_copy_range(first, end, channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m,
                     remaining_bits, step_count, fading, fading_db, fading_pos, params, outputs, received, sinr):
    """Copies first..end-1 of step_copies, written into ``outputs`` (a _step_outputs tuple); received
    and sinr: (B, N) scratch, rows first..end-1 used. Every copy is computed alone, so splitting the
    copies into ranges changes no number. Each part is a loop over the range, and the helpers are
    called once per range, not per copy: a call updates the reference count of each array it is
    passed with atomic instructions, which took a quarter of the step's time when the helpers were
    called per copy."""
    (used_channel, power_w, eta, rate_bps, delivered_bits, remaining_after, quality, energy_j, user_utility,
     utility_weight, uav_after, out_of_area, terminated, truncated, channel_reward, continuous_reward, next_cnr,
     obs_channel, obs_continuous) = outputs
    num_users = channel_action.shape[1]
    num_channels = cnr.shape[2]
    power_source = int(params[POWER_SOURCE])
    # Parameters in locals, as in observe_copies.
    eta_min, eta_span, max_power_w = params[ETA_MIN], params[ETA_SPAN], params[MAX_POWER_W]
    bandwidth_hz, slot_s, inv_data_bits = params[BANDWIDTH_HZ], params[SLOT_S], params[INV_DATA_BITS]
    w1, w2, w3, w4 = params[W1], params[W2], params[W3], params[W4]
    energy_at_full_scale_j, per_bit_utility = params[ENERGY_AT_FULL_SCALE_J], params[PER_BIT_UTILITY]
    quality_weight, energy_weight = params[QUALITY_WEIGHT], params[ENERGY_WEIGHT]
    max_move_m, area_size_m, max_steps = params[MAX_MOVE_M], params[AREA_SIZE_M], params[MAX_STEPS]
    time_reward, fail_penalty = params[TIME_REWARD], params[FAIL_PENALTY]
    out_of_area_penalty = params[OUT_OF_AREA_PENALTY]
    for b in range(first, end):
        # Action mapping (decode_actions): [-1, 1] -> eta in [eta_min, 1], p in [0, P_max], move in m.
        for n in range(num_users):
            unit_eta = min(max(continuous_action[b, n], -1.0), 1.0)
            eta[b, n] = eta_min + 0.5 * (unit_eta + 1.0) * eta_span
            if power_source == POWER_FROM_CONTINUOUS:
                unit = min(max(continuous_action[b, num_users + n], -1.0), 1.0)
            elif power_source == POWER_FROM_POWER_AGENT:
                unit = min(max(power_action[b, n], -1.0), 1.0)
            else:
                unit = 1.0
            power_w[b, n] = 0.5 * (unit + 1.0) * max_power_w
            # Users that have finished no longer transmit (they would only add interference).
            if remaining_bits[b, n] > 0.0:
                used_channel[b, n] = channel_action[b, n]
            c = used_channel[b, n]
            received[b, n] = power_w[b, n] * cnr[b, n, c - 1] if c > 0 else 0.0
    _noma_sinr_of_copies(first, end, power_w, received, used_channel, num_channels, sinr)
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
            uav_after[b, axis] = min(max(target, 0.0), area_size_m)
        out_of_area[b] = leaves
        step_count[b] += 1
        terminated[b] = all_delivered
        truncated[b] = not all_delivered and step_count[b] >= max_steps
        # eqs. (16), (19): time cost + utility, r_fail when T_max ends the mission with data left.
        channel_reward[b] = time_reward + utility + fail_penalty * truncated[b]
        continuous_reward[b] = channel_reward[b] + out_of_area_penalty * leaves
    observe_copies(np.arange(first, end), fading, fading_db, fading_pos, uav_after, users_xy_m, remaining_after,
                   step_count, params, next_cnr, obs_channel, obs_continuous)


@_compiled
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
        Per-user (B, N) arrays: channel used, power W, eta, rate bit/s, delivered bits, remaining
        bits, quality, energy J, utility lambda Q - (1 - lambda) E and its weight in r_u (delivered / U
        with per_bit, 1 with per_slot); the new UAV position (B, 2) m; (B,) out_of_area, terminated,
        truncated; (B,) rewards of the channel and of the continuous agent; the next slot's CNR
        (B, N, M); float32 observations of the channel and of the continuous agent.
    """
    num_copies, num_users = channel_action.shape
    outputs = _step_outputs(num_copies, num_users, cnr, obs_channel_size, obs_continuous_size)
    _step_copy_range(0, num_copies, channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m,
                     remaining_bits, step_count, fading, fading_db, fading_pos, params, outputs,
                     np.empty(channel_action.shape), np.empty(channel_action.shape))
    return outputs


@_compiled_parallel
def step_copies_threaded(num_ranges, channel_action, continuous_action, power_action, cnr, uav_xy_m, users_xy_m,
                         remaining_bits, step_count, fading, fading_db, fading_pos, params, obs_channel_size,
                         obs_continuous_size):
    """step_copies with the copies split into ``num_ranges`` ranges stepped side by side on numba's
    threads (at most ``num_ranges`` threads work). The same numbers as step_copies: each copy is
    computed alone."""
    num_copies, num_users = channel_action.shape
    outputs = _step_outputs(num_copies, num_users, cnr, obs_channel_size, obs_continuous_size)
    received, sinr = np.empty(channel_action.shape), np.empty(channel_action.shape)  # shared: rows per range
    for part in numba.prange(num_ranges):
        _step_copy_range(part * num_copies // num_ranges, (part + 1) * num_copies // num_ranges, channel_action,
                         continuous_action, power_action, cnr, uav_xy_m, users_xy_m, remaining_bits, step_count,
                         fading, fading_db, fading_pos, params, outputs, received, sinr)
    return outputs
