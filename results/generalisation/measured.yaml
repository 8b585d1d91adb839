# The part of configs/experiments/generalisation.yaml measured so far (the learners are defined exactly
# as there, so the rows count for that spec too; claims.md says how many of the 5 seeds each row has).
# uav-marl experiment generalisation --config results/generalisation/measured.yaml
title: Held-out placements, ratio to the planner (default budget, randomize_users)
seeds: 5
train_episodes: 0
eval_episodes: 100
eval_num_users: [4, 5, 6, 7, 8, 10, 12, 16]
env_config: default.yaml
env:
  randomize_users: true
learners:
  mlp_n5: {num_users: 5, train: {network: mlp, move_head: mlp}}
  attention_n5: {num_users: 5, train: {network: mlp, move_head: attention}}
  data_attention_n5: {num_users: 5, train: {network: mlp, move_head: data_attention}}
  data_attention_n8: {num_users: 8, train: {network: mlp, move_head: data_attention}}
  deepsets_n5: {num_users: 5, train: {network: deepsets, move_head: mlp}}
  deepsets_mix: {num_users: 5, train: {network: deepsets, num_users_mix: [4, 5, 6, 7, 8], move_head: mlp}}
  deepsets_data_attention_mix: {num_users: 5, train: {network: deepsets, num_users_mix: [4, 5, 6, 7, 8],
                                                      move_head: data_attention}}
