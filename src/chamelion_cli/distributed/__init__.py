"""Running work on Ray: a local instance started for one command, or a cluster joined by address.

Ray is an optional extra (``pip install 'chamelion-cli[cluster]'``); nothing here imports it before
a command asks for workers, so the single-process path and ``chamelion --help`` never load it.
"""

from chamelion_cli.distributed.ray_env import (
    EXTRA,
    SIGNALS,
    RaySession,
    python_handlers,
    ray_session,
    require_ray,
    signals_between_waits,
    threads_per_worker,
)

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
