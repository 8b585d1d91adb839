"""Learners in worker processes (trainers.parallel): the same run, bit for bit; failures reach the main process."""

from __future__ import annotations

import copy
import csv
import multiprocessing
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from trainers import loop
from trainers.checkpoint import save_checkpoint
from trainers.config import TrainConfig
from trainers.loop import build_learners, train
from trainers.parallel import LearnerGroup
from trainers.ppo import PPOLearner
from trainers.rundir import lock_holder
from uav_marl.config import EnvConfig
from uav_marl.configs import CONFIG_DIR

EASY = EnvConfig(ref_gain_db=-30.0)
WALL_CLOCK_COLUMNS = ("wall_time_s", "steps_per_s")

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="learner workers run on Linux only")


def tiny(**changes) -> TrainConfig:
    values = dict(num_envs=4, rollout_steps=16, steps=4 * 64, episodes=None, hidden_sizes=(16,),
                  update_epochs=2, num_minibatches=2, checkpoint_every=2)
    values.update(changes)
    return TrainConfig(**values)


def rows_without_wall_clock(path):
    rows = list(csv.reader(path.read_text().splitlines()))
    keep = [i for i, name in enumerate(rows[0]) if name not in WALL_CLOCK_COLUMNS]
    return [[row[i] for i in keep] for row in rows]


def assert_same_tensors(a, b, where=""):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same_tensors(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_tensors(x, y, f"{where}/{i}")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), where
    else:
        assert a == b, where


class RecordingGroup(LearnerGroup):
    """A LearnerGroup that records which agents it put in workers."""
    remotes: list[dict[str, int]] = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        RecordingGroup.remotes.append(dict(self.remote))


def run_recorded(monkeypatch, out, config):
    """train() with every checkpoint payload kept (without what differs between any two runs: the wall
    time, the digest over it, and the train_config with its learner_workers)."""
    saved = []

    def keep(payload, path):
        saved.append(copy.deepcopy(payload))  # a main-process learner's state_dict holds its live tensors
        save_checkpoint(payload, path)

    monkeypatch.setattr(loop, "save_checkpoint", keep)
    monkeypatch.setattr(loop, "LearnerGroup", RecordingGroup)
    RecordingGroup.remotes = []
    result = train(config, EASY, out_dir=out)
    for payload in saved:
        payload.pop("train_config")
        payload["loop"] = {k: v for k, v in payload["loop"].items() if k != "wall_time_s"}
    return (rows_without_wall_clock(out / "metrics.csv"), (out / "episodes.csv").read_text(), saved,
            {a: learner.state_dict() for a, learner in result.learners.items()}), RecordingGroup.remotes


@pytest.mark.parametrize(("layout", "options", "workers", "expected_remote"), [
    ("hybrid", {}, 1, {"continuous_agent": 0}),
    ("triple", {}, 1, {"continuous_agent": 0, "power_agent": 0}),
    ("triple", {}, 2, {"continuous_agent": 0, "power_agent": 1}),
    ("ep", {}, 1, {"continuous_agent": 0}),
    ("hybrid", {"normalize_obs": True, "bootstrap_truncation": True, "potential_shaping": 5.0}, 1,
     {"continuous_agent": 0}),
])
def test_a_run_with_learner_workers_is_the_run_without(tmp_path, monkeypatch, layout, options, workers,
                                                        expected_remote):
    """Logs, every checkpoint written and the returned learners are identical; only the wall time differs."""
    sequential, remotes = run_recorded(monkeypatch, tmp_path / "w0", tiny(layout=layout, learner_workers=0, **options))
    assert remotes == [{}]
    parallel, remotes = run_recorded(monkeypatch, tmp_path / "w", tiny(layout=layout, learner_workers=workers,
                                                                        **options))
    assert remotes == [expected_remote]  # the learners did live in workers
    assert not multiprocessing.active_children()  # and the workers have stopped
    metrics, episodes, checkpoints, learners = parallel
    assert metrics == sequential[0]
    assert episodes == sequential[1]
    assert len(checkpoints) == len(sequential[2]) == 3  # updates 2, 4 and the end
    assert_same_tensors(checkpoints, sequential[2], "checkpoints")
    assert_same_tensors(learners, sequential[3], "learners")
    assert_same_tensors(learners, checkpoints[-1]["learners"], "learners vs checkpoint")


@pytest.mark.parametrize(("before", "after"), [(1, 0), (0, 1), (1, 1)])
def test_a_run_resumed_with_other_learner_workers_is_the_uninterrupted_run(tmp_path, before, after):
    whole = train(tiny(learner_workers=0), EASY, out_dir=tmp_path / "whole")
    part = tmp_path / "part"
    train(tiny(learner_workers=before), EASY, out_dir=part, stop_after_updates=2)
    resumed = train(tiny(learner_workers=after), EASY, out_dir=part, resume=True)
    assert_same_tensors({a: x.state_dict() for a, x in resumed.learners.items()},
                        {a: x.state_dict() for a, x in whole.learners.items()})


def test_more_than_one_torch_thread_keeps_every_learner_in_the_main_process():
    """torch's OpenMP pool does not survive a fork: a worker on two threads would hang."""
    learners = build_learners(tiny(), EASY)
    assert LearnerGroup(learners, workers=1, torch_threads=2).remote == {}
    code = ("from trainers.config import TrainConfig; from trainers.loop import train; "
            "from uav_marl.config import EnvConfig; "
            "train(TrainConfig(num_envs=8, rollout_steps=8, steps=256, episodes=None, torch_threads=2), "
            "EnvConfig(ref_gain_db=-30.0))")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120, cwd=Path(__file__).resolve().parents[1])


def test_large_requests_to_a_worker_with_two_agents_do_not_deadlock():
    """Each worker gets one message per call and sends one answer: requests and answers larger than
    the pipe's buffer cannot wait on each other (Triple PPO's two agents in one worker, 2048 copies)."""
    env = EASY.replace(num_users=32)
    learners = build_learners(tiny(layout="triple", num_envs=2048), env)
    group = LearnerGroup(learners, workers=1)
    previous = signal.signal(signal.SIGALRM, lambda *_: pytest.fail("deadlock: act did not return in 60 s"))
    signal.alarm(60)
    try:
        obs = {agent: np.zeros((2048, learner.obs_dim), np.float32) for agent, learner in learners.items()}
        assert len(pickle.dumps([obs[a] for a in group.remote])) > 2**20  # far beyond a pipe's 64 KiB buffer
        actions = group.act(obs)
        assert {agent: a.shape[0] for agent, a in actions.items()} == dict.fromkeys(learners, 2048)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
        group.close(sync=False)


def test_the_first_agent_and_custom_learners_stay_in_the_main_process():
    learners = build_learners(tiny(layout="triple"), EASY)
    group = LearnerGroup(learners, workers=1)
    try:
        assert group.remote == {"continuous_agent": 0, "power_agent": 0}
    finally:
        group.close()

    class Custom:  # any object with the Learner methods; not a PPOLearner, so it is not moved
        pass

    class Subclass(PPOLearner):  # may keep state outside state_dict, which a worker would not send back
        pass

    learners["continuous_agent"] = Custom()
    learners["power_agent"].__class__ = Subclass
    assert LearnerGroup(learners, workers=2).remote == {}


def test_a_failure_in_a_worker_is_raised_in_the_main_process_with_its_traceback(monkeypatch):
    original = PPOLearner.update

    def failing_update(self, next_obs, progress=0.0):
        if self.is_box:  # the continuous agent, which lives in the worker
            raise ValueError("injected failure")
        return original(self, next_obs, progress)

    monkeypatch.setattr(PPOLearner, "update", failing_update)  # before the fork: the worker has it too
    with pytest.raises(RuntimeError, match=r"update of continuous_agent:(.|\n)*ValueError: injected failure"):
        train(tiny(learner_workers=1), EASY)
    assert not multiprocessing.active_children()


def test_a_failure_in_a_workers_observe_is_raised_at_the_next_answer(monkeypatch):
    original = PPOLearner.observe

    def failing_observe(self, *args):
        if self.is_box:
            raise ValueError("injected failure")
        return original(self, *args)

    monkeypatch.setattr(PPOLearner, "observe", failing_observe)
    with pytest.raises(RuntimeError, match=r"observe_slot of continuous_agent:(.|\n)*ValueError: injected failure"):
        train(tiny(learner_workers=1), EASY)
    assert not multiprocessing.active_children()


def test_the_workers_stop_when_the_final_sync_fails(monkeypatch):
    original = PPOLearner.state_dict

    def failing_state_dict(self):
        if self.is_box:
            raise ValueError("injected failure")
        return original(self)

    monkeypatch.setattr(PPOLearner, "state_dict", failing_state_dict)
    with pytest.raises(RuntimeError, match=r"state_dict of continuous_agent"):
        train(tiny(learner_workers=1), EASY)  # no run directory: close() is the only sync
    assert not multiprocessing.active_children()


def test_a_run_without_a_run_directory_returns_the_learners_of_one_process():
    """Without checkpoints, the sync at the end is close()'s alone."""
    one, two = (train(tiny(learner_workers=w), EASY) for w in (0, 1))
    assert_same_tensors({a: x.state_dict() for a, x in two.learners.items()},
                        {a: x.state_dict() for a, x in one.learners.items()})


def test_a_group_is_unusable_after_a_failed_call(monkeypatch):
    """The worker's answer to the failed call is left unread: a later call must not take it for its own."""
    learners = build_learners(tiny(), EASY)
    group = LearnerGroup(learners, workers=1)
    obs = {agent: np.zeros((4, learner.obs_dim), np.float32) for agent, learner in learners.items()}
    try:
        monkeypatch.setattr(learners["channel_agent"], "act", lambda obs: (_ for _ in ()).throw(ValueError("x")))
        with pytest.raises(ValueError):
            group.act(obs)
        with pytest.raises(RuntimeError, match="unusable after a failure"):
            group.act(obs)
    finally:
        group.close()  # without the sync, which would read the stale answer
    assert not multiprocessing.active_children()


def test_a_ctrl_c_while_sending_leaves_the_group_unusable_and_close_ends_the_workers(monkeypatch):
    """A message interrupted on its way may be half written: no later call (the final sync included)
    may wait for the worker's answer to it."""
    learners = build_learners(tiny(), EASY)
    group = LearnerGroup(learners, workers=1)
    obs = {agent: np.zeros((4, learner.obs_dim), np.float32) for agent, learner in learners.items()}
    try:
        monkeypatch.setattr("trainers.parallel.pickle.dumps", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
        with pytest.raises(KeyboardInterrupt):
            group.act(obs)
        monkeypatch.undo()
        with pytest.raises(RuntimeError, match="unusable after a failure"):
            group.act(obs)
    finally:
        group.close()
    assert not multiprocessing.active_children()


def test_a_failure_in_the_main_processs_own_learner_stops_the_workers(monkeypatch):
    original = PPOLearner.update

    def failing_update(self, next_obs, progress=0.0):
        if not self.is_box:  # the channel agent, updated in the main process while the worker updates
            raise ValueError("injected failure")
        return original(self, next_obs, progress)

    monkeypatch.setattr(PPOLearner, "update", failing_update)
    with pytest.raises(ValueError, match="injected failure"):
        train(tiny(learner_workers=1), EASY)
    assert not multiprocessing.active_children()


def test_a_worker_that_dies_is_reported_with_its_agent_and_exit_code():
    learners = build_learners(tiny(), EASY)
    group = LearnerGroup(learners, workers=1)
    try:
        worker = multiprocessing.active_children()[0]
        os.kill(worker.pid, signal.SIGKILL)
        worker.join()
        obs = {agent: np.zeros((4, learner.obs_dim), np.float32)
               for agent, learner in learners.items()}
        with pytest.raises(RuntimeError, match=r"worker process of continuous_agent ended \(exit code -9\)"):
            group.act(obs)
    finally:
        group.close(sync=False)
    assert not multiprocessing.active_children()


def test_a_killed_training_process_leaves_no_worker_and_no_lock_behind(tmp_path):
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "trainers.cli", "train", "--env-config",
                             str(CONFIG_DIR / "easy.yaml"), "--set", "train.num_envs=4", "--set",
                             "train.rollout_steps=8", "--set", "train.checkpoint_every=1", "--steps", "10000000",
                             "--out", str(out)], cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not (out / "checkpoint.pt").exists():
            time.sleep(0.05)
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        assert len(children) == 1  # the continuous agent's learner worker
        lock = (out / ".lock").resolve()
        worker_files = [os.readlink(fd) for fd in Path(f"/proc/{children[0]}/fd").iterdir()]
        assert str(lock) not in worker_files  # it let go of the lock file when forked
        # Stopped, the worker can neither read the end of its pipe nor close anything itself: it ends only
        # by the death signal it asked for (and had let go of the lock file when forked).
        os.kill(int(children[0]), signal.SIGSTOP)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:  # an assertion above failed: do not leave the trainer running
            proc.kill()
        proc.wait(timeout=30)
    assert lock_holder(out) is None
    worker = Path(f"/proc/{children[0]}")
    deadline = time.monotonic() + 10
    while worker.exists() and "Z" not in (worker / "stat").read_text().split()[2] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not worker.exists() or (worker / "stat").read_text().split()[2] == "Z", "the worker outlived its trainer"


RESET_PIPE_SCRIPT = '''
import multiprocessing
import pickle

from trainers.parallel import _serve


class Learner:
    def state_dict(self):
        return {"weight": 1.0}


if __name__ == "__main__":
    context = multiprocessing.get_context("fork")
    main_end, worker_end = context.Pipe()
    worker = context.Process(target=_serve, args=(worker_end, {"agent": Learner()}, [main_end]))
    worker.start()
    worker_end.close()
    main_end.send_bytes(pickle.dumps([("state_dict", "agent", ())]))
    assert main_end.poll(30)  # the worker's answer has come
    main_end.close()  # unread, as a killed main process leaves it: the worker's next read is a reset connection
    worker.join(30)
    print(worker.exitcode)
'''


def test_a_worker_whose_main_process_is_gone_with_an_answer_unread_ends_quietly(tmp_path):
    """A main process killed before it read a worker's answer resets the pipe (ECONNRESET on the
    worker's next read, not EOF): the worker ends with status 0 and prints no traceback."""
    (tmp_path / "reset_pipe.py").write_text(RESET_PIPE_SCRIPT)
    done = subprocess.run([sys.executable, str(tmp_path / "reset_pipe.py")], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[1],
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert (done.returncode, done.stdout, done.stderr) == (0, "0\n", "")
