"""`chamelion score`: score detect runs against ground-truth labels; write score.json and report.md."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from chamelion_cli.commands._common import PANEL_SCORE
from chamelion_cli.commands._options import MAP_FRAME, MapFrame, topic_option

HELP = """Score one or more detect runs against ground-truth labels; write score.json and report.md.

Predictions come from each run's bag (the annotated scans' `change` field) and map_labels.pcd, so runs \
of any tool that follows the data contract can be scored. Ground truth comes from the session's \
per-point `label` field and the prior map's `label` field. Metrics: scan-wise IoU_PC (micro average \
over frames), PC precision/recall, map-wise PR, RR, F1.

Each run gets score.json, report.md and pictures (in the run directory, or OUT/<run name>/ with \
--output). Several runs also give one comparison table (comparison.md/.json in --output, default the \
first run's parent directory).

[bold]Example[/bold]

  chamelion score demo/run_occ demo/run_vis --session demo/session_b --map demo/prior_map.pcd
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("score", rich_help_panel=PANEL_SCORE, help=HELP)
    def _cmd(
        runs: list[Path] = typer.Argument(
            ..., help="Run directories written by `chamelion detect` (or any tool)."
        ),
        session: Path = typer.Option(
            ..., "--session", "-s", help="The session the runs were made on (with labels)."
        ),
        map_path: Path = typer.Option(
            ...,
            "--map",
            "-m",
            help="The ground-truth prior map (`label` field). If the run used another map (e.g. from "
            "build-map), labels are carried to its points by nearest neighbour.",
        ),
        output: Path | None = typer.Option(
            None, "--output", "-o", help="Where to write reports (see above)."
        ),
        topic: Annotated[str | None, topic_option("Session PointCloud2 topic (auto when only one).")] = None,
        run_topic: str | None = typer.Option(
            None, "--run-topic", help="Annotated-scan topic in the run bags."
        ),
        map_frame: MapFrame = MAP_FRAME,
        no_plots: bool = typer.Option(False, "--no-plots", help="Skip the pictures."),
    ) -> None:
        from rich.console import Console

        from chamelion_cli.score.compare import score_run
        from chamelion_cli.score.report import print_comparison, print_score, write_comparison, write_report

        console = Console()
        scores = []
        for run in runs:
            sc = score_run(
                run,
                session,
                map_path,
                topic=topic,
                map_frame=map_frame,
                run_topic=run_topic,
                keep_bev=not no_plots,
            )
            dest = run if output is None else (output / run.name if len(runs) > 1 else output)
            files = write_report(sc, dest, plots=not no_plots)
            print_score(console, sc)
            console.print(f"wrote {files['report.md']}")
            scores.append(sc)
        if len(scores) > 1:
            dest = output if output is not None else runs[0].resolve().parent
            files = write_comparison(scores, dest)
            print_comparison(console, scores)
            console.print(f"wrote {files['comparison.md']}")
