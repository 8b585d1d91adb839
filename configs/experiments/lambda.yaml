# Fig. 5a: model scale eta, quality Q(eta) (left axis) and energy (right axis) vs lambda.
# 'analytic' is the per-bit optimum eta*(lambda) and its Q and energy (eta does not change the
# dynamics, so a learner's eta should approach it).
figure: Fig. 5a
title: Model scale, quality and energy vs lambda (N = 5, 100 Mb)
kind: lambda
sweep_field: quality_weight
sweep_values: [0.0, 0.2, 0.4, 0.5, 0.6, 0.8, 1.0]
sweep_label: Importance factor lambda
methods: [greedy, analytic]
seeds: 3
train_episodes: 1000
eval_episodes: 100
env_config: configs/default.yaml
env:
  num_users: 5
  data_bits: 100.0e+6
quick:
  sweep_values: [0.0, 0.5, 1.0]
  seeds: 2
  train_episodes: 2
  eval_episodes: 4
