"""Physics of the paper's system as pure, vectorised, stateless numpy functions.

Every function accepts arrays with any number of leading batch axes (written ``...``) and keeps
them. Equation numbers refer to Si, Zhao, Lam and Yang, "UAV-assisted Semantic Communication with
Hybrid Action Reinforcement Learning", GLOBECOM 2023. Interpretations of the paper are listed in
``docs/model.md``.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = [
    "distance_m",
    "large_scale_gain",
    "rician_fading",
    "rician_amplitudes",
    "rician_power_gain",
    "channel_to_noise_ratio",
    "noma_sinr",
    "rate_bps",
    "reconstruction_quality",
    "computation_energy_j",
    "model_scale_utility",
    "semantic_utility",
    "optimal_model_scale",
]


def distance_m(uav_xy_m: np.ndarray, users_xy_m: np.ndarray, height_m: float) -> np.ndarray:
    """UAV-user distance, eq. (6): d_n = sqrt((x_n - x_uav)^2 + (y_n - y_uav)^2 + H^2).

    Args:
        uav_xy_m: (..., 2) horizontal UAV position, m.
        users_xy_m: (..., N, 2) user positions on the ground, m.
        height_m: H, UAV altitude, m.

    Returns:
        (..., N) distance in m.
    """
    uav = np.asarray(uav_xy_m, dtype=np.float64)
    users = np.asarray(users_xy_m, dtype=np.float64)
    diff = users - uav[..., None, :]
    return np.sqrt(np.sum(diff * diff, axis=-1) + float(height_m) ** 2)


def large_scale_gain(distance_m: np.ndarray, ref_gain: float, path_loss_exponent: float) -> np.ndarray:
    """Large-scale power gain, eq. (4): beta_n = beta_0 * d_n^(-alpha).

    Args:
        distance_m: (...) distance in m (>= the reference distance d_0 = 1 m).
        ref_gain: beta_0, linear power gain at 1 m (dimensionless).
        path_loss_exponent: alpha (dimensionless).

    Returns:
        (...) linear power gain beta.
    """
    return float(ref_gain) * np.asarray(distance_m, dtype=np.float64) ** (-float(path_loss_exponent))


def rician_fading(rng: np.random.Generator, shape: tuple[int, ...], k_factor: float) -> np.ndarray:
    """Small-scale Rician fading coefficients, eq. (5).

    g = sqrt(K/(K+1)) e^{j phi} + sqrt(1/(K+1)) g~, with a LoS term of unit modulus and uniform
    phase phi, and a scattered term g~ ~ CN(0, 1). E|g|^2 = 1.

    Args:
        rng: numpy Generator every draw comes from.
        shape: output shape, e.g. (..., N, M).
        k_factor: K, Rician factor (linear, >= 0).

    Returns:
        complex128 array of ``shape``.
    """
    k = float(k_factor)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=shape)
    scattered = rng.standard_normal(size=(*shape, 2))
    los = np.sqrt(k / (k + 1.0)) * np.exp(1j * phase)
    nlos = np.sqrt(1.0 / (k + 1.0)) * (scattered[..., 0] + 1j * scattered[..., 1]) / np.sqrt(2.0)
    return los + nlos


def rician_amplitudes(k_factor: float) -> tuple[float, float]:
    """The two amplitudes of eq. (5)'s power gain as :func:`rician_power_gain` draws it: the LoS
    amplitude sqrt(K / (K + 1)) and the scale sqrt(1 / (2 (K + 1))) of each real normal of the
    scattered term. k_factor: K, Rician factor (linear, >= 0)."""
    k = float(k_factor)
    return float(np.sqrt(k / (k + 1.0))), float(np.sqrt(0.5 / (k + 1.0)))


def rician_power_gain(rng: np.random.Generator, shape: tuple[int, ...], k_factor: float) -> np.ndarray:
    """|g|^2 of eq. (5) drawn directly: the same distribution as ``abs(rician_fading(...))**2``.

    CN(0, 1) is circularly symmetric, so |e^{j phi} a + z| has the law of |a + z| for any phase phi:
    |g|^2 = (sqrt(K/(K+1)) + x sqrt(1/(2(K+1))))^2 + (y sqrt(1/(2(K+1))))^2 with x, y ~ N(0, 1).
    Used by the simulator, which needs only the power gain; half the random draws of the complex form.

    Args:
        rng: numpy Generator every draw comes from.
        shape: output shape, e.g. (..., N, M).
        k_factor: K, Rician factor (linear, >= 0).

    Returns:
        float64 array of ``shape``, the fading power gain (mean 1).
    """
    los_amplitude, scatter_scale = rician_amplitudes(k_factor)
    xy = rng.standard_normal(size=(2, *shape))
    xy *= scatter_scale
    xy[0] += los_amplitude
    xy *= xy
    return xy[0] + xy[1]


def channel_to_noise_ratio(beta: np.ndarray, fading: np.ndarray, noise_power_w: float) -> np.ndarray:
    """Channel-to-noise ratio, eqs. (3) and (7): Gamma_{n,m} = |h_{n,m}|^2 / sigma^2.

    h_{n,m} = sqrt(beta_n) g_{n,m} (eq. 3), so |h|^2 = beta_n |g_{n,m}|^2. The paper prints
    h / (B sigma^2); we use the power gain over the total noise power (see docs/model.md).

    Args:
        beta: (..., N) large-scale power gain (linear).
        fading: (..., N, M) complex small-scale coefficients g.
        noise_power_w: sigma^2, total noise power per channel, W.

    Returns:
        (..., N, M) CNR in 1/W (received SNR per watt of transmit power).
    """
    power_gain = np.asarray(beta, dtype=np.float64)[..., None] * np.abs(fading) ** 2
    return power_gain / float(noise_power_w)


def noma_sinr(power_w: np.ndarray, cnr: np.ndarray, channel: np.ndarray) -> np.ndarray:
    """SINR of uplink NOMA with successive interference cancellation, eq. (8).

    gamma_n = p_n Gamma_{n,m} / (1 + sum over users i of channel m decoded after n of p_i Gamma_{i,m}).
    Within a channel users are decoded in descending transmit power (the paper's rank J_{n,m});
    ties are broken by higher received power p Gamma first, then by lower user index.

    Args:
        power_w: (..., N) transmit power, W.
        cnr: (..., N, M) channel-to-noise ratio, 1/W.
        channel: (..., N) integers in 0..M; 0 = not scheduled (SINR 0), m >= 1 uses CNR column m-1.

    Returns:
        (..., N) SINR (linear).
    """
    power = np.asarray(power_w, dtype=np.float64)
    channel = np.asarray(channel)
    cnr = np.asarray(cnr, dtype=np.float64)
    num_channels = cnr.shape[-1]
    # One-hot over channels 1..M picks each user's CNR column; unscheduled users (0) get gain 0.
    gain = np.add.reduce(cnr * (channel[..., None] == _channel_numbers(num_channels)), axis=-1)
    received = power * gain
    # SIC position: sort by descending power, then descending received power, then index (lexsort
    # is stable, so equal keys keep index order); position[n] < position[i] means n is decoded first.
    order = np.lexsort((-received, -power), axis=-1)
    position = np.argsort(order, axis=-1)
    r_i = received[..., None, :]
    decoded_after = (position[..., None, :] > position[..., :, None]) & (channel[..., :, None] == channel[..., None, :])
    interference = np.add.reduce(r_i * decoded_after, axis=-1)
    return received / (1.0 + interference)


@functools.cache
def _channel_numbers(num_channels: int) -> np.ndarray:
    return np.arange(1, num_channels + 1)


def rate_bps(sinr: np.ndarray, bandwidth_hz: float) -> np.ndarray:
    """Achievable rate, eq. (9): R = B log2(1 + SINR).

    Args:
        sinr: (...) linear SINR.
        bandwidth_hz: B, bandwidth of one channel, Hz.

    Returns:
        (...) rate in bit/s.
    """
    return float(bandwidth_hz) * np.log2(1.0 + np.asarray(sinr, dtype=np.float64))


def reconstruction_quality(eta: np.ndarray, weights: tuple[float, float, float, float]) -> np.ndarray:
    """Reconstruction quality of a model of scale eta, eq. (2): Q = w1 ln(w2/eta + w3) + w4.

    Args:
        eta: (...) model scale in (0, 1].
        weights: (w1, w2, w3, w4), fitted constants (dimensionless).

    Returns:
        (...) quality Q (dimensionless; ~0.65 at eta = 0.05, ~0.90 at eta = 1 for the paper's weights).
    """
    w1, w2, w3, w4 = (float(w) for w in weights)
    return w1 * np.log(w2 / np.asarray(eta, dtype=np.float64) + w3) + w4


def computation_energy_j(eta: np.ndarray, latent_size: float, enc_coeff: float, enc_freq_hz: float,
                         enc_cycles: float, dec_coeff: float, dec_freq_hz: float,
                         dec_cycles: float) -> np.ndarray:
    """Computing energy of encoder and decoder, eq. (12).

    E_n = K eta_n^2 (epsilon_e f_e^2 W_e + epsilon_d f_d^2 W_d).

    Args:
        eta: (...) model scale in (0, 1].
        latent_size: K, size of the latent space.
        enc_coeff, dec_coeff: epsilon_e, epsilon_d, hardware energy coefficients, J/(cycle Hz^2).
        enc_freq_hz, dec_freq_hz: f_e, f_d, computing frequencies, Hz.
        enc_cycles, dec_cycles: W_e, W_d, workloads, CPU cycles.

    Returns:
        (...) energy in J.
    """
    per_unit_scale = float(latent_size) * (float(enc_coeff) * float(enc_freq_hz) ** 2 * float(enc_cycles)
                                           + float(dec_coeff) * float(dec_freq_hz) ** 2 * float(dec_cycles))
    eta = np.asarray(eta, dtype=np.float64)
    return per_unit_scale * eta * eta


def semantic_utility(quality: np.ndarray, energy_j: np.ndarray, quality_weight: float) -> np.ndarray:
    """Per-user semantic utility, the summand of eq. (11): lambda Q - (1 - lambda) E.

    Args:
        quality: (...) reconstruction quality Q of eq. (2) (dimensionless).
        energy_j: (...) computing energy E of eq. (12), J (broadcasts against ``quality``).
        quality_weight: lambda in [0, 1], the weight of quality against energy.

    Returns:
        (...) utility (dimensionless; E enters in J, as in the paper's eq. (11)).
    """
    lam = float(quality_weight)
    return lam * np.asarray(quality, dtype=np.float64) - (1.0 - lam) * np.asarray(energy_j, dtype=np.float64)


def model_scale_utility(eta: np.ndarray, quality_weight: float, weights: tuple[float, float, float, float],
                        energy_at_full_scale_j: float) -> np.ndarray:
    """Per-bit utility of the model scale: lambda Q(eta) - (1 - lambda) E(eta), with E(eta) = E(1) eta^2.

    The summand of eq. (11) with Q from eq. (2) and E from eq. (12), whose only eta-dependence is
    the factor eta^2.

    Args:
        eta: (...) model scale in [eta_min, 1] (dimensionless).
        quality_weight: lambda in [0, 1].
        weights: (omega_1, omega_2, omega_3, omega_4) of Q(eta), eq. (2).
        energy_at_full_scale_j: E(1), the computing energy at eta = 1, J.

    Returns:
        (...) utility (dimensionless; E enters in J, as in eq. (11)).
    """
    eta = np.asarray(eta, dtype=np.float64)
    return semantic_utility(reconstruction_quality(eta, weights), energy_at_full_scale_j * eta * eta, quality_weight)


def optimal_model_scale(quality_weight: float, weights: tuple[float, float, float, float],
                        energy_at_full_scale_j: float, eta_min: float) -> float:
    """eta* maximising the per-bit utility lambda Q(eta) - (1 - lambda) E(eta) over [eta_min, 1].

    Not an equation of the paper: it is the analytic optimum of the summand of eq. (11) with E from
    eq. (12) written as E(eta) = E(1) eta^2. Used by the greedy baseline and Fig. 5a's reference line.
    The utility is unimodal on (0, 1] for the paper's weights, so a bracketed ternary search on a
    fine grid is exact to 1e-9.
    """
    def utility(eta):
        return model_scale_utility(eta, quality_weight, weights, energy_at_full_scale_j)

    grid = np.linspace(eta_min, 1.0, 20001)
    best = int(np.argmax(utility(grid)))
    lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, grid.size - 1)]
    for _ in range(60):
        a, b = lo + (hi - lo) / 3.0, hi - (hi - lo) / 3.0
        lo, hi = (a, hi) if utility(a) < utility(b) else (lo, b)
    return float(np.clip(0.5 * (lo + hi), eta_min, 1.0))
