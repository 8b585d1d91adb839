"""Checking and decoding the simulator's actions: :class:`ActionDecoding`, a part of
:class:`uav_marl.vector.UAVSemComVector`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from uav_marl.actions import (
    CHANNEL_AGENT,
    CONTINUOUS_AGENT,
    POWER_AGENT,
    eta_from_action,
    joint_channel_indices,
    move_from_action,
    power_from_action,
)
from uav_marl.layout import PowerSource


class ActionDecoding:
    """Validation of normalised actions against the action spaces (a clear ValueError naming the
    agent and index) and their mapping to physical values, for the simulator it is part of: it reads
    ``agents``, ``config``, ``layout_spec``, ``num_envs``, ``_act_spaces``, ``_n`` and ``_m``."""

    def decode_actions(self, actions: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Validate normalised actions and map them to physical values (B, ...) arrays.

        Returns a dict with ``channel`` (B, N) ints 0..M, ``eta`` (B, N), ``power_w`` (B, N) and
        ``move_m`` (B, 2). Continuous values outside [-1, 1] are clipped; NaN/inf, a wrong shape, a
        missing or unknown agent, or a channel index outside 0..M raise ValueError.
        """
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ValueError(f"actions: unknown agent(s) {unknown}; agents are {list(self.agents)}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: missing action for agent(s) {missing}")
        cfg, b, n = self.config, self.num_envs, self._n
        channel = self._decode_channel(actions[CHANNEL_AGENT])
        cont = self._continuous(CONTINUOUS_AGENT, actions[CONTINUOUS_AGENT])
        layout = self.layout_spec
        eta = eta_from_action(cont[:, layout.eta_entries(n)], cfg.eta_min)
        move = move_from_action(cont[:, layout.move_entries(n)], cfg.max_move_m)
        if layout.power_source == PowerSource.CONTINUOUS_ACTION:
            power = power_from_action(cont[:, layout.power_entries(n)[CONTINUOUS_AGENT]], cfg.max_power_w)
        elif layout.power_source == PowerSource.POWER_AGENT:
            power = power_from_action(self._continuous(POWER_AGENT, actions[POWER_AGENT]), cfg.max_power_w)
        else:  # Equal Power benchmark: every user at P_max.
            power = np.full((b, n), cfg.max_power_w)
        return {"channel": channel, "eta": eta, "power_w": power, "move_m": move}

    def _batched(self, agent: str, action: Any, single_shape: tuple[int, ...]) -> np.ndarray:
        if action is None:
            raise ValueError(f"{agent}: action is None; expected an array of shape {single_shape} per copy")
        try:
            arr = np.asarray(action)
        except ValueError:  # nested sequences of unequal lengths
            raise ValueError(f"{agent}: action is a ragged sequence; expected an array of shape {single_shape} "
                             f"per copy") from None
        if arr.shape == single_shape and self.num_envs == 1:
            arr = arr[None]
        if arr.shape != (self.num_envs, *single_shape):
            raise ValueError(f"{agent}: action has shape {arr.shape}; expected {single_shape} per copy "
                             f"({(self.num_envs, *single_shape)} for {self.num_envs} copies)")
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"{agent}: action must be numeric, got dtype {arr.dtype}")
        return arr

    @staticmethod
    def _require_finite(agent: str, arr: np.ndarray) -> None:
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            where = np.argwhere(~np.isfinite(arr))[0]
            raise ValueError(f"{agent}: action index {tuple(int(i) for i in where[1:])} is "
                             f"{arr[tuple(where)]} (copy {int(where[0])}); NaN and inf are not allowed")

    def _continuous(self, agent: str, action: Any) -> np.ndarray:
        space = self._act_spaces[agent]
        arr = self._batched(agent, action, space.shape)
        self._require_finite(agent, arr)
        # np.minimum/maximum: np.clip's Python wrapper costs more than the work at small B.
        return np.minimum(np.maximum(arr.astype(np.float64, copy=False), -1.0), 1.0)

    def _decode_channel(self, action: Any) -> np.ndarray:
        space = self._act_spaces[CHANNEL_AGENT]
        n, m = self._n, self._m
        arr = self._batched(CHANNEL_AGENT, action, space.shape)
        self._require_finite(CHANNEL_AGENT, arr)
        if arr.dtype.kind == "f" and np.any(arr != np.round(arr)):
            where = np.argwhere(arr != np.round(arr))[0]
            raise ValueError(f"{CHANNEL_AGENT}: action index {tuple(int(i) for i in where[1:])} is "
                             f"{arr[tuple(where)]}; channel actions must be integers")
        # Ranges are checked before the cast to int64, which would wrap 1e30 or a large uint64.
        if isinstance(space, spaces.Discrete):
            if np.any((arr < 0) | (arr >= space.n)):
                raise ValueError(f"{CHANNEL_AGENT}: joint channel code must lie in [0, {space.n - 1}]")
            return joint_channel_indices(arr.astype(np.int64), n, m)
        bad = (arr < 0) | (arr > m)
        if bad.any():
            where = np.argwhere(bad)[0]
            raise ValueError(f"{CHANNEL_AGENT}: action index {int(where[1])} is {arr[tuple(where)].item():g}; "
                             f"allowed channels are 0..{m} (0 = not scheduled)")
        return arr.astype(np.int64)
