"""The data-size curriculum as an env-side option any library can drive.

Why: at the paper's U (100 Mb per user at N = 5) a random policy rarely finishes a mission before
T_max, so every early episode ends truncated with the same return and the time reward carries no
gradient. Starting the training episodes with less data and growing U to the paper's value lets
the first random missions finish (docs/training.md, "A data-size curriculum"). The objective and any
evaluation keep the env's U: the curriculum only changes what the first training episodes ask.

The schedule is :class:`DataCurriculum` (the native trainer's ``curriculum_data_fraction`` /
``curriculum_budget_fraction``): U starts at ``start_fraction`` of the env's and grows linearly to it
over the first ``ramp_fraction`` of the training budget. Three ways to drive it:

- by hand, from any training loop: ``env.set_data_fraction(curriculum.fraction(spent))`` on the
  ParallelEnv, :class:`~uav_marl.vector.UAVSemComVector` or the batched adapters
  (:mod:`uav_marl.gym_vector`, :mod:`uav_marl.integrations`), ``spent`` the share of the budget used;
- inside a batched adapter: pass ``curriculum=DataCurriculum(budget_steps=...)`` and it follows its
  own env-step count (all copies together);
- inside each PettingZoo env: :func:`data_curriculum` wraps a ParallelEnv that follows its own step
  count, for libraries that build the env copies in their workers (RLlib env runners, SuperSuit's
  process vector envs), where the training loop cannot reach them; ``budget_steps`` is then that
  copy's share of the budget.

The env-side drives change U at most ``UPDATES`` times over the ramp (each change rebuilds the
simulator's parameters); the default ``data_fraction`` 1 is the paper's setting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from uav_marl.config import ConfigError

#: How many times an env-side drive changes U over the ramp.
UPDATES = 100


def check_data_fraction(fraction: Any) -> float:
    """``fraction`` as a float; ConfigError naming ``data_fraction`` unless it is a number in (0, 1]."""
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float, np.integer, np.floating)) \
            or not 0.0 < float(fraction) <= 1.0:
        raise ConfigError(f"data_fraction: expected a number in (0, 1], got {fraction!r}")
    return float(fraction)


def _check_range(name: str, value: Any) -> float:
    try:
        return check_data_fraction(value)
    except ConfigError:
        raise ConfigError(f"{name}: expected a number in (0, 1], got {value!r}") from None


@dataclass(frozen=True)
class DataCurriculum:
    """U of the training episodes as a function of the budget spent.

    Args:
        start_fraction: U at the start, as a fraction of the env's ``data_bits``, in (0, 1]
            (1 = no curriculum).
        ramp_fraction: share of the budget, in (0, 1], after which U is the env's.
        budget_steps: the training's env-step budget (every copy's steps counted), needed only by
            the env-side drives (:class:`CurriculumClock`).
    """

    start_fraction: float = 0.5
    ramp_fraction: float = 0.2
    budget_steps: int | None = None

    def __post_init__(self) -> None:
        _check_range("start_fraction", self.start_fraction)
        _check_range("ramp_fraction", self.ramp_fraction)
        if self.budget_steps is not None and (isinstance(self.budget_steps, bool) or
                                              not isinstance(self.budget_steps, (int, np.integer)) or
                                              self.budget_steps < 1):
            raise ConfigError(f"budget_steps: expected an integer in [1, inf) or None, got {self.budget_steps!r}")

    def fraction(self, spent: float) -> float:
        """U as a fraction of the env's after ``spent`` (0..1) of the budget: ``start_fraction`` at
        0, growing linearly to exactly 1 at ``ramp_fraction``."""
        progress = spent / self.ramp_fraction
        if progress >= 1.0:
            return 1.0
        return self.start_fraction + (1.0 - self.start_fraction) * progress


class DataFractionSettable(Protocol):
    def set_data_fraction(self, fraction: float) -> None: ...


class CurriculumClock:
    """Drives a :class:`DataCurriculum` from an env-step count: :meth:`advance` after each step
    sets the target's data fraction whenever the count crosses the next of ``UPDATES`` points of
    the ramp (and once at 1 after it)."""

    def __init__(self, curriculum: DataCurriculum, target: DataFractionSettable) -> None:
        if curriculum.budget_steps is None:
            raise ConfigError("budget_steps: an env-side curriculum needs the training's env-step budget, got None")
        self.curriculum = curriculum
        self.target = target
        self.steps = 0
        ramp_steps = curriculum.ramp_fraction * curriculum.budget_steps
        self._interval = max(1, math.ceil(ramp_steps / UPDATES))
        self._next = 0
        self.advance(0)

    def advance(self, env_steps: int) -> None:
        """Count ``env_steps`` more steps and update the target's U if a point was crossed."""
        self.steps += int(env_steps)
        if self.steps < self._next:
            return
        fraction = self.curriculum.fraction(self.steps / self.curriculum.budget_steps)
        self.target.set_data_fraction(fraction)
        self._next = math.inf if fraction == 1.0 else (self.steps // self._interval + 1) * self._interval


class DataCurriculumEnv(BaseParallelWrapper):
    """A ParallelEnv that follows a :class:`DataCurriculum` from its own step count (see the
    module docstring); ``set_data_fraction`` / ``data_fraction`` pass through to the env."""

    def __init__(self, env: ParallelEnv, curriculum: DataCurriculum) -> None:
        super().__init__(env)
        self.clock = CurriculumClock(curriculum, env.unwrapped)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        out = super().step(actions)
        self.clock.advance(1)
        return out

    @property
    def data_fraction(self) -> float:
        return self.env.unwrapped.data_fraction


def data_curriculum(env: ParallelEnv, start_fraction: float = 0.5, ramp_fraction: float = 0.2, *,
                    budget_steps: int) -> DataCurriculumEnv:
    """``env`` following the data curriculum over ``budget_steps`` of its own steps."""
    return DataCurriculumEnv(env, DataCurriculum(start_fraction, ramp_fraction, budget_steps))
