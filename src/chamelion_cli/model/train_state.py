"""The resumable training state that ``chamelion train`` keeps beside its model file.

``NAME.pt`` (with ``NAME.json``) is the model a run chose, in :mod:`chamelion_cli.model.checkpoint`
format; ``NAME.last.pt`` is everything needed to continue the run where it stopped: weights,
optimizer, scheduler, step and epoch counters, the position inside the epoch, the history and
best score so far, the run's configuration and the loss sampler's random state. It holds only
tensors, numbers, strings and plain containers, so it loads with ``torch.load(weights_only=True)``
and no pickled code runs. It is written atomically.

:func:`check_outputs` is what ``train --force`` may replace: those three files, each only when it
is of its kind (a torch archive, checkpoint metadata).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from chamelion_cli.io.atomic import Marker, atomic_write_bytes, check_output, file_marker, read_head

__all__ = ["check_outputs", "last_path", "load_state", "save_state", "training_state"]


def _torch_archive(path: Path) -> bool:
    return read_head(path, 4) == b"PK\x03\x04"  # torch.save writes a zip archive


def _checkpoint_metadata(path: Path) -> bool:
    from chamelion_cli.model.checkpoint import FORMAT

    meta = json.loads(path.read_text(encoding="utf-8"))
    return isinstance(meta, dict) and meta.get("format") == FORMAT


MODEL_MARKER = file_marker("a model checkpoint", "not a torch archive", _torch_archive)
METADATA_MARKER = file_marker("checkpoint metadata", "no chamelion checkpoint format", _checkpoint_metadata)
STATE_MARKER = file_marker("a training state", "not a torch archive", _torch_archive)


def last_path(output: Path) -> Path:
    """Where the resumable training state of model file ``output`` lives (``<stem>.last.pt``)."""
    return Path(output).with_name(Path(output).stem + ".last.pt")


def check_outputs(output: Path, *, force: bool, inputs: Iterable[str | os.PathLike[str] | None] = ()) -> None:
    """Raise unless ``train`` may write model file ``output``, its ``.json`` and its ``.last.pt``.

    ``force`` (or a resumed run) replaces a previous model, metadata and training state; nothing
    else, and never one of ``inputs`` (:func:`chamelion_cli.io.atomic.check_output`).
    """
    from chamelion_cli.model.checkpoint import metadata_path

    outputs: list[tuple[Path, Marker]] = [
        (Path(output), MODEL_MARKER),
        (metadata_path(output), METADATA_MARKER),
        (last_path(output), STATE_MARKER),
    ]
    read = list(inputs)
    for path, marker in outputs:
        check_output(path, force=force, marker=marker, inputs=read)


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
    import io

    import torch

    # Serialized in memory first: torch reports a failed file write (a full disk) as a bare
    # RuntimeError, the atomic write as an OutputError.
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_state(path: Path) -> dict[str, Any]:
    """Read a state written by :func:`save_state` onto the CPU (weights only, no pickled code)."""
    import torch

    return torch.load(path, map_location="cpu", weights_only=True)
