"""`chamelion augment`: compose pseudo-change training samples from a session, its map and object database."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from chamelion_cli.commands._common import PANEL_TRAIN
from chamelion_cli.commands._options import Poses, Topic
from chamelion_cli.errors import InputError

HELP = """Compose pseudo-change training samples from ONE session, its map and object database.

Static objects of the database are pasted as single-frame snapshots into scans (positive changes)
and as whole accumulated objects into the map (negative changes), on ground points, with a random
yaw, never overlapping structure or each other, and occlusion-aware (what the sensor would have
seen). No second session and no ground truth are used. Same inputs and seed, same samples.

[bold]Example[/bold]

  chamelion build-map demo/session_a -o demo/prior.pcd --objects demo/objects
  chamelion augment demo/session_a --map demo/prior.pcd --objects demo/objects -o demo/train
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("augment", rich_help_panel=PANEL_TRAIN, help=HELP)
    def _cmd(
        session: Path = typer.Argument(
            ..., help="The session (bag, rosbag2 directory or .mcap) the map was built from."
        ),
        map_path: Path = typer.Option(
            ..., "--map", "-m", help="Its static prior map (PCD), from `chamelion build-map`."
        ),
        objects: Path = typer.Option(
            ..., "--objects", help="Its object database, from `build-map --objects`."
        ),
        output: Path = typer.Option(..., "--output", "-o", help="Training directory to write."),
        samples: int = typer.Option(200, "--samples", "-n", min=1, help="Number of samples to compose."),
        seed: int = typer.Option(0, "--seed", help="Random seed (same seed, same samples)."),
        topic: Topic = None,
        poses: Poses = None,
        pc_range: str = typer.Option("2-5", "--pc", help="Objects pasted into each scan (min-max)."),
        nc_range: str = typer.Option("2-5", "--nc", help="Objects added to the map per sample (min-max)."),
        max_range: float = typer.Option(
            20.0, "--place-range", help="Objects are placed at most this far from the sensor (m)."
        ),
        min_range: float = typer.Option(
            3.0,
            "--place-min-range",
            help="Objects are placed at least this far from the sensor (m); an object's footprint"
            " also stays 0.5 m clear of the sensor.",
        ),
        ground: str = typer.Option(
            "travel", "--ground", help="Ground segmentation for placement: travel or patchwork."
        ),
        map_ground_share: float = typer.Option(
            0.5,
            "--map-ground-share",
            min=0.0,
            max=1.0,
            help="Share of placements on the prior map's floor instead of the scan's ground"
            " (reaches where a sparse sensor sees no ground; 0: scan ground only, as the paper).",
        ),
        force: bool = typer.Option(
            False, "--force", "-f", help="Replace an earlier training directory (only that)."
        ),
    ) -> None:
        run_augment(
            session=session,
            map_path=map_path,
            objects=objects,
            output=output,
            samples=samples,
            seed=seed,
            topic=topic,
            poses=poses,
            pc_range=pc_range,
            nc_range=nc_range,
            max_range=max_range,
            min_range=min_range,
            ground=ground,
            map_ground_share=map_ground_share,
            force=force,
        )


def parse_range(text: str, name: str) -> tuple[int, int]:
    """``"2-5"`` -> (2, 5); ``"3"`` -> (3, 3); ``name`` is the option, for the message."""
    try:
        parts = [int(v) for v in text.split("-")]
    except ValueError:
        raise InputError(f"{name} must look like 2-5 or 3, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or parts[0] < 0 or parts[1] < parts[0]:
        raise InputError(f"{name} must look like 2-5 (min <= max, both >= 0), got {text!r}")
    return parts[0], parts[1]


def run_augment(
    session: Path,
    map_path: Path,
    objects: Path,
    output: Path,
    samples: int,
    seed: int,
    topic: str | None,
    poses: Path | None,
    pc_range: str,
    nc_range: str,
    max_range: float,
    ground: str,
    force: bool,
    map_ground_share: float,
    min_range: float,
) -> dict[str, Any]:
    """Check the options, run :func:`~chamelion_cli.augment.pipeline.augment_files` with a progress
    bar, and print the summary table; returns the manifest."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from chamelion_cli.augment.compose import ComposeConfig
    from chamelion_cli.augment.pipeline import augment_files, check_training_output

    pc = parse_range(pc_range, "--pc")
    nc = parse_range(nc_range, "--nc")
    if not 0.0 <= map_ground_share <= 1.0:
        raise InputError(f"--map-ground-share must be in [0, 1], got {map_ground_share}")
    if not 0.0 <= min_range < max_range:
        raise InputError(
            f"--place-min-range must be >= 0 and below --place-range ({max_range}), got {min_range}"
        )
    cfg = ComposeConfig(
        pc_per_sample=pc,
        nc_per_sample=nc,
        min_range=min_range,
        max_range=max_range,
        map_ground_share=map_ground_share,
    )
    # before the progress bar, so that a refusal is the only line
    check_training_output(Path(output), force, [session, map_path, objects, poses])
    console = Console(stderr=True)
    with Progress(
        TextColumn("composing"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    ) as bar:
        task = bar.add_task("compose", total=samples)
        result = augment_files(
            session,
            map_path,
            objects,
            Path(output),
            cfg,
            samples=samples,
            seed=seed,
            topic=topic,
            poses=poses,
            ground=ground,
            force=force,
            progress=lambda done, total: bar.update(task, completed=done),
        )
    c = result.counts
    table = Table(title=f"augment → {output}", show_header=True)
    table.add_column("item")
    table.add_column("value", justify="right")
    rows = [
        ("scans in session", result.scans),
        ("objects usable / in database", f"{result.objects_usable} / {result.objects_in_db}"),
        ("samples", c["samples"]),
        ("positive-change objects pasted", c["pc_objects"]),
        ("positive-change points", c["pc_points"]),
        ("negative-change objects added", c["nc_objects"]),
        ("negative-change points", c["nc_points"]),
        ("scan points (total)", c["scan_points"]),
        ("map points", c["map_points"]),
        ("seed", seed),
        ("time", f"{result.seconds:.1f} s"),
    ]
    for k, v in rows:
        table.add_row(k, str(v))
    Console().print(table)
    return result.manifest
