"""Ray RLlib backend: PPO on RLlib's new API stack, one policy (RLModule) per agent.

``uav-marl train --backend rllib ...`` is the native trainer's command line (:mod:`trainers.cli`:
the same flags, ``--config`` / ``--env-config`` / ``--set`` precedence and resume rules) plus a few
RLlib-only flags; :func:`trainers.rllib.launch.launch` starts the run. The PPO hyperparameters are
mapped onto RLlib's (see :func:`~trainers.rllib.algorithm.build_algo_config`); what RLlib cannot
express is listed in ``docs/interop.md``.

The env reaches RLlib through its PettingZoo wrapper, ``ParallelPettingZooEnv``, registered under
:data:`~trainers.rllib.env_wrapper.ENV_ID`. Two traps of that wrapper are handled by our subclass of
it (:func:`~trainers.rllib.env_wrapper.env_creator`): it builds its agent list from a set (so the
order changes between processes; we take the env's own ``possible_agents`` and never rely on order
anyway, every mapping is by agent id), and its ``render()`` passes an argument PettingZoo >= 1.24
no longer accepts (we render the raw env).

Ray is started on loopback by default (node address 127.0.0.1, no dashboard, no usage stats),
unless ``--address`` (or ``RAY_ADDRESS``) names a running cluster; then the ``uav_marl`` and
``trainers`` packages are shipped to its workers through ``runtime_env`` ``py_modules``.

Run folder (``--out``): ``checkpoint/`` (an RLlib Algorithm checkpoint plus ``uav_marl_rllib.json``:
layout, EnvConfig, TrainConfig), ``metrics.jsonl`` (one line per training iteration) and
``summary.json``. :func:`~trainers.rllib.checkpoints.is_checkpoint` and
:func:`~trainers.rllib.checkpoints.policy_from_checkpoint` let ``uav-marl
evaluate`` report an RLlib checkpoint exactly like a native one. Importing this package (or any of its
modules) does not import Ray or torch; only training and loading a checkpoint do.

Modules: :mod:`~trainers.rllib.env_wrapper` (the env as RLlib sees it), :mod:`~.metrics` (episode
metrics and per-iteration results), :mod:`~.algorithm` (TrainConfig mapped onto RLlib's PPO),
:mod:`~.ray_setup` (Ray on loopback or a cluster), :mod:`~.checkpoints` (checkpoints and the policy
rebuilt from one), :mod:`~.training` (the training loops) and :mod:`~.launch` (starting a run
from the command line).
"""
