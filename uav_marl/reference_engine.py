"""The numpy engine (``engine="reference"``): one slot of every copy written with the functions of
:mod:`uav_marl.physics`, the readable reference that the compiled kernel (:mod:`uav_marl.kernel`)
is checked against (tests/test_kernel.py). Also the observations computed from the state arrays,
which both engines use (for the global state, and for reset_copies with no copy to reset)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from uav_marl import kernel, physics


class ReferenceEngine:
    """The numpy dynamics of :class:`uav_marl.vector.UAVSemComVector`, a part of it: it reads and
    updates the simulator's state arrays and fading blocks."""

    def _advance_reference(self, actions: Mapping[str, Any]) -> kernel.StepOutputs:
        """One slot with the numpy functions of uav_marl.physics: updates the state and returns the
        slot's outputs, as kernel.step_copies does."""
        cfg = self.config
        decoded = self.decode_actions(actions)
        remaining = self.remaining_bits
        # Users that have finished no longer transmit (they would only add interference).
        channel = np.where(remaining > 0.0, decoded["channel"], 0)
        sinr = physics.noma_sinr(decoded["power_w"], self.cnr, channel)
        rate = physics.rate_bps(sinr, cfg.bandwidth_hz)
        delivered = np.minimum(rate * cfg.slot_s, remaining)
        self.remaining_bits = remaining = remaining - delivered
        eta = decoded["eta"]
        quality = physics.reconstruction_quality(eta, self._weights)
        energy = physics.computation_energy_j(eta, *cfg.energy_args)
        per_user_utility = physics.semantic_utility(quality, energy, cfg.quality_weight)
        if cfg.utility_reward == "per_bit":
            utility_weight = delivered * (1.0 / cfg.data_bits)
        else:  # literal eq. (14): the whole utility every slot.
            utility_weight = np.ones_like(per_user_utility)
        utility = np.add.reduce(utility_weight * per_user_utility, axis=-1)
        target = self.uav_xy_m + decoded["move_m"]
        out_of_area = np.logical_or.reduce((target < 0.0) | (target > cfg.area_size_m), axis=-1)
        self.uav_xy_m = np.minimum(np.maximum(target, 0.0), cfg.area_size_m)
        self.step_count += 1
        terminated = np.logical_and.reduce(remaining <= 0.0, axis=-1)
        truncated = ~terminated & (self.step_count >= self._max_steps)
        channel_reward = -cfg.time_penalty_per_s * cfg.slot_s + utility + cfg.fail_penalty * truncated
        continuous_reward = channel_reward + cfg.out_of_area_penalty * out_of_area
        self._refill_fading(self._all)
        self._draw_cnr(self._all)
        obs_channel, obs_continuous = self._observation_arrays()
        done = terminated | truncated
        return kernel.StepOutputs(
            channel=channel, power_w=decoded["power_w"], eta=eta, rate_bps=rate, delivered_bits=delivered,
            remaining_bits=remaining, quality=quality, energy_j=energy, user_utility=per_user_utility,
            utility_weight=utility_weight, uav_xy_m=self.uav_xy_m, out_of_area=out_of_area, terminated=terminated,
            truncated=truncated, done=done, channel_reward=channel_reward, continuous_reward=continuous_reward,
            cnr=self.cnr, obs_channel=obs_channel, obs_continuous=obs_continuous, num_done=int(np.count_nonzero(done)))

    def _features(self) -> tuple[np.ndarray, ...]:
        cfg = self.config
        b = self.num_envs
        residual = self.remaining_bits / cfg.data_bits
        cnr_db = 10.0 * np.log10(np.maximum(self.cnr, 1e-300))
        cnr_obs = np.minimum(np.maximum(self._cnr_scale * cnr_db + self._cnr_offset, -1.0), 1.0).reshape(b, -1)
        uav = self.uav_xy_m * (2.0 / cfg.area_size_m) - 1.0
        users = (self.users_xy_m * (2.0 / cfg.area_size_m) - 1.0).reshape(b, -1)
        time = (self.step_count / self._max_steps)[:, None]
        return residual, cnr_obs, uav, users, time

    def _draw_cnr(self, idx: np.ndarray) -> None:
        """Next slot's fading for copies ``idx`` (refilled) and their CNR at the current UAV position."""
        positions = self._fading_pos[idx]
        power_gain = self._fading[idx, positions]
        self._fading_pos[idx] = positions + 1
        cfg = self.config
        dist = physics.distance_m(self.uav_xy_m[idx], self.users_xy_m[idx], cfg.uav_height_m)
        beta = physics.large_scale_gain(dist, cfg.ref_gain, cfg.path_loss_exponent)
        # eqs. (3), (7): Gamma = beta |g|^2 / sigma^2, |g|^2 drawn by rician_power_gain.
        cnr = beta[..., None] * power_gain * (1.0 / cfg.noise_power_w)
        if idx is self._all:
            self.cnr = cnr  # a fresh array: infos may keep the previous one without a copy
        else:
            self.cnr = self.cnr.copy()
            self.cnr[idx] = cnr

    def _observation_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The float32 observations of the channel agent and of the continuous agent, from the state."""
        cfg = self.config
        residual, cnr_obs, uav, users, time = self._features()
        channel_parts = [residual, cnr_obs]
        cont_parts = [residual, cnr_obs, uav]
        if cfg.observes_positions:
            cont_parts.append(users)
        if cfg.observe_time:
            channel_parts.append(time)
            cont_parts.append(time)
        return (np.concatenate(channel_parts, axis=-1).astype(np.float32),
                np.concatenate(cont_parts, axis=-1).astype(np.float32))
