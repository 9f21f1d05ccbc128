"""`chamelion build-map`: build a clean static prior map (PCD) from one session, removing moving things."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_MAP, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("build-map", rich_help_panel=PANEL_MAP, help="Build a clean static prior map (PCD) from one session, removing moving things.")
    def _cmd() -> None:
        not_implemented("build-map", 4)
