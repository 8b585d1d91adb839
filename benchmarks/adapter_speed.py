"""Env-steps/s of the batched library adapters beside each library's per-copy PettingZoo/Gymnasium path.

    python benchmarks/adapter_speed.py                       # B = 64, N = 5
    python benchmarks/adapter_speed.py --copies 256 --duration 2 --repeats 5

Pairs, each timed in the same run, B copies:

- TorchRL: ``UAVSemComTorchRLEnv(B).rollout`` beside ``SerialEnv(B, PettingZooWrapper(parallel_env(),
  ONE_GROUP_PER_AGENT)).rollout``;
- Gymnasium: ``CentralisedVectorEnv(B).step`` beside ``SyncVectorEnv([CentralisedEnv(flatten=True)] * B)
  .step`` (same-step autoreset);
- Stable-Baselines3: ``UAVSemComVecEnv(B).step`` beside ``DummyVecEnv([CentralisedEnv(flatten=True)] * B)
  .step``.

TorchRL's rollouts draw random actions from the action spec at every step (in both paths); the
Gymnasium and SB3 paths cycle through actions drawn beforehand. Episode ends (T_max = 100 slots)
and their resets are included. Each figure is the median over ``--repeats`` runs of about
``--duration`` seconds after a warm-up; the variants alternate within a repeat and the speed-up is
the median of the per-repeat ratios. A library that is not installed is skipped.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
import warnings
from collections.abc import Callable

import numpy as np

from uav_marl import parallel_env
from uav_marl.gym_vector import CentralisedVectorEnv
from uav_marl.gym_view import CentralisedEnv

POOL = 16  # distinct pre-drawn batched actions cycled through


def steps_per_s(step: Callable[[], int], duration: float) -> float:
    """Env-steps/s of ``step`` (which returns the env-steps it took) over about ``duration`` s."""
    step()  # warm-up: compiled kernels, first resets
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < duration:
        done += step()
    return done / (time.perf_counter() - start)


def gymnasium_pair(copies: int, layout: str) -> dict[str, Callable[[], int]]:
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    batched = CentralisedVectorEnv(copies, layout)
    per_copy = SyncVectorEnv([lambda: CentralisedEnv(layout, flatten=True) for _ in range(copies)],
                             autoreset_mode=AutoresetMode.SAME_STEP)
    return {"batched": vector_stepper(batched, copies), "per_copy": vector_stepper(per_copy, copies)}


def vector_stepper(env, copies: int, chunk: int = 20) -> Callable[[], int]:
    """Steps a Gymnasium VectorEnv, or an SB3 VecEnv (whose action_space is one copy's)."""
    if hasattr(env, "step_async"):
        env.seed(0)
        env.reset()
    else:
        env.reset(seed=0)
    rng = np.random.default_rng(0)
    shape = (copies, *env.action_space.shape[-1:])
    pool = [rng.uniform(-1.0, 1.0, shape).astype(np.float32) for _ in range(POOL)]

    def run() -> int:
        for k in range(chunk):
            env.step(pool[k % POOL])
        return chunk * copies
    return run


def sb3_pair(copies: int, layout: str) -> dict[str, Callable[[], int]]:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from uav_marl.integrations.sb3 import UAVSemComVecEnv

    batched = UAVSemComVecEnv(copies, layout)
    per_copy = DummyVecEnv([lambda: CentralisedEnv(layout, flatten=True) for _ in range(copies)])
    return {"batched": vector_stepper(batched, copies), "per_copy": vector_stepper(per_copy, copies)}


def torchrl_pair(copies: int, layout: str) -> dict[str, Callable[[], int]]:
    from torchrl.envs import SerialEnv
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import MarlGroupMapType

    from uav_marl.integrations.torchrl_env import UAVSemComTorchRLEnv

    def wrapper() -> PettingZooWrapper:
        return PettingZooWrapper(env=parallel_env(layout), group_map=MarlGroupMapType.ONE_GROUP_PER_AGENT,
                                 categorical_actions=True)

    batched = UAVSemComTorchRLEnv(copies, layout)
    per_copy = SerialEnv(copies, wrapper)
    return {"batched": rollout_stepper(batched, copies), "per_copy": rollout_stepper(per_copy, copies)}


def rollout_stepper(env, copies: int, chunk: int = 4) -> Callable[[], int]:
    env.set_seed(0)
    state = {"td": env.reset()}

    def run() -> int:
        td = env.rollout(chunk, break_when_any_done=False, auto_reset=False, tensordict=state["td"])
        state["td"] = env.reset(td[..., -1]["next"]) if td[..., -1]["next", "done"].any() else td[..., -1]["next"]
        return chunk * copies
    return run


PAIRS = {"torchrl": ("torchrl", torchrl_pair), "gymnasium": ("gymnasium", gymnasium_pair),
         "sb3": ("stable_baselines3", sb3_pair)}


def measure(name: str, pair: dict[str, Callable[[], int]], duration: float, repeats: int) -> dict[str, float]:
    rates: dict[str, list[float]] = {"batched": [], "per_copy": []}
    ratios = []
    for _ in range(repeats):
        for variant in rates:
            rates[variant].append(steps_per_s(pair[variant], duration))
        ratios.append(rates["batched"][-1] / rates["per_copy"][-1])
    return {"batched": statistics.median(rates["batched"]), "per_copy": statistics.median(rates["per_copy"]),
            "ratio": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--copies", type=int, default=64, help="B, env copies per library")
    parser.add_argument("--layout", default="hybrid")
    parser.add_argument("--libraries", nargs="+", default=list(PAIRS), choices=list(PAIRS))
    parser.add_argument("--duration", type=float, default=1.0, help="seconds per timed run")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", category=UserWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    print(f"B = {args.copies}, layout {args.layout}, N = 5; medians of {args.repeats} runs of {args.duration:g} s")
    print("| library | batched env-steps/s | per-copy env-steps/s | batched / per-copy (min-max) |")
    print("|---|---|---|---|")
    for library in args.libraries:
        module, make = PAIRS[library]
        if importlib.util.find_spec(module) is None:
            print(f"| {library} | not installed | | |")
            continue
        row = measure(library, make(args.copies, args.layout), args.duration, args.repeats)
        print(f"| {library} | {row['batched']:,.0f} | {row['per_copy']:,.0f} | {row['ratio']:.1f}x "
              f"({row['ratio_min']:.1f}-{row['ratio_max']:.1f}) |", flush=True)


if __name__ == "__main__":
    main()
