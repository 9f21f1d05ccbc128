"""`chamelion align`: localize a session in the prior map and write its poses (TUM)."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_DETECT, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("align", rich_help_panel=PANEL_DETECT, help="Localize a session in the prior map and write its poses (TUM).")
    def _cmd() -> None:
        not_implemented("align", 8)
