"""What a trained policy can act on, and one clear error where an evaluation config asks for more.

A policy's networks fix some of the system: an MLP's input and output sizes fix N and M and which
observation entries exist (user positions, elapsed time), and the channel head fixes the channel
action form. A per-user network (``network: deepsets``, :mod:`trainers.per_user`) has no parameter
that depends on N, so it acts at any N. :func:`policy_scope` writes this down (native checkpoints
store it under ``policy_scope``); :func:`check_scope` compares it with an EnvConfig before any
observation reaches a network, so that ``uav-marl evaluate --config/--set`` on a config the policy
cannot act on is one ConfigError naming every field that differs, never a torch shape error.
Fields that change no space (placements, data size, powers, channel parameters, ...) never matter.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from uav_marl.config import ConfigError, EnvConfig

#: The EnvConfig properties that shape observations or actions, besides N.
SHAPING_FIELDS = ("num_channels", "observes_positions", "observe_time", "channel_action")


def policy_scope(env_config: EnvConfig, layout: str, any_num_users: bool = False,
                 trained_num_users: Sequence[int] | None = None) -> dict[str, Any]:
    """A plain (checkpoint-storable) record of what a policy trained on ``env_config`` acts on.

    ``num_users`` is the list of N it acts at, or ``"any"`` (``any_num_users``: a per-user network);
    ``trained_num_users`` the N it was trained on (the mix of N, or the env's N)."""
    trained = sorted({int(n) for n in (trained_num_users or (env_config.num_users,))})
    return {"layout": layout, "num_users": "any" if any_num_users else trained, "trained_num_users": trained,
            **{name: getattr(env_config, name) for name in SHAPING_FIELDS}}


def _difference(name: str, wanted: Any, scope: Mapping[str, Any]) -> str | None:
    """How ``name`` of the evaluation config differs from what the policy acts on (None: it does not)."""
    if name == "num_users":
        acts_on = scope["num_users"]
        if acts_on == "any" or wanted in acts_on:
            return None
        return f"num_users {wanted} (the policy acts at N = {', '.join(map(str, acts_on))} only: its networks are " \
               f"sized for it; a network: deepsets run acts at any N)"
    if wanted == scope[name]:
        return None
    if name == "observes_positions":
        have = "has" if wanted else "lacks"
        return (f"user positions in the observation (randomize_users or observe_user_positions): the config's "
                f"observation {have} them, the policy's {'lacks' if wanted else 'has'} them")
    return f"{name} {wanted!r} (the policy acts on {name} {scope[name]!r})"


def check_scope(scope: Mapping[str, Any], env_config: EnvConfig, what: str = "the policy") -> None:
    """ConfigError naming every difference between ``env_config`` and what ``scope`` acts on."""
    problems = [p for name in ("num_users", *SHAPING_FIELDS)
                if (p := _difference(name, getattr(env_config, name), scope)) is not None]
    if problems:
        raise ConfigError(f"{what} cannot act on this EnvConfig: " + "; ".join(problems))
