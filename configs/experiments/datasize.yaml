# Fig. 5b: mission time vs data size per user (N = 8, lambda 0.5).
# Near 200 Mb a greedy UAV already needs ~95 s of the 100 s T_max, so the sweep stops at 150 Mb.
figure: Fig. 5b
title: Mission time vs data size per user (N = 8, lambda = 0.5)
kind: sweep
sweep_field: data_bits
sweep_values: [25, 50, 75, 100, 125, 150]
sweep_scale: 1.0e+6  # display values in Mb, field in bits
sweep_label: Data size per user (Mb)
methods: [greedy, hover, lower_bound]
seeds: 3
train_episodes: 1000
eval_episodes: 100
env_config: configs/default.yaml
env:
  num_users: 8
  quality_weight: 0.5
quick:
  sweep_values: [25, 150]
  seeds: 2
  train_episodes: 2
  eval_episodes: 4
