"""Checkpoints of native training runs: written atomically, read with ``weights_only=True``, verified.

A run directory holds ``checkpoint.pt`` (the latest), ``config.yaml``, ``metrics.csv``,
``episodes.csv`` and TensorBoard event files under ``tb/``. A checkpoint is a dict::

    {"format": FORMAT, "version": VERSION, "train_config": {...}, "env_config": {...},
     "agents": [...], "policy_scope": {...}, "learners": {agent: learner.state_dict()}, "loop": {...},
     "env": {...}, "torch_rng": ByteTensor, "sha256": hex digest of everything else}

The loop entry holds counters, not the episode and update histories: those are the run
directory's episodes.csv and metrics.csv, which a resume reads back (so checkpoints stay small).
On load the digest is recomputed (a flipped bit anywhere is refused), every floating-point tensor
must be finite and the loop counters must be consistent.

numpy arrays are stored as tensors (tagged), because the safe unpickler only rebuilds tensors and
plain Python containers. Any failure to read or fit a checkpoint is a :class:`CheckpointError` with a
one-line message. torch is imported where a checkpoint is written or read, so that the command line
can name the run directory's files and errors on an install without torch.

This module owns the checkpoint: its payload (:func:`checkpoint_payload`), writing and reading it,
its verification, and the resume rules: which configuration a resumed run takes
(:func:`configs_from_checkpoint`), what may differ from it (:data:`RESUMABLE_CHANGES`,
:func:`check_compatible`, :func:`resume_settings`) and the logs it counts, read back (:func:`logged_rows`).
"""

from __future__ import annotations

import csv
import errno
import hashlib
import io
import math
import os
import pickle
import re
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainers.config import TrainConfig, apply_set_options
from uav_marl.config import ConfigError, EnvConfig, as_dict, from_mapping

FORMAT = "uav-marl-native"
VERSION = 2  # 2: a sha256 digest; histories in the run directory's CSVs, not in the checkpoint
EVALUATION_NAME = "evaluation.json"  # what uav-marl evaluate writes into a run directory
CHECKPOINT_NAME = "checkpoint.pt"
_NDARRAY = "__ndarray__"
#: TrainConfig fields a native resume may change with --set train.KEY=VALUE: how the run is carried
#: out, not what it computes (learner_workers changes no number computed: trainers.parallel).
RESUME_SET_FIELDS = ("checkpoint_every", "learner_workers")
#: TrainConfig fields a resumed run may change: the budget (--episodes / --steps) and RESUME_SET_FIELDS.
RESUMABLE_CHANGES = ("episodes", "steps", *RESUME_SET_FIELDS)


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
        """The checkpoint's ``loop`` entry, with the training time so far (``history`` and ``updates``
        are the rows of episodes.csv and metrics.csv, not stored here)."""
        return to_storable({"update": self.update, "global_step": self.global_step, "episodes": self.episodes,
                            "wall_time_s": wall_time_s, "obs": self.obs, "ep_return": self.ep_return})

    @classmethod
    def from_payload(cls, payload: dict[str, Any], agents: tuple[str, ...], history: dict[str, list],
                     updates: list[dict[str, float]]) -> RunState:
        """The state of a checkpoint's ``loop`` entry with the history and updates read from the CSVs."""
        loop = from_storable(payload)
        return cls(obs={a: np.asarray(loop["obs"][a], dtype=np.float32) for a in agents},
                   ep_return={a: np.asarray(loop["ep_return"][a], dtype=np.float64) for a in agents},
                   history=history, updates=updates,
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


class WriteError(RuntimeError):
    """A run's file could not be written (a full disk, no permission); its previous version is intact."""


def write_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` into a temporary file in the same directory, fsync, then os.replace: a reader
    (or a run killed mid-write) sees either the old file or the new one, never half of one. An
    OSError (ENOSPC, ...) is a one-line WriteError naming the path; the temporary file is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp's 0600, not the mode open() gives (0644 under umask 022)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise WriteError(f"cannot write {path}: {os_error_text(err)}; the previous {path.name} is "
                             f"intact") from None
        raise


def current_umask() -> int:
    """The process's umask, which os.umask reads only by setting it: set back at once, to 0o077 meanwhile,
    so that a file another thread creates in between is, if anything, less readable."""
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def os_error_text(err: OSError) -> str:
    """``No space left on device (ENOSPC)``: the message and the errno's name, which people search for."""
    name = errno.errorcode.get(err.errno, str(err.errno)) if err.errno is not None else "no errno"
    return f"{err.strerror or err} ({name})"


def atomic_save(payload: dict[str, Any], path: Path) -> None:
    """torch.save into memory (torch turns a failed file write into an error without its errno; a
    checkpoint holds no history, so it is small), then :func:`write_atomically`."""
    import torch

    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomically(path, buffer.getvalue())


def payload_digest(payload: Any) -> str:
    """SHA-256 of a checkpoint payload's content: keys in order, tensors by dtype, shape and bytes,
    other leaves by type and repr (exact for floats)."""
    import torch

    digest = hashlib.sha256()

    def feed(obj: Any) -> None:
        if isinstance(obj, dict):
            digest.update(b"{%d" % len(obj))
            for key, value in obj.items():
                feed(key)
                feed(value)
        elif isinstance(obj, (list, tuple)):
            digest.update(b"[%d" % len(obj))
            for value in obj:
                feed(value)
        elif isinstance(obj, torch.Tensor):
            flat = obj.detach().cpu().contiguous().reshape(-1)
            digest.update(f"T{flat.dtype}{tuple(obj.shape)}".encode())
            digest.update(flat.view(torch.uint8).numpy().tobytes())
        else:
            digest.update(repr((type(obj).__name__, obj)).encode())

    feed(payload)
    return digest.hexdigest()


def save_checkpoint(payload: dict[str, Any], path: Path) -> None:
    """:func:`atomic_save` of ``payload`` with its digest (``sha256``), which load_checkpoint verifies."""
    atomic_save({**payload, "sha256": payload_digest(payload)}, path)


def _non_finite_tensor(obj: Any, where: str) -> str | None:
    """The dotted name of the first floating-point tensor in ``obj`` holding NaN or inf, or None."""
    import torch

    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = enumerate(obj)
    else:
        if isinstance(obj, torch.Tensor) and obj.is_floating_point() and not bool(torch.isfinite(obj).all()):
            return where
        return None
    for key, value in items:
        found = _non_finite_tensor(value, f"{where}.{key}" if where else str(key))
        if found is not None:
            return found
    return None


def _counter_problem(payload: dict[str, Any]) -> str | None:
    """What is inconsistent in the loop counters, or None: each update is one rollout of
    num_envs x rollout_steps env steps, and an episode takes at least one step."""
    loop, train = payload["loop"], payload["train_config"]
    counters = {name: loop.get(name) for name in ("update", "global_step", "episodes")}
    for name, value in counters.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            return f"loop counter {name} = {value!r} is not a non-negative integer"
    wall = loop.get("wall_time_s")
    if not isinstance(wall, float) or not math.isfinite(wall) or wall < 0:
        return f"loop wall_time_s = {wall!r} is not a finite non-negative number"
    steps_per_update = int(train.get("num_envs", 0)) * int(train.get("rollout_steps", 0))
    if counters["global_step"] != counters["update"] * steps_per_update:
        return (f"loop counter global_step = {counters['global_step']} is not update x num_envs x rollout_steps "
                f"= {counters['update']} x {steps_per_update}")
    if counters["episodes"] > counters["global_step"]:
        return f"loop counter episodes = {counters['episodes']} exceeds global_step = {counters['global_step']}"
    return None


def verify_checkpoint(payload: dict[str, Any], file: Path) -> None:
    """CheckpointError ``FILE: what is wrong`` unless the digest matches, every floating-point tensor
    is finite and the loop counters are consistent."""
    stored = payload.pop("sha256", None)
    if stored is None:
        raise CheckpointError(f"{file}: no sha256 digest; it was not written by uav-marl's save_checkpoint")
    if payload_digest(payload) != stored:
        raise CheckpointError(f"{file}: sha256 mismatch: the file changed after it was written (a flipped bit, "
                              f"a partial copy or an edit); use an intact copy or train anew")
    non_finite = _non_finite_tensor(payload, "")
    if non_finite is not None:
        raise CheckpointError(f"{file}: {non_finite} holds NaN or inf")
    problem = _counter_problem(payload)
    if problem is not None:
        raise CheckpointError(f"{file}: {problem}")


def _refusal_reason(err: Exception) -> str:
    """Why torch's safe unpickler refused a file, in one line, keeping its warning about weights_only=False."""
    if not isinstance(err, pickle.UnpicklingError):
        return f"it is corrupt, truncated or holds more than tensors and plain containers ({type(err).__name__})"
    text = " ".join(str(err).split())
    refused = re.search(r"GLOBAL ([\w.]+)", text)
    warning = re.search(r"Re-running .*?arbitrary code execution\.(?: Do it only if you got the file from a "
                        r"trusted source\.)?", text)
    what = f" (GLOBAL {refused[1]})" if refused else ""
    return (f"it holds Python objects{what}, not only tensors and plain containers, and was refused; "
            f"torch's warning: {warning[0] if warning else text[:300]}")


def atomic_write_text(path: Path, text: str) -> None:
    write_atomically(path, text.encode())


def discard_previous_run(directory: Path) -> None:
    """Before a new run starts in ``directory`` (``uav-marl train --force``): remove the previous run's
    checkpoint and evaluation before anything of the new run is written, so that a new run killed
    before its own first checkpoint leaves no checkpoint that ``--resume`` or ``evaluate`` would take
    for it (both refuse: no checkpoint.pt)."""
    removed = False
    for name in (CHECKPOINT_NAME, EVALUATION_NAME):
        if (directory / name).exists():
            (directory / name).unlink()
            removed = True
    if removed:  # the removals reach the disk before the new run's files
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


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
        raise CheckpointError(f"cannot read checkpoint {file}: {_refusal_reason(err)}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{file} is not a uav-marl native checkpoint (format {FORMAT!r} expected)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{file} has checkpoint version {payload.get('version')!r}; this uav-marl reads "
                              f"version {VERSION}")
    missing = [k for k in ("train_config", "env_config", "agents", "learners", "loop") if k not in payload]
    if missing:
        raise CheckpointError(f"{file} is incomplete: missing {', '.join(missing)}")
    verify_checkpoint(payload, file)
    payload["path"] = str(file)
    return payload


def is_native_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` (run directory or file) holds a readable native checkpoint."""
    try:
        load_checkpoint(path)
    except CheckpointError:
        return False
    return True


# ---------------------------------------------------------------------------------------------
# The payload and the resume rules
# ---------------------------------------------------------------------------------------------
def checkpoint_payload(train_config: TrainConfig, env_config: EnvConfig, agents: tuple[str, ...], *,
                       policy_scope: dict[str, Any], learners: dict[str, dict[str, Any]], loop: dict[str, Any],
                       env: Any, torch_rng: Any, paused: list[Any] | None = None) -> dict[str, Any]:
    """A native checkpoint's payload (the module docstring lists its entries), for :func:`save_checkpoint`:
    ``learners`` the learners' state dicts, ``loop`` :meth:`RunState.to_payload`, ``env`` the stored
    simulator state (one per N with ``num_users_mix``), ``torch_rng`` torch's global RNG state,
    ``paused`` (only with ``num_users_mix``) the waiting copies' stored observations and returns."""
    payload = {"format": FORMAT, "version": VERSION, "train_config": as_dict(train_config),
               "env_config": as_dict(env_config), "agents": list(agents), "policy_scope": policy_scope,
               "learners": learners, "loop": loop, "env": env, "torch_rng": torch_rng}
    if paused is not None:
        payload["paused"] = paused
    return payload


def check_compatible(checkpoint: dict[str, Any], train_config: TrainConfig, env_config: EnvConfig) -> None:
    """CheckpointError unless the checkpoint was made with these configs (budget changes allowed). A
    field the checkpoint lacks (added to TrainConfig since) counts as its default, which trains as before."""
    saved_train = {**as_dict(TrainConfig()), **checkpoint["train_config"]}
    now_train = as_dict(train_config)
    diffs = [k for k in sorted(set(saved_train) | set(now_train))
             if k not in RESUMABLE_CHANGES and saved_train.get(k) != now_train.get(k)]
    saved_env, now_env = dict(checkpoint["env_config"]), as_dict(env_config)
    diffs += [f"env.{k}" for k in sorted(set(saved_env) | set(now_env)) if saved_env.get(k) != now_env.get(k)]
    if diffs:
        raise CheckpointError(f"checkpoint {checkpoint['path']} was made with a different configuration "
                              f"({', '.join(diffs[:8])}{', ...' if len(diffs) > 8 else ''}); resume with the "
                              f"run's own config")


def resume_settings(assignments: list[str]) -> dict[str, Any]:
    """The TrainConfig values of a native resume's ``--set train.KEY=VALUE``: only RESUME_SET_FIELDS,
    else a ConfigError naming the others."""
    train_values: dict[str, Any] = {}
    env_values: dict[str, Any] = {}
    apply_set_options(assignments, train_values, env_values)
    refused = [f"env.{k}" for k in env_values] + [f"train.{k}" for k in train_values if k not in RESUME_SET_FIELDS]
    if refused:
        raise ConfigError(f"--resume continues the run with its own configuration: --set {', '.join(refused)} cannot "
                          f"change (only {', '.join('train.' + k for k in RESUME_SET_FIELDS)} may)")
    return train_values


def configs_from_checkpoint(checkpoint: dict[str, Any]) -> tuple[TrainConfig, EnvConfig]:
    """The TrainConfig and EnvConfig stored in a checkpoint (CheckpointError if they no longer validate)."""
    try:
        return (from_mapping(TrainConfig, checkpoint["train_config"]),
                from_mapping(EnvConfig, checkpoint["env_config"]))
    except (ConfigError, TypeError) as err:
        raise CheckpointError(f"checkpoint {checkpoint['path']} holds a configuration this version cannot "
                              f"read: {err}") from None


def episode_fields(agents: tuple[str, ...]) -> list[str]:
    """The columns of episodes.csv (and the keys of a run's episode history)."""
    return ["episode", "global_step", "mission_time_s", "success", *(f"return/{a}" for a in agents)]


def _logged_number(text: str) -> float | int:
    """A metrics.csv cell as the loop wrote it: the counters are ints, the rest floats (repr, exact)."""
    try:
        return int(text)
    except ValueError:
        return float(text)


def _episode_value(key: str, text: str) -> Any:
    if key == "success":
        if text not in ("True", "False"):
            raise ValueError(f"success is {text!r}, not True or False")
        return text == "True"
    return int(text) if key in ("episode", "global_step") else float(text)


def logged_rows(out_dir: Path, agents: tuple[str, ...], updates: int,
                episodes: int) -> tuple[list[dict[str, float]], dict[str, list]]:
    """The first ``updates`` rows of metrics.csv and ``episodes`` rows of episodes.csv, which a
    checkpoint counts but does not hold, parsed back to the values the loop wrote. CheckpointError
    naming the file (and line) if one holds fewer rows, another header or a value that does not parse."""
    columns = episode_fields(agents)
    history: dict[str, list] = {key: [] for key in columns}
    update_rows: list[dict[str, float]] = []
    for name, wanted in (("metrics.csv", updates), ("episodes.csv", episodes)):
        path = out_dir / name
        if wanted == 0:
            continue
        try:
            with open(path, newline="") as fh:
                reader = csv.DictReader(fh)
                if name == "episodes.csv" and reader.fieldnames != columns:
                    raise CheckpointError(f"{path}: header {reader.fieldnames} is not {columns}")
                for index, row in enumerate(reader):
                    if index == wanted:
                        break
                    line = index + 2
                    if name == "metrics.csv":  # an empty cell is a key the row did not have (restval)
                        update_rows.append({key: _logged_number(text) for key, text in row.items() if text != ""})
                    else:
                        for key in columns:
                            history[key].append(_episode_value(key, row[key]))
        except OSError as err:
            raise CheckpointError(f"{path}: cannot read the run's {name} ({err.strerror}); the checkpoint counts "
                                  f"{wanted} rows in it") from None
        except (ValueError, TypeError) as err:
            raise CheckpointError(f"{path}: line {line}: {err}") from None
        have = len(update_rows) if name == "metrics.csv" else len(history["episode"])
        if have < wanted:
            raise CheckpointError(f"{path}: {have} rows, but the checkpoint counts {wanted}; the run directory's "
                                  f"logs do not belong to this checkpoint")
    return update_rows, history
