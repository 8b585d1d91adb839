"""Regenerate the figures of the paper's Sec. V: ``uav-marl experiment NAME``.

An experiment is a grid of jobs, one per (method, setting, seed). Its schema is
:class:`ExperimentSpec` (here, validated like every config of the project); its values live in
``configs/experiments/NAME.yaml`` (shipped with the package), which may also hold ``env``
(EnvConfig overrides), ``train`` (TrainConfig overrides for the learners) and a ``quick`` profile
(the same keys, tiny budgets).

Methods:

* ``hybrid``, ``ep``, ``triple``: PPO learners (``trainers.loop.train``), then a deterministic
  evaluation of the trained policy on ``eval_episodes`` fresh episodes;
* ``greedy``, ``hover``, ``random``: the non-learning baselines of :mod:`uav_marl.baselines`;
* ``lower_bound``: the lower bound on expected mission time of :mod:`uav_marl.planning` (one value per setting);
* ``analytic``: the per-bit optimum eta*(lambda) and its Q and energy (one value per setting).

Every finished job appends one row, with a hash of everything that determines its result, to
``OUT/NAME/runs.csv``: re-running skips the jobs whose hash is already there, so an interrupted
sweep resumes where it stopped, and a changed setting (budget, env value) re-runs only what it
changes. Training histories go to ``OUT/NAME/histories/``. Then ``summary.csv`` (mean, std and a
Student-t 95% confidence interval over seeds, per method and setting) and ``figure.png`` are
rebuilt from all matching rows.

Seeds: seed ``s`` trains with seed ``s`` and evaluates on episodes seeded from ``10**6 * (s + 1)``,
the same episodes for every method, so comparisons at one seed are paired; the user placement is
fixed by the env's ``placement_seed`` (the paper's single scenario) unless the env says otherwise.

Modules: :mod:`~trainers.experiments.spec` (the spec and its loading), :mod:`~.jobs` (one job and
how it runs), :mod:`~.store` (runs.csv, histories, summary.csv), :mod:`~.runner` (running a sweep,
in parallel, resuming), :mod:`~.summary` (per-setting statistics), :mod:`~.plots` (figures),
:mod:`~.claims` (the paper's claims against the runs) and :mod:`~.cli` (``uav-marl experiment``).
"""

from trainers.experiments.runner import run_experiment
from trainers.experiments.spec import EXPERIMENTS, Experiment, ExperimentSpec, load_experiment

__all__ = ["EXPERIMENTS", "Experiment", "ExperimentSpec", "load_experiment", "run_experiment"]
