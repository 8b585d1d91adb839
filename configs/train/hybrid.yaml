# Hybrid Action (Sec. IV): channel_agent + continuous_agent (eta, power, move).
# `uav-marl train --agents 2` uses these values (the TrainConfig defaults); edit a copy and pass
# it with --config. Every key is a TrainConfig field; unknown keys are errors. An optional `env:`
# entry (a mapping of EnvConfig fields or the path of an EnvConfig YAML) sets the system.
layout: hybrid  # agents: 'hybrid' (Hybrid Action, 2 agents), 'ep' (Equal Power, 2 agents), 'triple' (Triple PPO, adds power_agent); allowed one of 'hybrid', 'ep', 'triple'
seed: 0  # one seed for torch (network init, sampling, minibatches) and the env copies; allowed [0, 9223372036854775807]
episodes: 30000  # budget in finished episodes (the paper trains 5000); training stops after the update in which it is reached; null to budget by steps; allowed [1, inf)
steps: null  # budget in env steps (slots summed over copies), rounded up to whole updates; used when episodes is null; allowed [1, inf)
num_envs: 64  # B, copies of the system stepped together; allowed [1, 4096]
rollout_steps: 32  # slots per copy collected between two updates; allowed [1, 100000]
curriculum_data_fraction: 0.5  # U of the training episodes at the start, as a fraction of the env's data_bits; it grows linearly to data_bits over the first curriculum_budget_fraction of the budget, so that the first, random missions finish and the time reward has a gradient (1: no curriculum; docs/training.md); allowed (0, 1]
curriculum_budget_fraction: 0.2  # share of the budget (episodes or steps) after which the curriculum's U is the env's data_bits (relative to the budget, as anneal_lr: a budget extended on resume stretches it); allowed (0, 1]
gamma: 0.99  # discount factor per slot; allowed [0, 1]
gae_lambda: 0.95  # GAE lambda (0 = one-step TD, 1 = Monte Carlo); allowed [0, 1]
learning_rate: 0.0006  # Adam step size of actor and critic (6e-4: docs/training.md); allowed (0, 1]
anneal_lr: true  # decay the learning rate linearly to 0 over the budget; allowed any value
adam_eps: 1.0e-05  # Adam epsilon; allowed [1e-12, 1]
update_epochs: 4  # passes over each rollout per update; allowed [1, 1000]
num_minibatches: 4  # minibatches per epoch (the rollout is split evenly); allowed [1, inf)
clip_coef: 0.2  # PPO ratio clip epsilon; allowed (0, 1]
clip_vloss: false  # clip the value update around the rollout's values (CleanRL option); allowed any value
ent_coef: 0.0  # entropy bonus coefficient, for every agent; allowed [0, 1]
vf_coef: 0.5  # value loss coefficient; allowed [0, 10]
max_grad_norm: 0.5  # clip the global gradient norm of each loss (actor and critic together); allowed (0, 1e+06]
norm_adv: true  # normalise advantages per minibatch (zero mean, unit std); allowed any value
target_kl: null  # stop an update's epochs early when the approximate KL exceeds this; null never stops; allowed (0, 1]
bootstrap_truncation: false  # true: a copy truncated at T_max bootstraps r + gamma V(final_obs); false (default): T_max ends the task, as its fail_penalty says (see docs/training.md: bootstrapping there traps the learners); allowed any value
normalize_obs: false  # standardise each learner's observations by running mean and variance (kept in checkpoints; frozen in predict); allowed any value
utility_advantage: true  # the continuous agent's eta dimensions learn from their own advantage, w_n (u_n - V_u,n(s)) of the utility part of the reward (eta changes nothing else); the other dimensions from the full reward's GAE (docs/training.md); allowed any value
potential_shaping: 0.0  # coef of the potential Phi(s) = -coef mean_n (U_res,n/U)^2 whose shaping gamma Phi(s') - Phi(s) every learner adds to its reward (0 = off); policy-invariant, dense (docs/training.md); reward units; allowed [0, 1e+06]
reward_scale: 0.1  # rewards are multiplied by this before learning (returns of ~-40..-200 become ~-4..-20); logs keep the env's units; allowed (0, 1000]
hidden_sizes: [64, 64]  # hidden layer widths of every actor and critic MLP (1 to 8 layers); allowed [1, 1024]
activation: tanh  # hidden activation; allowed one of 'tanh', 'relu'
log_std_init: -0.5  # initial log standard deviation of the Gaussian heads; allowed [-20, 2]
model_scale_log_std_init: -2.3  # initial log standard deviation of the continuous agent's N model-scale entries (eta): -2.3 is sigma 0.10 of the [-1, 1] range, so the exploration noise does not pull the mean to the bound eta = 1 (benchmarks/eta_bias.py); null: log_std_init; allowed [-20, 2]
channel_head: per_user  # channel agent's head: 'mlp' (a linear layer per user and channel) or 'per_user' (one scorer shared by every user-channel pair; factorised channels only); allowed one of 'mlp', 'per_user'
network: mlp  # every agent's actor and critic: 'mlp' (MLPs over the whole observation, sized for the env's N and M) or 'deepsets' (per-user, permutation-equivariant networks whose parameters do not depend on N, trainers/per_user.py: the policy acts at any N); allowed one of 'mlp', 'deepsets'
num_users_mix: []  # N of the training episodes, one rollout (and update) per N in turn, each N with its own num_envs copies whose episodes go on at its next turn; empty: the env's num_users alone; needs network 'deepsets'; allowed [1, 64]
move_head: auto  # the continuous agent's UAV-move mean: 'mlp' (an output of the actor like every other entry), 'attention' (plus the step to a target point, the users' positions weighted by a softmax of learned per-user scores) or 'data_attention' (the same with log U_res,n / U added to each score: untrained, it flies to the data-weighted centroid of the users, greedy's flight); the attention heads need the users' positions observed; 'auto': data_attention where they are (randomize_users or observe_user_positions), else mlp (docs/training.md); allowed one of 'auto', 'mlp', 'attention', 'data_attention'
initial_power: max  # where the power dimensions' mean starts: 'max' (the head's bias at the top of the range, P_max: the equal-power point, which the planner finds optimal, docs/model.md) or 'mid' (CleanRL's zero-mean head, P_max / 2); allowed one of 'mid', 'max'
squash_actions: false  # Box actions are tanh(u), u Gaussian (log-probs with the tanh Jacobian), instead of a Gaussian clipped into the space: reaches the bounds smoothly; allowed any value
squash_model_scales: false  # the continuous agent's N model-scale entries (eta) alone are tanh(u), u Gaussian (log-probs with the tanh Jacobian); its powers and move stay clipped Gaussians: eta near 1 without the clip's pull to the bound; allowed any value
state_dependent_std: false  # Gaussian log-std from a head on the actor features instead of a free parameter per dimension; allowed any value
checkpoint_every: 25  # updates between two checkpoints (one is always written at the end); allowed [1, 1000000]
torch_threads: 1  # torch intra-op threads (small MLPs: 1 is fastest on 2 cores); allowed [1, 256]
learner_workers: 1  # worker processes that hold the learners of all agents but the first, which act and learn there while the main process does the first agent's (0: all in the main process; Linux with torch_threads 1 only, else 0); the numbers are the same either way, only the wall time differs; allowed [0, 64]
