"""TorchRL's PettingZooWrapper over the env (skipped without the ``torchrl`` extra): specs check,
one group per agent, rollouts across episode ends, and MultiDiscrete channel actions reach the env
unchanged (torchrl < 0.15 corrupted them)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import MarlGroupMapType, check_env_specs  # noqa: E402

from uav_marl import parallel_env  # noqa: E402
from uav_marl.vector import CHANNEL_AGENT, CONTINUOUS_AGENT, LAYOUTS  # noqa: E402

# TorchRL warns that it was tested with PettingZoo 1.24.3; these tests are the check for 1.27.
pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")

SHORT = {"max_time_s": 10.0}


def wrap(layout: str, **overrides) -> PettingZooWrapper:
    return PettingZooWrapper(env=parallel_env(layout, **{**SHORT, **overrides}),
                             group_map=MarlGroupMapType.ONE_GROUP_PER_AGENT, categorical_actions=True,
                             return_state=True, seed=0)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_specs_groups_and_rollout(layout):
    env = wrap(layout)
    assert env.group_map == {agent: [agent] for agent in LAYOUTS[layout]}
    check_env_specs(env, seed=0)
    td = env.rollout(25, break_when_any_done=False)  # T_max = 10 slots: two resets inside
    assert td.batch_size == torch.Size([25])
    channel = td[CHANNEL_AGENT, "action"]
    assert channel.shape == (25, 1, 5) and channel.dtype == torch.int64
    assert int(channel.min()) >= 0 and int(channel.max()) <= 3
    assert int(td["next", "done"].sum()) == 2
    assert td["next", "state"].shape[-1] == parallel_env(layout).state_space.shape[0]
    env.close()


def test_joint_channel_action():
    env = wrap("hybrid", channel_action="joint", num_users=3)
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    assert td[CHANNEL_AGENT, "action"].shape == (5, 1) and int(td[CHANNEL_AGENT, "action"].max()) < 4**3
    env.close()


def test_multidiscrete_actions_reach_the_env_unchanged():
    """Step the TorchRL env and the raw env with the same seed and actions: same rewards each slot."""
    env = wrap("hybrid")
    raw = parallel_env("hybrid", **SHORT)
    raw.reset(seed=3)
    td = env.reset(seed=3)
    rng = np.random.default_rng(5)
    for _ in range(8):
        channel = rng.integers(0, 4, size=5)
        cont = rng.uniform(-1.0, 1.0, size=12).astype(np.float32)
        td = td.update(TensorDict({
            CHANNEL_AGENT: {"action": torch.as_tensor(channel)[None]},
            CONTINUOUS_AGENT: {"action": torch.as_tensor(cont)[None]},
        }, batch_size=[]))
        out = env.step(td)
        _, rewards, *_ = raw.step({CHANNEL_AGENT: channel, CONTINUOUS_AGENT: cont})
        for agent in LAYOUTS["hybrid"]:
            assert float(out["next", agent, "reward"]) == pytest.approx(rewards[agent], rel=1e-6)
        td = out["next"]
    env.close()
