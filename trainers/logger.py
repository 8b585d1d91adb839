"""What a native run writes besides its checkpoint: ``metrics.csv`` (one row per update),
``episodes.csv`` (one row per finished episode), TensorBoard events under ``tb/``, ``config.yaml``
and the progress bar; and the rows themselves (:class:`EpisodeRow`, :class:`EpisodeTracker`,
:func:`update_row`)."""

from __future__ import annotations

import csv
import io
import math
from collections import deque
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from trainers.checkpoint import RunState, WriteError, atomic_write_text, episode_fields, os_error_text
from trainers.config import TrainConfig
from uav_marl.config import EnvConfig, as_dict

RECENT_EPISODES = 100  # the window of finished episodes the progress bar reports


class RunLogger:
    """metrics.csv (one row per update), episodes.csv (one row per episode) and TensorBoard."""

    def __init__(self, out_dir: Path | None, agents: tuple[str, ...], resume_rows: tuple[int, int] | None,
                 global_step: int) -> None:
        self.out_dir = out_dir
        self.agents = agents
        self._writer = None
        self._metrics_fh = self._episodes_fh = None
        self._metrics_csv = self._episodes_csv = None
        self._metric_fields: list[str] | None = None
        self.episode_fields = episode_fields(agents)
        if out_dir is None:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        if resume_rows is not None:
            # Drop rows written after the checkpoint: the resumed run writes them again.
            self._metric_fields = _truncate_csv(out_dir / "metrics.csv", resume_rows[0])
            _truncate_csv(out_dir / "episodes.csv", resume_rows[1])
        else:  # a fresh run replaces any earlier logs in the directory
            for name in ("metrics.csv", "episodes.csv"):
                (out_dir / name).unlink(missing_ok=True)
        episodes_path = out_dir / "episodes.csv"
        new_file = not episodes_path.exists() or episodes_path.stat().st_size == 0
        self._episodes_fh = open(episodes_path, "a", newline="")
        self._episodes_csv = csv.writer(self._episodes_fh)
        if new_file:
            self._episodes_csv.writerow(self.episode_fields)
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard not installed: CSV logs only
            SummaryWriter = None
        if SummaryWriter is not None:
            # Events logged after the checkpoint (or by an earlier run here) are dropped by TensorBoard.
            purge = global_step + 1 if resume_rows is not None else 0
            self._writer = SummaryWriter(str(out_dir / "tb"), purge_step=purge)

    def episodes(self, rows: list[list[Any]]) -> None:
        if self._episodes_csv is not None and rows:
            self._episodes_csv.writerows(rows)

    def update(self, row: dict[str, float]) -> None:
        if self.out_dir is None:
            return
        if self._metrics_fh is None:
            path = self.out_dir / "metrics.csv"
            new = not path.exists() or path.stat().st_size == 0
            if self._metric_fields is None or new:
                self._metric_fields = list(row)
            self._metrics_fh = open(path, "a", newline="")
            self._metrics_csv = csv.DictWriter(self._metrics_fh, self._metric_fields, extrasaction="ignore",
                                               restval="")
            if new:
                self._metrics_csv.writeheader()
        self._metrics_csv.writerow(row)
        if self._writer is not None:
            step = int(row["global_step"])
            for key, value in row.items():
                if key in ("update", "global_step") or value is None or not math.isfinite(value):
                    continue
                tag = key if "/" in key and key.split("/")[0] in ("charts", "losses") else f"charts/{key}"
                self._writer.add_scalar(tag, value, step)

    def flush(self) -> None:
        for fh in (self._metrics_fh, self._episodes_fh):
            if fh is not None:
                try:
                    fh.flush()
                except OSError as err:  # ENOSPC surfaces here for the buffered CSV rows
                    raise WriteError(f"cannot write {fh.name}: {os_error_text(err)}") from None
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        self.flush()
        for fh in (self._metrics_fh, self._episodes_fh):
            if fh is not None:
                fh.close()
        if self._writer is not None:
            self._writer.close()


def _truncate_csv(path: Path, rows: int) -> list[str] | None:
    """Keep the header and the first ``rows`` data rows of a CSV file; return its header."""
    if not path.exists():
        return None
    with open(path, newline="") as fh:
        lines = list(csv.reader(fh))
    if not lines:
        return None
    header, body = lines[0], lines[1:1 + rows]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(body)
    atomic_write_text(path, buf.getvalue())
    return header


def progress_bar(enabled: bool, config: TrainConfig, initial: int) -> Any:
    if not enabled:
        return None
    from tqdm import tqdm
    total = config.episodes if config.episodes is not None else config.steps
    unit = "ep" if config.episodes is not None else "step"
    return tqdm(total=total, initial=min(initial, total), unit=unit, dynamic_ncols=True, mininterval=1.0,
                desc=f"train {config.layout}")


def write_run_config(out_dir: Path, train_config: TrainConfig, env_config: EnvConfig) -> None:
    """config.yaml: a train YAML (TrainConfig keys plus an ``env`` mapping) that reproduces the run."""
    data = as_dict(train_config)
    data["env"] = as_dict(env_config)
    atomic_write_text(out_dir / "config.yaml", yaml.safe_dump(data, sort_keys=False))


class EpisodeRow(NamedTuple):
    """One finished episode: a row of episodes.csv and an entry of the history."""

    episode: int
    global_step: int
    mission_time_s: float
    success: bool
    returns: tuple[float, ...]  # per agent, in agent order, undiscounted, env units

    def csv_row(self) -> list[Any]:
        return [self.episode, self.global_step, self.mission_time_s, self.success, *self.returns]


class EpisodeTracker:
    """The running episodes' returns (one per copy and agent), the history of finished episodes
    and the window of recent ones that the progress bar shows."""

    def __init__(self, state: RunState, agents: tuple[str, ...]) -> None:
        self.state = state
        self.agents = agents
        self.recent_time = deque(state.history["mission_time_s"][-RECENT_EPISODES:], maxlen=RECENT_EPISODES)
        self.recent_success = deque(state.history["success"][-RECENT_EPISODES:], maxlen=RECENT_EPISODES)

    @staticmethod
    def empty_history(agents: tuple[str, ...]) -> dict[str, list]:
        return {key: [] for key in episode_fields(agents)}

    def add_rewards(self, rewards: dict[str, np.ndarray]) -> None:
        for a in self.agents:
            self.state.ep_return[a] += rewards[a]

    def finish(self, done: np.ndarray, info: dict[str, np.ndarray]) -> list[EpisodeRow]:
        """Record the episodes of the copies in ``done`` (which just ended) and restart their returns."""
        state, rows = self.state, []
        for i in np.flatnonzero(done):
            row = EpisodeRow(state.episodes, state.global_step, float(info["mission_time_s"][i]),
                             bool(info["success"][i]), tuple(float(state.ep_return[a][i]) for a in self.agents))
            for key, value in zip(state.history, row.csv_row(), strict=True):
                state.history[key].append(value)
            rows.append(row)
            self.recent_time.append(row.mission_time_s)
            self.recent_success.append(row.success)
            state.episodes += 1
        for a in self.agents:
            state.ep_return[a][done] = 0.0
        return rows

    def progress_text(self, steps_per_s: float) -> str:
        if not self.recent_time:
            return f"{steps_per_s:.0f} steps/s"
        return (f"{steps_per_s:.0f} steps/s, T {np.mean(self.recent_time):.1f} s, "
                f"success {np.mean(self.recent_success):.0%}")


def update_row(state: RunState, finished: list[EpisodeRow], agents: tuple[str, ...], wall_time_s: float,
               steps_per_s: float, metrics: dict[str, dict[str, float]]) -> dict[str, float]:
    """The metrics.csv row of an update: counters, the episodes that finished during its rollout
    (means; NaN if none) and each learner's update metrics."""
    def mean_or_nan(values: list[float]) -> float:
        return float(np.mean(values)) if finished else math.nan

    row: dict[str, float] = {
        "update": state.update, "global_step": state.global_step, "episodes": state.episodes,
        "wall_time_s": wall_time_s, "steps_per_s": steps_per_s,
        "charts/mission_time_s": mean_or_nan([r.mission_time_s for r in finished]),
        "charts/success_rate": mean_or_nan([r.success for r in finished]),
    }
    for j, a in enumerate(agents):
        row[f"charts/return/{a}"] = mean_or_nan([r.returns[j] for r in finished])
    for a in agents:
        for key, value in metrics[a].items():
            row[f"losses/{a}/{key}"] = float(value)
    return row
