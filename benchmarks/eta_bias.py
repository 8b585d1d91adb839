"""Why the learned eta misses eta* at the edge of its range: the exploration noise's bias.

    python benchmarks/eta_bias.py                       # N = 5 defaults, the table in docs/training.md
    python benchmarks/eta_bias.py --sigmas 0.5 0.1 --lambdas 0.8

A stochastic policy maximises the expected utility of its *sampled* model scale. For a Gaussian
action a ~ N(mu, sigma^2) that the env clips into [-1, 1] (or squashes by tanh), this prints, per
sigma and lambda, the deterministic eta (the clipped / squashed mean) of the mu that maximises
E[U(eta(a))], minus eta*(lambda). U is the per-bit utility lambda Q(eta) - (1 - lambda) E(eta)
(eq. 11's summand). No training: it isolates the noise effect that a learner with that sigma
converges toward. The expectation is a Monte Carlo mean over common random numbers, the argmax a
grid over mu.
"""

from __future__ import annotations

import argparse

import numpy as np

from uav_marl.actions import best_model_scale, eta_from_action, model_scale_utility
from uav_marl.config import EnvConfig

ACTION_MAPS = {"clip": lambda a: np.clip(a, -1.0, 1.0), "tanh": np.tanh}


def noise_optimal_eta_error(config: EnvConfig, sigma: float, action_map: str, draws: np.ndarray,
                            mean_grid: np.ndarray) -> float:
    """eta(map(mu_best)) - eta*, mu_best maximising the mean utility over ``mu + sigma * draws``."""
    squash = ACTION_MAPS[action_map]
    actions = squash(mean_grid[:, None] + sigma * draws[None, :])
    expected = model_scale_utility(eta_from_action(actions, config.eta_min), config).mean(axis=1)
    best_mean = mean_grid[int(np.argmax(expected))]
    return float(eta_from_action(squash(best_mean), config.eta_min) - best_model_scale(config))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=5)
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.5, 0.3, 0.2, 0.1],
                        help="action-space standard deviations (the action range is [-1, 1])")
    parser.add_argument("--lambdas", type=float, nargs="+", default=[0.0, 0.2, 0.4, 0.5, 0.6, 0.8, 1.0])
    parser.add_argument("--draws", type=int, default=20_000)
    args = parser.parse_args(argv)
    draws = np.random.default_rng(0).standard_normal(args.draws)
    mean_grid = np.linspace(-2.5, 3.5, 601)
    print("| sigma | map | " + " | ".join(f"lambda {lam:g}" for lam in args.lambdas) + " |")
    print("|---|---|" + "---|" * len(args.lambdas))
    for sigma in args.sigmas:
        for action_map in ACTION_MAPS:
            errors = [noise_optimal_eta_error(EnvConfig(num_users=args.users, quality_weight=lam), sigma,
                                              action_map, draws, mean_grid) for lam in args.lambdas]
            print(f"| {sigma:g} | {action_map} | " + " | ".join(f"{e:+.3f}" for e in errors) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
