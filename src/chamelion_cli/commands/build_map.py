"""`chamelion build-map`: build a clean static prior map (PCD) from one session, removing moving things."""

from __future__ import annotations

from pathlib import Path

import typer

from chamelion_cli.commands._common import PANEL_MAP
from chamelion_cli.commands._options import MAP_FRAME, MapFrame, Poses, PoseTopic, Topic

HELP = """Build a clean static prior map (PCD) from one session, removing moving things.

Every scan is moved into the map frame with its pose, cropped, and accumulated into a voxel hash
(one point per voxel: the centroid of its points, with the number of scans that saw it). Moving
things are removed by [bold]--hd-removal[/bold]:

  [bold]tracking[/bold] (default, the paper's way) ground segmentation, clustering and multi-object
           tracking; a track that moves farther than its own size leaves the map.
  [bold]dufomap[/bold]  ray-casting free-space carving (DUFOMap).
  [bold]none[/bold]     keep everything.

With [bold]--objects DIR[/bold] the static tracked objects (their per-scan snapshots and accumulated points)
are written to an object database for [bold]chamelion augment[/bold] (format: docs/object-db.md).

[bold]Examples[/bold]

  chamelion build-map demo/session_a -o demo/prior.pcd
  chamelion build-map demo/session_a -o demo/prior.pcd --objects demo/objects --carry-labels
  chamelion build-map run.bag --poses poses.tum -o prior.pcd --hd-removal dufomap --max-range 60
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("build-map", rich_help_panel=PANEL_MAP, help=HELP)
    def _cmd(
        session: Path = typer.Argument(..., help="Session: bag, bag directory, MCAP or scan folder."),
        output: Path = typer.Option(..., "--output", "-o", help="Output map, binary PCD."),
        voxel: float = typer.Option(0.1, "--voxel", help="Voxel size of the map (m)."),
        hd_removal: str = typer.Option(
            "tracking", "--hd-removal", help="High-dynamic removal: tracking, dufomap or none."
        ),
        objects: Path | None = typer.Option(
            None, "--objects", help="Write the static tracked objects to this database folder."
        ),
        topic: Topic = None,
        poses: Poses = None,
        pose_topic: PoseTopic = None,
        map_frame: MapFrame = MAP_FRAME,
        min_range: float = typer.Option(0.0, "--min-range", help="Drop points closer to the sensor (m)."),
        max_range: float | None = typer.Option(None, "--max-range", help="Drop points farther away (m)."),
        min_height: float | None = typer.Option(
            None, "--min-height", help="Drop points lower than this relative to the sensor (m, map z)."
        ),
        max_height: float | None = typer.Option(
            None, "--max-height", help="Drop points higher than this relative to the sensor (m, map z)."
        ),
        ground: str = typer.Option(
            "travel", "--ground", help="Ground segmentation for tracking: travel or patchwork."
        ),
        carry_labels: bool = typer.Option(
            False, "--carry-labels", help="Carry the scans' ground-truth 'label' field (majority per voxel)."
        ),
        object_min_points: int = typer.Option(
            1000, "--object-min-points", help="Objects need at least this many points over all scans."
        ),
        object_max_side: float = typer.Option(
            2.0, "--object-max-side", help="Objects may have no side longer than this (m)."
        ),
        max_scans: int | None = typer.Option(None, "--max-scans", help="Use only the first N scans."),
        every: int = typer.Option(1, "--every", help="Use every N-th scan."),
        compressed: bool = typer.Option(False, "--compressed", help="Write binary_compressed PCD."),
        free_voxel: float = typer.Option(
            0.5,
            "--free-voxel",
            help="Also write the session's free space (voxels its rays crossed) at this voxel size"
            " beside the map, as MAP.free.npz; detect calls points new only there (0: none).",
        ),
        json_out: Path | None = typer.Option(None, "--summary-json", help="Also write the summary as JSON."),
        force: bool = typer.Option(
            False,
            "--force",
            "-f",
            help="Replace an earlier map, free space and object database (only those).",
        ),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or summary."),
    ) -> None:
        run_build_map(**locals())


def run_build_map(
    session: Path,
    output: Path,
    voxel: float = 0.1,
    hd_removal: str = "tracking",
    objects: Path | None = None,
    topic: str | None = None,
    poses: Path | None = None,
    pose_topic: str | None = None,
    map_frame: str = "map",
    min_range: float = 0.0,
    max_range: float | None = None,
    min_height: float | None = None,
    max_height: float | None = None,
    ground: str = "travel",
    carry_labels: bool = False,
    object_min_points: int = 1000,
    object_max_side: float = 2.0,
    max_scans: int | None = None,
    every: int = 1,
    compressed: bool = False,
    free_voxel: float = 0.5,
    json_out: Path | None = None,
    force: bool = False,
    quiet: bool = False,
) -> None:
    """Body of ``chamelion build-map`` (heavy imports stay here so ``--help`` is instant)."""
    import itertools
    import json

    from rich.console import Console
    from rich.table import Table

    from chamelion_cli.errors import InputError
    from chamelion_cli.io.session import open_session
    from chamelion_cli.mapping.build import CropOptions, build_map

    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    if max_scans is not None and max_scans < 1:
        raise InputError(f"--max-scans must be at least 1, got {max_scans}")
    if hd_removal not in ("tracking", "dufomap", "none"):
        # Methods registered by plug-ins are reachable through the Python API.
        from chamelion_cli.mapping.removal import REMOVAL_METHODS, _load_builtin

        _load_builtin()
        if hd_removal not in REMOVAL_METHODS:
            raise InputError(f"unknown --hd-removal {hd_removal!r}: use tracking, dufomap or none")
    if ground not in ("travel", "patchwork"):
        raise InputError(f"unknown --ground {ground!r}: use travel or patchwork")
    if not session.exists():
        raise InputError(f"session not found: {session}")
    console = Console(stderr=True, quiet=quiet)
    sess = open_session(
        session, topic=topic, poses=poses, pose_topic=pose_topic, map_frame=map_frame, require_poses=True
    )
    scans = iter(sess)
    if every > 1:
        scans = itertools.islice(scans, 0, None, every)
    if max_scans is not None:
        scans = itertools.islice(scans, max_scans)
    config = None
    if hd_removal == "tracking":
        from chamelion_cli.mapping.tracking import SegmentConfig, TrackingConfig

        config = TrackingConfig(segment=SegmentConfig(ground=ground))
    crop = CropOptions(min_range=min_range, max_range=max_range, min_height=min_height, max_height=max_height)
    with console.status("building the map") as status:

        def progress(n: int) -> None:
            if n % 10 == 0:
                status.update(f"building the map: {n} scans")

        try:
            summary = build_map(
                scans,
                output,
                voxel=voxel,
                hd_removal=hd_removal,
                objects_dir=objects,
                crop=crop,
                carry_labels=carry_labels,
                force=force,
                removal_config=config,
                object_min_points=object_min_points,
                object_max_side=object_max_side,
                compressed=compressed,
                free_voxel=free_voxel,
                progress=progress,
                source=str(session),
                map_frame=map_frame,
                inputs=[session, poses],
            )
        except InputError as exc:
            skipped = getattr(sess, "skipped_no_pose", 0)
            if skipped and "no scans" in str(exc):
                raise InputError(f"{exc}: all {skipped} scans lie outside the poses' time range") from None
            raise
    if json_out is not None:
        from chamelion_cli.io.atomic import atomic_write_text

        atomic_write_text(json_out, json.dumps(summary.to_dict(), indent=1) + "\n")
    table = Table(title="chamelion build-map", show_header=False)
    for name, value in summary.rows():
        table.add_row(name, value)
    skipped = getattr(sess, "skipped_no_pose", 0)
    if skipped:
        table.add_row("skipped (no pose)", str(skipped))
    console.print(table)
