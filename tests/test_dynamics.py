"""Episode dynamics: the return identity, rewards and penalties, episode end, SIC scheduling,
action mapping, batched vs single-env equality, determinism and the baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest

import uav_marl
from uav_marl import CHANNEL_AGENT, CONTINUOUS_AGENT, POWER_AGENT, EnvConfig, UAVSemComVector, physics
from uav_marl.baselines import greedy, hover
from uav_marl.evaluation import run_episodes
from uav_marl.planning import mission_time_lower_bound_s

EASY = {"ref_gain_db": -30.0}


def quality(eta, w):
    return w[0] * np.log(w[1] / eta + w[2]) + w[3]


def energy(eta, cfg):
    per_scale = cfg.latent_size * (cfg.enc_coeff * cfg.enc_freq_hz**2 * cfg.enc_cycles
                                   + cfg.dec_coeff * cfg.dec_freq_hz**2 * cfg.dec_cycles)
    return per_scale * eta**2


def random_actions(env, rng, agents=None):
    """Uniform actions from an explicit generator (so two envs can get identical ones)."""
    actions = {}
    for agent in agents if agents is not None else env.agents:
        space = env.action_space(agent)
        if hasattr(space, "nvec"):
            actions[agent] = rng.integers(0, space.nvec)
        elif hasattr(space, "n"):
            actions[agent] = rng.integers(0, space.n)
        else:
            actions[agent] = rng.uniform(-1, 1, space.shape).astype(np.float32)
    return actions


def constant_actions(env, eta_action=0.0, power_action=1.0, move=(0.5, 0.5)):
    cfg = env.config
    n, m = cfg.num_users, cfg.num_channels
    channels = np.arange(n) % m + 1
    parts = [np.full(n, eta_action)]
    if env.layout == "hybrid":
        parts.append(np.full(n, power_action))
    parts.append(np.asarray(move, dtype=float))
    actions = {CONTINUOUS_AGENT: np.concatenate(parts).astype(np.float32)}
    if cfg.channel_action == "joint":
        actions[CHANNEL_AGENT] = int(np.sum(channels * (m + 1) ** np.arange(n)))
    else:
        actions[CHANNEL_AGENT] = channels
    if env.layout == "triple":
        actions[POWER_AGENT] = np.full(n, power_action, dtype=np.float32)
    return actions


def run_episode(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    steps = []
    while env.agents:
        actions = policy(env, obs)
        obs, rewards, terms, truncs, infos = env.step(actions)
        steps.append({"actions": actions, "obs": obs, "rewards": rewards, "terms": terms, "truncs": truncs,
                      "infos": infos})
    return steps


def u_hat_from_infos(steps, cfg):
    """sum_n sum_t delivered / U * (lambda Q(eta) - (1 - lambda) E(eta)), Q and E recomputed from eta."""
    lam = cfg.quality_weight
    total = 0.0
    for step in steps:
        info = step["infos"][CHANNEL_AGENT]
        eta = info["eta"]
        per_user = lam * quality(eta, cfg.quality_weights) - (1 - lam) * energy(eta, cfg)
        total += float(np.sum(info["delivered_bits"] / cfg.data_bits * per_user))
    return total


# Return identity ----------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["hybrid", "ep", "triple"])
@pytest.mark.parametrize(("overrides", "policy_name"), [
    ({}, "random"),                                          # truncated at T_max with data left
    (EASY, "random"),                                        # usually terminated
    (EASY, "constant"),                                      # terminated
    ({**EASY, "slot_s": 0.5, "time_penalty_per_s": 2.0, "max_time_s": 20.0}, "random"),
    ({"channel_action": "joint", "num_users": 4, **EASY}, "random"),
])
def test_return_identity(layout, overrides, policy_name):
    env = uav_marl.parallel_env(layout, **overrides)
    cfg = env.config
    rng = np.random.default_rng(0)
    policy = ((lambda e, o: random_actions(e, rng)) if policy_name == "random"
              else (lambda e, o: constant_actions(e)))
    for seed in range(2):
        steps = run_episode(env, policy, seed)
        last = steps[-1]["infos"][CHANNEL_AGENT]
        truncated = steps[-1]["truncs"][CHANNEL_AGENT]
        assert last["mission_time_s"] == pytest.approx(len(steps) * cfg.slot_s)
        ret = sum(s["rewards"][CHANNEL_AGENT] for s in steps)
        expected = (-cfg.time_penalty_per_s * last["mission_time_s"] + u_hat_from_infos(steps, cfg)
                    + cfg.fail_penalty * truncated)
        assert ret == pytest.approx(expected, rel=1e-9, abs=1e-9)
        for s in steps:
            info = s["infos"][CHANNEL_AGENT]
            np.testing.assert_allclose(info["quality"], quality(info["eta"], cfg.quality_weights), rtol=1e-12)
            np.testing.assert_allclose(info["energy_j"], energy(info["eta"], cfg), rtol=1e-12)
            r = s["rewards"]
            penalty = cfg.out_of_area_penalty * info["out_of_area"]
            assert r[CONTINUOUS_AGENT] == pytest.approx(r[CHANNEL_AGENT] + penalty)
            if layout == "triple":
                assert r[POWER_AGENT] == r[CHANNEL_AGENT]


def test_utility_sums_to_eq_11_when_mission_completes():
    """With a constant eta per user, the episode's utility is exactly U-hat of eq. (11)."""
    env = uav_marl.parallel_env("hybrid", **EASY)
    cfg = env.config
    eta_actions = np.linspace(-1, 1, cfg.num_users)

    def policy(e, o):
        actions = constant_actions(e)
        actions[CONTINUOUS_AGENT][: cfg.num_users] = eta_actions
        return actions

    steps = run_episode(env, policy, seed=3)
    assert steps[-1]["terms"][CHANNEL_AGENT] and steps[-1]["infos"][CHANNEL_AGENT]["success"]
    eta = cfg.eta_min + (eta_actions + 1) / 2 * (1 - cfg.eta_min)
    lam = cfg.quality_weight
    u_hat = lam * np.sum(quality(eta, cfg.quality_weights)) - (1 - lam) * np.sum(energy(eta, cfg))
    T = steps[-1]["infos"][CHANNEL_AGENT]["mission_time_s"]
    assert sum(s["rewards"][CHANNEL_AGENT] for s in steps) == pytest.approx(u_hat - T, rel=1e-9)


def test_per_slot_utility_option():
    env = uav_marl.parallel_env("hybrid", utility_reward="per_slot", max_time_s=10.0, **EASY)
    cfg = env.config
    rng = np.random.default_rng(1)
    steps = run_episode(env, lambda e, o: random_actions(e, rng), seed=0)
    lam = cfg.quality_weight
    for s in steps:
        info = s["infos"][CHANNEL_AGENT]
        eta = info["eta"]
        r_u = lam * np.sum(quality(eta, cfg.quality_weights)) - (1 - lam) * np.sum(energy(eta, cfg))
        fail = cfg.fail_penalty * s["truncs"][CHANNEL_AGENT]
        assert s["rewards"][CHANNEL_AGENT] == pytest.approx(-cfg.slot_s + r_u + fail, rel=1e-12)
    per_bit = uav_marl.parallel_env("hybrid", max_time_s=10.0, **EASY)
    rng = np.random.default_rng(1)
    steps_bit = run_episode(per_bit, lambda e, o: random_actions(e, rng), seed=0)
    assert steps_bit[0]["rewards"][CHANNEL_AGENT] != pytest.approx(steps[0]["rewards"][CHANNEL_AGENT])


# Movement, out-of-area penalty, action mapping -------------------------------------------------------
def test_out_of_area_penalty_only_for_continuous_agent():
    for layout in ("hybrid", "triple"):
        env = uav_marl.parallel_env(layout, uav_start_xy_m=(0.0, 100.0))
        env.reset(seed=0)
        _, rewards, _, _, infos = env.step(constant_actions(env, move=(-1.0, 0.3)))
        info = infos[CONTINUOUS_AGENT]
        assert info["out_of_area"] is True
        np.testing.assert_allclose(info["uav_xy_m"], [0.0, 103.0])  # clipped to the boundary
        assert rewards[CONTINUOUS_AGENT] == pytest.approx(rewards[CHANNEL_AGENT] - 10.0)
        if layout == "triple":
            assert rewards[POWER_AGENT] == rewards[CHANNEL_AGENT]
        _, rewards, _, _, infos = env.step(constant_actions(env, move=(1.0, -1.0)))
        assert infos[CONTINUOUS_AGENT]["out_of_area"] is False
        np.testing.assert_allclose(infos[CONTINUOUS_AGENT]["uav_xy_m"], [10.0, 93.0])
        assert rewards[CONTINUOUS_AGENT] == rewards[CHANNEL_AGENT]


def test_far_boundary_is_clipped_and_penalised():
    env = uav_marl.parallel_env("hybrid", uav_start_xy_m=(195.0, 200.0))
    env.reset(seed=0)
    _, rewards, _, _, infos = env.step(constant_actions(env, move=(1.0, 0.0)))
    assert infos[CHANNEL_AGENT]["out_of_area"] is True
    np.testing.assert_allclose(infos[CHANNEL_AGENT]["uav_xy_m"], [200.0, 200.0])
    assert rewards[CONTINUOUS_AGENT] == pytest.approx(rewards[CHANNEL_AGENT] - 10.0)
    # A move ending exactly on the boundary is inside the area.
    env = uav_marl.parallel_env("hybrid", uav_start_xy_m=(190.0, 0.0))
    env.reset(seed=0)
    _, rewards, _, _, infos = env.step(constant_actions(env, move=(1.0, 0.0)))
    assert infos[CHANNEL_AGENT]["out_of_area"] is False
    assert rewards[CONTINUOUS_AGENT] == rewards[CHANNEL_AGENT]


@pytest.mark.parametrize("layout", ["hybrid", "ep", "triple"])
def test_action_mapping(layout):
    env = uav_marl.parallel_env(layout, uav_start_xy_m=(100.0, 100.0))
    cfg = env.config
    n = cfg.num_users
    env.reset(seed=0)
    eta_action = np.linspace(-1, 1, n)
    power_action = np.linspace(1, -1, n)
    actions = constant_actions(env, move=(0.5, -0.25))
    actions[CONTINUOUS_AGENT][:n] = eta_action
    if layout == "hybrid":
        actions[CONTINUOUS_AGENT][n:2 * n] = power_action
    if layout == "triple":
        actions[POWER_AGENT] = power_action.astype(np.float32)
    _, _, _, _, infos = env.step(actions)
    info = infos[CHANNEL_AGENT]
    np.testing.assert_allclose(info["eta"], cfg.eta_min + (eta_action + 1) / 2 * (1 - cfg.eta_min), rtol=1e-6)
    expected_power = np.full(n, cfg.max_power_w) if layout == "ep" else (power_action + 1) / 2 * cfg.max_power_w
    np.testing.assert_allclose(info["power_w"], expected_power, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(info["uav_xy_m"], [105.0, 97.5], rtol=1e-6)
    np.testing.assert_array_equal(info["channel"], np.arange(n) % cfg.num_channels + 1)


def test_joint_channel_code_decoding():
    env = uav_marl.parallel_env("hybrid", channel_action="joint", num_users=4)
    env.reset(seed=0)
    actions = constant_actions(env)
    actions[CHANNEL_AGENT] = 1 + 0 * 4 + 3 * 16 + 2 * 64  # I = (1, 0, 3, 2), user 1 least significant
    _, _, _, _, infos = env.step(actions)
    np.testing.assert_array_equal(infos[CHANNEL_AGENT]["channel"], [1, 0, 3, 2])
    assert infos[CHANNEL_AGENT]["rate_bps"][1] == 0.0


# Slot physics as seen through the infos -------------------------------------------------------------
@pytest.mark.parametrize("layout", ["hybrid", "triple"])
def test_rates_follow_from_observed_cnr_and_finished_users_are_not_scheduled(layout):
    """Each slot: rate = B log2(1 + SINR) from the slot's CNR, with finished users unscheduled (they
    neither transmit nor interfere); delivered = min(rate t_slot, remaining); the observation's CNR
    block is that slot's CNR."""
    env = uav_marl.parallel_env(layout, **EASY, data_bits=30e6, max_time_s=40.0)
    cfg = env.config
    n, m = cfg.num_users, cfg.num_channels
    overhead = cfg.ref_gain * cfg.uav_height_m ** (-cfg.path_loss_exponent) / cfg.noise_power_w
    low, high = cfg.cnr_obs_range_db
    rng = np.random.default_rng(4)
    obs, _ = env.reset(seed=5)
    remaining = np.full(n, cfg.data_bits)
    finished_seen = 0
    while env.agents:
        actions = random_actions(env, rng)
        if hasattr(env.action_space(CHANNEL_AGENT), "nvec"):
            actions[CHANNEL_AGENT] = rng.integers(1, m + 1, n)  # schedule everyone, finished or not
        obs_cnr = obs[CHANNEL_AGENT][n:n + n * m].reshape(n, m)
        obs, rewards, terms, truncs, infos = env.step(actions)
        info = infos[CHANNEL_AGENT]
        expected_obs = np.clip((10 * np.log10(info["cnr"] / overhead) - low) / (high - low) * 2 - 1, -1, 1)
        np.testing.assert_allclose(obs_cnr, expected_obs, atol=1e-5)
        active = remaining > 0
        finished_seen += int(np.sum(~active))
        channel = np.where(active, actions[CHANNEL_AGENT], 0)
        np.testing.assert_array_equal(info["channel"], channel)
        sinr = reference_sinr(info["power_w"], info["cnr"], channel)
        np.testing.assert_allclose(info["rate_bps"], cfg.bandwidth_hz * np.log2(1 + sinr), rtol=1e-9)
        np.testing.assert_allclose(info["delivered_bits"], np.minimum(info["rate_bps"] * cfg.slot_s, remaining))
        assert np.all(info["delivered_bits"][~active] == 0) and np.all(info["rate_bps"][~active] == 0)
        remaining = remaining - info["delivered_bits"]
        np.testing.assert_allclose(info["remaining_bits"], remaining)
    assert finished_seen > 0, "no user finished before the end: the test did not exercise scheduling of finished users"


def reference_sinr(power, cnr, channel):
    """Loop version of SIC: decode by descending power, then received power, then index."""
    sinr = np.zeros(len(power))
    for c in set(channel.tolist()) - {0}:
        users = [i for i in range(len(power)) if channel[i] == c]
        received = {i: power[i] * cnr[i, c - 1] for i in users}
        order = sorted(users, key=lambda i: (-power[i], -received[i], i))
        for rank, i in enumerate(order):
            sinr[i] = received[i] / (1 + sum(received[j] for j in order[rank + 1:]))
    return sinr


def test_cnr_is_computed_at_the_position_before_the_move():
    """With K huge the fading is |g|^2 = 1, so Gamma = beta0 d^-alpha / sigma^2 at the UAV's position
    during the slot, i.e. where the previous move left it."""
    env = uav_marl.parallel_env("hybrid", rician_k=1e9, uav_start_xy_m=(20.0, 30.0))
    cfg = env.config
    users = uav_marl.vector.fixed_user_positions(cfg)
    env.reset(seed=0)
    position = np.array(cfg.uav_start_xy_m)
    for move in [(1.0, 0.0), (0.5, 1.0), (-1.0, 1.0), (0.0, 0.0)]:
        _, _, _, _, infos = env.step(constant_actions(env, move=move))
        info = infos[CHANNEL_AGENT]
        d = np.sqrt(np.sum((users - position) ** 2, axis=-1) + cfg.uav_height_m**2)
        expected = cfg.ref_gain * d ** (-cfg.path_loss_exponent) / cfg.noise_power_w
        np.testing.assert_allclose(info["cnr"], np.repeat(expected[:, None], cfg.num_channels, axis=1), rtol=1e-3)
        position = position + np.array(move) * cfg.max_move_m
        np.testing.assert_allclose(info["uav_xy_m"], position)


# Episode end -------------------------------------------------------------------------------------
def test_truncation_semantics():
    env = uav_marl.parallel_env("triple", max_time_s=7.0)
    rng = np.random.default_rng(0)
    steps = run_episode(env, lambda e, o: random_actions(e, rng), seed=0)
    assert len(steps) == 7
    for s in steps[:-1]:
        assert not any(s["terms"].values()) and not any(s["truncs"].values())
        assert "mission_time_s" not in s["infos"][CHANNEL_AGENT] and "success" not in s["infos"][CHANNEL_AGENT]
    last = steps[-1]
    assert set(last["truncs"]) == set(env.possible_agents) and all(last["truncs"].values())
    assert not any(last["terms"].values())
    for agent in env.possible_agents:
        assert last["infos"][agent]["mission_time_s"] == 7.0
        assert last["infos"][agent]["success"] is False
    assert env.agents == []
    fail = last["rewards"][CHANNEL_AGENT] - steps[-2]["rewards"][CHANNEL_AGENT]
    assert fail < -50  # the fail penalty lands on the truncating step only
    with pytest.raises(RuntimeError):
        env.step(random_actions(env, rng, env.possible_agents))


def test_termination_semantics_and_completion_on_the_last_slot():
    env = uav_marl.parallel_env("hybrid", **EASY)
    steps = run_episode(env, lambda e, o: constant_actions(e), seed=2)
    T = len(steps)
    last = steps[-1]
    assert all(last["terms"].values()) and not any(last["truncs"].values())
    info = last["infos"][CONTINUOUS_AGENT]
    assert info["success"] is True and info["mission_time_s"] == pytest.approx(T * env.config.slot_s)
    assert np.all(info["remaining_bits"] == 0)
    assert env.agents == []
    for s in steps[:-1]:
        assert np.any(s["infos"][CHANNEL_AGENT]["remaining_bits"] > 0)
    # The same episode with T_max equal to its completion time: completion wins over truncation.
    tight = uav_marl.parallel_env("hybrid", **EASY, max_time_s=float(T))
    again = run_episode(tight, lambda e, o: constant_actions(e), seed=2)
    assert len(again) == T
    assert all(again[-1]["terms"].values()) and not any(again[-1]["truncs"].values())
    assert again[-1]["infos"][CHANNEL_AGENT]["success"] is True
    assert again[-1]["rewards"][CHANNEL_AGENT] == pytest.approx(last["rewards"][CHANNEL_AGENT])


def test_infos_hold_documented_keys_and_shapes():
    env = uav_marl.parallel_env("hybrid", num_users=6, num_channels=2)
    env.reset(seed=0)
    _, _, _, _, infos = env.step(random_actions(env, np.random.default_rng(0)))
    shapes = {"rate_bps": (6,), "delivered_bits": (6,), "remaining_bits": (6,), "cnr": (6, 2), "channel": (6,),
              "power_w": (6,), "eta": (6,), "uav_xy_m": (2,), "quality": (6,), "energy_j": (6,)}
    for agent in env.possible_agents:
        info = infos[agent]
        for key, shape in shapes.items():
            assert np.shape(info[key]) == shape, key
        assert isinstance(info["out_of_area"], bool)
        assert np.issubdtype(np.asarray(info["channel"]).dtype, np.integer)
        assert np.all((info["channel"] >= 0) & (info["channel"] <= 2))
    assert infos[CHANNEL_AGENT] is not infos[CONTINUOUS_AGENT]


# Batched simulator vs single env, determinism ---------------------------------------------------------
@pytest.mark.parametrize(("layout", "overrides"), [
    # Payloads and T_max chosen so random play both completes and runs out of time.
    ("hybrid", {"data_bits": 15e6, "max_time_s": 8.0, **EASY}),
    ("triple", {"data_bits": 15e6, "max_time_s": 8.0, "randomize_users": True, "observe_time": True, **EASY}),
    ("ep", {"data_bits": 25e6, "max_time_s": 6.0, "channel_action": "joint", "num_users": 4, **EASY}),
])
def test_batched_copy_equals_single_env_across_autoreset(layout, overrides):
    B, seed, steps = 4, 10, 40
    cfg = EnvConfig(**overrides)
    batch = UAVSemComVector(B, layout, cfg, autoreset=True)
    singles = [uav_marl.parallel_env(layout, config=cfg) for _ in range(B)]
    b_obs, _ = batch.reset(seed=seed)
    s_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    np.testing.assert_array_equal(batch.state()[1], singles[1].state())
    rng = np.random.default_rng(0)
    ends = {"terminated": 0, "truncated": 0}
    for _ in range(steps):
        for i in range(B):
            for agent in batch.agents:
                np.testing.assert_array_equal(b_obs[agent][i], s_obs[i][agent])
        per_copy = [random_actions(singles[0], rng, batch.agents) for _ in range(B)]
        batched_actions = {a: np.stack([np.asarray(p[a]) for p in per_copy]) for a in batch.agents}
        b_obs, b_rew, b_term, b_trunc, b_info = batch.step(batched_actions)
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step(per_copy[i])
            for agent in batch.agents:
                assert b_rew[agent][i] == r[agent]
                assert bool(b_term[i]) == te[agent] and bool(b_trunc[i]) == tr[agent]
            for key, value in info[CHANNEL_AGENT].items():
                np.testing.assert_array_equal(np.asarray(b_info[key][i]), np.asarray(value), err_msg=key)
            if te[CHANNEL_AGENT] or tr[CHANNEL_AGENT]:
                ends["terminated" if te[CHANNEL_AGENT] else "truncated"] += 1
                for agent in batch.agents:
                    np.testing.assert_array_equal(b_info["final_obs"][agent][i], o[agent])
                o, _ = env.reset()  # no seed: the copy's generator carries on, as in autoreset
            s_obs[i] = o
    assert ends["terminated"] > 0 and ends["truncated"] > 0, ends


def test_determinism_same_seed_same_trajectory():
    def trajectory(seed, action_seed=0):
        env = uav_marl.parallel_env("hybrid", **EASY, max_time_s=30.0)
        rng = np.random.default_rng(action_seed)
        steps = run_episode(env, lambda e, o: random_actions(e, rng), seed)
        return np.concatenate([np.concatenate([s["obs"][a] for a in sorted(s["obs"])]) for s in steps]), \
            [s["rewards"][CHANNEL_AGENT] for s in steps]

    obs_a, rew_a = trajectory(7)
    obs_b, rew_b = trajectory(7)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert rew_a == rew_b
    obs_c, _ = trajectory(8)
    assert obs_c.shape != obs_a.shape or not np.array_equal(obs_c, obs_a)
    # Re-seeding one env replays its episode; not re-seeding continues its generator.
    env = uav_marl.parallel_env("hybrid")
    first, _ = env.reset(seed=3)
    second, _ = env.reset(seed=3)
    third, _ = env.reset()
    np.testing.assert_array_equal(first[CHANNEL_AGENT], second[CHANNEL_AGENT])
    assert not np.array_equal(first[CHANNEL_AGENT], third[CHANNEL_AGENT])


def test_fixed_placement_and_randomised_users():
    env = uav_marl.parallel_env("hybrid", observe_user_positions=True)
    pos = [env.reset(seed=s)[0][CONTINUOUS_AGENT][-10:] for s in (0, 1)]
    np.testing.assert_array_equal(pos[0], pos[1])  # the layout does not depend on the episode seed
    other = uav_marl.parallel_env("hybrid", observe_user_positions=True, placement_seed=1)
    assert not np.array_equal(other.reset(seed=0)[0][CONTINUOUS_AGENT][-10:], pos[0])
    explicit = [[10.0, 20.0], [30.0, 40.0], [50.0, 60.0], [70.0, 80.0], [200.0, 0.0]]
    env = uav_marl.parallel_env("hybrid", observe_user_positions=True, user_positions_m=explicit)
    got = env.reset(seed=0)[0][CONTINUOUS_AGENT][-10:]
    np.testing.assert_allclose(got, (np.array(explicit) / 100.0 - 1.0).ravel(), rtol=1e-6)
    env = uav_marl.parallel_env("hybrid", randomize_users=True)
    a = env.reset(seed=0)[0][CONTINUOUS_AGENT][-10:]
    b = env.reset()[0][CONTINUOUS_AGENT][-10:]
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(a, env.reset(seed=0)[0][CONTINUOUS_AGENT][-10:])


# Baselines -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [4, 5, 6, 7, 8])
def test_greedy_succeeds_at_defaults_and_beats_hover(n):
    cfg = EnvConfig(num_users=n)
    result = run_episodes(greedy, cfg, episodes=20, seed=0)
    assert result["success"].all()
    assert result["mission_time_s"].max() <= 0.8 * cfg.max_time_s
    assert result["mission_time_s"].mean() >= mission_time_lower_bound_s(cfg)
    hovering = run_episodes(hover, cfg, episodes=20, seed=0)
    slower = np.where(hovering["success"], hovering["mission_time_s"], math.inf)
    assert np.mean(slower) > 1.2 * result["mission_time_s"].mean()


def test_physics_is_what_the_env_uses():
    """The env's per-slot rates equal physics.noma_sinr and rate_bps on the info's own arrays."""
    env = uav_marl.parallel_env("hybrid")
    env.reset(seed=0)
    _, _, _, _, infos = env.step(random_actions(env, np.random.default_rng(2)))
    info = infos[CHANNEL_AGENT]
    sinr = physics.noma_sinr(info["power_w"], info["cnr"], info["channel"])
    np.testing.assert_allclose(info["rate_bps"], physics.rate_bps(sinr, env.config.bandwidth_hz), rtol=1e-12)


def test_seed_sequence_and_unseeded_resets():
    batch = UAVSemComVector(3, "hybrid", EnvConfig())
    b_obs, _ = batch.reset(seed=[5, 9, 2])
    single = uav_marl.parallel_env("hybrid")
    s_obs, _ = single.reset(seed=9)
    np.testing.assert_array_equal(b_obs[CHANNEL_AGENT][1], s_obs[CHANNEL_AGENT])
    with pytest.raises(ValueError, match="seed"):
        batch.reset(seed=[1, 2])
    # Without a seed, fresh envs draw fresh entropy.
    a = uav_marl.parallel_env("hybrid").reset()[0][CHANNEL_AGENT]
    b = uav_marl.parallel_env("hybrid").reset()[0][CHANNEL_AGENT]
    assert not np.array_equal(a, b)


def test_returned_arrays_are_not_overwritten_by_later_steps():
    """Observations and infos handed out stay as they were when later steps run (no shared buffers)."""
    rng = np.random.default_rng(0)
    env = uav_marl.parallel_env("triple", **EASY)
    obs0, _ = env.reset(seed=0)
    kept = [({a: o.copy() for a, o in obs0.items()}, obs0, None, None)]
    for _ in range(5):
        obs, rewards, _, _, infos = env.step(random_actions(env, rng))
        snapshot = {k: np.array(v, copy=True) for k, v in infos[CHANNEL_AGENT].items()}
        kept.append(({a: o.copy() for a, o in obs.items()}, obs, snapshot, infos[CHANNEL_AGENT]))
    for copy_obs, obs, copy_info, info in kept:
        for agent in copy_obs:
            np.testing.assert_array_equal(obs[agent], copy_obs[agent])
        if info is not None:
            for key, value in copy_info.items():
                np.testing.assert_array_equal(np.asarray(info[key]), value, err_msg=key)
    sim = UAVSemComVector(4, "hybrid", EnvConfig(**EASY))
    policy_rng = np.random.default_rng(1)
    obs, _ = sim.reset(seed=0)
    history = []
    for _ in range(20):
        actions = {CHANNEL_AGENT: policy_rng.integers(0, 4, (4, 5)),
                   CONTINUOUS_AGENT: policy_rng.uniform(-1, 1, (4, 12)).astype(np.float32)}
        out = sim.step(actions)
        history.append((out, [{a: o.copy() for a, o in out[0].items()}, {k: v.copy() for k, v in out[1].items()},
                              {k: np.array(v, copy=True) for k, v in out[4].items() if k != "final_obs"}]))
    for (obs, rewards, _, _, info), (obs_c, rewards_c, info_c) in history:
        for agent in obs_c:
            np.testing.assert_array_equal(obs[agent], obs_c[agent])
            np.testing.assert_array_equal(rewards[agent], rewards_c[agent])
        for key, value in info_c.items():
            np.testing.assert_array_equal(info[key], value, err_msg=key)


@pytest.mark.parametrize("engine", ["kernel", "reference"])
def test_set_data_bits_caps_running_episodes_and_starts_new_ones_with_the_new_data(engine):
    sim = UAVSemComVector(3, "hybrid", {**EASY, "data_bits": 4e7}, engine=engine)
    sim.reset(seed=5)
    rng = np.random.default_rng(0)

    def actions():
        return {agent: np.stack([a[agent] for a in (random_actions(sim, rng) for _ in range(3))])
                for agent in sim.agents}
    sim.step(actions())
    before = sim.remaining_bits.copy()
    sim.set_data_bits(1e7)
    assert sim.config.data_bits == 1e7
    np.testing.assert_array_equal(sim.remaining_bits, np.minimum(before, 1e7))
    obs, _, _, _, info = sim.step(actions())
    # U_res / U of the new U, and the utility weight is delivered / new U
    n = sim.config.num_users
    np.testing.assert_allclose(obs[CHANNEL_AGENT][:, :n], sim.remaining_bits / 1e7, rtol=1e-6)
    np.testing.assert_allclose(info["utility_weight"], info["delivered_bits"] / 1e7, rtol=1e-12)
    sim.reset(seed=5)
    np.testing.assert_array_equal(sim.remaining_bits, 1e7)
    with pytest.raises(uav_marl.ConfigError, match="data_bits"):
        sim.set_data_bits(0.0)
