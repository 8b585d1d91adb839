"""The batched TorchRL env (skipped without the ``torchrl`` extra): TorchRL's check_env_specs, the
group layout, the same episodes as B single ParallelEnvs seeded s + i across partial resets, a
reset of running copies, a collector and a PPO loss on one group's data."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")
from tensordict import TensorDict  # noqa: E402
from tensordict.nn import NormalParamExtractor, TensorDictModule  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from uav_marl import parallel_env  # noqa: E402
from uav_marl.curriculum import DataCurriculum  # noqa: E402
from uav_marl.integrations.torchrl_env import UAVSemComTorchRLEnv  # noqa: E402
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, LAYOUTS  # noqa: E402

# Little data and a short T_max: random actions finish some missions and run out of time in others
# (EP sends at P_max and needs more data to run out of time).
SHORT = {"hybrid": {"max_time_s": 6.0, "data_bits": 4e5}, "triple": {"max_time_s": 6.0, "data_bits": 4e5},
         "ep": {"max_time_s": 6.0, "data_bits": 3e6}}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_specs_and_groups(layout):
    env = UAVSemComTorchRLEnv(3, layout, **SHORT[layout])
    check_env_specs(env, seed=0)
    assert env.batch_size == torch.Size([3]) and env.group_map == {a: [a] for a in LAYOUTS[layout]}
    assert env.full_action_spec[CHANNEL_AGENT, "action"].shape == (3, 1, 5)
    assert env.full_done_spec[CONTINUOUS_AGENT, "terminated"].shape == (3, 1, 1)
    joint = UAVSemComTorchRLEnv(2, layout, num_users=3, channel_action="joint")
    check_env_specs(joint, seed=0)
    assert joint.full_action_spec[CHANNEL_AGENT, "action"].shape == (2, 1)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_same_episodes_as_single_envs(layout):
    """A rollout with partial resets equals B ParallelEnvs seeded s + i given the same actions."""
    copies, seed, steps = 3, 4, 30
    env = UAVSemComTorchRLEnv(copies, layout, **SHORT[layout])
    env.set_seed(seed)
    torch.manual_seed(0)
    td = env.rollout(steps, break_when_any_done=False)  # random actions from the spec
    assert td.batch_size == (copies, steps)
    ends = 0
    for i in range(copies):
        single = parallel_env(layout, **SHORT[layout])
        obs, _ = single.reset(seed=seed + i)
        for t in range(steps):
            for agent in single.possible_agents:
                np.testing.assert_allclose(td[agent, "observation"][i, t, 0].numpy(), obs[agent], atol=1e-6)
            actions = {a: td[a, "action"][i, t, 0].numpy() for a in single.possible_agents}
            obs, rewards, terminations, truncations, infos = single.step(actions)
            for agent in single.possible_agents:
                assert float(td["next", agent, "reward"][i, t]) == pytest.approx(rewards[agent], rel=1e-5, abs=1e-5)
            done = terminations[CHANNEL_AGENT] or truncations[CHANNEL_AGENT]
            assert bool(td["next", "done"][i, t]) == done
            assert bool(td["next", CONTINUOUS_AGENT, "terminated"][i, t]) == terminations[CHANNEL_AGENT]
            if done:
                ends += 1
                info = infos[CHANNEL_AGENT]
                assert float(td["next", "mission_time_s"][i, t]) == info["mission_time_s"]
                assert bool(td["next", "success"][i, t]) == info["success"]
                obs, _ = single.reset()  # the copy's generator continues, as the batched copy's
    assert ends >= copies


def test_reset_of_running_copies_and_seed_keyword():
    env = UAVSemComTorchRLEnv(3, "hybrid")
    first = env.reset(seed=2)
    td = env.rand_step(first)
    moved = td["next", CONTINUOUS_AGENT, "observation"].clone()
    mask = torch.tensor([[False], [True], [False]])
    out = env.reset(TensorDict({"_reset": mask, **td["next"].exclude("_reset")}, batch_size=[3]))
    observation = out[CONTINUOUS_AGENT, "observation"]
    torch.testing.assert_close(observation[[0, 2]], moved[[0, 2]])  # untouched copies keep their state
    assert float(observation[1, 0, 0]) == 1.0 and float(out["mission_time_s"][1]) == 0.0  # a new episode
    assert not torch.equal(observation[1], moved[1])
    again = UAVSemComTorchRLEnv(3, "hybrid").reset(seed=2)
    torch.testing.assert_close(again[CHANNEL_AGENT, "observation"], first[CHANNEL_AGENT, "observation"])


def test_collector_and_ppo_loss_run_on_a_group():
    """A TorchRL collector over the batched env, then GAE and ClipPPOLoss on the continuous agent's data."""
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    env = UAVSemComTorchRLEnv(8, "hybrid", max_time_s=5.0, curriculum=DataCurriculum(budget_steps=160))
    group, size = CONTINUOUS_AGENT, env.full_action_spec[CONTINUOUS_AGENT, "action"].shape[-1]
    obs_size = env.full_observation_spec[group, "observation"].shape[-1]
    net = TensorDictModule(torch.nn.Sequential(MLP(obs_size, 2 * size, num_cells=[16]), NormalParamExtractor()),
                           in_keys=[(group, "observation")], out_keys=[(group, "loc"), (group, "scale")])
    actor = ProbabilisticActor(net, in_keys=[(group, "loc"), (group, "scale")],
                               out_keys=[(group, "action")], distribution_class=TanhNormal, return_log_prob=True,
                               log_prob_key=(group, "log_prob"), spec=env.full_action_spec[group, "action"])
    critic = TensorDictModule(MLP(obs_size, 1, num_cells=[16]), in_keys=[(group, "observation")],
                              out_keys=[(group, "state_value")])

    channel_spec = env.full_action_spec[CHANNEL_AGENT, "action"]

    def policy(td):  # the channel agent acts at random here
        return actor(td).set((CHANNEL_AGENT, "action"), channel_spec.rand())

    collector = Collector(env, policy, frames_per_batch=80, total_frames=160)
    loss = ClipPPOLoss(actor, critic)
    loss.set_keys(reward=(group, "reward"), done=(group, "done"), terminated=(group, "terminated"),
                  action=(group, "action"), sample_log_prob=(group, "log_prob"), value=(group, "state_value"),
                  advantage=(group, "advantage"), value_target=(group, "value_target"))
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic)
    gae.set_keys(reward=(group, "reward"), done=(group, "done"), terminated=(group, "terminated"),
                 value=(group, "state_value"), advantage=(group, "advantage"), value_target=(group, "value_target"))
    batches = 0
    for batch in collector:
        assert batch.batch_size == (8, 10)
        assert int(batch["next", "done"].sum()) == 16  # T_max = 5 slots: every copy ends twice
        with torch.no_grad():
            gae(batch)
        losses = loss(batch)
        total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
        total.backward()
        assert all(torch.isfinite(p.grad).all() for p in actor.parameters() if p.grad is not None)
        batches += 1
    collector.shutdown()
    assert batches == 2 and env.data_fraction == 1.0  # the curriculum ran its ramp over the 160 steps
