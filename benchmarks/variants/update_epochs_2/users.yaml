# Variant of configs/experiments/users.yaml for the ablation in docs/training.md (seeds, settings, methods
# and the train: entry changed). Run: uav-marl experiment users --config benchmarks/variants/update_epochs_2/users.yaml --out DIR --jobs 2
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
seeds: 3
sweep_field: num_users
sweep_label: Number of users N
sweep_values:
- 5
- 8
title: Mission time vs number of users (100 Mb per user, lambda = 0.5)
train:
  learning_rate: 0.0003  # as when it was measured (the default then)
  model_scale_log_std_init: null  # as when it was measured (the default then)
  curriculum_data_fraction: 1.0  # as when it was measured (the default then)
  num_envs: 32
  rollout_steps: 64
  update_epochs: 2
  initial_power: mid  # as when it was measured (the default then)
train_episodes: 5000
zoom_x:
- 4
- 8
