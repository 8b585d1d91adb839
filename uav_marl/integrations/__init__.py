"""Batched adapters of :class:`uav_marl.vector.UAVSemComVector` for libraries that bring their own
tensors or vector-env classes. Each submodule imports its library (torch and TorchRL, or
Stable-Baselines3) when it is imported itself; ``import uav_marl`` imports none of them. They live
here rather than in ``trainers/`` because they are views of the env, not learners: a TorchRL or SB3
user installs ``uav-marl[torchrl]`` or ``uav-marl[sb3]`` and never needs the native trainers.

- :mod:`uav_marl.integrations.torchrl_env`: a TorchRL ``EnvBase`` with ``batch_size=[B]`` and one
  group per agent (extra ``torchrl``).
- :mod:`uav_marl.integrations.sb3`: a Stable-Baselines3 ``VecEnv`` of the centralised view (extra
  ``sb3``).
"""
