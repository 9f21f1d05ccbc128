"""Ray for one command: import it (or say which extra provides it), start or join an instance.

A command that is given ``workers > 1`` and no address starts a local Ray instance sized to this
machine and shuts it down when it ends; with an address it joins that cluster and only disconnects.
When the caller (a notebook, a batch driver) has already initialised Ray, that instance is used
and left running.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from chamelion_cli.errors import ClusterError

__all__ = [
    "EXTRA",
    "SIGNALS",
    "RaySession",
    "python_handlers",
    "ray_session",
    "require_ray",
    "signals_between_waits",
    "threads_per_worker",
]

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
    it offers, whether this command started it, and the command's own signal handlers."""

    address: str | None
    num_cpus: int
    started_here: bool
    handlers: dict[
        int, Any
    ]  # the Python SIGINT/SIGTERM handlers from before ray.init (signals_between_waits)


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[RaySession]:
    """Ray initialised for the ``with`` block.

    ``address``: join that cluster (``ray start --head`` printed it; ``auto`` finds one on this
    machine); None starts a local instance with ``num_cpus`` CPUs (default: this machine's). An
    instance initialised by the caller before is used as it is. Raises :class:`ClusterError` when
    Ray is missing or the cluster cannot be joined.
    """
    ray = require_ray()
    handlers = python_handlers()
    if ray.is_initialized():
        yield RaySession(address, _cpus(ray), False, handlers)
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
    # ray.init puts in its own SIGTERM handler, which exits 1 without the command's clean-up: the
    # command's own come back (and signals_between_waits keeps them out of Ray's blocking calls)
    for sig, handler in handlers.items():
        signal.signal(sig, handler)
    try:
        yield RaySession(address, _cpus(ray), True, handlers)
    finally:
        ray.shutdown()


def _cpus(ray: Any) -> int:
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


SIGNALS = (signal.SIGINT, signal.SIGTERM)


def python_handlers() -> dict[int, Any]:
    """The SIGINT and SIGTERM handlers Python code installed (the command line's: stop cleanly, exit
    130 / 143), before ``ray.init`` puts its own in; none off the main thread, which cannot set them."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: h for sig in SIGNALS if callable(h := signal.getsignal(sig))}


@contextlib.contextmanager
def signals_between_waits(handlers: dict[int, Any]) -> Iterator[Callable[[], None]]:
    """While the driver waits on Ray, a signal of ``handlers`` is only noted, and ``check()`` (called
    between the waits) then runs its handler, which raises (KeyboardInterrupt, the command's
    Terminated): raised inside Ray's wait, the exception came out as a SystemError, and Ray's own
    SIGTERM handler exits 1 without the clean-up. The handlers are back in place on the way out."""
    caught: list[int] = []
    for sig in handlers:
        signal.signal(sig, lambda signum, _frame: caught.append(signum))

    def check() -> None:
        if caught:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
            handlers[caught[0]](caught[0], None)

    try:
        yield check
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
