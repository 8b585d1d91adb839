"""uav_marl.physics against independent computations: explicit loops and hand-worked values."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uav_marl import physics
from uav_marl.config import EnvConfig

DEFAULTS = EnvConfig()
WEIGHTS = DEFAULTS.quality_weights
ENERGY_ARGS = (DEFAULTS.latent_size, DEFAULTS.enc_coeff, DEFAULTS.enc_freq_hz, DEFAULTS.enc_cycles,
               DEFAULTS.dec_coeff, DEFAULTS.dec_freq_hz, DEFAULTS.dec_cycles)


# Distance and large-scale gain --------------------------------------------------------------------
def test_distance_hand_value():
    # 3-4-5 triangle on the ground, H = 100: sqrt(30^2 + 40^2 + 100^2) = sqrt(12500).
    d = physics.distance_m(np.array([10.0, 20.0]), np.array([[40.0, 60.0], [10.0, 20.0]]), 100.0)
    assert d.shape == (2,)
    assert d[0] == pytest.approx(math.sqrt(12500.0))
    assert d[1] == pytest.approx(100.0)  # directly overhead: the height


def test_distance_batched_against_loops():
    rng = np.random.default_rng(1)
    uav = rng.uniform(0, 200, size=(3, 2, 2))
    users = rng.uniform(0, 200, size=(3, 2, 5, 2))
    d = physics.distance_m(uav, users, 75.0)
    assert d.shape == (3, 2, 5)
    for a, b, n in itertools.product(range(3), range(2), range(5)):
        dx = users[a, b, n, 0] - uav[a, b, 0]
        dy = users[a, b, n, 1] - uav[a, b, 1]
        assert d[a, b, n] == pytest.approx(math.sqrt(dx * dx + dy * dy + 75.0**2), rel=1e-12)


def test_large_scale_gain_hand_values_and_batch():
    # beta0 = -40 dB = 1e-4; at 100 m with alpha = 2: 1e-4 * 1e-4 = 1e-8.
    assert physics.large_scale_gain(np.array(100.0), 1e-4, 2.0) == pytest.approx(1e-8, rel=1e-12)
    assert physics.large_scale_gain(np.array(10.0), 1e-3, 3.0) == pytest.approx(1e-6, rel=1e-12)
    d = np.random.default_rng(2).uniform(1, 400, size=(4, 3, 6))
    beta = physics.large_scale_gain(d, 2e-5, 2.7)
    assert beta.shape == d.shape
    for idx in np.ndindex(d.shape):
        assert beta[idx] == pytest.approx(2e-5 / d[idx] ** 2.7, rel=1e-12)


# Rician fading -------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [0.0, 1.0, 10.0])
def test_rician_fading_statistics(k):
    g = physics.rician_fading(np.random.default_rng(123), (400_000,), k)
    assert g.shape == (400_000,)
    assert np.iscomplexobj(g)
    power = g.real**2 + g.imag**2
    m2, m4 = power.mean(), (power**2).mean()
    # E|g|^2 = K/(K+1) + 1/(K+1) = 1.
    assert m2 == pytest.approx(1.0, abs=0.01)
    # Rice moments with nu^2 = K/(K+1) (the LoS magnitude squared) and 2 s^2 = 1/(K+1):
    # E|g|^4 = nu^4 + 4 nu^2 (2 s^2) + 2 (2 s^2)^2 = (K^2 + 4K + 2) / (K+1)^2.
    assert m4 == pytest.approx((k * k + 4 * k + 2) / (k + 1) ** 2, rel=0.02)
    # Moment estimate of the LoS mean magnitude: nu^4 = 2 (E|g|^2)^2 - E|g|^4.
    nu = max(2 * m2 * m2 - m4, 0.0) ** 0.25
    assert nu == pytest.approx(math.sqrt(k / (k + 1)), abs=0.05)
    # Uniform LoS phase and circular scattering: E g = 0 and E g^2 = 0.
    assert abs(g.mean()) < 0.01
    assert abs((g * g).mean()) < 0.01


def test_rician_fading_large_k_is_unit_modulus():
    g = physics.rician_fading(np.random.default_rng(0), (10_000,), 1e8)
    assert np.allclose(np.abs(g), 1.0, atol=1e-3)
    # The LoS phase is uniform over the circle: each quadrant holds about a quarter of the draws.
    quadrant = (g.real > 0).astype(int) * 2 + (g.imag > 0)
    assert np.all(np.abs(np.bincount(quadrant, minlength=4) / g.size - 0.25) < 0.02)


def test_rayleigh_power_is_exponential():
    g = physics.rician_fading(np.random.default_rng(5), (200_000,), 0.0)
    power = np.abs(g) ** 2
    assert np.mean(power > 1.0) == pytest.approx(math.exp(-1.0), abs=0.005)
    assert np.mean(power > 2.0) == pytest.approx(math.exp(-2.0), abs=0.005)


def test_rician_fading_reproducible_and_shaped():
    a = physics.rician_fading(np.random.default_rng(7), (2, 3, 5, 4), 10.0)
    b = physics.rician_fading(np.random.default_rng(7), (2, 3, 5, 4), 10.0)
    c = physics.rician_fading(np.random.default_rng(8), (2, 3, 5, 4), 10.0)
    assert a.shape == (2, 3, 5, 4)
    np.testing.assert_array_equal(a, b)
    assert not np.any(a == c)


# CNR -----------------------------------------------------------------------------------------------
def test_cnr_hand_value_and_loops():
    # beta = 1e-8, |g| = 1, sigma^2 = 5e-8: Gamma = 0.2 per W.
    cnr = physics.channel_to_noise_ratio(np.array([1e-8]), np.array([[1.0 + 0j, 0.6 + 0.8j]]), 5e-8)
    np.testing.assert_allclose(cnr, [[0.2, 0.2]], rtol=1e-12)
    rng = np.random.default_rng(3)
    beta = rng.uniform(1e-9, 1e-7, size=(2, 4, 5))
    fading = rng.standard_normal((2, 4, 5, 3)) + 1j * rng.standard_normal((2, 4, 5, 3))
    cnr = physics.channel_to_noise_ratio(beta, fading, 3e-8)
    assert cnr.shape == (2, 4, 5, 3)
    for a, b, n, m in itertools.product(range(2), range(4), range(5), range(3)):
        h = math.sqrt(beta[a, b, n]) * fading[a, b, n, m]  # eq. (3)
        assert cnr[a, b, n, m] == pytest.approx(abs(h) ** 2 / 3e-8, rel=1e-12)


# NOMA SINR -----------------------------------------------------------------------------------------
def reference_sinr(power, cnr, channel):
    """SIC by explicit loops: per channel, decode by (power desc, received desc, index asc)."""
    n_users = len(power)
    sinr = [0.0] * n_users
    for m in set(int(c) for c in channel) - {0}:
        users = [n for n in range(n_users) if channel[n] == m]
        received = {n: power[n] * cnr[n][m - 1] for n in users}
        order = sorted(users, key=lambda n: (-power[n], -received[n], n))
        for rank, n in enumerate(order):
            interference = sum(received[i] for i in order[rank + 1:])
            sinr[n] = received[n] / (1.0 + interference)
    return sinr


def test_noma_two_users_hand_values():
    # User 1 (index 1) has the higher power: decoded first, sees user 0 as interference.
    power = np.array([1.0, 2.0])
    cnr = np.array([[2.0], [1.0]])
    sinr = physics.noma_sinr(power, cnr, np.array([1, 1]))
    np.testing.assert_allclose(sinr, [2.0 / 1.0, 2.0 / (1.0 + 2.0)])
    # Different channels: no interference at all.
    cnr2 = np.array([[2.0, 9.0], [9.0, 1.0]])
    np.testing.assert_allclose(physics.noma_sinr(power, cnr2, np.array([1, 2])), [2.0, 2.0])


def test_noma_ties_broken_by_received_power_then_index():
    # Equal powers: the higher received power p*Gamma is decoded first.
    sinr = physics.noma_sinr(np.array([1.0, 1.0]), np.array([[1.0], [3.0]]), np.array([1, 1]))
    np.testing.assert_allclose(sinr, [1.0, 3.0 / 2.0])
    # Equal powers and equal received power: the lower index is decoded first.
    sinr = physics.noma_sinr(np.array([2.0, 2.0, 2.0]), np.array([[1.5], [1.5], [1.5]]), np.array([1, 1, 1]))
    np.testing.assert_allclose(sinr, [3.0 / 7.0, 3.0 / 4.0, 3.0])


def test_noma_unscheduled_users_get_zero_and_do_not_interfere():
    power = np.array([5.0, 5.0, 1.0])
    cnr = np.array([[4.0, 4.0], [8.0, 8.0], [2.0, 2.0]])
    sinr = physics.noma_sinr(power, cnr, np.array([0, 2, 2]))
    assert sinr[0] == 0.0
    np.testing.assert_allclose(sinr[1:], [40.0 / (1.0 + 2.0), 2.0])
    assert np.all(physics.noma_sinr(power, cnr, np.zeros(3, dtype=int)) == 0.0)


def test_noma_uses_the_column_of_the_chosen_channel():
    cnr = np.array([[1.0, 10.0, 100.0]])
    for m in (1, 2, 3):
        assert physics.noma_sinr(np.array([1.0]), cnr, np.array([m]))[0] == pytest.approx(cnr[0, m - 1])


power_levels = st.sampled_from([0.0, 0.5, 1.0, 2.5, 5.0])
gain_levels = st.sampled_from([0.1, 0.4, 1.0, 2.0, 10.0])


@settings(max_examples=60, deadline=None)
@given(data=st.data(), n=st.integers(1, 7), m=st.integers(1, 4))
def test_noma_matches_reference_with_ties(data, n, m):
    # Small value sets make power ties and received-power ties frequent.
    power = data.draw(st.lists(power_levels, min_size=n, max_size=n))
    cnr = data.draw(st.lists(st.lists(gain_levels, min_size=m, max_size=m), min_size=n, max_size=n))
    channel = data.draw(st.lists(st.integers(0, m), min_size=n, max_size=n))
    sinr = physics.noma_sinr(np.array(power), np.array(cnr), np.array(channel))
    np.testing.assert_allclose(sinr, reference_sinr(power, cnr, channel), rtol=1e-12, atol=0)


def test_noma_batched_against_reference():
    rng = np.random.default_rng(11)
    shape = (3, 4)
    power = rng.choice([0.0, 1.0, 2.0, 5.0], size=(*shape, 6))
    cnr = rng.uniform(0.1, 5.0, size=(*shape, 6, 3))
    channel = rng.integers(0, 4, size=(*shape, 6))
    sinr = physics.noma_sinr(power, cnr, channel)
    assert sinr.shape == (*shape, 6)
    for idx in np.ndindex(shape):
        np.testing.assert_allclose(sinr[idx], reference_sinr(list(power[idx]), cnr[idx].tolist(),
                                                             list(channel[idx])), rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(data=st.data(), n=st.integers(1, 8), m=st.integers(1, 4))
def test_noma_sum_rate_identity(data, n, m):
    """SIC rates of one channel sum to B log2(1 + sum of p * Gamma) of that channel."""
    power = np.array(data.draw(st.lists(st.floats(0.0, 5.0), min_size=n, max_size=n)))
    cnr = np.array(data.draw(st.lists(st.lists(st.floats(1e-3, 1e3), min_size=m, max_size=m),
                                      min_size=n, max_size=n)))
    channel = np.array(data.draw(st.lists(st.integers(0, m), min_size=n, max_size=n)))
    bandwidth = 5e6
    rate = physics.rate_bps(physics.noma_sinr(power, cnr, channel), bandwidth)
    for c in range(1, m + 1):
        members = np.flatnonzero(channel == c)
        total = sum(power[i] * cnr[i, c - 1] for i in members)
        assert rate[members].sum() == pytest.approx(bandwidth * math.log2(1.0 + total), rel=1e-9, abs=1e-6)
    assert np.all(rate[channel == 0] == 0.0)


# Rate, quality, energy -----------------------------------------------------------------------------
def test_rate_hand_values():
    np.testing.assert_allclose(physics.rate_bps(np.array([0.0, 1.0, 3.0, 7.0]), 5e6), [0.0, 5e6, 10e6, 15e6])
    sinr = np.random.default_rng(4).uniform(0, 100, size=(2, 3, 4))
    rate = physics.rate_bps(sinr, 2e6)
    assert rate.shape == sinr.shape
    for idx in np.ndindex(sinr.shape):
        assert rate[idx] == pytest.approx(2e6 * math.log2(1 + sinr[idx]), rel=1e-12)


def test_quality_hand_values():
    # Q(1) = -0.0815 ln(10.7192 - 0.7957) + 1.0918 = 0.90476...
    assert float(physics.reconstruction_quality(np.array(1.0), WEIGHTS)) == pytest.approx(0.9048, abs=1e-4)
    assert float(physics.reconstruction_quality(np.array(1.0), WEIGHTS)) == pytest.approx(
        -0.0815 * math.log(9.9235) + 1.0918, rel=1e-12)
    # Q(0.05) = -0.0815 ln(214.384 - 0.7957) + 1.0918 = 0.6546...
    assert float(physics.reconstruction_quality(np.array(0.05), WEIGHTS)) == pytest.approx(0.6546, abs=1e-4)
    eta = np.linspace(0.05, 1.0, 24).reshape(2, 3, 4)
    q = physics.reconstruction_quality(eta, WEIGHTS)
    assert q.shape == eta.shape
    for idx in np.ndindex(eta.shape):
        assert q[idx] == pytest.approx(WEIGHTS[0] * math.log(WEIGHTS[1] / eta[idx] + WEIGHTS[2]) + WEIGHTS[3])
    assert np.all(np.diff(q.ravel()) > 0)  # bigger models reconstruct better


def test_energy_hand_values():
    # E(1) = 512 * 1e-26 * (1e8)^2 * (0.65e6 + 3.25e6) = 0.19968 J.
    assert float(physics.computation_energy_j(np.array(1.0), *ENERGY_ARGS)) == pytest.approx(0.1997, abs=1e-4)
    assert float(physics.computation_energy_j(np.array(1.0), *ENERGY_ARGS)) == pytest.approx(0.19968, rel=1e-12)
    # Encoder and decoder terms are separate: f_e, W_e only enter the encoder term.
    e = physics.computation_energy_j(np.array(1.0), 2, 1e-26, 2e8, 1e6, 3e-26, 1e8, 2e6)
    assert float(e) == pytest.approx(2 * (1e-26 * 4e16 * 1e6 + 3e-26 * 1e16 * 2e6), rel=1e-12)
    eta = np.random.default_rng(6).uniform(0.05, 1.0, size=(3, 5))
    e = physics.computation_energy_j(eta, *ENERGY_ARGS)
    assert e.shape == eta.shape
    np.testing.assert_allclose(e, 0.19968 * eta**2, rtol=1e-12)


def test_semantic_utility_hand_values_and_broadcast():
    assert float(physics.semantic_utility(0.9, 0.2, 0.8)) == pytest.approx(0.8 * 0.9 - 0.2 * 0.2, rel=1e-15)
    assert float(physics.semantic_utility(0.9, 0.2, 1.0)) == pytest.approx(0.9, rel=1e-15)
    assert float(physics.semantic_utility(0.9, 0.2, 0.0)) == pytest.approx(-0.2, rel=1e-15)
    quality = np.random.default_rng(7).uniform(0.6, 0.9, size=(4, 3))
    energy_j = np.array([0.1, 0.2, 0.3])
    got = physics.semantic_utility(quality, energy_j, 0.3)
    assert got.shape == (4, 3)
    for b, n in itertools.product(range(4), range(3)):
        assert got[b, n] == pytest.approx(0.3 * quality[b, n] - 0.7 * energy_j[n], rel=1e-14)


@pytest.mark.parametrize("lam", [0.0, 0.05, 0.2, 0.5, 0.8, 0.95, 1.0])
@pytest.mark.parametrize("e_full", [0.19968, 0.02, 2.0])
def test_optimal_model_scale_against_brute_force(lam, e_full):
    eta_min = 0.05
    grid = np.linspace(eta_min, 1.0, 950_001)  # step 1e-6
    w1, w2, w3, w4 = WEIGHTS
    utility = lam * (w1 * np.log(w2 / grid + w3) + w4) - (1 - lam) * e_full * grid**2
    best = grid[np.argmax(utility)]
    got = physics.optimal_model_scale(lam, WEIGHTS, e_full, eta_min)
    assert eta_min <= got <= 1.0
    assert got == pytest.approx(best, abs=2e-6)
    got_u = lam * (w1 * math.log(w2 / got + w3) + w4) - (1 - lam) * e_full * got**2
    assert got_u >= utility.max() - 1e-12


def test_optimal_model_scale_extremes():
    assert physics.optimal_model_scale(1.0, WEIGHTS, 0.19968, 0.05) == pytest.approx(1.0)
    assert physics.optimal_model_scale(0.0, WEIGHTS, 0.19968, 0.05) == pytest.approx(0.05)
    assert physics.optimal_model_scale(0.5, WEIGHTS, 0.19968, 0.3) >= 0.3


def test_model_scale_utility_is_eq_11s_summand_with_eq_12s_energy_at_that_scale():
    """E(1) eta^2 stands for eq. (12) at eta: check it against the energy computed at each eta."""
    from uav_marl.actions import model_scale_utility

    config = EnvConfig(quality_weight=0.3)
    eta = np.array([0.05, 0.2, 0.61, 1.0])
    direct = [config.quality_weight * physics.reconstruction_quality(e, config.quality_weights)
              - (1 - config.quality_weight) * physics.computation_energy_j(e, *config.energy_args) for e in eta]
    np.testing.assert_allclose(model_scale_utility(eta, config), direct, rtol=1e-12)
