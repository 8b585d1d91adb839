# Fig. 6: training curves (mission time per episode, mean and band over seeds) at N = 5, 100 Mb.
# Baselines and the lower bound are drawn as horizontal reference lines.
figure: Fig. 6
title: Training curves (N = 5, 100 Mb, lambda = 0.5)
kind: training
methods: [greedy, lower_bound]
seeds: 3
train_episodes: 5000
eval_episodes: 100
curve_bin_episodes: 100
env_config: configs/default.yaml
env:
  num_users: 5
  data_bits: 100.0e+6
  quality_weight: 0.5
quick:
  seeds: 2
  train_episodes: 4
  eval_episodes: 4
  curve_bin_episodes: 2
