"""PPO pieces against hand computation: distributions, GAE, truncation bootstrapping, learner API."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from gymnasium import spaces

from trainers.config import TrainConfig
from trainers.distributions import CategoricalDist, DiagGaussianDist, RaggedCategoricalDist
from trainers.networks import Actor
from trainers.ppo import PPOLearner, compute_gae

LN2, LN3 = math.log(2.0), math.log(3.0)


def test_categorical_log_prob_and_entropy_by_hand():
    # logits (0, ln 2) -> probabilities (1/3, 2/3)
    dist = CategoricalDist(torch.tensor([[[0.0, LN2]]]))
    assert dist.log_prob(torch.tensor([[1]])).item() == pytest.approx(math.log(2 / 3))
    assert dist.log_prob(torch.tensor([[0]])).item() == pytest.approx(math.log(1 / 3))
    entropy = -(1 / 3 * math.log(1 / 3) + 2 / 3 * math.log(2 / 3))
    assert dist.entropy().item() == pytest.approx(entropy)
    assert dist.mode().tolist() == [[1]]


def test_factorised_categorical_sums_over_users():
    # user 1: uniform over 3; user 2: (1/3, 2/3, 0) (a very negative logit)
    logits = torch.tensor([[[0.0, 0.0, 0.0], [0.0, LN2, -1e9]]])
    dist = CategoricalDist(logits)
    action = torch.tensor([[2, 1]])
    assert dist.log_prob(action).item() == pytest.approx(math.log(1 / 3) + math.log(2 / 3))
    entropy = LN3 + -(1 / 3 * math.log(1 / 3) + 2 / 3 * math.log(2 / 3))
    assert dist.entropy().item() == pytest.approx(entropy, abs=1e-6)
    # the same through torch.distributions, factor by factor
    ref = torch.distributions.Categorical(logits=logits[0])
    assert dist.log_prob(action).item() == pytest.approx(ref.log_prob(action[0]).sum().item())


def test_ragged_categorical_matches_independent_factors():
    logits = torch.tensor([[0.0, LN2, 0.0, 0.0, 0.0]])  # sizes 2 and 3
    dist = RaggedCategoricalDist(logits, [2, 3])
    action = torch.tensor([[0, 2]])
    assert dist.log_prob(action).item() == pytest.approx(math.log(1 / 3) + math.log(1 / 3))
    assert dist.entropy().item() == pytest.approx(-(1 / 3 * math.log(1 / 3) + 2 / 3 * math.log(2 / 3)) + LN3)
    sample = dist.sample(torch.Generator().manual_seed(0))
    assert sample.shape == (1, 2) and 0 <= sample[0, 0] < 2 and 0 <= sample[0, 1] < 3


def test_diagonal_gaussian_by_hand():
    mean = torch.tensor([[0.5, -1.0]])
    log_std = torch.tensor([LN2, 0.0])
    dist = DiagGaussianDist(mean, log_std)
    x = torch.tensor([[1.5, 0.0]])
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    expected = (-(1.0**2) / (2 * 4.0) - LN2 - half_log_2pi) + (-(1.0**2) / 2 - half_log_2pi)
    assert dist.log_prob(x).item() == pytest.approx(expected)
    assert dist.entropy().item() == pytest.approx(2 * (0.5 + half_log_2pi) + LN2)
    ref = torch.distributions.Normal(mean, log_std.exp())
    assert dist.log_prob(x).item() == pytest.approx(ref.log_prob(x).sum().item())
    assert dist.entropy().item() == pytest.approx(ref.entropy().sum().item())


@pytest.mark.parametrize("space, kind", [
    (spaces.Discrete(7), "categorical"),
    (spaces.MultiDiscrete([4, 4, 4]), "categorical"),
    (spaces.MultiDiscrete([2, 3]), "ragged"),
    (spaces.Box(-1, 1, (3,), np.float32), "gaussian"),
])
def test_heads_follow_the_action_space(space, kind):
    actor = Actor(5, space, TrainConfig())
    assert actor.kind == kind
    dist = actor(torch.zeros(4, 5))
    action = dist.sample(torch.Generator().manual_seed(1))
    assert dist.log_prob(action).shape == (4,)
    assert dist.entropy().shape == (4,)


def test_state_dependent_std_is_a_head():
    cfg = TrainConfig(state_dependent_std=True, log_std_init=-1.0)
    actor = Actor(5, spaces.Box(-1, 1, (3,), np.float32), cfg)
    assert not hasattr(actor, "log_std")
    dist = actor(torch.randn(4, 5))
    assert dist.log_std.shape == (4, 3)
    assert torch.allclose(dist.log_std, torch.full((4, 3), -1.0), atol=0.1)


def test_gae_hand_worked_example():
    # T = 3, one copy; gamma 0.9, lambda 0.8; the episode ends at t = 1.
    rewards = torch.tensor([[1.0], [2.0], [3.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    dones = torch.tensor([[0.0], [1.0], [0.0]])
    adv, ret = compute_gae(rewards, values, dones, torch.tensor([2.0]), 0.9, 0.8)
    # t=2: 3 + 0.9*2 - 1.5 = 3.3;  t=1: 2 - 1 = 1 (no bootstrap);  t=0: 1 + 0.9*1 - 0.5 + 0.72*1 = 2.12
    assert adv[:, 0].tolist() == pytest.approx([2.12, 1.0, 3.3])
    assert ret[:, 0].tolist() == pytest.approx([2.62, 2.0, 4.8])


def test_gae_lambda_one_is_discounted_return_minus_value():
    rewards = torch.tensor([[1.0], [1.0], [1.0]])
    values = torch.tensor([[0.3], [0.2], [0.1]])
    adv, ret = compute_gae(rewards, values, torch.zeros(3, 1), torch.tensor([10.0]), 0.5, 1.0)
    assert ret[0, 0].item() == pytest.approx(1 + 0.5 + 0.25 + 0.125 * 10)


def _learner(space: spaces.Space, **cfg) -> PPOLearner:
    torch.manual_seed(0)
    obs_space = spaces.Box(-1, 1, (3,), np.float32)
    return PPOLearner(obs_space, space, TrainConfig(num_envs=2, rollout_steps=2, num_minibatches=1, **cfg), seed=3)


def test_truncation_bootstraps_and_termination_does_not():
    learner = _learner(spaces.Discrete(3), gamma=0.9, reward_scale=0.5, bootstrap_truncation=True)
    obs = np.zeros((2, 3), np.float32)
    learner.act(obs)
    final_obs = np.array([[0.1, 0.2, 0.3], [0.9, 0.9, 0.9]], np.float32)
    # copy 0 hits T_max (truncated), copy 1 completes its mission (terminated)
    learner.observe(np.array([-1.0, -1.0]), np.array([False, True]), np.array([True, False]), final_obs)
    v_final = learner.value(final_obs[:1])[0]
    assert learner._rewards[0][0].item() == pytest.approx(0.5 * -1.0 + 0.9 * v_final, rel=1e-6)
    assert learner._rewards[0][1].item() == pytest.approx(-0.5)
    assert learner._dones[0].tolist() == [1.0, 1.0]
    learner.act(obs)
    with pytest.raises(ValueError, match="final_obs"):
        learner.observe(np.zeros(2), np.zeros(2, bool), np.array([True, False]), None)


def test_box_actions_are_clipped_for_the_env_but_learned_unclipped():
    learner = _learner(spaces.Box(-1, 1, (4,), np.float32), log_std_init=1.5)
    env_action = learner.act(np.zeros((2, 3), np.float32))
    raw = learner._actions[0]
    assert env_action.min() >= -1.0 and env_action.max() <= 1.0
    assert raw.abs().max() > 1.0  # std e^1.5 ~ 4.5: some samples fall outside the box
    dist = learner.actor(torch.zeros(2, 3))
    assert torch.allclose(learner._logp[0], dist.log_prob(raw))


def test_update_state_dict_round_trip():
    space = spaces.MultiDiscrete([3, 3])
    learner = _learner(space)
    rng = np.random.default_rng(0)
    for _ in range(2):
        action = learner.act(rng.uniform(-1, 1, (2, 3)).astype(np.float32))
        assert action.shape == (2, 2) and action.dtype == np.int64
        learner.observe(rng.normal(size=2), np.zeros(2, bool), np.zeros(2, bool))
    metrics = learner.update(np.zeros((2, 3), np.float32), progress=0.5)
    assert {"policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac"} <= set(metrics)
    assert metrics["learning_rate"] == pytest.approx(TrainConfig().learning_rate * 0.5)
    state = learner.state_dict()
    other = _learner(space)
    other.load_state_dict(state)
    obs = rng.uniform(-1, 1, (5, 3)).astype(np.float32)
    assert np.array_equal(other.predict(obs), learner.predict(obs))
    assert torch.equal(other.generator.get_state(), learner.generator.get_state())


def test_predict_has_no_side_effects():
    learner = _learner(spaces.Box(-1, 1, (2,), np.float32))
    before = learner.generator.get_state()
    obs = np.zeros((2, 3), np.float32)
    first = learner.predict(obs, deterministic=True)
    learner.predict(obs, deterministic=False, generator=torch.Generator().manual_seed(0))
    assert np.array_equal(first, learner.predict(obs, deterministic=True))
    assert torch.equal(before, learner.generator.get_state()) and not learner._obs


def test_without_truncation_bootstrap_t_max_ends_the_task():
    learner = _learner(spaces.Discrete(3), reward_scale=0.5, bootstrap_truncation=False)
    learner.act(np.zeros((2, 3), np.float32))
    learner.observe(np.array([-1.0, -2.0]), np.array([False, False]), np.array([True, False]), None)
    assert learner._rewards[0].tolist() == [-0.5, -1.0]
    assert learner._dones[0].tolist() == [1.0, 0.0]


def test_gaussian_log_prob_dims_are_the_per_dimension_normal_densities():
    mean, log_std = torch.tensor([[0.5, -1.0, 0.2]]), torch.tensor([LN2, 0.0, -1.0])
    x = torch.tensor([[1.5, 0.0, 0.1]])
    dims = DiagGaussianDist(mean, log_std).log_prob_dims(x)
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(x)
    assert torch.allclose(dims, ref)
    assert DiagGaussianDist(mean, log_std).log_prob(x).item() == pytest.approx(dims.sum().item())


def test_utility_advantage_steers_eta_through_the_noise_of_the_other_returns():
    """A bandit: eta dims (0, 1) are paid -(a - 0.6)^2 through the utility only; the main reward is
    large noise. With utility_dims the eta means move to 0.6; the other dimension stays unbiased."""
    config = TrainConfig(num_envs=64, rollout_steps=8, hidden_sizes=(16,), learning_rate=3e-3, anneal_lr=False,
                         log_std_init=-1.0)
    space = spaces.Box(-1, 1, (3,), np.float32)
    learner = PPOLearner(spaces.Box(-1, 1, (2,), np.float32), space, config, seed=0, utility_dims=2)
    rng = np.random.default_rng(0)
    obs = np.zeros((64, 2), np.float32)
    for _ in range(40):
        for _ in range(8):
            action = learner.act(obs)
            utility = -((action[:, :2] - 0.6) ** 2)
            learner.observe_utility(np.ones((64, 2)), utility)
            learner.observe(rng.normal(0.0, 30.0, 64) + utility.sum(-1), np.zeros(64, bool), np.zeros(64, bool))
        learner.update(obs)
    eta_mean = learner.predict(obs[:1])[0]
    assert np.all(np.abs(eta_mean[:2] - 0.6) < 0.1), eta_mean
    state = learner.state_dict()
    assert "utility_critic" in state
    other = PPOLearner(spaces.Box(-1, 1, (2,), np.float32), space, config, seed=0, utility_dims=2)
    other.load_state_dict(state)
    assert np.array_equal(other.predict(obs[:3]), learner.predict(obs[:3]))


def test_utility_dims_need_a_box_with_more_dimensions():
    with pytest.raises(ValueError, match="utility_dims"):
        PPOLearner(spaces.Box(-1, 1, (2,), np.float32), spaces.MultiDiscrete([3, 3]), TrainConfig(), utility_dims=2)
    with pytest.raises(ValueError, match="utility_dims"):
        PPOLearner(spaces.Box(-1, 1, (2,), np.float32), spaces.Box(-1, 1, (2,), np.float32), TrainConfig(),
                   utility_dims=2)


def test_running_mean_var_equals_the_statistics_of_all_batches_seen():
    from trainers.ppo import RunningMeanVar

    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 0.05, (n, 4)) for n in (7, 64, 1, 30)]
    stats = RunningMeanVar(4)
    for batch in batches:
        stats.update(batch)
    everything = np.concatenate(batches)
    np.testing.assert_allclose(stats.mean, everything.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(stats.var, everything.var(axis=0), rtol=1e-9)
    normalised = stats.normalise(torch.as_tensor(everything, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(normalised.std(axis=0), 1.0, rtol=1e-3)


def test_normalised_learner_keeps_its_statistics_in_the_state_dict():
    space = spaces.Box(-1, 1, (2,), np.float32)
    learner = _learner(space, normalize_obs=True)
    rng = np.random.default_rng(1)
    for _ in range(2):
        learner.act(rng.normal(0.5, 0.01, (2, 3)).astype(np.float32))
        learner.observe(rng.normal(size=2), np.zeros(2, bool), np.zeros(2, bool))
    learner.update(np.zeros((2, 3), np.float32))
    other = _learner(space, normalize_obs=True)
    other.load_state_dict(learner.state_dict())
    obs = rng.normal(0.5, 0.01, (5, 3)).astype(np.float32)
    assert np.array_equal(other.predict(obs), learner.predict(obs))
    before = learner.obs_stats.count
    learner.predict(obs)
    assert learner.obs_stats.count == before  # predict does not update the statistics


def test_squashed_gaussian_log_prob_and_entropy_against_torch_and_monte_carlo():
    mean, log_std = torch.tensor([[0.3, -1.2, 2.0]], dtype=torch.float64), torch.tensor([-0.5, 0.2, 0.0],
                                                                                         dtype=torch.float64)
    dist = DiagGaussianDist(mean, log_std, squash=True)
    u = torch.tensor([[0.1, -2.5, 4.0]], dtype=torch.float64)
    squashed = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.transforms.TanhTransform()])
    assert dist.log_prob(u).item() == pytest.approx(squashed.log_prob(torch.tanh(u)).sum().item(), rel=1e-9)
    draws = squashed.sample((400_000,), ).clamp(-1 + 1e-12, 1 - 1e-12)
    monte_carlo = -squashed.log_prob(draws).sum(-1).mean().item()
    assert dist.entropy().item() == pytest.approx(monte_carlo, abs=0.01)


def test_squashed_learner_sends_tanh_of_its_sample_into_the_space():
    space = spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 4.0], np.float32))
    learner = _learner(space, squash_actions=True, log_std_init=1.5)
    obs = np.zeros((256, 3), np.float32)
    env_action = learner.act(obs)
    stored = learner._actions[-1].numpy()
    np.testing.assert_allclose(env_action[:, 0], np.tanh(stored[:, 0]), atol=1e-6)
    np.testing.assert_allclose(env_action[:, 1], 2.0 * (np.tanh(stored[:, 1]) + 1.0), atol=1e-6)
    assert np.all(space.low <= env_action) and np.all(env_action <= space.high)


def test_partly_squashed_gaussian_is_tanh_on_the_masked_dimensions_and_gaussian_on_the_others():
    """squash_model_scales: the masked dimensions are tanh-squashed Gaussians, the others plain
    Gaussians; log-prob and entropy are the sums of the two kinds, by hand (torch's distributions)."""
    mean = torch.tensor([[0.3, -1.2, 2.0]], dtype=torch.float64)
    log_std = torch.tensor([-0.5, 0.2, 0.0], dtype=torch.float64)
    mask = torch.tensor([True, False, True])
    dist = DiagGaussianDist(mean, log_std, squash=mask)
    u = torch.tensor([[0.1, -2.5, 4.0]], dtype=torch.float64)
    normal = torch.distributions.Normal(mean, log_std.exp())
    squashed = torch.distributions.TransformedDistribution(normal, [torch.distributions.transforms.TanhTransform()])
    by_hand = squashed.log_prob(torch.tanh(u))[0, mask].sum() + normal.log_prob(u)[0, ~mask].sum()
    assert dist.log_prob(u).item() == pytest.approx(by_hand.item(), rel=1e-9)
    draws = squashed.sample((400_000,)).clamp(-1 + 1e-12, 1 - 1e-12)
    monte_carlo = -squashed.log_prob(draws)[..., 0, mask].sum(-1).mean().item()
    gaussian = normal.entropy()[0, ~mask].sum().item()
    assert dist.entropy().item() == pytest.approx(monte_carlo + gaussian, abs=0.01)
    # no mask (False or None) is the plain Gaussian
    for none in (None, False):
        plain = DiagGaussianDist(mean, log_std, squash=none)
        assert plain.log_prob(u).item() == pytest.approx(normal.log_prob(u).sum().item(), rel=1e-12)


def test_squash_model_scales_squashes_only_the_model_scale_dims():
    space = spaces.Box(np.array([0.0, -1.0], np.float32), np.array([4.0, 1.0], np.float32))
    torch.manual_seed(0)
    learner = PPOLearner(spaces.Box(-1, 1, (3,), np.float32), space,
                         TrainConfig(num_envs=2, rollout_steps=2, num_minibatches=1, log_std_init=1.5,
                                     squash_model_scales=True), seed=3, model_scale_dims=1)
    env_action = learner.act(np.zeros((256, 3), np.float32))
    stored = learner._actions[-1].numpy()
    np.testing.assert_allclose(env_action[:, 0], 2.0 * (np.tanh(stored[:, 0]) + 1.0), atol=1e-6)
    np.testing.assert_allclose(env_action[:, 1], np.clip(stored[:, 1], -1.0, 1.0), atol=0)
    assert np.any(np.abs(stored[:, 1]) > 1.0)  # the clip was exercised
    assert np.all(space.low <= env_action) and np.all(env_action <= space.high)


def test_per_user_channel_head_scores_each_pair_with_one_shared_scorer():
    n, m = 3, 2
    actor = Actor(n + n * m + 1, spaces.MultiDiscrete([m + 1] * n), TrainConfig(hidden_sizes=(8,)), (n, m))
    obs = torch.rand(4, n + n * m + 1)
    dist = actor(obs)
    assert dist.log_p.shape == (4, n, m + 1)
    action = dist.sample(torch.Generator().manual_seed(0))
    expected = sum(torch.log_softmax(dist.log_p[:, k], -1).gather(-1, action[:, k:k + 1]).squeeze(-1)
                   for k in range(n))
    assert torch.allclose(dist.log_prob(action), expected)
    # One scorer for every pair: the head has a single output, whatever N and M are.
    assert actor.head.out_features == 1
    # A pair's logit moves with its own CNR entry only through the pair features and the body;
    # swapping two users' rows in the CNR block and remaining data swaps their pair features.
    swapped = obs.clone()
    swapped[:, [0, 1]] = obs[:, [1, 0]]
    cnr = slice(n, n + n * m)
    rows = obs[:, cnr].reshape(4, n, m)
    swapped[:, cnr] = rows[:, [1, 0, 2]].reshape(4, n * m)
    features = actor.body(obs)
    assert torch.allclose(actor._pair_logits(actor.pair_features(swapped), features)[:, [1, 0, 2]],
                          actor._pair_logits(actor.pair_features(obs), features))
    # The update computes the pair features once for the whole rollout: a minibatch's rows of them must
    # be exactly the features of the minibatch's observations.
    rows = torch.tensor([3, 0, 2])
    assert torch.equal(actor.pair_features(obs)[rows], actor.pair_features(obs[rows]))


def test_per_user_channel_head_splits_its_first_product_without_changing_the_function():
    # The scorer's first layer is one Linear over [features, pair]; the head computes the features'
    # part once per observation. Check logits and gradients against the plain concatenation.
    n, m = 4, 3
    actor = Actor(n + n * m + 2, spaces.MultiDiscrete([m + 1] * n), TrainConfig(hidden_sizes=(16,)), (n, m))
    obs = torch.rand(6, n + n * m + 2, dtype=torch.float64)
    actor = actor.double()
    features = actor.body(obs)
    pairs = actor.pair_features(obs)
    context = features[:, None, None, :].expand(6, n, m + 1, features.shape[-1])
    plain = actor.head(actor.pair_body(torch.cat([context, pairs], -1))).squeeze(-1)
    split = actor._pair_logits(pairs, features)
    torch.testing.assert_close(split, plain, rtol=1e-12, atol=1e-12)
    weights = torch.rand(6, n, m + 1, dtype=torch.float64)
    grad_plain = torch.autograd.grad((plain * weights).sum(), actor.pair_body[0].weight, retain_graph=True)[0]
    grad_split = torch.autograd.grad((split * weights).sum(), actor.pair_body[0].weight)[0]
    torch.testing.assert_close(grad_split, grad_plain, rtol=1e-12, atol=1e-12)


def test_per_user_channel_head_refuses_other_action_spaces():
    with pytest.raises(ValueError, match="per_user"):
        Actor(10, spaces.Discrete(27), TrainConfig(), (3, 2))
    with pytest.raises(ValueError, match="per_user"):
        Actor(10, spaces.MultiDiscrete([3, 3]), TrainConfig(), (3, 2))


def test_foreach_adam_gives_the_parameters_of_the_per_tensor_loop_bit_for_bit():
    """The learners' Adam runs foreach (one multi-tensor kernel per step; torch's CPU default is a Python
    loop over the parameters) because it computes the same numbers: a seeded run must not change."""
    n, m = 3, 2
    obs_space = spaces.Box(0, 1, (n + n * m + 1,), np.float32)
    config = TrainConfig(num_envs=8, rollout_steps=4, num_minibatches=2, hidden_sizes=(16,))
    learners = []
    for foreach in (True, False):
        torch.manual_seed(0)
        learner = PPOLearner(obs_space, spaces.MultiDiscrete([m + 1] * n), config, seed=1, user_channels=(n, m))
        learner.optimizer = torch.optim.Adam(learner.optimizer.param_groups[0]["params"], lr=config.learning_rate,
                                             eps=config.adam_eps, foreach=foreach)
        rng = np.random.default_rng(0)
        for _ in range(3):
            for _ in range(config.rollout_steps):
                learner.act(rng.random((8, obs_space.shape[0]), np.float32))
                learner.observe(rng.normal(size=8), np.zeros(8, bool), np.zeros(8, bool))
            learner.update(rng.random((8, obs_space.shape[0]), np.float32))
        learners.append(learner)
    fast, loop = learners
    assert fast.optimizer.defaults["foreach"] and not loop.optimizer.defaults["foreach"]
    for p, q in zip(fast.optimizer.param_groups[0]["params"], loop.optimizer.param_groups[0]["params"], strict=True):
        assert torch.equal(p, q)


@pytest.mark.parametrize("layout", ["hybrid", "triple", "ep"])
def test_make_ppo_learner_fits_the_simulators_spaces(layout):
    """The factory reads the spaces from the configs alone; they are the simulator's, and its actions
    are valid ones. The utility path and the per_user head go to the agents they belong to."""
    from trainers.ppo import make_ppo_learner
    from uav_marl.config import EnvConfig
    from uav_marl.layout import layout_named
    from uav_marl.vector import UAVSemComVector

    env_config = EnvConfig(num_users=3, num_channels=2)
    sim = UAVSemComVector(2, layout, env_config)
    obs, _ = sim.reset(seed=0)
    for agent in sim.agents:
        learner = make_ppo_learner(layout_named(layout), agent, TrainConfig(layout=layout), env_config, seed=1)
        assert learner.action_space == sim.action_space(agent)
        assert learner.obs_dim == sim.observation_space(agent).shape[0]
        assert all(sim.action_space(agent).contains(a) for a in learner.predict(obs[agent]))
        assert learner.utility_dims == (3 if agent == "continuous_agent" else 0)
        assert learner.actor.user_channels == ((3, 2) if agent == "channel_agent" else None)
    with pytest.raises(ValueError, match="not an agent of layout"):
        make_ppo_learner(layout_named(layout), "uav_agent", TrainConfig(layout=layout), env_config, seed=1)
    with pytest.raises(ValueError, match="is not train_config.layout"):
        make_ppo_learner(layout_named("triple" if layout != "triple" else "ep"), "channel_agent",
                         TrainConfig(layout=layout), env_config, seed=1)


def test_takes_utility_gives_the_utility_path_to_learners_with_utility_dims_only():
    from trainers.learner import Learner, UtilityLearner, takes_utility

    obs_space, box = spaces.Box(-1, 1, (2,), np.float32), spaces.Box(-1, 1, (4,), np.float32)
    config = TrainConfig(hidden_sizes=(8,))
    with_path = PPOLearner(obs_space, box, config, utility_dims=2)
    without = PPOLearner(obs_space, box, config)
    assert isinstance(with_path, UtilityLearner) and takes_utility(with_path)
    assert isinstance(without, UtilityLearner) and not takes_utility(without)

    class NoUtility:  # the Learner methods only: no utility_dims, no observe_utility
        def act(self, obs): ...
        def observe(self, reward, terminated, truncated, final_obs): ...
        def update(self, next_obs, progress): ...
        def predict(self, obs, deterministic=True, generator=None): ...
        def state_dict(self): ...
        def load_state_dict(self, state): ...

    assert isinstance(NoUtility(), Learner) and not isinstance(NoUtility(), UtilityLearner)
    assert not takes_utility(NoUtility())
