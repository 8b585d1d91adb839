"""Running a sweep's pending jobs on a Ray cluster (``uav-marl experiment NAME --address ...``).

Each job is one Ray task of one CPU that runs :func:`~trainers.experiments.jobs.run_job` in a
scratch folder of its node and sends back its runs.csv row and its training history (bytes). The
driver alone writes the store, while the runner holds the results folder's lock, as results come
back: the history under ``histories/`` (written atomically), then the row through the runner's
``finished`` callback (``append_run``, fsynced). A job is named by its hash as in a local sweep, so
a driver killed mid-sweep and started again runs only the jobs without a row.

Ray retries a task whose worker process or node dies (:data:`TASK_RETRIES` times, elsewhere if the
node is gone); a job that raises, or whose retries are spent, is reported as failed and gets no row.
The package travels to the workers as the RLlib backend ships it (:func:`trainers.rllib.ray_setup.init_ray`).
"""

from __future__ import annotations

import socket
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from trainers.checkpoint import WriteError, write_atomically
from trainers.experiments.jobs import Job, run_job

#: Times Ray runs a job again after its worker process or node died (not after the job raised).
TASK_RETRIES = 3
#: Seconds between the driver's looks at its signals while it waits for results (Ctrl-C, SIGTERM).
WAIT_TIMEOUT_S = 1.0
#: Seconds to wait for the head's port to accept a connection before joining.
CONNECT_TIMEOUT_S = 10.0
RAY_EXTRA_HINT = "pip install 'uav-marl[rllib]'"

Finished = Callable[[Job, "dict[str, Any] | None", "BaseException | None"], None]


class RayClusterError(RuntimeError):
    """Ray is not installed, or the cluster at the given address cannot be joined."""


def require_ray(address: str) -> None:
    """RayClusterError naming the extra if Ray cannot be imported (call before any work starts)."""
    from trainers.rllib.ray_setup import loopback_environment

    loopback_environment(address)  # read by Ray at import
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise RayClusterError(f"--address {address}: running jobs on a Ray cluster needs Ray, which the rllib "
                              f"extra installs: {RAY_EXTRA_HINT} ({err})") from err


def run_job_on_worker(job: Job) -> tuple[dict[str, Any], bytes | None]:
    """A Ray task: run ``job`` in a scratch folder of this node; its row and its history file's bytes."""
    with tempfile.TemporaryDirectory(prefix="uav-marl-job-") as scratch:
        row = run_job(job, scratch)
        history = Path(scratch) / row["history"] if row["history"] else None
        return row, history.read_bytes() if history is not None else None


def run_on_ray(pending: list[Job], out_dir: Path, finished: Finished, address: str,
               ship_package: bool = True, retries: int = TASK_RETRIES) -> None:
    """Run ``pending`` as Ray tasks on the cluster at ``address``; ``finished(job, row, error)`` is
    called in this process for each, in the order they end (the caller writes the row)."""
    require_ray(address)
    import ray

    owns_ray = not ray.is_initialized()
    _join(address, ship_package)
    try:
        _report_cluster(ray, len(pending))
        task = ray.remote(num_cpus=1, max_retries=retries)(run_job_on_worker)
        jobs_of = {task.remote(job): job for job in pending}
        _collect(ray, jobs_of, out_dir, finished)
    finally:
        if owns_ray:
            ray.shutdown()


def _join(address: str, ship_package: bool) -> None:
    from trainers.rllib.ray_setup import init_ray

    try:
        _check_reachable(address)
        init_ray(address, ship_package=ship_package)
    except ConnectionError as err:
        raise RayClusterError(f"--address {address}: cannot join the Ray cluster there ({err}); start one "
                              "with 'ray start --head' (docs/interop.md, Sweeps on a Ray cluster)") from err


def _check_reachable(address: str) -> None:
    """ConnectionError at once if nothing listens at HOST:PORT (ray.init would retry for minutes)."""
    host, _, port = address.rpartition(":")
    if address == "auto" or address.startswith("ray://") or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as err:
        raise ConnectionError(f"nothing answers at {address}: {err}") from err


def _report_cluster(ray: Any, pending: int) -> None:
    nodes = [node for node in ray.nodes() if node.get("Alive")]
    cpus = ray.cluster_resources().get("CPU", 0)
    print(f"ray {ray.__version__}: {len(nodes)} node(s), {cpus:g} CPU(s); {pending} job(s) as tasks of 1 CPU",
          file=sys.stderr, flush=True)


def _collect(ray: Any, jobs_of: dict[Any, Job], out_dir: Path, finished: Finished) -> None:
    """Hand each result to ``finished`` as it comes back; cancel the rest if interrupted."""
    remaining = list(jobs_of)
    try:
        while remaining:
            done, remaining = ray.wait(remaining, num_returns=1, timeout=WAIT_TIMEOUT_S)
            for ref in done:
                job = jobs_of[ref]
                try:
                    row, history = ray.get(ref)
                except Exception as err:  # noqa: BLE001 - a failed job must not stop the sweep
                    finished(job, None, _cause(ray, err))
                    continue
                try:
                    if history is not None:
                        write_atomically(out_dir / row["history"], history)
                except WriteError as err:  # as a job whose history cannot be written locally
                    finished(job, None, err)
                    continue
                finished(job, row, None)
    except BaseException:
        # Interrupted: stop the queued and running tasks; finished rows are already on disk.
        for ref in remaining:
            ray.cancel(ref, force=True)
        raise


def _cause(ray: Any, error: Exception) -> BaseException:
    """The job's own exception for one it raised; Ray's (a lost worker or node) otherwise."""
    if isinstance(error, ray.exceptions.RayTaskError) and error.cause is not None:
        return error.cause
    return error

