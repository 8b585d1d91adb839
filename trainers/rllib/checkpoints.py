"""RLlib checkpoints of uav-marl: the Algorithm checkpoint plus our metadata file, recognised
without Ray, and the per-agent policy rebuilt from it for ``uav-marl evaluate``."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from trainers.config import TrainConfig
from uav_marl.config import EnvConfig, as_dict, from_mapping
from uav_marl.vector import LAYOUTS

META_FILE = "uav_marl_rllib.json"
CHECKPOINT_DIR = "checkpoint"
# RLlib's Algorithm checkpoint keeps each RLModule here (COMPONENT_LEARNER_GROUP / COMPONENT_LEARNER /
# COMPONENT_RL_MODULE / <module id>); a module can be rebuilt from it without the Algorithm or Ray.
MODULES_SUBDIR = ("learner_group", "learner", "rl_module")


def save_checkpoint(algo: Any, path: str | Path, train: TrainConfig, env_config: EnvConfig) -> Path:
    """``algo.save_to_path`` plus the uav_marl metadata that :func:`policy_from_checkpoint` reads."""
    path = Path(path).resolve()
    algo.save_to_path(str(path))
    meta = {"backend": "rllib", "layout": train.layout, "agents": list(LAYOUTS[train.layout]),
            "env_config": as_dict(env_config), "train_config": as_dict(train)}
    try:
        import ray

        meta["ray_version"] = ray.__version__
    except ImportError:  # pragma: no cover - save_to_path needs Ray
        pass
    (path / META_FILE).write_text(json.dumps(meta, indent=2))
    return path


def checkpoint_dir(path: str | Path) -> Path | None:
    """The absolute checkpoint folder at ``path`` or in its ``checkpoint/`` subfolder; None if neither."""
    path = Path(path)
    for candidate in (path, path / CHECKPOINT_DIR):
        if (candidate / META_FILE).is_file() and (candidate / Path(*MODULES_SUBDIR)).is_dir():
            return candidate.resolve()  # RLlib reads checkpoints through pyarrow, which needs absolute paths
    return None


def is_checkpoint(path: str | Path) -> bool:
    """True if ``path`` is an RLlib checkpoint written by this module, or a run folder holding one.
    Needs no Ray, so the CLI can ask before choosing a loader."""
    return checkpoint_dir(path) is not None


def read_checkpoint_meta(path: str | Path) -> dict:
    ckpt = checkpoint_dir(path)
    if ckpt is None:
        raise FileNotFoundError(f"{path}: not an RLlib checkpoint of uav-marl (no {META_FILE} beside "
                                f"{'/'.join(MODULES_SUBDIR)})")
    return json.loads((ckpt / META_FILE).read_text())


def policy_from_checkpoint(path: str | Path, deterministic: bool = False, seed: int = 0) -> tuple[Any, EnvConfig, str]:
    """(policy, EnvConfig, layout) from an RLlib checkpoint (or its run folder).

    The policy is a :data:`uav_marl.baselines.Policy`: each agent's RLModule, rebuilt from the
    checkpoint without the Algorithm (no Ray cluster needed), maps its (B, obs) observations to
    (B, ...) actions through ``forward_inference`` and the module's inference distribution, as
    RLlib's env runner does: a sample (the default, like ``uav-marl evaluate``) drawn from a torch
    generator state of its own seeded with ``seed``, or the mode if ``deterministic``. Box actions
    are clipped into the space (the env would clip them too).
    """
    import torch
    from gymnasium import spaces
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.rl_module import RLModule

    ckpt = checkpoint_dir(path)
    meta = read_checkpoint_meta(path)
    env_config = from_mapping(EnvConfig, meta["env_config"])
    layout = meta["layout"]
    # RLlib's own from_checkpoint logs a deprecation warning about its internal RLModuleConfig.
    rl_module_logger = logging.getLogger("ray.rllib.core.rl_module.rl_module")
    level = rl_module_logger.level
    rl_module_logger.setLevel(logging.ERROR)
    try:
        modules = {agent: RLModule.from_checkpoint(str(ckpt.joinpath(*MODULES_SUBDIR, agent)))
                   for agent in LAYOUTS[layout]}
    finally:
        rl_module_logger.setLevel(level)
    for module in modules.values():
        module.eval()
    dists = {agent: module.get_inference_action_dist_cls() for agent, module in modules.items()}
    # RLlib's distributions sample from torch's global generator: keep a private state and swap it in.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        rng_state = [torch.get_rng_state()]

    def rllib_policy(observations: dict[str, np.ndarray], sim: Any) -> dict[str, np.ndarray]:
        actions: dict[str, np.ndarray] = {}
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.set_rng_state(rng_state[0])
            for agent, module in modules.items():
                obs = torch.as_tensor(np.asarray(observations[agent], dtype=np.float32))
                out = module.forward_inference({Columns.OBS: obs})
                dist = dists[agent].from_logits(out[Columns.ACTION_DIST_INPUTS])
                if deterministic:
                    dist = dist.to_deterministic()
                action = dist.sample().cpu().numpy()
                space = sim.action_space(agent) if sim is not None else module.action_space
                if isinstance(space, spaces.Box):
                    action = np.clip(action, space.low, space.high).astype(np.float32)
                else:
                    action = action.astype(np.int64)
                actions[agent] = action
            rng_state[0] = torch.get_rng_state()
        return actions

    return rllib_policy, env_config, layout
