"""Batched adapters of :class:`uav_marl.vector.UAVSemComVector` for libraries that bring their own
tensors or vector-env classes. Each submodule imports its library (torch and TorchRL, or
Stable-Baselines3) when it is imported itself; ``import uav_marl`` imports none of them.

- :mod:`uav_marl.integrations.torchrl_env`: a TorchRL ``EnvBase`` with ``batch_size=[B]`` and one
  group per agent (extra ``torchrl``).
- :mod:`uav_marl.integrations.sb3`: a Stable-Baselines3 ``VecEnv`` of the centralised view (extra
  ``sb3``).
"""
