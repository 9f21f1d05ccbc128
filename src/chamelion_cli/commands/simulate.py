"""`chamelion simulate`: generate a synthetic two-session scenario with ground-truth change labels."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_SIMULATE, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("simulate", rich_help_panel=PANEL_SIMULATE, help="Generate a synthetic two-session scenario with ground-truth change labels.")
    def _cmd() -> None:
        not_implemented("simulate", 3)
