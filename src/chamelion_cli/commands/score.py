"""`chamelion score`: score one or more detect runs against ground-truth labels; write score.json and report.md."""

from __future__ import annotations

import typer

from chamelion_cli.commands._common import PANEL_SCORE, not_implemented


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("score", rich_help_panel=PANEL_SCORE, help="Score one or more detect runs against ground-truth labels; write score.json and report.md.")
    def _cmd() -> None:
        not_implemented("score", 5)
