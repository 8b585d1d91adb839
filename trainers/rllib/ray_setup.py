"""Ray start-up: a private instance on loopback by default, or a given cluster with the packages
shipped to its workers."""

from __future__ import annotations

import ipaddress
import os
from typing import Any

LOOPBACK = "127.0.0.1"


def _is_loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0] if ":" in address else address
    host = host.removeprefix("ray://").strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def loopback_environment(address: str | None = None) -> str | None:
    """Set the environment Ray reads at import for a local or loopback cluster; returns the address
    to join (``address``, else ``RAY_ADDRESS``, else None for a private local instance).

    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` makes Ray keep 127.0.0.1 as the node address instead of
    resolving it to the machine's external interface; it must be set before ``import ray`` and
    only for loopback (a driver joining a remote cluster must advertise a reachable address).
    """
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is None or address == "auto" or _is_loopback(address):
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    return address


def init_ray(address: str | None = None, *, num_cpus: int | None = None, ship_package: bool = True) -> Any:
    """Start (or join) Ray for training.

    Without ``address`` (and without ``RAY_ADDRESS``) a private Ray instance starts on this machine
    with node address 127.0.0.1, no dashboard and no usage stats, so no connection leaves loopback
    (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` stops Ray from replacing 127.0.0.1 by the machine's
    external interface). With ``address`` ('auto', 'host:6379' or 'ray://host:10001') it joins that
    cluster and, if ``ship_package``, ships ``uav_marl`` and ``trainers`` to its workers.
    """
    address = loopback_environment(address)
    import ray

    if ray.is_initialized():
        return ray
    if address is None:
        ray.init(_node_ip_address=LOOPBACK, include_dashboard=False, num_cpus=num_cpus,
                 log_to_driver=False, configure_logging=True, logging_level="warning")
    else:
        runtime_env = None
        if ship_package:
            import trainers
            import uav_marl

            # __path__, not __file__: an editable install may expose trainers as a namespace package.
            runtime_env = {"py_modules": [next(iter(uav_marl.__path__)), next(iter(trainers.__path__))]}
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=False, logging_level="warning")
    return ray


def node_addresses() -> list[str]:
    """Advertised addresses of every alive node, and of this driver, of the running Ray instance."""
    import ray

    nodes = [n["NodeManagerAddress"] for n in ray.nodes() if n.get("Alive", True)]
    return sorted(set(nodes) | {ray.util.get_node_ip_address()})
