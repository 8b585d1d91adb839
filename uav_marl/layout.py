"""Layouts: which agents act, and which entries of their actions carry which decision.

Every part of the package that depends on the layout (the simulator's spaces and action decoding,
the compiled kernel's power source, the action codec, the planner, the trainers) reads a
:class:`Layout` rather than comparing layout names.

==========  ============================================  =====================================
layout      agents                                        transmit powers
==========  ============================================  =====================================
'hybrid'    channel_agent, continuous_agent               continuous action entries N..2N-1
'ep'        channel_agent, continuous_agent               every user at P_max (Equal Power)
'triple'    channel_agent, continuous_agent, power_agent  the power agent's action (N entries)
==========  ============================================  =====================================

The continuous agent's action is [eta_1..eta_N, (p_1..p_N in 'hybrid'), dx, dy], all in [-1, 1].
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from uav_marl.actions import CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT


class PowerSource(enum.IntEnum):
    """Where the transmit powers come from (an int: the compiled kernel reads it)."""

    CONTINUOUS_ACTION = 0  # entries N..2N-1 of the continuous agent's action
    MAXIMUM = 1  # every user at P_max
    POWER_AGENT = 2  # the power agent's action


@dataclass(frozen=True)
class Layout:
    """One layout: its name, its agents (in order) and where the powers come from."""

    name: str
    agents: tuple[str, ...]
    power_source: PowerSource

    @property
    def chooses_power(self) -> bool:
        """Whether an agent chooses the transmit powers (all but 'ep')."""
        return self.power_source != PowerSource.MAXIMUM

    @property
    def has_power_agent(self) -> bool:
        return self.power_source == PowerSource.POWER_AGENT

    def continuous_action_size(self, num_users: int) -> int:
        """Length of the continuous agent's action: N model scales, the N powers in 'hybrid', the move."""
        powers = num_users if self.power_source == PowerSource.CONTINUOUS_ACTION else 0
        return num_users + powers + 2

    def eta_entries(self, num_users: int) -> slice:
        """The continuous action's entries holding the N model scales."""
        return slice(0, num_users)

    def move_entries(self, num_users: int) -> slice:
        """The continuous action's entries holding the UAV's move (x, y)."""
        size = self.continuous_action_size(num_users)
        return slice(size - 2, size)

    def power_entries(self, num_users: int) -> dict[str, slice]:
        """Which entries of which agent's action are the N transmit powers (none in 'ep')."""
        if self.power_source == PowerSource.CONTINUOUS_ACTION:
            return {CONTINUOUS_AGENT: slice(num_users, 2 * num_users)}
        if self.power_source == PowerSource.POWER_AGENT:
            return {POWER_AGENT: slice(0, num_users)}
        return {}


HYBRID = Layout("hybrid", (CHANNEL_AGENT, CONTINUOUS_AGENT), PowerSource.CONTINUOUS_ACTION)
EQUAL_POWER = Layout("ep", (CHANNEL_AGENT, CONTINUOUS_AGENT), PowerSource.MAXIMUM)
TRIPLE = Layout("triple", (CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT), PowerSource.POWER_AGENT)
LAYOUTS_BY_NAME: dict[str, Layout] = {layout.name: layout for layout in (HYBRID, EQUAL_POWER, TRIPLE)}


def layout_named(name: str) -> Layout:
    """The Layout called ``name``; ValueError naming the allowed ones otherwise."""
    if not isinstance(name, str) or name not in LAYOUTS_BY_NAME:
        raise ValueError(f"layout: {name!r} is not allowed; expected one of {', '.join(LAYOUTS_BY_NAME)}")
    return LAYOUTS_BY_NAME[name]
