"""Sweeps on a Ray cluster (``uav-marl experiment ... --address``, trainers/experiments/ray_pool.py),
on a two-node cluster that the tests start with ``ray start`` and stop at the end (skipped without
the rllib extra): the rows a local ``--jobs 2`` sweep gives, a lost worker node, a killed driver.

Every node is on loopback: the head at 127.0.0.2 and the worker at 127.0.0.3 (127.0.0.0/8). Ray
2.61's ``ray start --address`` rewrites 127.0.0.1 (and ``localhost``) to the machine's external
interface, and refuses to join a cluster under RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, the flag that
stops that rewrite; other loopback addresses it keeps. The nodes share a random token (Ray's token
authentication), passed to them and to the drivers only, and are stopped by process id (those whose
command line names one of their temporary folders, and their children), never by ``ray stop``, which
would stop every Ray instance of the machine. The drivers are ``uav-marl experiment`` processes.
"""

from __future__ import annotations

import csv
import gzip
import importlib.util
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml

if importlib.util.find_spec("ray") is None:
    pytest.skip("the Ray cluster tests need the rllib extra", allow_module_level=True)
pytest.importorskip("torch")
if not Path("/proc/self/cmdline").exists():
    pytest.skip("the cluster's processes are found through /proc", allow_module_level=True)

from trainers.experiments import cli, jobs, spec  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).parent / "ray"
HEAD_IP, WORKER_IP = "127.0.0.2", "127.0.0.3"
TIMING_FIELDS = ("wall_s", "finished_at")
QUICK_USERS = spec.load_experiment("users", quick=True)
#: The sweeps that the faults interrupt: the quick users sweep without its learners, whose first job in
#: each new worker process spends most of its time importing torch.
NO_LEARNERS = [m for m in QUICK_USERS.spec.methods if m not in spec.RL_METHODS]
DRIVER_TIMEOUT_S = 240


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_table(folders: list[Path]) -> dict[int, tuple[int, str, bool]]:
    """pid -> (parent pid, command line, whether it has a file under one of ``folders`` open)."""
    table = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            files = [os.readlink(fd) for fd in (entry / "fd").iterdir()]
        except (OSError, IndexError, ValueError):  # gone meanwhile, or not ours to read
            continue
        table[int(entry.name)] = (ppid, cmdline, any(f.startswith(str(d)) for f in files for d in folders))
    return table


def processes_naming(folders: list[Path], program: str = "") -> set[int]:
    """Processes whose command line names one of ``folders`` or that hold a file under one open (Ray's
    worker processes rename themselves 'ray::...' and outlive a killed raylet), and their descendants;
    with ``program``, only those whose command is that program."""
    table = process_table(folders)
    found = {pid for pid, (_, cmd, holds) in table.items() if holds or any(str(d) in cmd for d in folders)}
    if program:
        return {pid for pid in found if Path(table[pid][1].split(" ", 1)[0]).name == program}
    while True:
        children = {pid for pid, (ppid, _, _) in table.items() if ppid in found} - found
        if not children:
            return found
        found |= children


def kill_and_wait(pids: set[int], timeout_s: float = 20.0) -> set[int]:
    """SIGKILL ``pids``; those still alive after ``timeout_s``."""
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        alive = {pid for pid in pids if Path(f"/proc/{pid}").exists() and "Z" not in _state(pid)}
        if not alive:
            return set()
        time.sleep(0.1)
    return alive


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "Z"


class LocalCluster:
    """A head and a worker node, one CPU each, started by ``ray start`` on loopback."""

    def __init__(self) -> None:
        self.token = secrets.token_hex(32)
        self.port = free_port()
        self.address = f"{HEAD_IP}:{self.port}"
        # Short paths: Ray's Unix sockets live under them.
        self.head_dir = Path(tempfile.mkdtemp(prefix="uvh", dir="/tmp"))
        self.worker_dir = Path(tempfile.mkdtemp(prefix="uvw", dir="/tmp"))

    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH")}
        return {**env, "RAY_AUTH_TOKEN": self.token, "RAY_USAGE_STATS_ENABLED": "0", **extra}

    def start(self) -> None:
        common = ["--num-cpus", "1", "--disable-usage-stats"]
        self._ray_start(["--head", "--node-ip-address", HEAD_IP, "--port", str(self.port), "--include-dashboard",
                         "false", "--dashboard-port", str(free_port()), "--temp-dir", str(self.head_dir), *common])
        self._ray_start(["--address", self.address, "--node-ip-address", WORKER_IP,
                         "--temp-dir", str(self.worker_dir), *common])

    def _ray_start(self, args: list[str]) -> None:
        # Output to a file: the node's daemons inherit it, and a pipe would stay open after ray start exits.
        with tempfile.TemporaryFile("w+") as log:
            # A worker node joins only where multi-node clusters are enabled (the explicit loopback IPs keep it local).
            done = subprocess.run([str(RAY), "start", *args], stdout=log, stderr=subprocess.STDOUT, timeout=120,
                                  stdin=subprocess.DEVNULL, env=self.env(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="1"))
            log.seek(0)
            assert done.returncode == 0, log.read()[-3000:]

    def kill_worker_raylet(self) -> int:
        (raylet,) = processes_naming([self.worker_dir], program="raylet")
        assert not kill_and_wait({raylet})
        return raylet

    def stop(self) -> None:
        folders = [self.head_dir, self.worker_dir]
        left = kill_and_wait(processes_naming(folders))
        for folder in folders:
            shutil.rmtree(folder, ignore_errors=True)
        assert not left, f"Ray processes still alive: {left}"


@pytest.fixture(scope="module")
def cluster():
    cluster = LocalCluster()
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.stop()
    assert not processes_naming([cluster.head_dir, cluster.worker_dir])


def spec_file(folder: Path, methods: list[str]) -> Path:
    """The packaged users.yaml whose quick profile runs only ``methods`` (same jobs, same hashes)."""
    data = yaml.safe_load((spec.EXPERIMENT_DIR / "users.yaml").read_text())
    data["quick"]["methods"] = methods
    path = folder / "spec" / "users.yaml"  # the file's stem is the experiment's name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data))
    return path


def driver_args(config: Path | None, out: Path, address: str) -> list[str]:
    return [sys.executable, "-m", "trainers.experiments.cli", "users", "--quick", "--out", str(out), "--no-progress",
            "--address", address, *(["--config", str(config)] if config else [])]


def run_driver(cluster: LocalCluster, config: Path | None, out: Path) -> subprocess.CompletedProcess:
    done = subprocess.run(driver_args(config, out, cluster.address), capture_output=True, text=True, cwd=ROOT,
                          env=cluster.env(), timeout=DRIVER_TIMEOUT_S, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    return done


def stored_rows(out: Path) -> list[dict[str, str]]:
    """Every complete line of OUT/users/runs.csv (a repeated job would be two)."""
    with (out / "users" / "runs.csv").open(newline="") as f:
        return [row for row in csv.DictReader(f) if row.get("finished_at")]


def timeless(rows: list[dict[str, str]]) -> dict[str, dict[str, str]]:
    """Rows by job hash, without their timings; a job stored twice is an error."""
    by_hash = {row["config_hash"]: {k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in rows}
    assert len(by_hash) == len(rows), "a job has two rows"
    return by_hash


def history_without_times(path: Path) -> list[list[str]]:
    with gzip.open(path, "rt", newline="") as f:
        table = list(csv.reader(f))
    drop = table[0].index("wall_time_s")
    return [[cell for i, cell in enumerate(line) if i != drop] for line in table]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, dict[str, dict[str, str]]]:
    """The quick users sweep with --jobs 2 (local processes): its folder and its rows."""
    folder = tmp_path_factory.mktemp("local")
    assert cli.main(["users", "--quick", "--jobs", "2", "--out", str(folder), "--no-progress"]) == 0
    return folder, timeless(stored_rows(folder))


def test_cluster_sweep_gives_the_rows_of_a_local_two_process_sweep(cluster, reference, tmp_path):
    local, expected = reference
    done = run_driver(cluster, None, tmp_path)
    assert "2 node(s), 2 CPU(s)" in done.stderr and "0 failed" in done.stdout
    rows = timeless(stored_rows(tmp_path))
    assert len(rows) == len(jobs.make_jobs(QUICK_USERS)) and rows == expected  # cell for cell, code_version too
    histories = [row["history"] for row in rows.values() if row["history"]]
    assert len(histories) == sum(job.method in spec.RL_METHODS for job in jobs.make_jobs(QUICK_USERS))
    for history in histories:
        assert history_without_times(tmp_path / "users" / history) == history_without_times(local / "users" / history)
    assert not list((tmp_path / "users").glob("runs/*")), "the workers' trainer folders stay on their nodes"


def wait_for_rows(out: Path, count: int, driver: subprocess.Popen, timeout_s: float = DRIVER_TIMEOUT_S) -> None:
    runs = out / "users" / "runs.csv"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert driver.poll() is None, "the driver ended before the fault"
        if runs.exists() and len(stored_rows(out)) >= count:
            return
        time.sleep(0.05)
    raise AssertionError(f"fewer than {count} rows after {timeout_s} s")


def test_a_driver_killed_mid_sweep_and_started_again_runs_only_the_missing_jobs(cluster, reference, tmp_path):
    _, expected = reference
    config = spec_file(tmp_path, NO_LEARNERS)
    driver = subprocess.Popen(driver_args(config, tmp_path, cluster.address), cwd=ROOT, env=cluster.env(),
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_rows(tmp_path, 3, driver)
    finally:
        driver.kill()
        driver.wait()
    before = stored_rows(tmp_path)
    total = len(jobs.make_jobs(spec.load_experiment(config, quick=True)))
    assert 3 <= len(before) < total
    done = run_driver(cluster, config, tmp_path)
    assert re.search(rf"\b{total - len(before)} jobs ran, {len(before)} already done", done.stdout), done.stdout
    after = stored_rows(tmp_path)
    assert after[:len(before)] == before  # the rows of the killed driver, untouched
    rows = timeless(after)
    assert len(rows) == total and rows == {h: expected[h] for h in rows}


def test_a_worker_node_lost_mid_sweep_still_ends_with_every_row_once(cluster, reference, tmp_path):
    # Last: the cluster keeps only its head after this.
    _, expected = reference
    config = spec_file(tmp_path, NO_LEARNERS)
    driver = subprocess.Popen(driver_args(config, tmp_path, cluster.address), cwd=ROOT, env=cluster.env(),
                              stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_rows(tmp_path, 1, driver)
        cluster.kill_worker_raylet()
        stdout, stderr = driver.communicate(timeout=DRIVER_TIMEOUT_S)
    finally:
        driver.kill()
        driver.wait()
    assert driver.returncode == 0, stdout + stderr[-3000:]
    assert "0 failed" in stdout and "job failed" not in stderr
    rows = timeless(stored_rows(tmp_path))
    assert len(rows) == len(jobs.make_jobs(spec.load_experiment(config, quick=True)))
    assert rows == {h: expected[h] for h in rows}


def test_an_address_where_no_cluster_answers_is_one_error_line(tmp_path):
    port = free_port()  # nothing listens there
    done = subprocess.run(driver_args(None, tmp_path, f"{HEAD_IP}:{port}"), capture_output=True, text=True, cwd=ROOT,
                          env={k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}, timeout=60)
    assert done.returncode == 2 and done.stderr.startswith(f"uav-marl experiment: --address {HEAD_IP}:{port}: "
                                                           "cannot join the Ray cluster there")
    assert len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "users" / "runs.csv").exists()
