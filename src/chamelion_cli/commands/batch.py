"""`chamelion batch`: every site of a manifest through `track`, sites side by side on Ray."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from chamelion_cli.commands._common import PANEL_DETECT

HELP = """Run many sites, each with its ordered sessions, through the long-term chain of [bold]track[/bold].

[bold]chamelion batch MANIFEST.toml[/bold] reads the manifest (the output root, the options the \
sites share, and one \\[\\[site]] table a site with its name and sessions in order; relative paths from \
the manifest's folder; every mistake is found before anything runs) and makes OUTPUT/NAME for each \
site, the files `chamelion track` writes. With --workers N the sites run N at a time on a local Ray \
instance (--ray-address: on that cluster), one CPU a site; without, one after another in this \
process. A site that fails is reported with its error and the others go on (exit code 2 when any \
failed). Running the manifest again redoes only what is missing or failed: finished sites are not \
touched, a failed one resumes from the session that failed, new sessions at the end of a site's \
list are added. OUTPUT/batch.json records each site's status, sessions, error and time. Manifest \
format: docs/batch.md.

[bold]Examples[/bold]

  chamelion batch fleet.toml --dry-run        (what would run)
  chamelion batch fleet.toml --workers 3
  chamelion batch fleet.toml --site north --site yard
  chamelion batch fleet.toml --ray-address auto
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("batch", rich_help_panel=PANEL_DETECT, help=HELP)
    def _cmd(
        manifest: Path = typer.Argument(..., help="The batch manifest (TOML)."),
        workers: int | None = typer.Option(
            None,
            "--workers",
            "-w",
            help="Sites at once on a local Ray instance. Default: one at a time here.",
        ),
        ray_address: str | None = typer.Option(
            None, "--ray-address", help="Run the sites on this Ray cluster (`auto`: the one on this machine)."
        ),
        site: list[str] = typer.Option([], "--site", help="Run only this site (repeatable)."),
        session_workers: int | None = typer.Option(
            None,
            "--session-workers",
            help="detect --workers for the scans of each session (sites one at a time). Default: none.",
        ),
        dry_run: bool = typer.Option(False, "--dry-run", help="Print what would run and exit."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the per-site display."),
    ) -> None:
        run_batch_command(**locals())


def run_batch_command(
    manifest: Path,
    workers: int | None = None,
    ray_address: str | None = None,
    site: list[str] | None = None,
    session_workers: int | None = None,
    dry_run: bool = False,
    progress: bool = True,
) -> None:
    """Body of ``chamelion batch`` (heavy imports stay here so ``--help`` is instant)."""
    import sys

    from rich.console import Console
    from rich.table import Table

    from chamelion_cli.batch import plan_batch, read_batch_manifest, run_batch

    only = list(site) if site else None
    given: dict[str, Any] = {
        k: v for k, v in {"workers": workers, "session_workers": session_workers}.items() if v is not None
    }
    console = Console(stderr=True)
    if dry_run:
        parsed = read_batch_manifest(manifest)
        plans = plan_batch(parsed, only)
        out = Console()
        table = Table(title=f"chamelion batch: {manifest} → {parsed.output}")
        for column in ("site", "sessions", "done", "will", "folder"):
            table.add_column(column, justify="right" if column in ("sessions", "done") else "left")
        will = {
            "new": "make the site",
            "resume": "resume",
            "add": "add the new sessions",
            "skip": "nothing (done)",
            "refuse": "fail: other sessions",
        }
        for p in plans:
            table.add_row(p.name, str(p.total), str(p.done), will[p.action], str(Path(p.site)))
        out.print(table)
        return
    result = run_batch(
        manifest,
        ray_address=ray_address,
        only=only,
        notice=lambda text: console.print(f"[bold]batch:[/bold] {text}", highlight=False),
        progress=progress,
        **given,
    )
    table = Table(title=f"chamelion batch: {result.output}")
    for column in ("site", "status", "sessions done", "seconds", "peak RSS (MB)"):
        table.add_column(column, justify="left" if column in ("site", "status") else "right")
    for s in result.sites:
        status = "done (before)" if s.skipped else s.status
        rss = "–" if s.peak_rss_mb is None or s.skipped else f"{s.peak_rss_mb:,.0f}"
        table.add_row(s.name, status, f"{s.sessions_done}/{s.sessions}", f"{s.seconds:.1f}", rss)
    console.print(table)
    console.print(f"record: {result.record}")
    if result.failed:
        for s in result.failed:  # plain print: one line each, never wrapped
            print(f"chamelion: error: site {s.name}: {s.error}", file=sys.stderr)
        raise typer.Exit(2)
