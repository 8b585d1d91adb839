"""The interface between the shared rollout loop (:mod:`trainers.loop`) and one agent's learner.

The loop owns the batched simulator and calls, for every agent, once per slot::

    env_action = learner.act(obs)                    # (B, obs) -> (B, ...) action
    learner.observe_utility(weight, user_utility)    # only a learner that takes_utility (below)
    learner.observe(reward, terminated, truncated, final_obs)   # (B,) arrays; final_obs (B, obs) or None

and, every ``rollout_steps`` slots::

    metrics = learner.update(next_obs, progress)     # {name: float}, logged as losses/<agent>/<name>

``final_obs`` holds each copy's last observation where it finished this slot (the simulator
autoresets, so ``obs`` of the next ``act`` is already the new episode's first one); it is None when
no copy finished. ``truncated`` copies hit T_max (bootstrap from ``final_obs`` if your method
bootstraps), ``terminated`` ones completed the mission. ``progress`` in [0, 1] is the fraction of the
budget spent. The loop adds ``potential_shaping`` (a TrainConfig option) to every learner's reward
before ``observe``. ``predict(obs, deterministic, generator)`` is used for evaluation and must not
change the learner. ``state_dict()`` / ``load_state_dict()`` are called between updates for
checkpoints and must hold only tensors, numbers, strings and (nested) lists/dicts of those, as
``torch.load(..., weights_only=True)`` reads them back.

The utility path: a :class:`UtilityLearner` whose ``utility_dims`` is above 0 also gets, before each
``observe``, ``observe_utility(weight, user_utility)``: the env's (B, N) ``utility_weight`` and
``user_utility`` infos, whose products sum to the utility part of the reward (PPOLearner's eta
advantage uses them). :func:`takes_utility` is the one test for it.

Any object with the :class:`Learner` methods can replace one agent's :class:`~trainers.ppo.PPOLearner`::

    from trainers.loop import train
    result = train(train_config, env_config, learners={"channel_agent": MyDQN(...)})
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Learner(Protocol):
    """What the rollout loop calls on every agent's learner."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Exploratory actions for (B, obs) observations, remembered for the next update."""

    def observe(self, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                final_obs: np.ndarray | None) -> None:
        """Outcome of the last ``act``: (B,) rewards and episode ends; ``final_obs`` (B, obs) or None."""

    def update(self, next_obs: np.ndarray, progress: float) -> dict[str, float]:
        """Learn from what was collected since the last update; return scalar metrics."""

    def predict(self, obs: np.ndarray, deterministic: bool = True, generator: Any = None) -> np.ndarray:
        """Actions for evaluation, without side effects (a sample from ``generator`` if not deterministic)."""

    def state_dict(self) -> dict[str, Any]:
        """Everything ``load_state_dict`` needs to go on exactly, between updates (weights_only-readable)."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`; the rollout buffer starts empty."""


@runtime_checkable
class UtilityLearner(Learner, Protocol):
    """A learner that can also take the per-user utility part of its reward (PPOLearner)."""

    #: How many leading action entries the utility path concerns (the N model scales); 0: none, and
    #: the loop then calls no ``observe_utility``.
    utility_dims: int

    def observe_utility(self, weight: np.ndarray, user_utility: np.ndarray) -> None:
        """The last slot's (B, N) utility weights and per-user utilities, before its ``observe``."""


def takes_utility(learner: Learner) -> bool:
    """Whether the loop gives ``learner`` the utility path (``observe_utility`` before each ``observe``)."""
    return isinstance(learner, UtilityLearner) and learner.utility_dims > 0
