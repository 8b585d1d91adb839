"""Trainers for uav-marl: independent PPO learners in one shared rollout loop (Sec. IV of the paper).

Torch lives only in this package. ``uav-marl train`` / ``evaluate`` (:mod:`trainers.cli`) call
:func:`trainers.loop.train` and :func:`trainers.loop.load_learners`.
"""
