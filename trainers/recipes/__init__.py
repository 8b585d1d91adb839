"""Recipes: other libraries' own algorithms learning the paper's task (Hybrid Action, N = 5).

Each module is a short runnable script (``python -m trainers.recipes.NAME --help``) whose ``train``
returns a :class:`~trainers.recipes.common.RecipeResult` (a deterministic policy and the training cost);
``benchmarks/libraries.py`` trains them all on one budget and judges them against the planner on the same
evaluation episodes. The library's algorithm (its rollout storage, advantages, losses and optimiser
steps) does the learning; the networks are the native trainer's modules inside the library's model
classes. Modules: ``skrl_ippo`` (skrl IPPO), ``rllib_ppo`` (RLlib PPO through ``trainers.rllib``).
Importing this package imports no optional library; each recipe needs its extra.
"""
