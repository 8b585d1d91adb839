"""The experiment's files: ``runs.csv`` (one row per finished job, appended and fsynced), the
per-episode training histories (``histories/*.csv.gz``) and ``summary.csv``.

runs.csv is read with a schema: a row that does not parse (a non-numeric or non-finite number, an
empty required cell, a line cut short) is skipped with a :class:`RunsFileWarning` naming the file
and line, and so is a second row of a job already read (a job counts once, however often it was
appended). A header that is not :data:`RUN_FIELDS` is a :class:`RunsFileError`: every row would
look unknown and every job would run again, so the sweep stops and says how to repair the file.
"""

from __future__ import annotations

import csv
import dataclasses
import gzip
import io
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from trainers.checkpoint import WriteError, os_error_text, write_atomically

RUN_FIELDS = ("experiment", "method", "x", "seed", "config_hash", "mission_time_s", "mission_time_std",
              "mission_time_ci95", "success_rate", "eta", "quality", "energy_j", "train_episodes",
              "eval_episodes", "wall_s", "history", "code_version", "finished_at")
# The schema of a runs.csv row: cells that must not be empty, integers, and numbers ("" is a missing
# value, written for NaN, e.g. the eta of a job with no delivered data); every number must be finite.
REQUIRED_RUN_FIELDS = ("experiment", "method", "seed", "config_hash", "finished_at")
INTEGER_RUN_FIELDS = ("seed", "train_episodes", "eval_episodes")
NUMBER_RUN_FIELDS = ("x", "mission_time_s", "mission_time_std", "mission_time_ci95", "success_rate", "eta",
                     "quality", "energy_j", "wall_s")
SUMMARY_FIELDS = ("experiment", "method", "x", "metric", "n", "mean", "std", "ci95", "ci_low", "ci_high")
HISTORIES = "histories"  # the results folder's folder of per-episode training histories


def history_rows(history: Any) -> list[dict[str, Any]]:
    """A TrainResult history (list of per-episode dicts, or dict of per-episode columns) as rows."""
    if history is None:
        return []
    if isinstance(history, dict):
        keys = list(history)
        length = len(next(iter(history.values()))) if keys else 0
        return [{k: _plain(history[k][i]) for k in keys} for i in range(length)]
    rows = []
    for item in history:
        item = dataclasses.asdict(item) if dataclasses.is_dataclass(item) else dict(item)
        rows.append({k: _plain(v) for k, v in item.items()})
    return rows


def _plain(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def write_history(path: Path, rows: list[dict[str, Any]]) -> None:
    """A per-episode history as CSV (gzip-compressed when the name ends in .gz; floats to 7
    significant digits, which keeps mission times exact and returns to 1e-7 relative)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = list(dict.fromkeys(k for row in rows for k in row))
    tmp = path.with_name(path.name + ".tmp")
    with _open_text(tmp, "w") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows({k: f"{v:.7g}" if isinstance(v, float) else v for k, v in row.items()} for row in rows)
    tmp.replace(path)


def _open_text(path: Path, mode: str) -> Any:
    gz = path.name.endswith(".gz") or path.name.endswith(".gz.tmp")
    return gzip.open(path, mode + "t", newline="") if gz else path.open(mode, newline="")


class HistoryFileError(ValueError):
    """A training history that a runs.csv row names is missing, unreadable or lacks a column."""


def history_columns(path: Path, columns: tuple[str, ...] = ("mission_time_s",)) -> dict[str, np.ndarray]:
    """Per-episode columns of a history CSV (.csv or .csv.gz), in episode order (float arrays).
    HistoryFileError naming the file if it is missing or damaged, or a column is missing."""
    try:
        with _open_text(Path(path), "r") as f:
            rows = list(csv.DictReader(f))
    except (OSError, EOFError) as err:  # gzip.BadGzipFile is an OSError
        raise HistoryFileError(f"{path}: the training history a runs.csv row names cannot be read ({err}); "
                               "restore it, or delete that row so that its job runs again") from err
    missing = [c for c in columns if not rows or c not in rows[0]]
    if missing:
        raise HistoryFileError(f"{path}: no {', '.join(missing)} column")
    if "episode" in rows[0]:
        rows.sort(key=lambda r: float(r["episode"]))
    return {c: np.array([float(r[c]) for r in rows]) for c in columns}


class RunsFileError(ValueError):
    """runs.csv cannot be read as a table of runs (its header is damaged)."""


class RunsFileWarning(UserWarning):
    """A runs.csv row was skipped (it does not parse, or repeats a job)."""


def _row_problem(row: dict[str | None, Any]) -> str | None:
    """Why a runs.csv row does not fit the schema, or None."""
    if None in row:  # DictReader's key for cells beyond the header
        return f"more cells than the {len(RUN_FIELDS)} of the header"
    if None in row.values():  # DictReader's value for cells the line lacks
        return f"fewer cells than the {len(RUN_FIELDS)} of the header (a line cut short)"
    for key in REQUIRED_RUN_FIELDS:
        if not row[key]:
            return f"{key} is empty"
    for key in INTEGER_RUN_FIELDS + NUMBER_RUN_FIELDS:
        problem = _number_cell_problem(key, row[key])
        if problem is not None:
            return problem
    return None


def _number_cell_problem(key: str, text: str) -> str | None:
    """Why the cell ``text`` of an integer or number column does not parse, or None ("" is a missing
    value, except for seed)."""
    if text == "" and key != "seed":
        return None
    try:
        value = int(text) if key in INTEGER_RUN_FIELDS else float(text)
    except ValueError:
        return f"{key} = {text!r} is not {'an integer' if key in INTEGER_RUN_FIELDS else 'a number'}"
    if not math.isfinite(value):
        return f"{key} = {text!r} is not finite"
    return None


def read_runs(path: Path) -> list[dict[str, str]]:
    """The valid rows of runs.csv, one per job (see the module docstring); [] if there is no file."""
    if not path.exists() or path.stat().st_size == 0:
        return []
    rows: list[dict[str, str]] = []
    first_line: dict[str, int] = {}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != RUN_FIELDS:
            raise RunsFileError(
                f"{path}: damaged header {','.join(reader.fieldnames or ())!r}; expected {','.join(RUN_FIELDS)}. "
                f"Repair it by making that the first line (the rows keep their columns in this order), or move "
                f"the file away to run every job again")
        for row in reader:
            line = reader.line_num
            problem = _row_problem(row)
            job = row.get("config_hash")
            if problem is None and job in first_line:
                problem = f"job {job} is already on line {first_line[job]} (a job counts once)"
            if problem is not None:
                warnings.warn(f"{path}:{line}: row skipped: {problem}", RunsFileWarning, stacklevel=2)
                continue
            first_line[job] = line
            rows.append(row)
    return rows


def append_run(path: Path, row: dict[str, Any]) -> None:
    """Append one job's row and fsync. A number that read_runs would skip (inf of any type, a string
    such as 'inf', 'nan' or 'abc') is a ValueError naming the column, and nothing is written; a float
    NaN is written as a missing value. A write that fails (a full disk) is a WriteError naming the
    file: the rows before it stay, and a row cut short is skipped on reading (its job runs again)."""
    cells = {key: _fmt(row.get(key)) for key in RUN_FIELDS}
    for key in INTEGER_RUN_FIELDS + NUMBER_RUN_FIELDS:
        problem = _number_cell_problem(key, cells[key])
        if problem is not None:
            raise ValueError(f"{path}: {problem}; the row of job {row.get('config_hash')} is not written")
    try:
        _append_cells(path, cells)
    except OSError as err:
        raise WriteError(f"cannot write {path}: {os_error_text(err)}; the rows of the jobs before are "
                         f"intact") from None


def _append_cells(path: Path, cells: dict[str, str]) -> None:
    new = not path.exists() or path.stat().st_size == 0
    if not new:
        with path.open("rb") as f:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":  # a line cut by an interruption: end it so this row stands alone
                with path.open("a") as g:
                    g.write("\n")
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RUN_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow(cells)
        f.flush()
        os.fsync(f.fileno())


def fmt_x(x: float | None) -> str:
    return "" if x is None else f"{x:g}"


def _fmt(value: Any) -> str:
    """A CSV cell: a numpy scalar as its Python number (repr of np.float64 is 'np.float64(...)'), None and a
    float NaN as a missing value, a float by repr (it reads back exactly)."""
    value = _plain(value)
    if value is None:
        return ""
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


def write_summary(path: Path, rows: list[dict[str, Any]]) -> None:
    """summary.csv, written atomically (a full disk leaves the previous one: a WriteError)."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=SUMMARY_FIELDS)
    writer.writeheader()
    writer.writerows({k: _fmt(r[k]) for k in SUMMARY_FIELDS} for r in rows)
    write_atomically(path, text.getvalue().encode())


def read_summary(path: Path) -> list[dict[str, Any]]:
    with Path(path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["x"] = None if r["x"] == "" else float(r["x"])
        for k in ("n", "mean", "std", "ci95", "ci_low", "ci_high"):
            r[k] = to_float(r[k])
    return rows


def to_float(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan
