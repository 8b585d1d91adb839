"""Every agent's learner, some of them in worker processes, so that the agents act and learn side by side.

The learners of a layout are independent (each has its own networks, optimiser, generator, rollout
and observation statistics), so what one computes never depends on another's timing. The rollout
loop asks every agent for its action and every agent for its update; :class:`LearnerGroup` sends
each worker one message with the requests of its agents, does the main process's own agent in the
meantime, then reads each worker's one answer. Not Python threads: torch's small-tensor ops spend
much of their time in Python with the GIL held, so two threads' updates would run one after the
other (docs/performance.md).

A worker's learners are copies of the main process's, made by ``fork`` when the run starts (after
a checkpoint is restored); from then on the worker's copy is the one that acts, observes and
learns, and the main process's copy is brought up to date (``load_state_dict``) for each checkpoint
and when the run ends. Every number is the one the main process alone would have computed, bit for
bit (``tests/test_parallel.py`` compares whole runs with ``learner_workers`` 0, 1 and 2).

Messages are pickled: the pipe joins two processes of one run, so nothing foreign is ever
unpickled. Workers are started with ``fork``, so on Linux only (macOS's system libraries do not
survive a fork, and Windows has none), and only with ``torch_threads`` 1: torch's OpenMP thread
pool does not survive a fork either, and a child that runs torch ops on more than one thread after
its parent has hangs. Otherwise every learner stays in the main process, as do learners that are
not :class:`~trainers.ppo.PPOLearner` itself (``train(learners=...)``, subclasses included: they
may keep state outside ``state_dict``). A fork copies only the calling thread; the run forks before
its logger starts TensorBoard's writer thread, and the worker touches nothing another thread of the
caller may hold. After a failed call a group is unusable (a worker's answer may be left unread):
every later call raises, and :meth:`LearnerGroup.close` stops the workers without syncing.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import pickle
import signal
import sys
import time
import traceback
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from typing import Any, NoReturn

import numpy as np
import torch

from trainers.learner import Learner, takes_utility
from trainers.ppo import PPOLearner
from trainers.rundir import die_with_parent


def observe_slot(learner: Learner, utility: tuple[np.ndarray, np.ndarray] | None, *outcome: Any) -> None:
    """One slot's outcome for ``learner``: ``observe_utility(*utility)`` first where it takes the
    utility path (:func:`trainers.learner.takes_utility`; None otherwise), then ``observe(*outcome)``.
    One request, so one message to a worker."""
    if utility is not None:
        learner.observe_utility(*utility)
    learner.observe(*outcome)


#: The requests a worker serves: name -> (function of (learner, *args), whether the main process waits
#: for its answer). observe_slot is not answered: a failure in it is reported with the next answer.
REQUESTS: dict[str, tuple[Callable[..., Any], bool]] = {
    "act": (lambda learner, *args: learner.act(*args), True),
    "update": (lambda learner, *args: learner.update(*args), True),
    "state_dict": (lambda learner: learner.state_dict(), True),
    "observe_slot": (observe_slot, False),
}
#: Seconds a process polls for the next message before it blocks (see _wait): long enough to cover a
#: worker's wait for the next slot while the main process finishes the first agent's update, the
#: longer one in the hybrid layout (docs/performance.md compares it with a shorter spin).
SPIN_S = 0.02


def _wait(conn: Connection) -> None:
    """Poll ``conn`` for up to SPIN_S before the blocking read. A process that blocks at once lets its
    CPU idle, and on a virtual machine waking an idle CPU can take long and varied times; the
    learners exchange a message every slot, a fraction of a millisecond apart. The price is up to
    SPIN_S of a busy core per wait, which a machine whose cores are all taken would feel: use
    ``learner_workers: 0`` there."""
    deadline = time.perf_counter() + SPIN_S
    while not conn.poll() and time.perf_counter() < deadline:
        pass


def _serve(conn: Connection, learners: dict[str, Learner], main_ends: list[Connection]) -> None:
    """A worker's loop: a list of (request, agent, args) in; if any of them is answered, the list of
    their ("ok", value) or ("error", traceback) out, in order. A failure ends the worker's work: every
    later answer is that error. Empty bytes or a closed pipe end the loop; Ctrl-C and SIGTERM are the
    main process's to handle. ``main_ends`` are the main process's ends of the pipes, which the fork
    copied: closed here, so that the main process's end of this pipe closes with it."""
    die_with_parent()
    for end in main_ends:
        end.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    torch.set_num_threads(1)  # as the group forks only then (a parent may have used more before)
    failure: str | None = None
    while True:
        try:
            _wait(conn)
            message = conn.recv_bytes()
        except (EOFError, OSError):  # the main process has ended (a reset connection when it was killed)
            return
        if not message:
            return
        answers = []
        for request, agent, args in pickle.loads(message):
            function, answered = REQUESTS[request]
            value = None
            if failure is None:
                try:
                    value = function(learners[agent], *args)
                except Exception:  # noqa: BLE001 -- every failure goes back to the main process, which raises it
                    failure = f"{request} of {agent}:\n{traceback.format_exc()}"
            if answered:
                answers.append(("ok", value) if failure is None else ("error", failure))
        if answers:
            try:
                conn.send_bytes(pickle.dumps(answers, protocol=pickle.HIGHEST_PROTOCOL))
            except OSError:  # the main process has closed the pipe: it no longer waits for this answer
                return


class LearnerGroup:
    """The learners of one run, the first agent's in the main process and the others' dealt in turn
    to ``workers`` worker processes (with one worker and the hybrid layout: the channel agent here,
    the continuous agent there; with Triple PPO both others in the one worker). ``workers`` 0 keeps
    every learner here, and so do ``torch_threads`` above 1 and systems other than Linux (see the
    module's docstring). Call :meth:`close` when the run ends: it brings the main process's learners
    up to date and stops the workers."""

    def __init__(self, learners: Mapping[str, Learner], workers: int, torch_threads: int = 1) -> None:
        self.learners = dict(learners)
        # PPOLearner itself only: a subclass may keep state outside state_dict, which a worker would not send back.
        movable = [a for a in list(self.learners)[1:] if type(self.learners[a]) is PPOLearner]
        if not sys.platform.startswith("linux") or torch_threads != 1:
            movable = []
        workers = min(workers, len(movable))
        self.remote: dict[str, int] = {agent: i % workers for i, agent in enumerate(movable)} if workers else {}
        self._processes: list[multiprocessing.process.BaseProcess] = []
        self._conns: list[Connection] = []
        self._synced = True  # the main process's copies hold the workers' learners' state
        self._failed = False  # a call failed: a worker's answer may be unread, so no later call can trust one
        context = multiprocessing.get_context("fork") if workers else None
        try:
            for index in range(workers):
                theirs = {agent: self.learners[agent] for agent in self._agents_of(index)}
                parent_end, child_end = context.Pipe()
                process = context.Process(target=_serve, args=(child_end, theirs, [*self._conns, parent_end]),
                                          name=f"uav-marl-learner-{index}", daemon=True)
                self._conns.append(parent_end)
                process.start()
                child_end.close()
                self._processes.append(process)
        except BaseException:
            self.close(sync=False)
            raise

    # Messages ----------------------------------------------------------------------------------
    def _send(self, requests: Mapping[str, tuple]) -> None:
        """One message per worker with its agents' (request name, *args), in agent order."""
        if self._failed:
            raise RuntimeError("this LearnerGroup is unusable after a failure; close it")
        by_worker: dict[int, list] = {}
        for agent, (request, *args) in requests.items():
            by_worker.setdefault(self.remote[agent], []).append((request, agent, tuple(args)))
        for index, batch in by_worker.items():
            try:
                self._conns[index].send_bytes(pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL))
            except OSError:  # BrokenPipeError: the worker has gone
                self._raise_worker_ended(index)
        self._synced = False

    def _agents_of(self, index: int) -> list[str]:
        """The agents whose learners worker ``index`` holds, in agent order."""
        return [agent for agent, worker in self.remote.items() if worker == index]

    def _answers(self) -> dict[str, Any]:
        """Every worker's answers to the answered requests last sent it, by agent."""
        values: dict[str, Any] = {}
        for index, conn in enumerate(self._conns):
            try:
                _wait(conn)
                answers = pickle.loads(conn.recv_bytes())
            except (EOFError, OSError):
                self._raise_worker_ended(index)
            for agent, (status, value) in zip(self._agents_of(index), answers, strict=True):
                if status != "ok":
                    raise RuntimeError(f"a learner failed in its worker process: {value}")
                values[agent] = value
        return values

    def _raise_worker_ended(self, index: int) -> NoReturn:
        process = self._processes[index]
        process.join(timeout=1.0)
        raise RuntimeError(f"the worker process of {', '.join(self._agents_of(index))} ended "
                           f"(exit code {process.exitcode})") from None

    def _all(self, request: str, args: Mapping[str, tuple]) -> dict[str, Any]:
        """``request(*args[agent])`` of every agent: the workers' sent first, then the main process's
        own done, then the workers' answers read (nothing for an unanswered request)."""
        function, answered = REQUESTS[request]
        try:
            # Inside the try: a Ctrl-C during a send can leave a message half written, and a worker
            # waiting for its rest would never answer the final sync.
            self._send({agent: (request, *args[agent]) for agent in self.remote})
            local = {agent: function(learner, *args[agent])
                     for agent, learner in self.learners.items() if agent not in self.remote}
            remote = self._answers() if answered else dict.fromkeys(self.remote)
        except BaseException:
            self._failed = True
            raise
        return {agent: local[agent] if agent in local else remote[agent] for agent in self.learners}

    # The Learner interface, for every agent at once ----------------------------------------------
    def act(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Every agent's ``act(obs[agent])``."""
        return self._all("act", {agent: (obs[agent],) for agent in self.learners})

    def observe(self, utility: tuple[np.ndarray, np.ndarray], outcomes: Mapping[str, tuple]) -> None:
        """Every agent's :func:`observe_slot`: ``utility`` is (utility_weight, user_utility), given to the
        learners with ``utility_dims``; ``outcomes[agent]`` the arguments of its ``observe``. The
        workers' requests go first, so that they have done before the next :meth:`act` arrives."""
        self._all("observe_slot", {agent: (utility if takes_utility(learner) else None,
                                           *outcomes[agent]) for agent, learner in self.learners.items()})

    def update(self, next_obs: Mapping[str, np.ndarray], progress: float) -> dict[str, dict[str, float]]:
        """Every agent's ``update(next_obs[agent], progress)``: the metrics by agent."""
        return self._all("update", {agent: (next_obs[agent], progress) for agent in self.learners})

    def state_dicts(self) -> dict[str, dict[str, Any]]:
        """Every learner's state_dict (between updates), the workers' learners loaded into the main
        process's copies on the way."""
        states = self._all("state_dict", {agent: () for agent in self.learners})
        for agent in self.remote:
            self.learners[agent].load_state_dict(states[agent])
        self._synced = True
        return states

    def close(self, sync: bool = True) -> None:
        """Stop the workers; with ``sync``, first load their learners' state into the main process's
        copies (unless nothing has changed since the last :meth:`state_dicts`). The workers stop even
        if that fails."""
        try:
            if sync and self.remote and not self._synced and not self._failed:
                self.state_dicts()
        finally:
            for conn in self._conns:
                with contextlib.suppress(OSError):  # the worker has gone already
                    conn.send_bytes(b"")
                conn.close()
            for process in self._processes:
                process.join(timeout=5.0)
                if process.is_alive():  # busy, or stopped (SIGTERM would not end a stopped process)
                    process.kill()
                    process.join()
            self._processes, self._conns, self.remote = [], [], {}
