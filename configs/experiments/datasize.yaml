# Fig. 5b: mission time vs data size per user (N = 8, lambda 0.5).
# 200 Mb goes beyond the paper's 150 Mb: greedy needs ~95 s of the 100 s T_max there, the planner less.
figure: Fig. 5b
title: Mission time vs data size per user (N = 8, lambda = 0.5)
kind: sweep
sweep_field: data_bits
sweep_values: [25, 50, 100, 150, 200]  # 100 Mb is Fig. 4's N = 8 setting (its runs are reused while both specs give the same TrainConfig)
sweep_scale: 1.0e+6  # display values in Mb, field in bits
sweep_label: Data size per user (Mb)
methods: [hybrid, ep, triple, hybrid_long, planner, greedy, hover, lower_bound]
seeds: 5
train_episodes: 5000  # the paper's budget (Fig. 6)
long_values: [100, 150, 200]  # hybrid_long (TrainConfig's default budget) where the data makes the task hard; 100 Mb is Fig. 4's N = 8 run
eval_episodes: 100
env_config: default.yaml
env:
  num_users: 8
  quality_weight: 0.5
# The learners' TrainConfig is train/METHOD.yaml with these values on top (pinned so that
# retuning the trainer's defaults for long runs does not silently change this figure's settings).
train:
  num_envs: 32
  rollout_steps: 64
# On top of train for hybrid, ep and triple (the paper's budget; not hybrid_long) at one data size. At
# 200 Mb the default curriculum would start at 100 Mb, where even hover fails at N = 8, so no early
# mission finishes; 0.375 starts it at 75 Mb (the 150 Mb point's start, where hover finishes), and a
# ramp over half the budget lets the learners keep up with U (docs/training.md, "More data").
train_at:
  200:
    curriculum_data_fraction: 0.375
    curriculum_budget_fraction: 0.5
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
  sweep_values: [25, 150]
  long_values: [150]
  seeds: 2
  train_episodes: 4
  long_train_episodes: 6
  eval_episodes: 4
