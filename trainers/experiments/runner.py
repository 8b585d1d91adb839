"""Running an experiment: its pending jobs (in parallel processes if asked), rows copied from
sibling experiments, then summary.csv and figure.png."""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from trainers.experiments.jobs import Job, make_jobs, run_job
from trainers.experiments.plots import plot_experiment
from trainers.experiments.ray_pool import run_on_ray
from trainers.experiments.spec import EXPERIMENTS, REFERENCE_METHODS, RL_METHODS, Experiment
from trainers.experiments.store import HISTORIES, append_run, fmt_x, read_runs, write_summary
from trainers.experiments.summary import matching_runs, summarise_experiment
from trainers.rundir import SIGTERM_EXIT_STATUS, die_with_parent, hold_directory
from uav_marl.jit import compiling_notice_flag, say_when_compiling

#: Seconds an interrupted sweep gives its workers to unwind their jobs after SIGTERM (releasing the
#: jobs' locks, removing their ``*.tmp`` files) before it kills them.
WORKER_STOP_GRACE_S = 5.0


def _init_worker(parent_pid: int, compiling_said: Any) -> None:
    # A worker that outlived a killed sweep would finish its job holding the job's lock, then wait forever.
    die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group: the sweep stops its workers (_stop_workers), so that none
    # unwinds its job alone and then takes the next queued one.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    if compiling_said is not None:  # the sweep's one line for the kernels its workers compile
        say_when_compiling(compiling_said)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"


def run_experiment(experiment: Experiment, out_root: str | Path = "results", jobs: int = 1,
                   progress: bool = True, address: str | None = None, ship_package: bool = True) -> dict[str, Any]:
    """Run the experiment's pending jobs, then write summary.csv and figure.png (atomically), unless
    every learner job that ran failed: those files would show the baselines alone as the figure.

    Returns a dict with the out dir, the number of jobs, how many ran, how many were skipped, the
    failures (label, error) of jobs that raised (those get no row and re-run next time) and whether
    the summary was written. A runs.csv that cannot be written (a full disk) stops the sweep with a
    WriteError; the rows already there stay.

    With ``address`` ('auto', 'HOST:PORT') the jobs run as tasks on that Ray cluster
    (:mod:`~trainers.experiments.ray_pool`, shipping the package unless ``ship_package`` is False)
    instead of ``jobs`` local processes.
    """
    out_dir = Path(out_root) / experiment.spec.name
    # One sweep per results folder: two would append every job twice (DirectoryInUse for the second).
    with hold_directory(out_dir, "results folder", folders=(HISTORIES,)):
        return _run_pending_jobs(experiment, out_dir, jobs, progress, address, ship_package)


def _run_pending_jobs(experiment: Experiment, out_dir: Path, jobs: int, progress: bool, address: str | None,
                      ship_package: bool) -> dict[str, Any]:
    runs_path = out_dir / "runs.csv"
    all_jobs = make_jobs(experiment)
    done = {row["config_hash"] for row in read_runs(runs_path)}
    reused = reuse_sibling_runs(all_jobs, done, out_dir)
    done |= reused
    pending = [job for job in all_jobs if job.config_hash not in done]
    failures: list[tuple[str, str]] = []
    bar = _progress_bar(len(all_jobs), len(all_jobs) - len(pending), experiment.spec.name, progress)
    started = time.perf_counter()

    def finished(job: Job, row: dict[str, Any] | None, error: BaseException | None) -> None:
        if error is not None:
            failures.append((job.label, f"{type(error).__name__}: {error}"))
            print(f"job failed: {job.label}: {type(error).__name__}: {error}", file=sys.stderr)
        else:
            try:
                append_run(runs_path, row)
            except ValueError as err:  # a non-finite result: the job counts as failed, the sweep goes on
                failures.append((job.label, str(err)))
                print(f"job failed: {job.label}: {err}", file=sys.stderr)
        if bar is not None:
            bar.set_postfix_str(job.label, refresh=False)
            bar.update(1)

    try:
        if address is not None and pending:
            run_on_ray(pending, out_dir, finished, address, ship_package)
        elif jobs <= 1 or len(pending) <= 1:
            for job in pending:
                try:
                    row, error = run_job(job, out_dir), None
                except Exception as err:  # noqa: BLE001 - a failed job must not stop the sweep
                    row, error = None, err
                finished(job, row, error)
        else:
            _run_parallel(pending, out_dir, jobs, finished)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - started
    failed = {label for label, _ in failures}
    learners = [job for job in pending if job.method in RL_METHODS]
    summary_written = not (learners and all(job.label in failed for job in learners))
    if summary_written:
        write_outputs(experiment, out_dir)
    return {"out_dir": out_dir, "jobs": len(all_jobs), "ran": len(pending) - len(failures),
            "skipped": len(all_jobs) - len(pending) - len(reused), "reused": len(reused), "failures": failures,
            "elapsed_s": elapsed, "summary_written": summary_written}


def write_outputs(experiment: Experiment, out_dir: Path) -> None:
    """summary.csv and figure.png from the rows under ``out_dir``, each written atomically."""
    summary_rows = summarise_experiment(experiment, out_dir)
    write_summary(out_dir / "summary.csv", summary_rows)
    plot_experiment(experiment, summary_rows, out_dir / "figure.png", matching_runs(experiment, out_dir))


def reuse_sibling_runs(jobs: list[Job], done: set[str], out_dir: Path) -> set[str]:
    """Copy finished jobs with the same hash from the other experiments under the same root.

    The settings overlap (Fig. 6's are Fig. 4's at N = 5; Fig. 5b's 100 Mb is Fig. 4's N = 8;
    Fig. 5a's lambda = 0.5 is Fig. 4's N = 5), and where the specs' TrainConfigs agree too, the jobs
    have the same hash. A hash covers everything that determines a job's result, so a copy is exactly
    the row a re-run would give. Returns the hashes copied.
    """
    wanted = {job.config_hash: job for job in jobs if job.config_hash not in done
              and job.method not in REFERENCE_METHODS}
    copied: set[str] = set()
    if not wanted:
        return copied
    # The figure experiments' folders only: others under the root (generalisation/) keep rows of another form.
    siblings = (out_dir.parent / name / "runs.csv" for name in EXPERIMENTS if name != out_dir.name)
    for sibling in sorted(path for path in siblings if path.exists()):
        for row in read_runs(sibling):
            job = wanted.get(row["config_hash"])
            if job is None or row["config_hash"] in copied:
                continue
            # The sibling's x is its own setting (N = 8 for Fig. 5b's 100 Mb): the row gets this job's,
            # and its history this job's file name.
            row = dict(row, experiment=job.experiment, x=fmt_x(job.x))
            if row.get("history"):
                source = sibling.parent / row["history"]
                if not source.exists():
                    continue
                target = out_dir / job.history
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(source.read_bytes())
                row["history"] = job.history
            append_run(out_dir / "runs.csv", row)
            copied.add(row["config_hash"])
    return copied


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    # The running job's finally blocks let go of its run directory; _run_job_in_worker then ends the worker.
    raise SystemExit(SIGTERM_EXIT_STATUS)


def _run_job_in_worker(job: Job, out_dir: Path) -> dict[str, Any]:
    """:func:`run_job` in a pool worker; SIGTERM ends the worker once the job has unwound. The pool
    would report the SystemExit as the job's error and hand the worker the next queued job."""
    try:
        return run_job(job, out_dir)
    except SystemExit:
        sys.stderr.flush()
        os._exit(SIGTERM_EXIT_STATUS)


def _run_parallel(pending: list[Job], out_dir: Path, workers: int, finished: Any) -> None:
    """Run jobs in ``workers`` spawned processes; rows are written here, by one writer, as jobs end."""
    context = multiprocessing.get_context("spawn")
    others = set(multiprocessing.active_children())
    # The workers are started by this thread (submit), whose end they die with (see die_with_parent).
    executor = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker,
                                   initargs=(os.getpid(), compiling_notice_flag()))
    futures: dict[Future, Job] = {}
    try:
        for job in pending:
            futures[executor.submit(_run_job_in_worker, job, out_dir)] = job
        remaining = set(futures)
        while remaining:
            complete, remaining = wait(remaining, return_when=FIRST_COMPLETED)
            for future in complete:
                error = future.exception()
                finished(futures[future], None if error else future.result(), error)
    except BaseException:
        # Interrupted: drop queued jobs and stop running ones (their trainer checkpoints stay, so
        # they resume next time); finished rows are already on disk.
        with _signals_ignored():  # a second SIGTERM or Ctrl-C must not cut the stopping short
            executor.shutdown(wait=False, cancel_futures=True)
            _stop_workers([process for process in multiprocessing.active_children() if process not in others])
            executor.shutdown(wait=True)
        raise
    executor.shutdown(wait=True)


def _stop_workers(workers: list[multiprocessing.process.BaseProcess]) -> None:
    """SIGTERM each worker, SIGKILL those still there after WORKER_STOP_GRACE_S (busy in native code,
    or stopped), and wait for them to be gone."""
    for worker in workers:
        worker.terminate()
    if _wait_for_exit(workers, WORKER_STOP_GRACE_S):
        return
    for worker in workers:
        worker.kill()
    _wait_for_exit(workers, WORKER_STOP_GRACE_S)


def _wait_for_exit(workers: list[multiprocessing.process.BaseProcess], timeout_s: float) -> bool:
    """Wait up to ``timeout_s`` for every worker to end; whether they all did."""
    deadline = time.monotonic() + timeout_s
    running = [worker.sentinel for worker in workers]
    while running and time.monotonic() < deadline:
        ended = multiprocessing.connection.wait(running, timeout=max(deadline - time.monotonic(), 0.0))
        running = [sentinel for sentinel in running if sentinel not in ended]
    return not running


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """SIGINT and SIGTERM ignored for the block (signal handlers are the main thread's only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.signal(signum, signal.SIG_IGN) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _progress_bar(total: int, initial: int, name: str, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc=f"{name} jobs", unit="job", dynamic_ncols=True)
