# The part of configs/experiments/generalisation.yaml measured in this session (seed 0 of each learner
# that was trained; the learners are defined exactly as there, so the rows count for that spec too).
# uav-marl experiment generalisation --config results/generalisation/measured.yaml
title: Held-out placements, ratio to the planner (default budget, randomize_users; seed 0 only)
seeds: 1
train_episodes: 0
eval_episodes: 100
eval_num_users: [4, 5, 6, 7, 8, 10, 12, 16]
env_config: default.yaml
env:
  randomize_users: true
learners:
  mlp_n5: {num_users: 5, train: {network: mlp}}
  deepsets_n5: {num_users: 5, train: {network: deepsets}}
  deepsets_mix: {num_users: 5, train: {network: deepsets, num_users_mix: [4, 5, 6, 7, 8]}}
