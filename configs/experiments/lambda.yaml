# Fig. 5a: model scale eta, quality Q(eta) (left axis) and energy (right axis) vs lambda.
# 'analytic' is the per-bit optimum eta*(lambda) and its Q and energy (eta does not change the
# dynamics, so a learner's eta should approach it).
figure: Fig. 5a
title: Model scale, quality and energy vs lambda (N = 5, 100 Mb)
kind: lambda
sweep_field: quality_weight
sweep_values: [0.0, 0.2, 0.4, 0.5, 0.6, 0.8, 1.0]  # 0.5 is Fig. 4's N = 5 setting (its runs are reused while both specs give the same TrainConfig)
sweep_label: Importance factor lambda
methods: [hybrid, hybrid_long, analytic]
seeds: 5
train_episodes: 5000  # the paper's budget (Fig. 6)
long_values: [0.2, 0.5, 0.8]  # hybrid_long (TrainConfig's default budget) at the interior optimum's two sides and the middle: the whole design's 2.5 h budget
eval_episodes: 100
env_config: default.yaml
env:
  num_users: 5
  data_bits: 100.0e+6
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
  sweep_values: [0.0, 0.5, 1.0]
  seeds: 2
  train_episodes: 4
  long_train_episodes: 6
  eval_episodes: 4
