"""Rendering of one copy of the system: ANSI table, RGB image and a human window (matplotlib)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

CHANNEL_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")


@dataclass
class Snapshot:
    """What a frame shows: positions, remaining data and, after a step, that slot's links."""

    area_size_m: float
    time_s: float
    uav_xy_m: np.ndarray
    users_xy_m: np.ndarray
    remaining_fraction: np.ndarray
    trail_xy_m: np.ndarray
    info: dict[str, Any] | None

    @classmethod
    def from_core(cls, core: Any, index: int, trail: list[np.ndarray], info: dict | None) -> Snapshot:
        cfg = core.config
        return cls(cfg.area_size_m, float(core.step_count[index] * cfg.slot_s), core.uav_xy_m[index].copy(),
                   core.users_xy_m[index].copy(), core.remaining_bits[index] / cfg.data_bits,
                   np.asarray(trail) if trail else core.uav_xy_m[index][None].copy(), info)


def ansi_table(snap: Snapshot) -> str:
    """A text table of the slot: one row per user."""
    lines = [f"t = {snap.time_s:6.1f} s   UAV at ({snap.uav_xy_m[0]:6.1f}, {snap.uav_xy_m[1]:6.1f}) m",
             " user      x_m      y_m  remaining  channel  power_w     eta   rate_Mbps"]
    for n, (x, y) in enumerate(snap.users_xy_m):
        if snap.info is None:
            link = f"{'-':>8} {'-':>8} {'-':>7} {'-':>11}"
        else:
            link = (f"{int(snap.info['channel'][n]):>8} {snap.info['power_w'][n]:8.2f} "
                    f"{snap.info['eta'][n]:7.3f} {snap.info['rate_bps'][n] / 1e6:11.3f}")
        lines.append(f"{n:>5} {x:8.1f} {y:8.1f} {snap.remaining_fraction[n]:10.1%} {link}")
    return "\n".join(lines)


def _draw(ax: Any, snap: Snapshot) -> None:
    from matplotlib.patches import Rectangle

    size = snap.area_size_m
    ax.clear()
    ax.set_xlim(-0.05 * size, 1.05 * size)
    ax.set_ylim(-0.05 * size, 1.05 * size)
    ax.set_aspect("equal")
    ax.add_patch(Rectangle((0, 0), size, size, fill=False, linestyle="--", color="grey"))
    ax.plot(snap.trail_xy_m[:, 0], snap.trail_xy_m[:, 1], "-", color="black", linewidth=1)
    if snap.info is not None:
        for n, channel in enumerate(snap.info["channel"]):
            if channel > 0:
                colour = CHANNEL_COLOURS[(int(channel) - 1) % len(CHANNEL_COLOURS)]
                ax.plot([snap.uav_xy_m[0], snap.users_xy_m[n, 0]], [snap.uav_xy_m[1], snap.users_xy_m[n, 1]],
                        color=colour, linewidth=1.5, alpha=0.8)
    ax.scatter(snap.users_xy_m[:, 0], snap.users_xy_m[:, 1], c=snap.remaining_fraction,
                         cmap="RdYlGn_r", vmin=0.0, vmax=1.0, s=80, edgecolors="black", zorder=3)
    ax.scatter([snap.uav_xy_m[0]], [snap.uav_xy_m[1]], marker="^", s=140, color="black", zorder=4)
    ax.set_title(f"t = {snap.time_s:.0f} s")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    channels = [] if snap.info is None else sorted({int(c) for c in snap.info["channel"] if c > 0})
    ax.legend(handles=legend_handles(channels), loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize="small",
              frameon=False)


def legend_handles(channels: list[int]) -> list[Any]:
    """What the colours mean: the UAV and its path, users by data left, one line per channel in use."""
    from matplotlib import colormaps
    from matplotlib.lines import Line2D

    scale = colormaps["RdYlGn_r"]
    handles = [Line2D([], [], marker="^", color="black", linestyle="", markersize=9, label="UAV"),
               Line2D([], [], color="black", linewidth=1, label="UAV path"),
               Line2D([], [], marker="o", color=scale(1.0), markeredgecolor="black", linestyle="",
                      label="user, all data left"),
               Line2D([], [], marker="o", color=scale(0.0), markeredgecolor="black", linestyle="",
                      label="user, done")]
    handles += [Line2D([], [], color=CHANNEL_COLOURS[(m - 1) % len(CHANNEL_COLOURS)], linewidth=1.5,
                       label=f"uplink on channel {m}") for m in channels]
    return handles


def rgb_array(snap: Snapshot) -> np.ndarray:
    """(H, W, 3) uint8 image: area, users coloured by remaining data, UAV path and channel links, and a
    legend of those colours."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=80)  # the legend sits right of the area
    canvas = FigureCanvasAgg(fig)
    _draw(fig.add_subplot(1, 1, 1), snap)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


class HumanWindow:
    """A matplotlib window updated every frame; headless backends draw without showing."""

    def __init__(self) -> None:
        import matplotlib.pyplot as plt

        self._plt = plt
        self._fig, self._ax = plt.subplots(figsize=(7, 5))

    def show(self, snap: Snapshot) -> None:
        _draw(self._ax, snap)
        self._fig.canvas.draw_idle()
        self._plt.pause(0.001)

    def close(self) -> None:
        self._plt.close(self._fig)
