"""Faults of an experiment's sweep (issue 29): a killed sweep's workers, a core-only install, every
learner job failing, a full disk."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from trainers.experiments import cli, runner, spec, store
from trainers.rundir import lock_holder

ROOT = Path(__file__).resolve().parents[1]


def _children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid`` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_workers_of_a_killed_sweep_die_with_it_and_let_go_of_their_jobs(tmp_path):
    sweep = subprocess.Popen([sys.executable, "-m", "trainers.experiments.cli", "users", "--quick", "--jobs", "2",
                              "--episodes", "100000", "--out", str(tmp_path), "--no-progress"],
                             cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 90
        held: list[Path] = []
        while not held and time.monotonic() < deadline:  # until a worker trains, holding its job's lock
            time.sleep(0.1)
            held = [p.parent for p in (tmp_path / "users" / "runs").glob("*/.lock") if lock_holder(p.parent)]
        assert held, "no job started within 90 s"
        workers = _children(sweep.pid)  # the pool's workers and multiprocessing's resource tracker
        assert len(workers) >= 2, workers
        sweep.kill()
        sweep.wait()
        deadline = time.monotonic() + 10
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in workers if _alive(pid)], "processes of the killed sweep live on"
        assert [lock_holder(d) for d in held] == [None] * len(held)
    finally:
        for pid in [sweep.pid, *workers]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def _held_runs(out: Path) -> list[Path]:
    return [lock.parent for lock in (out / "users" / "runs").glob("*/.lock") if lock_holder(lock.parent)]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc lists the processes")
def test_a_stopped_sweep_stops_its_workers_at_once_and_a_rerun_runs_only_the_missing_jobs(tmp_path, capsys):
    """SIGTERM of the sweep alone (``kill PID``), then Ctrl-C (SIGINT to its process group), each while
    two workers train and a third learner job waits in the pool's queue: the sweep ends within
    WORKER_STOP_GRACE_S and its workers with it, no job starts after the signal (the pool hands a
    worker whose job raised the next queued job, which the sweep then waits for), no lock is held,
    the rows there are kept; the rerun runs the missing jobs only."""
    config = _users_spec(tmp_path, "stopped", methods=["hybrid", "lower_bound"], sweep_values=[4], seeds=3,
                         train_episodes=24, eval_episodes=2)
    out = tmp_path / "results"
    argv = ["users", "--config", str(config), "--jobs", "2", "--out", str(out), "--no-progress"]
    runner.run_experiment(spec.load_experiment(config, methods=["lower_bound"]), out, progress=False)
    kept = (out / "users" / "runs.csv").read_bytes()  # lower_bound's row, which the stopped sweeps skip and keep
    for signum, whole_group in ((signal.SIGTERM, False), (signal.SIGINT, True)):
        with (tmp_path / f"stderr{signum}.txt").open("w+") as stderr:
            sweep = subprocess.Popen([sys.executable, "-m", "trainers.experiments.cli", *argv], cwd=ROOT,
                                     stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
            processes: list[int] = []
            try:
                deadline = time.monotonic() + 60
                while len(_held_runs(out)) < 2 and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert len(_held_runs(out)) == 2, "two jobs did not start training within 60 s"
                started = sorted((out / "users" / "runs").iterdir())
                processes = _children(sweep.pid)
                if whole_group:
                    os.killpg(sweep.pid, signum)
                else:
                    sweep.send_signal(signum)
                signalled = time.monotonic()
                assert sweep.wait(timeout=30) == 130
                assert time.monotonic() - signalled < runner.WORKER_STOP_GRACE_S
                deadline = time.monotonic() + 2
                while any(map(_alive, processes)) and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert not [pid for pid in processes if _alive(pid)], "processes of the stopped sweep live on"
            finally:
                for pid in [sweep.pid, *processes]:
                    if _alive(pid):
                        os.kill(pid, signal.SIGKILL)
            stderr.seek(0)
            assert stderr.read().endswith("interrupted: finished jobs are in runs.csv; run the same command "
                                          "again to resume\n")
        assert sorted((out / "users" / "runs").iterdir()) == started  # no job started after the signal
        assert [lock_holder(path) for path in [out / "users", *started]] == [None] * (1 + len(started))
        assert (out / "users" / "runs.csv").read_bytes().startswith(kept)
    done = len(store.read_runs(out / "users" / "runs.csv"))
    capsys.readouterr()
    assert cli.main([arg for arg in argv if arg not in ("--jobs", "2")]) == 0  # one job at a time
    assert capsys.readouterr().out.startswith(f"users: {4 - done} jobs ran, {done} already done, 0 copied from "
                                              "sibling experiments, 0 failed")
    assert len(store.read_runs(out / "users" / "runs.csv")) == 4


HOLD_FOR_A_MOMENT = """
import sys
import time

from trainers.rundir import hold_directory

with hold_directory(sys.argv[1]):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
"""


class _Stopped(Exception):
    pass


def test_a_job_waits_for_the_lock_of_a_dying_worker_instead_of_failing(tmp_path, monkeypatch):
    """A worker of a sweep killed a moment ago may hold its job's run directory while it dies: the
    rerun's job waits for the lock to be let go (up to 10 s), then trains there (without the wait it
    met the holder: DirectoryInUse, a failed job)."""
    from trainers import loop
    from trainers.experiments.jobs import make_jobs, run_job

    experiment = spec.load_experiment("users", quick=True, methods=["hybrid"], sweep_values=[4], seeds=1)
    job = next(job for job in make_jobs(experiment) if job.method == "hybrid")
    run_dir = tmp_path / "users" / "runs" / job.stem
    holder = subprocess.Popen([sys.executable, "-c", HOLD_FOR_A_MOMENT, str(run_dir), "1.5"], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        seen = []

        def train(train_config, env_config, out_dir, **options):
            seen.append(lock_holder(out_dir))
            raise _Stopped

        monkeypatch.setattr(loop, "train", train)
        with pytest.raises(_Stopped):
            run_job(job, tmp_path / "users")
        assert seen == [None]  # the holder had let go before the job trained
    finally:
        holder.kill()
        holder.wait()


def test_a_sweep_with_learners_is_refused_in_one_line_without_torch(tmp_path):
    code = ("import sys; sys.modules['torch'] = None\n"  # `import torch` fails as on a core-only install
            "from trainers.experiments.cli import main\n"
            f"sys.exit(main(['users', '--quick', '--out', {str(tmp_path)!r}, '--no-progress']))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert done.stderr == ("uav-marl experiment users: its learners (hybrid, ep, triple, hybrid_long) need the "
                           "training extra (torch): pip install 'uav-marl[train]'\n")
    assert not (tmp_path / "users").exists()


def test_no_summary_or_figure_from_a_sweep_whose_learner_jobs_all_failed(tmp_path, monkeypatch):
    experiment = spec.load_experiment("users", quick=True, methods=["hybrid", "greedy"], sweep_values=[4], seeds=1)
    real = runner.run_job

    def learners_fail(job, out_dir):
        if job.method in spec.RL_METHODS:
            raise ModuleNotFoundError("No module named 'torch'")
        return real(job, out_dir)

    monkeypatch.setattr(runner, "run_job", learners_fail)
    report = runner.run_experiment(experiment, tmp_path, progress=False)
    out = tmp_path / "users"
    assert not (out / "summary.csv").exists() and not (out / "figure.png").exists()
    assert report["summary_written"] is False and [label for label, _ in report["failures"]] == ["hybrid x=4 seed=0"]
    assert len((out / "runs.csv").read_text().splitlines()) == 2  # the header and greedy's row


def _users_spec(tmp_path: Path, file_name: str, **fields) -> Path:
    """An experiment file: Fig. 4 with its quick profile folded in and ``fields`` on top."""
    data = yaml.safe_load((spec.EXPERIMENT_DIR / "users.yaml").read_text())
    quick = data.pop("quick")
    data.update(quick, name="users", env={**data["env"], **quick["env"]}, train={**data["train"], **quick["train"]},
                **fields)
    path = tmp_path / f"{file_name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _baseline_spec(tmp_path: Path, seeds: int) -> Path:
    """Two baselines only (no training, seconds)."""
    return _users_spec(tmp_path, f"baselines{seeds}", methods=["greedy", "hover"], sweep_values=[4], seeds=seeds,
                       eval_episodes=2)


def _fsync_fails_for(name: str):
    real = os.fsync

    def fsync(fd):
        if Path(os.readlink(f"/proc/self/fd/{fd}")).name.startswith(name):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    return fsync


@pytest.mark.parametrize("full", ["runs.csv", "summary.csv"])
def test_a_full_disk_during_a_sweep_is_one_line_and_keeps_the_previous_summary(full, tmp_path, monkeypatch, capsys):
    out = tmp_path / "results"
    base = ["--out", str(out), "--no-progress"]
    assert cli.main(["users", "--config", str(_baseline_spec(tmp_path, 1)), *base]) == 0
    summary = (out / "users" / "summary.csv").read_bytes()
    runs = (out / "users" / "runs.csv").read_bytes()
    capsys.readouterr()
    monkeypatch.setattr(os, "fsync", _fsync_fails_for(full))
    assert cli.main(["users", "--config", str(_baseline_spec(tmp_path, 2)), *base]) == 1
    path = out / "users" / full
    intact = ("the rows of the jobs before are intact" if full == "runs.csv"
              else "the previous summary.csv is intact")
    assert capsys.readouterr().err == (f"uav-marl experiment: cannot write {path}: No space left on device "
                                       f"(ENOSPC); {intact}; run the same command again to resume\n")
    assert (out / "users" / "summary.csv").read_bytes() == summary
    assert (out / "users" / "runs.csv").read_bytes().startswith(runs)
    assert not list((out / "users").glob("*.tmp"))
