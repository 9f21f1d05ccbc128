"""`chamelion score`: score detect runs against ground-truth labels; write score.json and report.md."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from chamelion_cli.commands._common import PANEL_SCORE
from chamelion_cli.commands._options import MAP_FRAME, MapFrame, topic_option
from chamelion_cli.errors import InputError

HELP = """Score one or more detect runs against ground-truth labels; write score.json and report.md.

Predictions come from each run's bag (the annotated scans' `change` field) and map_labels.pcd, so runs \
of any tool that follows the data contract can be scored. Ground truth comes from the session's \
per-point `label` field and the prior map's `label` field. Metrics: scan-wise IoU_PC (micro average \
over frames), PC precision/recall, map-wise PR, RR, F1.

Each run gets score.json, report.md and pictures (in the run directory, or OUT/<run name>/ with \
--output). Several runs also give one comparison table (comparison.md/.json in --output, default the \
first run's parent directory).

A site of `chamelion track` is scored with --truth, against a scenario of `chamelion simulate --sessions N`: \
per session scan IoU_PC and map PR/RR/F1 against the session before's true world, high-dynamic recall \
and precision, and map_K's precision and recall against session K's true world (SITE/score.json, \
SITE/score.md).

[bold]Examples[/bold]

  chamelion score demo/run_occ demo/run_vis --session demo/session_b --map demo/prior_map.pcd
  chamelion score site/ --truth chain/
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("score", rich_help_panel=PANEL_SCORE, help=HELP)
    def _cmd(
        runs: list[Path] = typer.Argument(
            ...,
            help="Run directories written by `chamelion detect` (or any tool); with --truth, one track site.",
        ),
        session: Path | None = typer.Option(
            None, "--session", "-s", help="The session the runs were made on (with labels)."
        ),
        map_path: Path | None = typer.Option(
            None,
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
        truth: Path | None = typer.Option(
            None,
            "--truth",
            help="Score a track site (one SITE argument) against this multi-session scenario.",
        ),
    ) -> None:
        from rich.console import Console

        if truth is not None:
            _score_site(runs, truth, session, map_path, output, map_frame)
            return
        if session is None or map_path is None:
            raise InputError("--session and --map are needed to score runs (or --truth SCENARIO for a site)")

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


def _score_site(
    runs: list[Path],
    truth: Path,
    session: Path | None,
    map_path: Path | None,
    output: Path | None,
    map_frame: str,
) -> None:
    """``chamelion score SITE --truth SCENARIO``: the chain's scores into SITE (or --output)."""
    from rich.console import Console

    from chamelion_cli.score.chain import chain_markdown, score_chain, write_chain_report

    if len(runs) != 1:
        raise InputError(f"--truth scores one site, got {len(runs)} paths")
    if session is not None or map_path is not None:
        raise InputError(
            "--truth takes the sessions and maps from the site and the scenario: drop --session/--map"
        )
    score = score_chain(runs[0], truth, map_frame=map_frame)
    files = write_chain_report(score, output if output is not None else runs[0])
    console = Console()
    # soft_wrap: the Markdown table's rows stay one line each, whatever the terminal's width
    console.print(chain_markdown(score), markup=False, soft_wrap=True)
    console.print(f"wrote {files['score.json']} and {files['score.md']}")
