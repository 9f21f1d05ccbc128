"""Ray for one command: import it (or say which extra provides it), start or join an instance.

A command that is given ``workers > 1`` and no address starts a local Ray instance sized to this
machine and shuts it down when it ends; with an address it joins that cluster and only disconnects.
When the caller (a notebook, a batch driver) has already initialised Ray, that instance is used
and left running.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from chamelion_cli.errors import ClusterError

__all__ = ["EXTRA", "RaySession", "ray_session", "require_ray", "threads_per_worker"]

# The install line that provides Ray (pyproject.toml's optional-dependencies "cluster").
EXTRA = "pip install 'chamelion-cli[cluster]'"


def require_ray(what: str = "--workers > 1") -> Any:
    """The ``ray`` module; raises :class:`ClusterError` naming the extra when it is not installed."""
    try:
        import ray
    except ImportError:
        raise ClusterError(f"{what} needs Ray, an optional extra: {EXTRA}") from None
    return ray


def threads_per_worker(workers: int, cores: int | None = None) -> int:
    """Threads each of ``workers`` workers may use so that workers x threads = the cores (at least 1)."""
    n = cores if cores is not None else (os.cpu_count() or 1)
    return max(1, int(n) // max(1, int(workers)))


@dataclass(frozen=True)
class RaySession:
    """The Ray instance a command works on: where it is (None: local, started here), how many CPUs
    it offers, and whether this command started it."""

    address: str | None
    num_cpus: int
    started_here: bool


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[RaySession]:
    """Ray initialised for the ``with`` block.

    ``address``: join that cluster (``ray start --head`` printed it; ``auto`` finds one on this
    machine); None starts a local instance with ``num_cpus`` CPUs (default: this machine's). An
    instance initialised by the caller before is used as it is. Raises :class:`ClusterError` when
    Ray is missing or the cluster cannot be joined.
    """
    ray = require_ray()
    if ray.is_initialized():
        yield RaySession(address, _cpus(ray), started_here=False)
        return
    # No usage reports and no dashboard: a command line tool should not phone home or open ports
    # beyond what Ray itself needs.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    kwargs: dict[str, Any] = {
        "include_dashboard": False,
        "logging_level": "ERROR",
        "log_to_driver": False,
        "configure_logging": True,
    }
    try:
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=num_cpus or os.cpu_count() or 1, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray instance"
        raise ClusterError(f"cannot start or join {where}: {_first_line(exc)}") from None
    try:
        yield RaySession(address, _cpus(ray), started_here=True)
    finally:
        ray.shutdown()


def _cpus(ray: Any) -> int:
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__
