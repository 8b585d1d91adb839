"""Trainers for uav-marl: independent PPO learners in one shared rollout loop (Sec. IV of the paper),
the RLlib backend (:mod:`trainers.rllib`) and the experiments (:mod:`trainers.experiments`).

Torch lives only in this package, and only where training or a checkpoint needs it.
:mod:`trainers.cli` is the ``uav-marl`` command line (every command); its ``train`` and
``evaluate`` call :func:`trainers.loop.train` and :func:`trainers.loop.load_learners`.
"""
