"""`chamelion info`: show what a bag, bag directory, MCAP or scan folder holds: topics, clouds, fields, pose sources."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_INSPECT, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("info", rich_help_panel=PANEL_INSPECT, help="Show what a bag, bag directory, MCAP or scan folder holds: topics, clouds, fields, pose sources.")
    def _cmd() -> None:
        not_implemented("info", 2)
