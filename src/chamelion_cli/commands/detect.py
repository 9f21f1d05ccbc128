"""`chamelion detect`: detect positive/negative changes in a later session and update the prior map."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_DETECT, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("detect", rich_help_panel=PANEL_DETECT, help="Detect positive/negative changes in a later session and update the prior map.")
    def _cmd() -> None:
        not_implemented("detect", 5)
