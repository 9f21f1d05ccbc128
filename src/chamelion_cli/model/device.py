"""Which torch device training and inference run on."""

from __future__ import annotations

from typing import Any

from chamelion_cli.errors import InputError

__all__ = ["pick_device"]


def pick_device(name: str) -> Any:
    """``auto`` (CUDA when present), ``cpu`` or ``cuda`` as a ``torch.device``.

    Raises InputError for ``cuda`` without a GPU and for any other name.
    """
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available here")
    if name not in ("cpu", "cuda"):
        raise InputError(f"--device must be auto, cpu or cuda, got {name!r}")
    return torch.device(name)
