"""The resumable training state that ``chamelion train`` keeps beside its model file.

``NAME.pt`` (with ``NAME.json``) is the model a run chose, in :mod:`chamelion_cli.model.checkpoint`
format; ``NAME.last.pt`` is everything needed to continue the run where it stopped: weights,
optimizer, scheduler, step and epoch counters, the position inside the epoch, the history and
best score so far, the run's configuration and the loss sampler's random state. It holds only
tensors, numbers, strings and plain containers, so it loads with ``torch.load(weights_only=True)``
and no pickled code runs. It is written atomically.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from chamelion_cli.io.atomic import atomic_path

__all__ = ["last_path", "load_state", "save_state", "training_state"]


def last_path(output: Path) -> Path:
    """Where the resumable training state of model file ``output`` lives (``<stem>.last.pt``)."""
    return Path(output).with_name(Path(output).stem + ".last.pt")


def training_state(
    net: Any,
    opt: Any,
    sched: Any,
    *,
    step: int,
    epoch: int,
    in_epoch: int,
    history: list[dict[str, Any]],
    best: dict[str, Any],
    config: dict[str, Any],
    loss_rng: Any,
) -> dict[str, Any]:
    """The state dict :func:`save_state` writes.

    ``in_epoch`` is the number of samples of ``epoch`` already trained on, ``config`` the run's
    JSON-ready configuration and ``loss_rng`` the state of the loss's torch generator.
    """
    return {
        "model": net.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": step,
        "epoch": epoch,
        "in_epoch": in_epoch,
        "history": json.dumps(history),
        "best": json.dumps(best),
        "config": json.dumps(config),
        "loss_rng": loss_rng,
    }


def save_state(path: Path, state: dict[str, Any]) -> None:
    """Write ``state`` (from :func:`training_state`) to ``path`` atomically."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_state(path: Path) -> dict[str, Any]:
    """Read a state written by :func:`save_state` onto the CPU (weights only, no pickled code)."""
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)
