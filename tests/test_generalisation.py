"""Policies on configs they were not trained on: ``uav-marl evaluate --config/--set``, the checks of
what a policy can act on (trainers.policy_scope) and the per-user network that acts at any N."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from trainers.cli import main as uav_main
from trainers.config import TrainConfig
from trainers.loop import train
from trainers.per_user import PerUserActor, PerUserCritic
from uav_marl.config import ConfigError, EnvConfig
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, UAVSemComVector

TINY = dict(num_envs=2, rollout_steps=4, steps=8, episodes=None, hidden_sizes=(8,))


@pytest.fixture(scope="module")
def mlp_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mlp")
    train(TrainConfig(**TINY), EnvConfig(ref_gain_db=-30.0), out_dir=out)
    return out


def test_evaluate_on_another_placement_and_data_size(mlp_run, tmp_path, capsys):
    config = tmp_path / "eval.yaml"
    config.write_text("data_bits: 50.0e+6\n")
    report_path = tmp_path / "report.json"
    assert uav_main(["evaluate", str(mlp_run), "--episodes", "3", "--config", str(config), "--set",
                     "placement_seed=7", "--output", str(report_path), "--json"]) == 0
    report = json.loads(report_path.read_text())
    assert report["env_config"]["placement_seed"] == 7 and report["env_config"]["data_bits"] == 50e6
    assert report["env_config"]["ref_gain_db"] == -30.0  # the run's own value, where nothing replaced it
    assert report["changed_from_run"] == {"placement_seed": 7, "data_bits": 50e6}
    assert {"greedy", "planner"} <= set(report) and "ratio_to_planner" in report


def test_an_incompatible_config_is_one_error_naming_what_differs(mlp_run, capsys):
    assert uav_main(["evaluate", str(mlp_run), "--episodes", "2", "--set", "num_users=8", "--set", "num_channels=2",
                     "--set", "randomize_users=true"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("config error: the policy of")
    for part in ("num_users 8", "num_channels 2", "user positions", "the config's observation has them"):
        assert part in err, part
    assert "mat1" not in err and "Traceback" not in err
    assert uav_main(["evaluate", str(mlp_run), "--set", "train.seed=3"]) == 2
    assert "EnvConfig fields only" in capsys.readouterr().err


def _permuted(obs: torch.Tensor, perm: torch.Tensor, n: int, m: int, positions: bool) -> torch.Tensor:
    """The observation with the users in the order ``perm`` (the global entries where they were)."""
    b = obs.shape[0]
    parts = [obs[:, :n][:, perm], obs[:, n:n + n * m].reshape(b, n, m)[:, perm].reshape(b, -1)]
    k = n + n * m
    if positions:
        parts += [obs[:, k:k + 2], obs[:, k + 2:k + 2 + 2 * n].reshape(b, n, 2)[:, perm].reshape(b, -1)]
    return torch.cat(parts, -1)


@pytest.mark.parametrize("layout", ["hybrid", "triple"])
def test_per_user_networks_act_at_any_n_and_are_permutation_equivariant(layout):
    torch.manual_seed(0)
    config, env = TrainConfig(layout=layout, network="deepsets"), EnvConfig(randomize_users=True)
    agents = UAVSemComVector(1, layout, env).agents
    actors = {a: PerUserActor(a, layout, env, config, None, 5 if a == CONTINUOUS_AGENT else 0) for a in agents}
    critic = PerUserCritic(CONTINUOUS_AGENT, env, config)
    sizes = {a: sum(p.numel() for p in net.parameters()) for a, net in actors.items()}
    assert sizes == {a: sum(p.numel() for p in PerUserActor(a, layout, env.replace(num_users=9), config).parameters())
                     for a in agents}  # no parameter depends on N
    for n in (3, 9):
        sim = UAVSemComVector(4, layout, env.replace(num_users=n))
        obs, _ = sim.reset(seed=1)
        perm = torch.randperm(n)
        for agent, actor in actors.items():
            o = torch.as_tensor(obs[agent])
            dist, swapped = actor(o), actor(_permuted(o, perm, n, 3, agent != CHANNEL_AGENT))
            action = dist.mode()
            assert tuple(action.shape[1:]) == sim.action_space(agent).shape
            if agent == CHANNEL_AGENT:
                torch.testing.assert_close(swapped.log_p, dist.log_p[:, perm])
                continue
            per_user = action.shape[-1] // n
            means = dist.mean[:, :per_user * n].reshape(4, per_user, n)[:, :, perm].reshape(4, -1)
            torch.testing.assert_close(swapped.mean[:, :per_user * n], means)
            torch.testing.assert_close(swapped.mean[:, per_user * n:], dist.mean[:, per_user * n:])
            if agent == CONTINUOUS_AGENT:
                torch.testing.assert_close(critic(_permuted(o, perm, n, 3, True)), critic(o))


MIX = dict(TINY, steps=8 * 6, network="deepsets", num_users_mix=(3, 4, 6), learner_workers=0)
MIX_ENV = EnvConfig(ref_gain_db=-30.0, randomize_users=True, max_time_s=10.0)


def test_a_mix_of_n_trains_in_turn_resumes_exactly_and_is_evaluated_at_any_n(tmp_path, capsys):
    whole = train(TrainConfig(**MIX), MIX_ENV, out_dir=tmp_path / "whole")
    part = tmp_path / "part"
    train(TrainConfig(**MIX), MIX_ENV, out_dir=part, stop_after_updates=4)  # stops at N = 4's second turn
    resumed = train(TrainConfig(**MIX), MIX_ENV, out_dir=part, resume=True)
    assert resumed.history["mission_time_s"].tolist() == whole.history["mission_time_s"].tolist()
    assert [u["losses/channel_agent/policy_loss"] for u in resumed.updates] == \
        [u["losses/channel_agent/policy_loss"] for u in whole.updates]
    scope = torch.load(part / "checkpoint.pt", weights_only=True)["policy_scope"]
    assert scope["num_users"] == "any" and scope["trained_num_users"] == [3, 4, 6]
    assert uav_main(["evaluate", str(part), "--episodes", "2", "--deterministic", "--set", "num_users=12",
                     "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["env_config"]["num_users"] == 12
    assert uav_main(["evaluate", str(part), "--episodes", "2", "--set", "num_channels=2", "--overwrite"]) == 2
    assert "num_channels 2" in capsys.readouterr().err


def test_a_mix_needs_a_per_user_network():
    with pytest.raises(ConfigError, match="num_users_mix: .* needs network 'deepsets'"):
        TrainConfig(num_users_mix=(4, 8))
    with pytest.raises(ConfigError, match="normalize_obs: true is not offered with network 'deepsets'"):
        train(TrainConfig(**{**MIX, "normalize_obs": True}), MIX_ENV)


def test_generalisation_experiment_evaluates_where_each_learner_can_act_and_resumes(tmp_path):
    from trainers.experiments.cli import main as experiment_main

    spec = tmp_path / "generalisation.yaml"
    spec.write_text("""seeds: 1
train_episodes: 2
eval_episodes: 2
eval_num_users: [3, 4]
env: {randomize_users: true, ref_gain_db: -30.0, max_time_s: 10.0}
train: {num_envs: 2, rollout_steps: 4, num_minibatches: 2, update_epochs: 1, hidden_sizes: [8]}
learners:
  mlp_n4: {num_users: 4}
  sets_mix: {train: {network: deepsets, num_users_mix: [3, 5]}}
""")
    args = ["generalisation", "--config", str(spec), "--out", str(tmp_path), "--no-progress"]
    assert experiment_main(args) == 0
    out = tmp_path / "generalisation"
    rows = [line.split(",")[:3] for line in (out / "runs.csv").read_text().splitlines()[1:]]
    assert rows == [["mlp_n4", "0", "4"], ["sets_mix", "0", "3"], ["sets_mix", "0", "4"]]
    claims = (out / "claims.md").read_text()
    assert "| sets_mix | 3 5 | 4 | 1 |" in claims and "<= 1.10, 100%" in claims and "<= 1.06, 100%" in claims
    assert (out / "figure.png").stat().st_size > 0 and (out / "summary.csv").is_file()
    before = (out / "runs.csv").read_text()
    assert experiment_main(args) == 0
    assert (out / "runs.csv").read_text() == before  # nothing left to evaluate
    spec.write_text(spec.read_text() + "  typo: {numusers: 3}\n")
    assert experiment_main(args) == 2


def test_the_num_users_mix_flag(tmp_path, capsys):
    from trainers.cli import train_parser, users_mix

    assert users_mix("4-8") == [4, 5, 6, 7, 8] and users_mix("4,6") == [4, 6]
    with pytest.raises(SystemExit):
        train_parser().parse_args(["--num-users-mix", "four"])
    assert "expected N,N,... or LOW-HIGH" in capsys.readouterr().err
    assert uav_main(["train", "--num-users-mix", "4-6", "--steps", "8", "--out", str(tmp_path / "r"), "--quiet"]) == 2
    assert "num_users_mix: [4, 5, 6] needs network 'deepsets'" in capsys.readouterr().err


def test_the_committed_generalisation_rows_are_rows_of_the_packaged_spec():
    """results/generalisation/ was measured with a subset of configs/experiments/generalisation.yaml
    (measured.yaml): its rows must count for the full spec, so a later run adds only the missing ones."""
    from pathlib import Path

    from trainers.experiments.generalisation import config_hash, load_generalisation, read_rows

    experiment = load_generalisation()
    wanted = {config_hash(experiment, learner, seed, n) for learner in experiment.learners
              for seed in range(experiment.spec.seeds) for n in experiment.spec.eval_num_users}
    rows = read_rows(Path(__file__).resolve().parents[1] / "results" / "generalisation" / "runs.csv")
    assert rows and {row["config_hash"] for row in rows} <= wanted


def _zero_move_outputs(actor: torch.nn.Module) -> None:
    """Zero the learned parts of the move mean: the target's scores and the residual move output."""
    with torch.no_grad():
        for p in actor.target_move.parameters():
            p.zero_()
        head = actor.global_head if hasattr(actor, "global_head") else actor.head
        head.weight[-2:] = 0.0
        head.bias[-2:] = 0.0


@pytest.mark.parametrize("network", ["mlp", "deepsets"])
def test_the_target_move_heads_fly_to_their_target_and_need_positions(network):
    """move_head data_attention (what 'auto' picks where positions are observed) with its learned parts
    at zero steps toward the data-weighted centroid of the users, as greedy does; 'attention' toward
    their plain mean. Without observed positions 'auto' is the MLP move (no new parameter) and an
    attention head is refused."""
    from trainers.ppo import make_ppo_learner
    from uav_marl.actions import action_from_move
    from uav_marl.layout import layout_named

    env = EnvConfig(num_users=4, randomize_users=True, max_speed_mps=150.0)
    sim = UAVSemComVector(6, "hybrid", env)
    obs, _ = sim.reset(seed=3)
    for _ in range(3):  # some data delivered, unevenly
        obs, *_ = sim.step({a: np.stack([sim.action_space(a).sample() for _ in range(6)]) for a in sim.agents})
    remaining = np.asarray(sim.remaining_bits, dtype=np.float64)
    for head, weights in (("auto", remaining), ("attention", np.ones_like(remaining))):
        config = TrainConfig(network=network, move_head=head)
        learner = make_ppo_learner(layout_named("hybrid"), CONTINUOUS_AGENT, config, env, seed=0)
        _zero_move_outputs(learner.actor)
        target = np.einsum("bn,bnk->bk", weights, sim.users_xy_m) / weights.sum(-1, keepdims=True)
        expected = action_from_move(target - sim.uav_xy_m, env.max_move_m)
        assert np.abs(expected).min() < 0.9  # targets within one slot's reach: the gain is checked too
        np.testing.assert_allclose(learner.predict(obs[CONTINUOUS_AGENT])[:, -2:], expected, atol=1e-4)
    fixed = EnvConfig(num_users=4)
    learner = make_ppo_learner(layout_named("hybrid"), CONTINUOUS_AGENT, TrainConfig(network=network), fixed, seed=0)
    assert not any("target_move" in name for name, _ in learner.actor.named_parameters())
    with pytest.raises(ConfigError, match="move_head: 'data_attention' needs the users' positions observed"):
        make_ppo_learner(layout_named("hybrid"), CONTINUOUS_AGENT, TrainConfig(network=network,
                                                                               move_head="data_attention"), fixed, 0)
