"""Helpers shared by the command modules (no heavy imports here)."""

from __future__ import annotations

from chamelion_cli.errors import ChamelionError

PANEL_INSPECT = "Inspect"
PANEL_SIMULATE = "Simulate"
PANEL_MAP = "Build the prior map"
PANEL_TRAIN = "Train a model"
PANEL_DETECT = "Detect changes"
PANEL_SCORE = "Evaluate"


class NotImplementedYetError(ChamelionError):
    """A registered command whose implementation has not landed yet."""


def not_implemented(command: str, issue: int) -> None:
    """Fail plainly for a command that is registered but not built yet."""
    raise NotImplementedYetError(f"`chamelion {command}` is not implemented yet (issue #{issue})")
