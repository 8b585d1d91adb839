"""Every agent's learner, some of them in worker processes, so that the agents act and learn side by side.

The learners of a layout are independent (each has its own networks, optimiser, generator, rollout
and observation statistics), so what one computes never depends on another's timing. The rollout
loop asks every agent for its action and every agent for its update; :class:`LearnerGroup` sends
the requests of the agents that live in a worker first, does the main process's own agent in the
meantime, then collects the answers. Python threads would not do: torch's small-tensor ops spend
much of their time in Python with the GIL held, and two threads updating the hybrid layout's two
learners took as long as one after the other.

A worker's learners are copies of the main process's, made by ``fork`` when the run starts (after
a checkpoint is restored); from then on the worker's copy is the one that acts, observes and
learns, and the main process's copy is brought up to date (``load_state_dict``) for each checkpoint
and when the run ends. Every number is the one the main process alone would have computed, bit for
bit (``tests/test_parallel.py`` compares whole runs with ``learner_workers`` 0, 1 and 2).

Messages are pickled: the pipe joins two processes of one run, so nothing foreign is ever
unpickled. Workers are started with ``fork``, so on Linux only (macOS's system libraries do not
survive a fork, and Windows has none); elsewhere, and for learners that are not
:class:`~trainers.ppo.PPOLearner` (``train(learners=...)``), every learner stays in the main process.
"""

from __future__ import annotations

import multiprocessing
import pickle
import signal
import sys
import time
import traceback
from collections.abc import Mapping
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import torch

from trainers.learner import Learner
from trainers.ppo import PPOLearner


def observe_slot(learner: Learner, utility: tuple[np.ndarray, np.ndarray] | None, *outcome: Any) -> None:
    """One slot's outcome for ``learner``: ``observe_utility(*utility)`` first where the learner takes
    it (see trainers.learner), then ``observe(*outcome)``. One request, so one message to a worker."""
    if utility is not None:
        learner.observe_utility(*utility)
    learner.observe(*outcome)


#: Seconds a process polls for the next message before it blocks (see _wait): long enough to cover a
#: worker's wait while the main process finishes the first agent's update, the longest (hybrid: about
#: 20 ms). Measured, hybrid, 4 alternating pairs: 17.0k env-steps/s (median) with 2 ms, 18.2k with 20 ms.
SPIN_S = 0.02
#: The requests a worker serves: name -> function of (learner, *args).
REQUESTS = {"act": lambda learner, *args: learner.act(*args),
            "update": lambda learner, *args: learner.update(*args),
            "state_dict": lambda learner: learner.state_dict(),
            "observe_slot": observe_slot}
#: The requests a worker answers; observe_slot gets no answer.
ANSWERED = ("act", "update", "state_dict")


def _wait(conn: Connection) -> None:
    """Poll ``conn`` for up to SPIN_S before the blocking read. A process that blocks at once lets its
    CPU idle, and on a virtual machine waking an idle CPU can take long and varied times; the
    learners exchange a message every slot, a fraction of a millisecond apart. The price is up to
    SPIN_S of a busy core per wait, which a machine whose cores are all taken would feel: use
    ``learner_workers: 0`` there."""
    deadline = time.perf_counter() + SPIN_S
    while not conn.poll() and time.perf_counter() < deadline:
        pass


def _serve(conn: Connection, learners: dict[str, Learner], torch_threads: int,
           main_ends: list[Connection]) -> None:
    """A worker's loop: (request, agent, args) in, ("ok", value) or ("error", traceback) out for the
    requests in ANSWERED. A failure in an unanswered request is reported at the next answered one.
    Empty bytes or a closed pipe end it; Ctrl-C and SIGTERM are the main process's to handle.
    ``main_ends`` are the main process's ends of the pipes, which the fork copied: closed here, so that
    a main process that dies closes its pipe for good and the worker reads the end of it."""
    for end in main_ends:
        end.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    torch.set_num_threads(torch_threads)
    failure: str | None = None
    while True:
        try:
            _wait(conn)
            message = conn.recv_bytes()
        except EOFError:
            return
        if not message:
            return
        request, agent, args = pickle.loads(message)
        value = None
        if failure is None:
            try:
                value = REQUESTS[request](learners[agent], *args)
            except Exception:  # noqa: BLE001 -- every failure goes back to the main process, which raises it
                failure = f"{request} of {agent}:\n{traceback.format_exc()}"
        if request in ANSWERED:
            answer = ("ok", value) if failure is None else ("error", failure)
            try:
                conn.send_bytes(pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL))
            except OSError:  # the main process has closed the pipe: it no longer waits for this answer
                return


class LearnerGroup:
    """The learners of one run, the first agent's in the main process and the others' dealt in turn
    to ``workers`` worker processes (with one worker and the hybrid layout: the channel agent here,
    the continuous agent there). ``workers`` 0 keeps every learner here. Call :meth:`close` when the
    run ends: it brings the main process's learners up to date and stops the workers."""

    def __init__(self, learners: Mapping[str, Learner], workers: int, torch_threads: int = 1) -> None:
        self.learners = dict(learners)
        agents = list(self.learners)
        movable = [a for a in agents[1:] if isinstance(self.learners[a], PPOLearner)]
        if not sys.platform.startswith("linux"):
            movable = []
        workers = min(workers, len(movable))
        self.remote: dict[str, int] = {agent: i % workers for i, agent in enumerate(movable)} if workers else {}
        self._processes: list[multiprocessing.process.BaseProcess] = []
        self._conns: list[Connection] = []
        context = multiprocessing.get_context("fork") if workers else None
        for index in range(workers):
            theirs = {agent: self.learners[agent] for agent, w in self.remote.items() if w == index}
            parent_end, child_end = context.Pipe()
            process = context.Process(target=_serve, args=(child_end, theirs, torch_threads,
                                                           [*self._conns, parent_end]),
                                      name=f"uav-marl-learner-{index}", daemon=True)
            process.start()
            child_end.close()
            self._processes.append(process)
            self._conns.append(parent_end)

    # Requests ----------------------------------------------------------------------------------
    def _send(self, request: str, agent: str, *args: Any) -> None:
        message = pickle.dumps((request, agent, args), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._conns[self.remote[agent]].send_bytes(message)
        except OSError:  # BrokenPipeError: the worker has gone
            self._worker_ended(agent)

    def _answer(self, agent: str) -> Any:
        try:
            conn = self._conns[self.remote[agent]]
            _wait(conn)
            status, value = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            self._worker_ended(agent)
        if status != "ok":
            raise RuntimeError(f"a learner failed in its worker process: {value}")
        return value

    def _worker_ended(self, agent: str) -> None:
        process = self._processes[self.remote[agent]]
        process.join(timeout=1.0)
        raise RuntimeError(f"the worker process of {agent} ended (exit code {process.exitcode})") from None

    def _all(self, request: str, args: Mapping[str, tuple]) -> dict[str, Any]:
        """``request(*args[agent])`` of every agent: the workers' first, then the main process's own,
        then the workers' answers (a worker answers in the order it was asked)."""
        for agent in self.remote:
            self._send(request, agent, *args[agent])
        local = {agent: REQUESTS[request](learner, *args[agent])
                 for agent, learner in self.learners.items() if agent not in self.remote}
        answers = {agent: self._answer(agent) for agent in self.remote}
        return {agent: local[agent] if agent in local else answers[agent] for agent in self.learners}

    # The Learner interface, per agent or for all of them ---------------------------------------
    def act(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Every agent's ``act(obs[agent])``."""
        return self._all("act", {agent: (obs[agent],) for agent in self.learners})

    def update(self, next_obs: Mapping[str, np.ndarray], progress: float) -> dict[str, dict[str, float]]:
        """Every agent's ``update(next_obs[agent], progress)``: the metrics by agent."""
        return self._all("update", {agent: (next_obs[agent], progress) for agent in self.learners})

    def observe(self, utility: tuple[np.ndarray, np.ndarray], outcomes: Mapping[str, tuple]) -> None:
        """Every agent's :func:`observe_slot`: ``utility`` is (utility_weight, user_utility), given to the
        learners with ``utility_dims``; ``outcomes[agent]`` the arguments of its ``observe``. The
        workers' requests go first, so that they have done before the next :meth:`act` arrives."""
        def request(agent: str) -> tuple:
            takes_utility = getattr(self.learners[agent], "utility_dims", 0)
            return (utility if takes_utility else None, *outcomes[agent])

        for agent in self.remote:
            self._send("observe_slot", agent, *request(agent))
        for agent, learner in self.learners.items():
            if agent not in self.remote:
                observe_slot(learner, *request(agent))

    def state_dicts(self) -> dict[str, dict[str, Any]]:
        """Every learner's state_dict (between updates), the workers' learners loaded into the main
        process's copies on the way."""
        states = self._all("state_dict", {agent: () for agent in self.learners})
        for agent in self.remote:
            self.learners[agent].load_state_dict(states[agent])
        return states

    def close(self, sync: bool = True) -> None:
        """Stop the workers; with ``sync``, first load their learners' state into the main process's."""
        if sync:
            for agent in self.remote:
                self._send("state_dict", agent)
            for agent in self.remote:
                self.learners[agent].load_state_dict(self._answer(agent))
        for conn in self._conns:
            try:
                conn.send_bytes(b"")
            except OSError:  # the worker has gone already
                pass
            conn.close()
        for process in self._processes:
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join()
        self._processes, self._conns, self.remote = [], [], {}
