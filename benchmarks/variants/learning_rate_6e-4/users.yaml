# Variant of configs/experiments/users.yaml for the learning-rate check in docs/training.md: the
# TrainConfig defaults with learning_rate 6e-4 (twice 3e-4), only Hybrid, EP and Triple, at the paper's
# budget; paired with benchmarks/variants/curriculum/users.yaml (3e-4) on the same episodes.
# Run: uav-marl experiment users --config benchmarks/variants/learning_rate_6e-4/users.yaml --out DIR --jobs 2
env:
  data_bits: 100000000.0
  quality_weight: 0.5
env_config: default.yaml
eval_episodes: 100
figure: Fig. 4
kind: sweep
long_values: []
methods:
- hybrid
- ep
- triple
quick:
  env:
    max_time_s: 20.0
    ref_gain_db: -30.0
  eval_episodes: 4
  long_train_episodes: 6
  long_values:
  - 4
  seeds: 2
  sweep_values:
  - 4
  - 8
  train:
    hidden_sizes:
    - 16
    num_envs: 2
    num_minibatches: 2
    rollout_steps: 10
    update_epochs: 1
  train_episodes: 4
seeds: 5
sweep_field: num_users
sweep_label: Number of users N
sweep_values:
- 4
- 5
- 6
- 7
- 8
title: Mission time vs number of users (100 Mb per user, lambda = 0.5)
train:
  num_envs: 32
  rollout_steps: 64
  learning_rate: 0.0006
train_episodes: 5000
zoom_x:
- 4
- 8
