# Fig. 4: mission time vs number of users N (data 100 Mb per user, lambda 0.5).
# Keys are ExperimentSpec fields (trainers/experiments/spec.py); unknown keys are errors.
# env: EnvConfig overrides on top of env_config; train: TrainConfig overrides for the learners.
figure: Fig. 4
title: Mission time vs number of users (100 Mb per user, lambda = 0.5)
kind: sweep
sweep_field: num_users
sweep_values: [4, 5, 6, 7, 8, 12, 16]  # 12 and 16 go beyond the paper (the planner's channels are heuristic there)
sweep_label: Number of users N
methods: [hybrid, ep, triple, hybrid_long, planner, greedy, hover, lower_bound]
seeds: 5
train_episodes: 5000  # the paper's budget (Fig. 6)
zoom_x: [4, 8]  # an inset over the paper's N (the means)
long_values: [4, 5, 6, 7, 8]  # hybrid_long (TrainConfig's default budget) at the paper's N only: at N = 12, 16 it alone would take ~1 h
eval_episodes: 100
env_config: default.yaml
env:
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
  sweep_values: [4, 8]
  long_values: [4]
  seeds: 2
  train_episodes: 4
  long_train_episodes: 6
  eval_episodes: 4
