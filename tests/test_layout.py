"""uav_marl.layout: each Layout's action entries are where the simulator reads each decision."""

from __future__ import annotations

import numpy as np
import pytest

from uav_marl import LAYOUTS, EnvConfig, UAVSemComVector, layout_named
from uav_marl.actions import CONTINUOUS_AGENT, normalised_actions
from uav_marl.layout import PowerSource


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_each_decision_is_read_from_the_layouts_entries(name):
    """Distinct values in every action entry: decode_actions takes eta, the move and the powers from
    the entries the Layout names (P_max where it names none), and the action codec writes there."""
    cfg = EnvConfig(num_users=4)
    sim = UAVSemComVector(2, name, cfg)
    layout, n = layout_named(name), cfg.num_users
    assert sim.layout_spec is layout and sim.agents == layout.agents == LAYOUTS[name]
    assert sim.action_space(CONTINUOUS_AGENT).shape == (layout.continuous_action_size(n),)
    values = {agent: np.linspace(-0.9, 0.9, 2 * int(np.prod(sim.action_space(agent).shape))).reshape(2, -1)
              for agent in layout.agents if agent != "channel_agent"}
    decoded = sim.decode_actions({"channel_agent": np.zeros((2, n), np.int64), **values})
    continuous = values[CONTINUOUS_AGENT]
    eta_min = cfg.eta_min
    eta_actions = continuous[:, layout.eta_entries(n)]
    np.testing.assert_allclose(decoded["eta"], eta_min + 0.5 * (eta_actions + 1) * (1 - eta_min))
    np.testing.assert_allclose(decoded["move_m"], continuous[:, layout.move_entries(n)] * cfg.max_move_m)
    entries = layout.power_entries(n)
    assert layout.chooses_power == bool(entries) == (layout.power_source != PowerSource.MAXIMUM)
    expected_power = (np.full((2, n), cfg.max_power_w) if not entries else
                      0.5 * (values[next(iter(entries))][:, next(iter(entries.values()))] + 1) * cfg.max_power_w)
    np.testing.assert_allclose(decoded["power_w"], expected_power)
    power_w = np.array([[0.1, 0.2, 0.3, 0.4], [0.5, 0.6, 0.7, 0.8]]) * cfg.max_power_w
    encoded = normalised_actions(sim, np.ones((2, n), np.int64), np.full((2, 2), 3.0), power_w)
    np.testing.assert_allclose(sim.decode_actions(encoded)["power_w"], power_w if entries else expected_power,
                               rtol=1e-6)


def test_an_unknown_layout_is_refused_naming_the_allowed_ones():
    with pytest.raises(ValueError, match="layout: 'quad' is not allowed; expected one of hybrid, ep, triple"):
        layout_named("quad")
    with pytest.raises(ValueError, match="layout: 'quad' is not allowed"):
        UAVSemComVector(1, "quad")
