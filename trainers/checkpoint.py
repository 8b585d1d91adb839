"""Checkpoints of native training runs: written atomically, read with ``weights_only=True``.

A run directory holds ``checkpoint.pt`` (the latest), ``config.yaml``, ``metrics.csv``,
``episodes.csv`` and TensorBoard event files under ``tb/``. A checkpoint is a dict::

    {"format": FORMAT, "version": VERSION, "train_config": {...}, "env_config": {...},
     "agents": [...], "learners": {agent: learner.state_dict()}, "loop": {...}, "env": {...},
     "torch_rng": ByteTensor}

numpy arrays are stored as tensors (tagged), because the safe unpickler only rebuilds tensors and
plain Python containers. Any failure to read or fit a checkpoint is a :class:`CheckpointError` with a
one-line message. torch is imported where a checkpoint is written or read, so that the command line
can name the run directory's files and errors on an install without torch.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "uav-marl-native"
VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
_NDARRAY = "__ndarray__"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, of another format or does not fit the configuration."""


@dataclass
class RunState:
    """The training loop's counters and buffers: what a checkpoint holds besides the learners, the
    simulator and torch's RNG (its ``loop`` entry).

    ``obs`` are the agents' current (B, obs) observations, ``ep_return`` the returns of the running
    episodes, ``history`` one list per column of the finished episodes, ``updates`` the rows of
    metrics.csv; ``wall_time_s`` is the training time before the current call of ``train``.
    """

    obs: dict[str, np.ndarray]
    ep_return: dict[str, np.ndarray]
    history: dict[str, list]
    updates: list[dict[str, float]] = field(default_factory=list)
    update: int = 0
    global_step: int = 0
    episodes: int = 0
    wall_time_s: float = 0.0

    def to_payload(self, wall_time_s: float) -> dict[str, Any]:
        """The checkpoint's ``loop`` entry, with the training time so far."""
        return to_storable({"update": self.update, "global_step": self.global_step, "episodes": self.episodes,
                            "wall_time_s": wall_time_s, "obs": self.obs, "ep_return": self.ep_return,
                            "history": self.history, "updates": self.updates})

    @classmethod
    def from_payload(cls, payload: dict[str, Any], agents: tuple[str, ...]) -> RunState:
        loop = from_storable(payload)
        return cls(obs={a: np.asarray(loop["obs"][a], dtype=np.float32) for a in agents},
                   ep_return={a: np.asarray(loop["ep_return"][a], dtype=np.float64) for a in agents},
                   history={k: list(v) for k, v in loop["history"].items()}, updates=list(loop["updates"]),
                   update=int(loop["update"]), global_step=int(loop["global_step"]), episodes=int(loop["episodes"]),
                   wall_time_s=float(loop["wall_time_s"]))


def to_storable(obj: Any) -> Any:
    """Replace numpy arrays and scalars (recursively) by tensors and Python numbers."""
    if isinstance(obj, np.ndarray):
        import torch

        return {_NDARRAY: torch.from_numpy(np.ascontiguousarray(obj).copy())}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: to_storable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_storable(v) for v in obj]
    return obj


def from_storable(obj: Any) -> Any:
    """Inverse of :func:`to_storable`."""
    if isinstance(obj, dict):
        if set(obj) == {_NDARRAY}:
            return obj[_NDARRAY].numpy().copy()
        return {k: from_storable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_storable(v) for v in obj]
    return obj


def atomic_save(payload: dict[str, Any], path: Path) -> None:
    """torch.save into a temporary file in the same directory, fsync, then os.replace: a reader (or
    a run killed mid-write) sees either the old checkpoint or the new one, never half of one."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def find_checkpoint(path: str | Path) -> Path | None:
    """The checkpoint file of a run directory or the file itself; None if there is none."""
    path = Path(path)
    if path.is_dir():
        candidate = path / CHECKPOINT_NAME
        return candidate if candidate.is_file() else None
    return path if path.is_file() else None


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and check a native checkpoint; CheckpointError (one line, no torch traceback) otherwise."""
    path = Path(path)
    file = find_checkpoint(path)
    if file is None:
        raise CheckpointError(f"no checkpoint at {path} (expected a run directory holding {CHECKPOINT_NAME} "
                              f"or a checkpoint file)")
    # torch.save writes a zip archive; anything else would get torch's long unpickling advice.
    if not zipfile.is_zipfile(file):
        raise CheckpointError(f"cannot read checkpoint {file}: not a checkpoint file (torch checkpoints are zip "
                              f"archives; this one is corrupt or another kind of file)")
    import torch

    try:
        payload = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds (UnpicklingError, RuntimeError, EOFError, ...)
        raise CheckpointError(f"cannot read checkpoint {file}: it is corrupt, truncated or holds more than "
                              f"tensors and plain containers ({type(err).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{file} is not a uav-marl native checkpoint (format {FORMAT!r} expected)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{file} has checkpoint version {payload.get('version')!r}; this uav-marl reads "
                              f"version {VERSION}")
    missing = [k for k in ("train_config", "env_config", "agents", "learners", "loop") if k not in payload]
    if missing:
        raise CheckpointError(f"{file} is incomplete: missing {', '.join(missing)}")
    payload["path"] = str(file)
    return payload


def is_native_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` (run directory or file) holds a readable native checkpoint."""
    try:
        load_checkpoint(path)
    except CheckpointError:
        return False
    return True
