"""The shared rollout loop: seeding, bootstrapping data flow, custom learners, resume equivalence."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from trainers.checkpoint import CheckpointError, load_checkpoint
from trainers.config import TrainConfig
from trainers.loop import curriculum_data_bits, load_learners, train
from trainers.ppo import PPOLearner
from uav_marl.config import EnvConfig
from uav_marl.evaluation import run_episodes

EASY = EnvConfig(ref_gain_db=-30.0)  # configs/easy.yaml: missions take a few slots


def tiny(**changes) -> TrainConfig:
    values = dict(num_envs=4, rollout_steps=16, steps=4 * 64, episodes=None, hidden_sizes=(16,),
                  update_epochs=2, num_minibatches=2, checkpoint_every=1)
    values.update(changes)
    return TrainConfig(**values)


def assert_same_learners(a, b):
    for agent in a:
        sa, sb = a[agent].state_dict(), b[agent].state_dict()
        for net in ("actor", "critic"):
            for key in sa[net]:
                assert torch.equal(sa[net][key], sb[net][key]), (agent, net, key)


def test_same_seed_same_curve_and_other_seed_differs():
    first = train(tiny(seed=3), EASY)
    second = train(tiny(seed=3), EASY)
    other = train(tiny(seed=4), EASY)
    assert first.history["mission_time_s"].size > 0
    assert np.array_equal(first.history["mission_time_s"], second.history["mission_time_s"])
    assert np.array_equal(first.history["return/channel_agent"], second.history["return/channel_agent"])
    assert_same_learners(first.learners, second.learners)
    assert not np.array_equal(first.history["return/continuous_agent"], other.history["return/continuous_agent"])


def test_budget_by_episodes_stops_after_the_update_reaching_it():
    result = train(tiny(steps=None, episodes=10), EASY)
    assert 10 <= result.history["episode"].size
    assert len(result.updates) == int(np.ceil(result.global_step / 64))
    assert result.updates[-2]["episodes"] < 10 <= result.updates[-1]["episodes"]


class RecordingLearner(PPOLearner):
    """A PPOLearner that records what the loop hands to observe()."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = []

    def observe(self, reward, terminated, truncated, final_obs=None):
        self.calls.append((np.array(truncated), np.array(terminated),
                           None if final_obs is None else np.array(final_obs)))
        super().observe(reward, terminated, truncated, final_obs)


def test_truncated_copies_reach_the_learner_with_their_final_obs():
    # T_max = 3 slots at the default (weak) channel: every copy is truncated at slot 3.
    env = EnvConfig(max_time_s=3.0)
    cfg = tiny(steps=16 * 4, rollout_steps=16, bootstrap_truncation=True)
    from uav_marl.vector import UAVSemComVector
    probe = UAVSemComVector(1, "hybrid", env)
    recorder = RecordingLearner(probe.observation_space("channel_agent"), probe.action_space("channel_agent"), cfg)
    result = train(cfg, env, learners={"channel_agent": recorder})
    assert result.learners["channel_agent"] is recorder
    truncations = [c for c in recorder.calls if c[0].any()]
    assert len(truncations) == 5  # slots 3, 6, 9, 12, 15
    for truncated, terminated, final_obs in truncations:
        assert truncated.all() and not terminated.any()
        assert final_obs is not None and final_obs.shape == (4, probe.observation_space("channel_agent").shape[0])
        # the final observation still shows the data left; the new episode's starts at 100%
        assert np.all(final_obs[:, :5].sum(axis=1) < 5.0)
    assert np.all(result.history["mission_time_s"] == 3.0) and not result.history["success"].any()


def test_resume_equals_uninterrupted(tmp_path):
    whole = train(tiny(), EASY, out_dir=tmp_path / "whole")
    part = tmp_path / "part"
    first = train(tiny(), EASY, out_dir=part, stop_after_updates=2)
    assert len(first.updates) == 2
    assert int(load_checkpoint(part)["loop"]["update"]) == 2
    # rows written after the checkpoint (as by a run killed later) are dropped on resume
    with open(part / "episodes.csv", "a") as fh:
        fh.write("999,999,1.0,True,0,0\n")
    resumed = train(tiny(), EASY, out_dir=part, resume=True)
    assert np.array_equal(whole.history["mission_time_s"], resumed.history["mission_time_s"])
    assert np.array_equal(whole.history["return/continuous_agent"], resumed.history["return/continuous_agent"])
    assert_same_learners(whole.learners, resumed.learners)
    assert (tmp_path / "whole" / "episodes.csv").read_text() == (part / "episodes.csv").read_text()

    def curve(path):
        with open(path / "metrics.csv") as fh:
            return [(r["update"], r["episodes"], r["charts/mission_time_s"], r["losses/channel_agent/value_loss"])
                    for r in csv.DictReader(fh)]
    assert curve(tmp_path / "whole") == curve(part)


def test_resume_with_another_config_is_refused(tmp_path):
    train(tiny(), EASY, out_dir=tmp_path, stop_after_updates=1)
    with pytest.raises(CheckpointError, match="different configuration.*gamma"):
        train(tiny(gamma=0.5), EASY, out_dir=tmp_path, resume=True)
    with pytest.raises(CheckpointError, match="env.num_users"):
        train(tiny(), EASY.replace(num_users=4), out_dir=tmp_path, resume=True)


def test_policy_plugs_into_run_episodes_and_checkpoint_reloads(tmp_path):
    result = train(tiny(layout="triple"), EASY, out_dir=tmp_path)
    stats = run_episodes(result.policy(deterministic=True), EASY, "triple", episodes=3, seed=0)
    learners, train_config, env_config = load_learners(tmp_path)
    again = run_episodes(result.policy(deterministic=True).__class__ and
                         __import__("trainers.loop", fromlist=["make_policy"]).make_policy(learners), env_config,
                         train_config.layout, episodes=3, seed=0)
    assert np.array_equal(stats["mission_time_s"], again["mission_time_s"])
    assert set(learners) == {"channel_agent", "continuous_agent", "power_agent"}


class RoundRobinChannels:
    """The docs/training.md example: a non-learning stand-in for the channel agent's learner."""

    def __init__(self, num_users, num_channels):
        self.n, self.m = num_users, num_channels

    def act(self, obs):
        active = obs[:, :self.n] > 0
        rank = np.cumsum(active, axis=1) - 1
        return np.where(active, rank % self.m + 1, 0)

    def observe(self, reward, terminated, truncated, final_obs):
        pass

    def update(self, next_obs, progress):
        return {"calls": 1.0}

    def predict(self, obs, deterministic=True, generator=None):
        return self.act(obs)

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


def test_a_custom_learner_replaces_one_agent(tmp_path):
    from trainers.learner import Learner
    custom = RoundRobinChannels(EASY.num_users, EASY.num_channels)
    assert isinstance(custom, Learner)
    result = train(tiny(), EASY, out_dir=tmp_path, learners={"channel_agent": custom})
    assert result.learners["channel_agent"] is custom
    assert isinstance(result.learners["continuous_agent"], PPOLearner)
    assert result.updates[-1]["losses/channel_agent/calls"] == 1.0
    stats = run_episodes(result.policy(), EASY, "hybrid", episodes=2, seed=0)
    assert stats["mission_time_s"].shape == (2,)
    with pytest.raises(ValueError, match="unknown agent"):
        train(tiny(), EASY, learners={"power_agent": custom})


class Hovering(RoundRobinChannels):
    """A continuous-agent stand-in: mid-range eta and power, no move (its rewards are ignored)."""

    def __init__(self, dim):
        self.dim = dim

    def act(self, obs):
        return np.zeros((obs.shape[0], self.dim), dtype=np.float32)


class RewardRecorder(RoundRobinChannels):
    """Round-robin channels that keep every reward the loop hands over, per copy."""

    def __init__(self, num_users, num_channels):
        super().__init__(num_users, num_channels)
        self.rewards, self.dones = [], []

    def observe(self, reward, terminated, truncated, final_obs):
        self.rewards.append(np.array(reward))
        self.dones.append(np.asarray(terminated) | np.asarray(truncated))


@pytest.mark.parametrize("env", [EASY, EnvConfig(max_time_s=4.0)], ids=["terminated", "truncated"])
def test_potential_shaping_adds_a_telescoping_sum_over_each_episode(env):
    """With gamma = 1 the shaping of a whole episode sums to -Phi(s_0) = coef (all data left at the
    start, Phi = 0 at the end), whether the episode completes or hits T_max; logs keep env rewards."""
    coef = 7.0
    plain, shaped = (RewardRecorder(env.num_users, env.num_channels) for _ in range(2))
    # curriculum off: a U that changes within an episode would break the telescoping
    results = [train(tiny(gamma=1.0, potential_shaping=k, curriculum_data_fraction=1.0), env,
                     learners={"channel_agent": learner, "continuous_agent": Hovering(2 * env.num_users + 2)})
               for k, learner in ((0.0, plain), (coef, shaped))]
    np.testing.assert_array_equal(results[0].history["return/channel_agent"],
                                  results[1].history["return/channel_agent"])
    extra = np.array(shaped.rewards) - np.array(plain.rewards)  # (slots, B)
    dones = np.array(plain.dones)
    finished = 0
    for copy in range(extra.shape[1]):
        ends = np.flatnonzero(dones[:, copy])
        for start, end in zip(np.r_[0, ends[:-1] + 1], ends, strict=True):
            assert extra[start:end + 1, copy].sum() == pytest.approx(coef)
            finished += 1
    assert finished > 0


def test_per_user_channel_head_trains_and_needs_the_factorised_channel_action():
    result = train(tiny(channel_head="per_user"), EASY)
    assert result.learners["channel_agent"].actor.user_channels == (EASY.num_users, EASY.num_channels)
    from uav_marl.config import ConfigError
    with pytest.raises(ConfigError, match="per_user"):
        train(tiny(channel_head="per_user"), EASY.replace(channel_action="joint"))


@pytest.mark.parametrize("layout", ["hybrid", "triple", "ep"])
def test_squash_model_scales_squashes_the_continuous_agents_etas_only(layout):
    from trainers.loop import build_learners

    env_config = EnvConfig(num_users=3)
    learners = build_learners(TrainConfig(layout=layout, squash_model_scales=True), env_config)
    for agent, learner in learners.items():
        squash = getattr(learner.actor, "squash", None)
        if agent == "continuous_agent":
            dims = learner.action_space.shape[0]
            assert squash.tolist() == [True] * 3 + [False] * (dims - 3)
        else:
            assert squash is None, agent


@pytest.mark.parametrize("state_dependent_std", [False, True])
def test_model_scale_log_std_init_starts_the_etas_only(state_dependent_std):
    from trainers.loop import build_learners

    env_config = EnvConfig(num_users=3)
    config = TrainConfig(model_scale_log_std_init=-2.0, state_dependent_std=state_dependent_std)
    actor = build_learners(config, env_config)["continuous_agent"].actor
    log_std = actor.log_std_head.bias if state_dependent_std else actor.log_std
    expected = [-2.0] * 3 + [config.log_std_init] * (log_std.numel() - 3)
    np.testing.assert_allclose(log_std.detach().numpy(), expected, rtol=1e-6)


def test_resume_equals_uninterrupted_with_squashed_model_scales(tmp_path):
    config = tiny(squash_model_scales=True, model_scale_log_std_init=-2.0)
    whole = train(config, EASY, out_dir=tmp_path / "whole")
    train(config, EASY, out_dir=tmp_path / "part", stop_after_updates=2)
    resumed = train(config, EASY, out_dir=tmp_path / "part", resume=True)
    assert np.array_equal(whole.history["return/continuous_agent"], resumed.history["return/continuous_agent"])
    assert_same_learners(whole.learners, resumed.learners)


@pytest.mark.parametrize("layout", ["hybrid", "triple", "ep"])
def test_initial_power_max_starts_every_user_at_p_max(layout):
    """initial_power 'max': the untrained policy's mean powers decode to P_max (the env's own decoder),
    the other entries stay at the zero-mean start; 'mid' keeps CleanRL's zero-mean head (P_max / 2)."""
    from trainers.loop import build_learners
    from uav_marl.vector import UAVSemComVector

    env_config = EnvConfig(num_users=3)
    sim = UAVSemComVector(4, layout, env_config)
    obs, _ = sim.reset(seed=0)
    for initial_power, squash, expected_w in (("max", False, env_config.max_power_w),
                                              ("max", True, env_config.max_power_w),
                                              ("mid", False, env_config.max_power_w / 2)):
        learners = build_learners(TrainConfig(layout=layout, initial_power=initial_power, squash_actions=squash),
                                  env_config)
        actions = {agent: learner.predict(obs[agent], deterministic=True) for agent, learner in learners.items()}
        decoded = sim.decode_actions(actions)
        tolerance = 0.05 * env_config.max_power_w
        if layout == "ep":
            expected_w = env_config.max_power_w
        np.testing.assert_allclose(decoded["power_w"], expected_w, atol=tolerance)
        np.testing.assert_allclose(decoded["move_m"], 0.0, atol=0.05 * env_config.max_speed_mps * env_config.slot_s)


def test_curriculum_data_bits_grows_linearly_to_the_envs_data_over_its_share_of_the_budget():
    config = TrainConfig(curriculum_data_fraction=0.4, curriculum_budget_fraction=0.5)
    data_bits = 1e8
    assert curriculum_data_bits(config, data_bits, 0.0) == pytest.approx(0.4e8)
    assert curriculum_data_bits(config, data_bits, 0.25) == pytest.approx(0.7e8)
    assert curriculum_data_bits(config, data_bits, 0.5) == pytest.approx(1e8)
    assert curriculum_data_bits(config, data_bits, 0.9) == pytest.approx(1e8)
    assert curriculum_data_bits(TrainConfig(curriculum_data_fraction=1.0), data_bits, 0.0) == data_bits  # off


def test_curriculum_trains_on_less_data_first_and_logs_it(tmp_path):
    config = tiny(curriculum_data_fraction=0.25, curriculum_budget_fraction=0.5, steps=4 * 16 * 6)
    result = train(config, EASY, out_dir=tmp_path)
    with open(tmp_path / "metrics.csv") as fh:
        logged = [float(r["charts/data_bits"]) for r in csv.DictReader(fh)]
    # U before update k's rollout: spent k/6 of the budget, so 0.25 + 0.75 min(1, (k/6) / 0.5) of U
    expected = [EASY.data_bits * (0.25 + 0.75 * min(1.0, k / 6 / 0.5)) for k in range(6)]
    np.testing.assert_allclose(logged, expected, rtol=1e-12)
    assert result.updates[-1]["charts/data_bits"] == EASY.data_bits
    assert "charts/data_bits" not in train(tiny(curriculum_data_fraction=1.0), EASY).updates[-1]  # off: no column


def test_resume_equals_uninterrupted_with_a_data_curriculum(tmp_path):
    config = tiny(curriculum_data_fraction=0.3, curriculum_budget_fraction=0.6)
    whole = train(config, EASY, out_dir=tmp_path / "whole")
    train(config, EASY, out_dir=tmp_path / "part", stop_after_updates=2)
    resumed = train(config, EASY, out_dir=tmp_path / "part", resume=True)
    assert np.array_equal(whole.history["mission_time_s"], resumed.history["mission_time_s"])
    assert np.array_equal(whole.history["return/channel_agent"], resumed.history["return/channel_agent"])
    assert_same_learners(whole.learners, resumed.learners)
