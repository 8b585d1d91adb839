# Fig. 6: training curves (mission time per episode, mean and band over seeds) at N = 5, 100 Mb.
# Baselines and the lower bound are drawn as horizontal reference lines.
figure: Fig. 6
title: Training curves (N = 5, 100 Mb, lambda = 0.5)
kind: training
methods: [hybrid, ep, triple, hybrid_long, planner, greedy, lower_bound]
seeds: 5
train_episodes: 5000  # the paper's budget (Fig. 6)
eval_episodes: 100
curve_bin_episodes: 100
env_config: default.yaml
env:
  num_users: 5
  data_bits: 100.0e+6
  quality_weight: 0.5
# The learners' TrainConfig is train/METHOD.yaml with these values on top (pinned so that
# retuning the trainer's defaults for long runs does not silently change this figure's settings).
train:
  num_envs: 32
  rollout_steps: 64
# --quick: tiny budgets for the test suite (seconds), not results.
quick:
  env:  # a strong channel and a short T_max: episodes of a few slots
    ref_gain_db: -30.0
    max_time_s: 20.0
  train:  # a few tiny updates: the pipeline, not learning
    num_envs: 2
    rollout_steps: 10
    num_minibatches: 2
    update_epochs: 1
    hidden_sizes: [16]
  seeds: 2
  train_episodes: 4
  long_train_episodes: 6
  eval_episodes: 4
  curve_bin_episodes: 2
