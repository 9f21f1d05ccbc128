"""`chamelion score-map`: score a built map's high-dynamic removal (SA, DA, AA) against a raw ground-truth map."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_SCORE, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("score-map", rich_help_panel=PANEL_SCORE, help="Score a built map's high-dynamic removal (SA, DA, AA) against a raw ground-truth map.")
    def _cmd() -> None:
        not_implemented("score-map", 4)
