# Issue 26: learned policies on user placements (and numbers of users) they never trained on.
# Keys are GeneralisationSpec fields (trainers/experiments/generalisation.py); unknown keys are errors.
# Every learner trains with placements drawn anew each episode (env: randomize_users) and is evaluated,
# deterministically, on the held-out episodes HELD_OUT_SEED + i at every N of eval_num_users it can act on,
# with the planner and greedy on the same episodes.
title: Held-out placements, ratio to the planner (default budget, randomize_users)
seeds: 5
train_episodes: 0  # 0: TrainConfig's default budget (30,000 episodes)
eval_episodes: 100
eval_num_users: [4, 5, 6, 7, 8, 10, 12, 16]
env_config: default.yaml
env:
  randomize_users: true
# learners: name -> {num_users: N it trains at, train: TrainConfig values}. The first five fly with
# move_head mlp (the move an output of the actor, as before the option existed); the data_attention ones
# with the target-point move head, the default (move_head auto) where positions are observed.
learners:
  mlp_n5: {num_users: 5, train: {network: mlp, move_head: mlp}}
  deepsets_n5: {num_users: 5, train: {network: deepsets, move_head: mlp}}
  mlp_n8: {num_users: 8, train: {network: mlp, move_head: mlp}}
  deepsets_n8: {num_users: 8, train: {network: deepsets, move_head: mlp}}
  deepsets_mix: {num_users: 5, train: {network: deepsets, num_users_mix: [4, 5, 6, 7, 8], move_head: mlp}}
  attention_n5: {num_users: 5, train: {network: mlp, move_head: attention}}
  data_attention_n5: {num_users: 5, train: {network: mlp, move_head: data_attention}}
  data_attention_n8: {num_users: 8, train: {network: mlp, move_head: data_attention}}
  deepsets_data_attention_mix: {num_users: 5, train: {network: deepsets, num_users_mix: [4, 5, 6, 7, 8],
                                                      move_head: data_attention}}
# --quick: tiny budgets for the test suite (seconds), not results.
quick:
  seeds: 1
  train_episodes: 4
  eval_episodes: 3
  eval_num_users: [4, 5, 9]
  env:
    ref_gain_db: -30.0
    max_time_s: 20.0
  train:
    num_envs: 2
    rollout_steps: 8
    num_minibatches: 2
    update_epochs: 1
    hidden_sizes: [16]
