"""What a newcomer meets first (issue 29): abbreviated options, Ctrl-C, the run directory printed at
the start, what a run leaves behind, a full disk in evaluate, an unusable --out."""

from __future__ import annotations

import errno
import fcntl
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from trainers import rundir
from trainers.cli import main as uav_main
from uav_marl.configs import CONFIG_DIR

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--env-config", str(CONFIG_DIR / "easy.yaml"), "--set", "train.num_envs=4",
        "--set", "train.rollout_steps=8", "--set", "train.hidden_sizes=[16]", "--quiet"]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("first") / "run"
    assert uav_main(["train", *TINY, "--steps", "32", "--out", str(run)]) == 0
    return run


@pytest.mark.parametrize(("argv", "suggestion"), [
    (["train", "--agent", "2", "--steps", "1", "--out", "{tmp}/run"], "--agent 2 (did you mean --agents?)"),
    (["evaluate", "{tmp}/run", "--determ"], "--determ (did you mean --deterministic?)"),
    (["experiment", "users", "--dry-ru", "--out", "{tmp}"], "--dry-ru (did you mean --dry-run?)"),
    (["baseline", "greedy", "--episode", "1"], "--episode 1 (did you mean --episodes?)"),
])
def test_an_abbreviated_option_is_refused_with_the_option_it_may_mean(argv, suggestion, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        uav_main([arg.format(tmp=tmp_path) for arg in argv])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1].endswith(f"error: unrecognized arguments: {suggestion}")
    assert not (tmp_path / "run").exists()


def test_a_clean_run_leaves_no_lock_file(trained_run):
    left = sorted(p.name for p in trained_run.iterdir())
    assert left == ["checkpoint.pt", "config.yaml", "episodes.csv", "metrics.csv", "tb"]
    # The README's list of what a finished run directory holds, and docs/training.md's table, name each.
    readme = re.search(r"A finished run\s+directory holds (.*?);", (ROOT / "README.md").read_text(), re.S)
    assert readme and set(left) <= {name.rstrip("/") for name in re.findall(r"`([^`]+)`", readme[1])}
    training = (ROOT / "docs" / "training.md").read_text().split("## What a run directory holds", 1)[1]
    assert set(left) <= {name.rstrip("/") for name in re.findall(r"^\| `([^`]+)` \|", training, re.M)}


def test_removing_the_lock_file_never_lets_two_processes_hold_a_directory(tmp_path, monkeypatch):
    """A process that opened ``.lock`` just before its holder removed it (and another process took the
    new one) locks a file nobody else sees: it must notice, and meet the new holder."""
    directory = tmp_path / "run"
    directory.mkdir()
    lock = directory / rundir.LOCK_NAME
    real_open = os.open
    others: list[int] = []

    def open_then_lose_the_race(path, flags, mode=0o777):
        fd = real_open(path, flags, mode)
        if not others:  # meanwhile: the file is removed, and another process creates and holds a new one
            lock.unlink()
            others.append(real_open(lock, os.O_RDWR | os.O_CREAT, 0o644))
            fcntl.flock(others[0], fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd

    monkeypatch.setattr(rundir.os, "open", open_then_lose_the_race)
    try:
        with pytest.raises(rundir.DirectoryInUse), rundir.hold_directory(directory):
            pass
    finally:
        os.close(others[0])


def _interruptible() -> None:
    """SIGINT as a terminal gives it: a shell runs a background job (a CI script started with ``&``)
    with SIGINT ignored, the child inherits that, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_is_one_line_naming_the_checkpoint_kept_and_the_resume_command(tmp_path):
    out = tmp_path / "run"
    # -X faulthandler: a process that does not end after the SIGINT is sent SIGABRT, which prints
    # where each of its threads waits, so that the failure says where it hung.
    proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "trainers.cli", "train", *TINY, "--set",
                             "train.checkpoint_every=1", "--steps", "10000000", "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_interruptible)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not (out / "checkpoint.pt").exists():
            time.sleep(0.05)
        had_checkpoint = (out / "checkpoint.pt").exists()
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            _, err = proc.communicate(timeout=30)
            pytest.fail(f"train did not end within 60 s of SIGINT (checkpoint before it: {had_checkpoint}):\n{err}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = err.splitlines()
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert lines[0] == f"run directory: {out}  (watch it: tensorboard --logdir {out / 'tb'})"  # at the start
    match = re.fullmatch(rf"interrupted: kept {out}/checkpoint\.pt \(update (\d+), \d+ episodes\); continue with: "
                         rf"uav-marl train --resume --out {out}", lines[-1])
    assert match, lines[-1]
    import torch

    assert int(match[1]) == int(torch.load(out / "checkpoint.pt", weights_only=True)["loop"]["update"])
    assert not (out / rundir.LOCK_NAME).exists()


def test_a_full_disk_in_evaluate_is_one_line_and_leaves_no_file_that_blocks_the_rerun(trained_run, monkeypatch,
                                                                                      capsys):
    output = trained_run.parent / "full.json"
    argv = ["evaluate", str(trained_run), "--episodes", "2", "--output", str(output)]
    real = os.fsync

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").startswith(str(output)):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    assert uav_main(argv) == 1
    assert capsys.readouterr().err == (f"uav-marl evaluate: cannot write {output}: No space left on device (ENOSPC); "
                                       f"the previous full.json is intact\n")
    assert not output.exists() and not list(output.parent.glob("*.tmp"))
    monkeypatch.setattr(os, "fsync", real)
    assert uav_main(argv) == 0 and output.stat().st_size > 0


@pytest.mark.parametrize("case", ["file", "under a file", "read-only"])
@pytest.mark.parametrize("command", ["train", "experiment"])
def test_an_unusable_out_is_one_line(command, case, tmp_path, monkeypatch, capsys):
    (tmp_path / "file").write_text("not a folder")
    out = {"file": tmp_path / "file", "under a file": tmp_path / "file" / "run", "read-only": tmp_path / "ro"}[case]
    if case == "read-only":  # a filesystem mounted read-only, as statvfs reports it
        real = os.statvfs
        monkeypatch.setattr(os, "statvfs", lambda path: os.statvfs_result(
            (*real(path)[:8], real(path).f_flag | os.ST_RDONLY, real(path).f_namemax)))
    argv = (["train", *TINY, "--steps", "8"] if command == "train" else ["experiment", "users", "--quick"])
    assert uav_main([*argv, "--out", str(out)]) == 2
    reason = {"file": "is a file, not a folder", "under a file": f"cannot be created: {tmp_path / 'file'} is a file, "
              "not a folder", "read-only": f"is on a read-only filesystem ({tmp_path})"}[case]
    assert capsys.readouterr().err == f"uav-marl {command}: --out: {out} {reason}\n"
    assert not (tmp_path / "ro").exists()


def test_a_resume_may_change_checkpoint_every_and_nothing_else_by_set(trained_run, tmp_path, capsys):
    import shutil

    import torch

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    assert uav_main(["train", "--resume", "--out", str(run), "--steps", "64", "--quiet",
                     "--set", "train.checkpoint_every=3"]) == 0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["train_config"]["checkpoint_every"] == 3
    capsys.readouterr()
    assert uav_main(["train", "--resume", "--out", str(run), "--steps", "96", "--set", "train.learning_rate=0.1"]) == 2
    assert capsys.readouterr().err == (
        "config error: --resume continues the run with its own configuration: --set train.learning_rate cannot "
        "change (only train.checkpoint_every, train.learner_workers may)\n")


def test_a_run_whose_rollout_buffers_would_not_fit_is_refused_before_it_allocates(tmp_path, capsys):
    from trainers.config import TrainConfig
    from trainers.loop import train
    from trainers.memory_bound import check_rollout_memory, rollout_bytes
    from uav_marl.config import ConfigError, EnvConfig

    huge = ["--num-envs", "4096", "--set", "train.rollout_steps=100000", "--set", "num_users=64",
            "--set", "num_channels=16"]  # every value inside its declared range
    started = time.perf_counter()
    assert uav_main(["train", *huge, "--steps", "1", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(r"config error: train\.num_envs = 4096 x train\.rollout_steps = 100000 with num_users = 64, "
                        r"num_channels = 16: the rollout buffers alone would take 7263\.2 GiB, more than 50% of this "
                        r"machine's [0-9.]+ GiB; lower one of them\n", err), err
    assert not (tmp_path / "run").exists() and time.perf_counter() - started < 10
    with pytest.raises(ConfigError, match="rollout buffers alone would take"):
        train(TrainConfig(num_envs=4096, rollout_steps=100000, steps=1, episodes=None),
              EnvConfig(num_users=64, num_channels=16), out_dir=tmp_path / "api")
    assert not (tmp_path / "api").exists()
    check_rollout_memory(TrainConfig(), EnvConfig())
    # The defaults (hybrid, N = 5, M = 3): 64 x 32 slots of (20 + 5 + 4) + (22 + 12 + 4) float32, held twice.
    assert rollout_bytes(TrainConfig(), EnvConfig()) == 64 * 32 * ((20 + 5 + 4) + (22 + 12 + 4)) * 4 * 2


def test_a_force_run_stopped_before_its_first_checkpoint_leaves_nothing_to_mistake_for_it(trained_run, tmp_path,
                                                                                          monkeypatch, capsys):
    """kill -9 of ``train --force`` over a finished run, before the new run's first checkpoint: the old
    checkpoint must not be resumed or evaluated as the new run's."""
    import shutil

    import trainers.loop

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)

    def killed(self):  # the moment of the kill: the new run's config and logs written, its checkpoint not yet
        raise KeyboardInterrupt

    monkeypatch.setattr(trainers.loop.TrainingRun, "save", killed)
    assert uav_main(["train", *TINY, "--seed", "7", "--steps", "64", "--force", "--out", str(run)]) == 130
    monkeypatch.undo()
    assert not (run / "checkpoint.pt").exists() and "seed: 7" in (run / "config.yaml").read_text()
    capsys.readouterr()
    assert uav_main(["evaluate", str(run), "--episodes", "2"]) == 2
    assert capsys.readouterr().err == (f"checkpoint error: {run} is not a run directory (checkpoint.pt missing) "
                                       f"nor a checkpoint\n")
    with pytest.raises(SystemExit):
        uav_main(["train", "--resume", "--out", str(run)])
    assert f"--resume: no checkpoint.pt in {run}" in capsys.readouterr().err


def _stderr_until(argv: list[str], wanted: str, env: dict[str, str], timeout_s: float) -> list[str]:
    """The stderr lines of ``python -m trainers.cli ARGV`` up to the first that is ``wanted`` (then the
    process is killed) or to its end."""
    proc = subprocess.Popen([sys.executable, "-m", "trainers.cli", *argv], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    lines: list[str] = []
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and wanted not in lines:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line.rstrip("\n"))
    finally:
        proc.kill()
        proc.wait()
    return lines


@pytest.mark.parametrize("command", ["baseline", "evaluate", "experiment", "train"])
def test_every_command_says_when_it_compiles_the_kernels(command, trained_run, tmp_path):
    """The first command after an install compiles the kernels (an empty numba cache here): each says
    so in its stderr as the compiling starts (once: tests/test_first_run.py's mechanism test)."""
    from uav_marl.jit import COMPILING_NOTICE

    argv = {"baseline": ["baseline", "greedy", "--episodes", "2"],
            "evaluate": ["evaluate", str(trained_run), "--episodes", "2", "--output", str(tmp_path / "e.json")],
            "experiment": ["experiment", "users", "--quick", "--no-progress", "--out", str(tmp_path / "sweep")],
            "train": ["train", *TINY[:-1], "--steps", "32", "--out", str(tmp_path / "run")]}[command]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    lines = _stderr_until(argv, COMPILING_NOTICE, env, timeout_s=60)
    assert lines.count(COMPILING_NOTICE) == 1, lines
    if command == "train":  # after what train says first
        assert lines.index(COMPILING_NOTICE) == 2 and lines[1] == "loading torch, the learners and the simulator ..."


KERNELS_MODULE = '''
import numba
from uav_marl.jit import compiled, compiled_inline, say_when_compiling

@compiled_inline
def inner(x):
    return x + 1

@compiled
def outer(x):
    return inner(x) * 2

@numba.njit
def foreign(x):
    return x - 1

def child(said):
    say_when_compiling(said)
    outer(1)
'''
FIRST_PROCESS = '''
import multiprocessing, sys
import kernels_for_notice as k
from uav_marl import jit

if __name__ == "__main__":
    jit.say_when_compiling()
    jit.say_when_compiling()
    k.foreign(1)
    print("foreign compiled", file=sys.stderr, flush=True)
    spawn = multiprocessing.get_context("spawn")
    children = [spawn.Process(target=k.child, args=(jit.compiling_notice_flag(),)) for _ in range(2)]
    for child in children:
        child.start()
    for child in children:
        child.join()
    print("children done", file=sys.stderr, flush=True)
    k.outer(2.0)
'''
SECOND_PROCESS = '''
import sys
import kernels_for_notice as k
from uav_marl import jit

jit.say_when_compiling()
k.outer(1)
k.outer(2.0)
print("loaded from the cache", file=sys.stderr, flush=True)
k.outer(1j)
'''


def test_the_compiling_notice_is_one_line_when_a_package_kernel_compiles(tmp_path):
    """The notice is said once per process (nested kernels, new signatures and a second
    say_when_compiling change nothing), once for processes that share its flag (a sweep's spawned
    workers, compiling side by side), never for numba functions outside the package nor for kernels
    loaded from the cache."""
    from uav_marl.jit import COMPILING_NOTICE

    (tmp_path / "kernels_for_notice.py").write_text(KERNELS_MODULE)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    runs = [subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True,
                           timeout=60) for script in (FIRST_PROCESS, SECOND_PROCESS)]
    assert [run.returncode for run in runs] == [0, 0], [run.stderr for run in runs]
    assert runs[0].stderr.splitlines() == ["foreign compiled", COMPILING_NOTICE, "children done"]
    assert runs[1].stderr.splitlines() == ["loaded from the cache", COMPILING_NOTICE]


def test_a_reader_that_closes_stdout_early_gets_no_traceback(tmp_path):
    """``uav-marl baseline ... | head -1``: stdout is a pipe whose reader has gone (closed before the
    command writes, so that every write fails, not only a late one)."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        proc = subprocess.run([sys.executable, "-m", "trainers.cli", "baseline", "greedy", "--episodes", "2",
                               "--config", str(CONFIG_DIR / "easy.yaml")],
                              cwd=ROOT, stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr, proc.stderr
