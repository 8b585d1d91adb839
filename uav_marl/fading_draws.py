"""Compiled fading draws: each copy's block of Rician power gains |g|^2 (eq. 5), drawn from the
copy's own numpy Generator in numba.

The draws call numba's ``Generator.standard_normal`` (numpy's ziggurat on the same bit generator)
in the order in which ``physics.rician_power_gain`` takes the normals, so they give its numbers and
leave the generators in its states. That numba's normals are numpy's is checked once per process
(:func:`compiled_draws_match_numpy`); where they are not, ``UAVSemComVector`` draws with numpy
instead, the same numbers. The draws also take each block's dB, 10 log10 |g|^2 (what the kernel's
observations read), where numba's log10 gives numpy's numbers (checked once per process as well,
:func:`compiled_decibels_match_numpy`: numpy's log10 is its own SIMD code on some processors);
elsewhere the simulator takes it with ``np.log10``.
"""

from __future__ import annotations

import functools
import math

import numba
import numba.typed
import numpy as np

from uav_marl import physics
from uav_marl.jit import compiled, compiled_inline, compiled_parallel


@compiled_inline
def _fill_power_gain(rng, los_amplitude, scatter_scale, values):
    """|g|^2 of eq. (5) into the flat array ``values`` from the numpy Generator ``rng``: 2 normals a
    value, all the x's before all the y's, the order in which physics.rician_power_gain takes them."""
    for j in range(values.size):
        x = rng.standard_normal() * scatter_scale + los_amplitude
        values[j] = x * x
    for j in range(values.size):
        y = rng.standard_normal() * scatter_scale
        values[j] = values[j] + y * y


@compiled_inline
def _fill_decibels(values, decibels):
    """decibels = 10 log10(values), flat arrays of one size (-inf where a value is 0)."""
    for j in range(values.size):
        decibels[j] = 10.0 * math.log10(values[j])


@compiled
def draw_power_gain_block(rng, los_amplitude, scatter_scale, block, block_db, with_decibels):
    """Fill ``block`` (a C-contiguous float64 array of any shape) with |g|^2 drawn from the numpy
    Generator ``rng``: the numbers, and the generator state after, of
    ``physics.rician_power_gain(rng, block.shape, K)`` wherever ``compiled_draws_match_numpy()``;
    and ``block_db`` (the same shape) with 10 log10 of them when ``with_decibels``.

    los_amplitude, scatter_scale: ``physics.rician_amplitudes(K)``.
    """
    _fill_power_gain(rng, los_amplitude, scatter_scale, block.reshape(-1))
    if with_decibels:
        _fill_decibels(block.reshape(-1), block_db.reshape(-1))


@compiled
def draw_power_gain_blocks(rngs, copies, first, end, los_amplitude, scatter_scale, fading, fading_db, with_decibels):
    """draw_power_gain_block for copies ``copies[first:end]``: ``fading[c]`` (and ``fading_db[c]``)
    from ``rngs[c]`` (a ``generator_list``), in one call (passing a Generator to a compiled function
    costs more than drawing a block).

    copies: (K,) distinct int copy indices. fading, fading_db: (B, S, N, M) C-contiguous blocks
    (rows of ``copies[first:end]`` written).
    """
    for j in range(first, end):
        copy = copies[j]
        _fill_power_gain(rngs[copy], los_amplitude, scatter_scale, fading[copy].reshape(-1))
        if with_decibels:
            _fill_decibels(fading[copy].reshape(-1), fading_db[copy].reshape(-1))


@compiled_parallel
def draw_power_gain_blocks_threaded(num_ranges, rngs, copies, los_amplitude, scatter_scale, fading, fading_db,
                                    with_decibels):
    """draw_power_gain_blocks for all of ``copies``, split into ``num_ranges`` ranges drawn side by
    side on numba's threads; each copy from its own generator, so the numbers are those of one thread."""
    count = copies.shape[0]
    for part in numba.prange(num_ranges):
        draw_power_gain_blocks(rngs, copies, part * count // num_ranges, (part + 1) * count // num_ranges,
                               los_amplitude, scatter_scale, fading, fading_db, with_decibels)


def generator_list(rngs: list[np.random.Generator]) -> numba.typed.List:
    """The generators as the numba list that draw_power_gain_blocks takes (it refers to the same
    generators: drawing advances them)."""
    return numba.typed.List(rngs)


# Probe draws of compiled_draws_match_numpy: (seed, block shape, K), 0.1M normals in all, so that
# the ziggurat's wedge and tail branches are met as well as its common path.
DRAW_PROBES = ((0, (128, 5, 3), 10.0), (1, (64, 16, 16), 0.0), (2, (1, 1, 1), 1e4), (3, (512, 8, 8), 3.0))


@functools.cache
def compiled_draws_match_numpy() -> bool:
    """Whether numba's ``Generator.standard_normal`` gives numpy's numbers here, checked once per
    process on probe draws: the compiled fading draws rest on it (numba follows numpy's ziggurat on
    the same bit generator, which numpy may change in a feature release). Where it does not, the
    simulator draws the fading with numpy in Python (``physics.rician_power_gain``), the same numbers."""
    return draws_match_reference(DRAW_PROBES)


def draws_match_reference(probes: tuple[tuple[int, tuple[int, ...], float], ...]) -> bool:
    """Whether draw_power_gain_block gives physics.rician_power_gain's blocks and leaves the generator
    in the same state, for each (seed, shape, K) of ``probes``."""
    for seed, shape, k_factor in probes:
        compiled, reference = np.random.default_rng(seed), np.random.default_rng(seed)
        block = np.empty(shape)
        draw_power_gain_block(compiled, *physics.rician_amplitudes(k_factor), block, block, False)
        if (not np.array_equal(block, physics.rician_power_gain(reference, shape, k_factor))
                or compiled.bit_generator.state != reference.bit_generator.state):
            return False
    return True


@functools.cache
def compiled_decibels_match_numpy() -> bool:
    """Whether the compiled draws' dB (10 log10 in numba, the C library's log10) are numpy's
    ``10.0 * np.log10`` here, checked once per process on the probe draws' blocks and on zero,
    subnormal, tiny, huge and infinite gains. numpy runs its own log10 on some processors (SIMD, not
    always the same last bit); where the check fails the simulator takes the dB with ``np.log10``."""
    blocks = [physics.rician_power_gain(np.random.default_rng(seed), shape, k_factor)
              for seed, shape, k_factor in DRAW_PROBES]
    special = np.array([0.0, 5e-324, 1e-310, 1e-300, 1e-30, 0.1, 1.0, 10.0, 1e30, 1e300, np.inf])
    return decibels_match_reference(np.concatenate([block.reshape(-1) for block in blocks] + [special]))


def decibels_match_reference(values: np.ndarray) -> bool:
    """Whether the compiled draws' dB of the gains ``values`` (a flat float64 array) equal
    ``10.0 * np.log10(values)``, bit for bit."""
    decibels = np.empty_like(values)
    draw_decibels(values, decibels)
    with np.errstate(divide="ignore"):
        return bool(np.array_equal(decibels, 10.0 * np.log10(values)))


@compiled
def draw_decibels(values, decibels):
    """decibels = 10 log10(values) as the compiled draws take it (flat float64 arrays of one size)."""
    _fill_decibels(values, decibels)
