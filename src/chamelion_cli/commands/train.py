"""`chamelion train`: train the dual-head change network on augmented samples."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_TRAIN, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("train", rich_help_panel=PANEL_TRAIN, help="Train the dual-head change network on augmented samples.")
    def _cmd() -> None:
        not_implemented("train", 7)
