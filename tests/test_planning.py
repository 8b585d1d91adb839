"""The planner baseline and the per-episode lower bound (uav_marl.planning)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from uav_marl import physics
from uav_marl.baselines import greedy, hover, make_random
from uav_marl.config import EnvConfig
from uav_marl.evaluation import run_episodes
from uav_marl.planning import (
    Planner,
    PlannerConfig,
    best_assignment,
    episode_fading,
    episode_lower_bounds_for,
    local_search_assignment,
    max_gain_slope,
    mission_time_lower_bound_s,
    slot_delivery_bits,
)
from uav_marl.vector import LAYOUTS, UAVSemComVector


def random_slot(rng: np.random.Generator, k: int, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Powers, CNRs and remaining data of one slot, drawn over the ranges the defaults produce."""
    power = rng.uniform(0.5, 5.0, k)
    cnr = rng.uniform(0.02, 0.3, (k, 1)) * physics.rician_power_gain(rng, (k, m), 10.0)
    remaining = rng.uniform(1e5, 1e8, k)
    return power, cnr, remaining


def test_slot_delivery_matches_the_noma_equations_one_assignment_at_a_time():
    rng = np.random.default_rng(1)
    power, cnr, remaining = random_slot(rng, 4, 3)
    candidates = np.array(list(itertools.product(range(4), repeat=4)))
    got = slot_delivery_bits(power, cnr, candidates, remaining, 5e6, 1.0)
    for row, channels in zip(got, candidates, strict=True):
        # eq. (8) by hand: interference from same-channel users decoded later (lower power, or equal
        # power and lower received power, or equal both and higher index).
        received = np.array([power[n] * cnr[n, c - 1] if c else 0.0 for n, c in enumerate(channels)])
        expected = np.zeros(4)
        for n, c in enumerate(channels):
            if c == 0:
                continue
            later = [i for i, ci in enumerate(channels) if ci == c and i != n and
                     (power[i], received[i], -i) < (power[n], received[n], -n)]
            sinr = received[n] / (1.0 + sum(received[i] for i in later))
            expected[n] = min(5e6 * math.log2(1.0 + sinr), remaining[n])
        np.testing.assert_allclose(row, expected, rtol=1e-12)


@pytest.mark.parametrize("objective", ["maxweight", "sum_bits"])
def test_enumeration_finds_the_best_assignment_of_a_plain_search(objective):
    rng = np.random.default_rng(2)
    for _ in range(20):
        power, cnr, remaining = random_slot(rng, 4, 3)
        weights = remaining if objective == "maxweight" else np.ones(4)
        best = best_assignment(power, cnr, remaining, objective, 5e6, 1.0, enumeration_limit=10**6)
        scores = {c: float(slot_delivery_bits(power, cnr, np.array([c]), remaining, 5e6, 1.0)[0] @ weights)
                  for c in itertools.product(range(1, 4), repeat=4)}
        assert scores[tuple(best)] == pytest.approx(max(scores.values()), rel=1e-12)


@pytest.mark.parametrize(("k", "m"), [(4, 3), (5, 3), (6, 3), (6, 2), (5, 4)])
def test_local_search_is_within_a_small_gap_of_enumeration(k, m):
    rng = np.random.default_rng(k * 10 + m)
    gaps = []
    for _ in range(60):
        power, cnr, remaining = random_slot(rng, k, m)
        exact = best_assignment(power, cnr, remaining, "maxweight", 5e6, 1.0, enumeration_limit=10**6)
        heuristic = local_search_assignment(power, cnr, remaining, remaining, 5e6, 1.0)
        score = slot_delivery_bits(power, cnr, np.stack([exact, heuristic]), remaining, 5e6, 1.0) @ remaining
        gaps.append(1.0 - score[1] / score[0])
    gaps = np.array(gaps)
    assert gaps.min() >= -1e-12  # enumeration is the optimum
    # measured over these cases: mean gap 0.10-0.25%, worst slot 2.6-6.4%, exact in 85-95% of slots
    assert gaps.mean() < 0.005 and gaps.max() < 0.08
    assert np.mean(gaps < 1e-9) >= 0.8


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("channel_action", ["multidiscrete", "joint"])
@pytest.mark.parametrize("options", [{}, {"sic_order": "weight", "objective": "sum_bits"},
                                     {"trajectory": "throughput", "enumeration_limit": 1}])
def test_planner_actions_lie_in_every_layouts_spaces(layout, channel_action, options):
    cfg = EnvConfig(num_users=4, channel_action=channel_action)
    sim = UAVSemComVector(3, layout, cfg, autoreset=True)
    obs, _ = sim.reset(seed=0)
    planner = Planner(PlannerConfig(**options))
    for _ in range(5):
        actions = planner(obs, sim)
        for agent in sim.agents:
            space = sim.action_space(agent)
            assert all(space.contains(np.asarray(actions[agent][i]).astype(space.dtype)) for i in range(3)), agent
        obs, *_ = sim.step(actions)
        decoded = sim.last_info
        assert np.all(decoded["channel"][sim.remaining_bits > 0] >= 0)


def test_weight_order_decodes_the_user_with_most_data_left_last():
    cfg = EnvConfig(num_users=3, num_channels=1)
    sim = UAVSemComVector(1, "hybrid", cfg, autoreset=False)
    obs, _ = sim.reset(seed=0)
    sim.step(Planner(PlannerConfig(sic_order="weight"))(obs, sim))  # leaves users with unequal data
    decoded = sim.decode_actions(Planner(PlannerConfig(sic_order="weight"))(obs, sim))
    last = int(np.argmax(sim.remaining_bits[0]))
    assert int(np.argmin(decoded["power_w"][0])) == last  # lowest power: decoded last in eq. (8)
    assert decoded["power_w"][0].min() > 0.999 * cfg.max_power_w


def test_planner_beats_greedy_by_15_percent_on_paired_episodes():
    cfg = EnvConfig()
    planner = run_episodes(Planner(), cfg, episodes=20, seed=0)
    reference = run_episodes(greedy, cfg, episodes=20, seed=0)
    assert planner["success"].all()
    diff = planner["mission_time_s"] - reference["mission_time_s"]
    assert diff.mean() + 1.96 * diff.std(ddof=1) / math.sqrt(diff.size) < 0.0
    assert planner["mission_time_s"].mean() <= 0.85 * reference["mission_time_s"].mean()


def test_planner_runs_at_16_users_and_8_channels_with_local_search():
    cfg = EnvConfig(num_users=16, num_channels=8)
    result = run_episodes(Planner(), cfg, episodes=2, seed=0)
    assert result["success"].all()
    assert result["mission_time_s"].mean() < run_episodes(greedy, cfg, episodes=2, seed=0)["mission_time_s"].mean()


# Lower bound -----------------------------------------------------------------------------------
def test_episode_fading_is_the_fading_the_episodes_see():
    cfg = EnvConfig(num_users=3, randomize_users=True)
    users, fading = episode_fading(cfg, seed=7, episodes=4)
    sim = UAVSemComVector(4, "hybrid", cfg, autoreset=False)
    obs, _ = sim.reset(seed=7)
    np.testing.assert_array_equal(users, sim.users_xy_m)
    for slot in range(6):
        dist = physics.distance_m(sim.uav_xy_m, sim.users_xy_m, cfg.uav_height_m)
        beta = physics.large_scale_gain(dist, cfg.ref_gain, cfg.path_loss_exponent)
        np.testing.assert_allclose(sim.cnr, beta[..., None] * fading[:, slot] / cfg.noise_power_w, rtol=1e-12)
        obs, *_ = sim.step(greedy(obs, sim))


def test_max_gain_slope_is_the_steepest_change_of_the_path_gain():
    for cfg in (EnvConfig(), EnvConfig(path_loss_exponent=3.5, uav_height_m=40.0)):
        r = np.linspace(0.0, 1000.0, 2_000_001)
        beta = physics.large_scale_gain(np.sqrt(r * r + cfg.uav_height_m ** 2), cfg.ref_gain, cfg.path_loss_exponent)
        steepest = np.max(np.abs(np.diff(beta)) / np.diff(r))
        assert steepest == pytest.approx(max_gain_slope(cfg), rel=1e-6)


BOUND_CASES = [
    EnvConfig(num_users=4),
    EnvConfig(num_users=6, num_channels=2),
    EnvConfig(num_users=3, num_channels=4, data_bits=30e6),
    EnvConfig(num_users=5, ref_gain_db=-35.0, data_bits=150e6),
    EnvConfig(num_users=5, randomize_users=True, rician_k=1.0),
]


@pytest.mark.parametrize("cfg", BOUND_CASES, ids=lambda c: f"N{c.num_users}M{c.num_channels}")
def test_no_policy_beats_the_bound_on_any_episode_or_in_expectation(cfg):
    episodes = 16
    bound = episode_lower_bounds_for(cfg, episodes, seed=3)
    expected = mission_time_lower_bound_s(cfg, episodes=64)  # other fading draws than the episodes'
    policies = {"random": make_random(0), "hover": hover, "greedy": greedy, "planner": Planner(),
                "planner-weight": Planner(PlannerConfig(sic_order="weight", objective="sum_bits"))}
    for name, policy in policies.items():
        times = run_episodes(policy, cfg, "hybrid", episodes, seed=3)["mission_time_s"]
        assert np.all(times >= bound), name  # realisation by realisation
        upper = times.mean() + 1.96 * times.std(ddof=1) / math.sqrt(episodes)
        assert upper >= expected, name  # in expectation: no policy's mean lies significantly below


@pytest.mark.parametrize("cfg", [EnvConfig(num_users=4, ref_gain_db=-34.0), *BOUND_CASES[1:4]],
                         ids=lambda c: f"N{c.num_users}M{c.num_channels}")
def test_a_briefly_trained_learner_does_not_beat_the_bound(cfg):
    pytest.importorskip("torch")
    from trainers.config import TrainConfig
    from trainers.loop import train

    result = train(TrainConfig(num_envs=8, rollout_steps=32, steps=8 * 32 * 6, episodes=None, hidden_sizes=(32,)),
                   cfg)
    episodes = 16
    times = run_episodes(result.policy(deterministic=False), cfg, "hybrid", episodes, seed=0)["mission_time_s"]
    assert np.all(times >= episode_lower_bounds_for(cfg, episodes, seed=0))
    upper = times.mean() + 1.96 * times.std(ddof=1) / math.sqrt(episodes)
    assert upper >= mission_time_lower_bound_s(cfg, episodes=64)


def _static_bound_s(cfg: EnvConfig) -> float:
    """The earlier bound (every user at distance H at once, mean fading), kept here only to compare."""
    a = cfg.max_power_w * cfg.ref_gain * cfg.uav_height_m ** (-cfg.path_loss_exponent) / cfg.noise_power_w
    k = min(cfg.num_users, cfg.num_channels)
    total = k * cfg.bandwidth_hz * math.log2(1.0 + cfg.num_users * a / k)
    return max(cfg.num_users * cfg.data_bits / total, cfg.data_bits / (cfg.bandwidth_hz * math.log2(1.0 + a)))


@pytest.mark.parametrize("n", [4, 5, 6, 7, 8])
def test_expected_bound_is_above_the_static_one(n):
    cfg = EnvConfig(num_users=n)
    assert mission_time_lower_bound_s(cfg, episodes=40) > _static_bound_s(cfg)
