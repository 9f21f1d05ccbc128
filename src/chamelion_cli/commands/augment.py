"""`chamelion augment`: compose pseudo-change training samples from one session, its map and object database."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_TRAIN, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("augment", rich_help_panel=PANEL_TRAIN, help="Compose pseudo-change training samples from one session, its map and object database.")
    def _cmd() -> None:
        not_implemented("augment", 7)
