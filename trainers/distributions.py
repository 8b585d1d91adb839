"""The action distributions of the PPO policy heads: plain tensor math, so each can be checked by hand
(tests/test_trainers_ppo.py). The head follows the agent's action space (:class:`trainers.networks.Actor`):

===================  ==================================================================
``Discrete(n)``      :class:`CategoricalDist` over n logits (the paper's joint channel code)
``MultiDiscrete``    one independent Categorical per entry (per user), :class:`CategoricalDist`
                     for equal sizes, :class:`RaggedCategoricalDist` for unequal ones; log-probs
                     and entropies are summed over the factors
``Box``              :class:`DiagGaussianDist`, a diagonal Gaussian N(mu, sigma^2) (the paper's
                     mean and variance heads), optionally tanh-squashed; summed over dimensions
===================  ==================================================================
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import nn

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class CategoricalDist:
    """One or more independent Categoricals over the last axis of ``logits`` (..., K, n).

    For ``Discrete`` the factor axis K has length 1; for ``MultiDiscrete`` with equal ``nvec`` it
    is one factor per entry. Log-probs and entropies are summed over the K factors.
    """

    def __init__(self, logits: torch.Tensor) -> None:
        self.log_p = torch.log_softmax(logits, dim=-1)

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        """(...) summed log-probability of integer actions (..., K)."""
        return self.log_p.gather(-1, action.long().unsqueeze(-1)).squeeze(-1).sum(-1)

    def entropy(self) -> torch.Tensor:
        return -(self.log_p.exp() * self.log_p).sum(-1).sum(-1)

    def sample(self, generator: torch.Generator | None) -> torch.Tensor:
        probs = self.log_p.exp()
        flat = probs.reshape(-1, probs.shape[-1])
        return torch.multinomial(flat, 1, generator=generator).reshape(probs.shape[:-1])

    def mode(self) -> torch.Tensor:
        return self.log_p.argmax(-1)


class RaggedCategoricalDist:
    """Independent Categoricals with different sizes (a MultiDiscrete with unequal ``nvec``)."""

    def __init__(self, logits: torch.Tensor, sizes: list[int]) -> None:
        self.parts = [CategoricalDist(chunk.unsqueeze(-2)) for chunk in torch.split(logits, sizes, dim=-1)]

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        return sum(d.log_prob(action[..., i:i + 1]) for i, d in enumerate(self.parts))

    def entropy(self) -> torch.Tensor:
        return sum(d.entropy() for d in self.parts)

    def sample(self, generator: torch.Generator | None) -> torch.Tensor:
        return torch.cat([d.sample(generator) for d in self.parts], dim=-1)

    def mode(self) -> torch.Tensor:
        return torch.cat([d.mode() for d in self.parts], dim=-1)


class DiagGaussianDist:
    """Diagonal Gaussian over the last axis; log-probs and entropies summed over dimensions.

    ``squash`` (True: every dimension; a (D,) bool mask: those dimensions; None or False: none) makes
    the env action of a squashed dimension a = tanh(u) for u ~ N(mu, sigma^2): samples and stored
    actions are u, and the log-density of a is log N(u) - log(1 - tanh(u)^2) (the change of
    variables). The correction depends on u alone, so PPO's ratios are those of the Gaussian; the
    entropy of a is H(u) + E[log(1 - tanh(u)^2)], the expectation by 32-point Gauss-Hermite quadrature.
    """

    def __init__(self, mean: torch.Tensor, log_std: torch.Tensor,
                 squash: bool | torch.Tensor | None = None) -> None:
        self.mean = mean
        self.log_std = log_std.expand_as(mean)
        self.squash = None if squash is None or squash is False else squash

    def log_prob(self, action: torch.Tensor) -> torch.Tensor:
        return self.log_prob_dims(action).sum(-1)

    def log_prob_dims(self, action: torch.Tensor) -> torch.Tensor:
        """(..., D) log-density of each dimension (they are independent)."""
        z = (action - self.mean) * torch.exp(-self.log_std)
        log_density = -0.5 * z * z - self.log_std - _HALF_LOG_2PI
        if self.squash is None:
            return log_density
        return log_density - self._masked(_log_tanh_jacobian(action))

    def entropy(self) -> torch.Tensor:
        gaussian = 0.5 + _HALF_LOG_2PI + self.log_std
        if self.squash is None:
            return gaussian.sum(-1)
        nodes, weights = _gauss_hermite(self.mean.dtype)
        u = self.mean.unsqueeze(-1) + math.sqrt(2.0) * torch.exp(self.log_std).unsqueeze(-1) * nodes
        expected_log_jacobian = (_log_tanh_jacobian(u) * weights).sum(-1) / math.sqrt(math.pi)
        return (gaussian + self._masked(expected_log_jacobian)).sum(-1)

    def _masked(self, per_dim: torch.Tensor) -> torch.Tensor:
        """``per_dim`` on the squashed dimensions, 0 on the others."""
        return per_dim if self.squash is True else torch.where(self.squash, per_dim, torch.zeros_like(per_dim))

    def sample(self, generator: torch.Generator | None) -> torch.Tensor:
        noise = torch.randn(self.mean.shape, generator=generator, dtype=self.mean.dtype)
        return self.mean + torch.exp(self.log_std) * noise

    def mode(self) -> torch.Tensor:
        return self.mean


def _log_tanh_jacobian(u: torch.Tensor) -> torch.Tensor:
    """log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|."""
    return 2.0 * (math.log(2.0) - u - nn.functional.softplus(-2.0 * u))


@functools.cache
def _gauss_hermite(dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """32-point Gauss-Hermite nodes and weights, computed once per dtype (entropy runs per minibatch)."""
    nodes, weights = np.polynomial.hermite.hermgauss(32)
    return torch.as_tensor(nodes, dtype=dtype), torch.as_tensor(weights, dtype=dtype)
