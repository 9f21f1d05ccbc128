"""`chamelion align`: localize a session in the prior map and write its poses (TUM)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from chamelion_cli.commands._common import PANEL_DETECT
from chamelion_cli.commands._options import Poses, PoseTopic, Topic

if TYPE_CHECKING:
    from collections.abc import Iterator

    import numpy as np

    from chamelion_cli.types import Scan

HELP = """Localize a session in the prior map and write its poses (TUM).

Odometry comes from the session's own poses (their increments: their frame may differ from the map's) \
or, when it has none or with [bold]--ignore-poses[/bold], from KISS-ICP. The first scans are placed in \
the map from [bold]--initial-pose[/bold], else from the session's first pose, else by global \
registration (FPFH + RANSAC); then every scan is refined against the map by robust point-to-plane ICP, \
falling back to odometry (and counting it) when the fit is poor or the correction jumps. A per-scan CSV \
report (fitness, RMSE, correction, fallback) is written beside the poses.

[bold]Examples[/bold]

  chamelion align demo/session_b --map demo/prior_map.pcd -o demo/poses_b_aligned.tum

  chamelion align my.bag --map prior.pcd -o aligned.tum --initial-pose 12.5,-3,0.2,90
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("align", rich_help_panel=PANEL_DETECT, help=HELP)
    def _cmd(
        session: Path = typer.Argument(..., help="Session: bag, bag directory, MCAP or scan folder."),
        map_path: Path = typer.Option(..., "--map", "-m", help="Prior map (PCD) in the map frame."),
        output: Path = typer.Option(..., "--output", "-o", help="Aligned poses, TUM file."),
        topic: Topic = None,
        poses: Poses = None,
        pose_topic: PoseTopic = None,
        ignore_poses: bool = typer.Option(
            False, "--ignore-poses", help="Ignore the session's poses: odometry + global alignment."
        ),
        initial_pose: str | None = typer.Option(
            None,
            "--initial-pose",
            help="First scan's pose in the map: x,y,z,yaw (degrees) or x,y,z,roll,pitch,yaw.",
        ),
        odometry: str = typer.Option("auto", "--odometry", help="auto, session, kiss-icp or open3d-gicp."),
        report: Path | None = typer.Option(
            None, "--report", help="Per-scan CSV report (default: OUTPUT with .csv suffix)."
        ),
        max_scans: int | None = typer.Option(None, "--max-scans", help="Align only the first N scans."),
        force: bool = typer.Option(
            False, "--force", "-f", help="Replace the poses and report of an earlier align (only those)."
        ),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar or summary."),
    ) -> None:
        run_align(
            session=session,
            map_path=map_path,
            output=output,
            topic=topic,
            poses=poses,
            pose_topic=pose_topic,
            ignore_poses=ignore_poses,
            initial_pose=initial_pose,
            odometry=odometry,
            report=report,
            max_scans=max_scans,
            force=force,
            quiet=quiet,
        )


def run_align(
    session: Path,
    map_path: Path,
    output: Path,
    topic: str | None = None,
    poses: Path | None = None,
    pose_topic: str | None = None,
    ignore_poses: bool = False,
    initial_pose: str | None = None,
    odometry: str = "auto",
    report: Path | None = None,
    max_scans: int | None = None,
    force: bool = False,
    quiet: bool = False,
) -> None:
    """Body of ``chamelion align`` (heavy imports stay here so ``--help`` is instant)."""
    import itertools

    import numpy as np
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from chamelion_cli.align import AlignConfig, MapIndex, align_session, parse_initial_pose
    from chamelion_cli.align.output import write_report, write_tum
    from chamelion_cli.errors import InputError
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.session import open_session

    console = Console(stderr=True, quiet=quiet)
    report = report if report is not None else output.with_suffix(".csv")
    _check_outputs(output, report, force=force, inputs=[session, map_path, poses])
    if odometry not in ("auto", "session", "kiss-icp", "open3d-gicp"):
        raise InputError(f"unknown --odometry {odometry!r}: use auto, session, kiss-icp or open3d-gicp")
    if ignore_poses and odometry == "session":
        raise InputError("--odometry session needs the session's poses; drop --ignore-poses")
    seed = parse_initial_pose(initial_pose) if initial_pose is not None else None
    if not map_path.exists():
        raise InputError(f"prior map not found: {map_path}")
    from chamelion_cli.geometry.local_frame import choose_origin, within_extent

    # Georeferenced maps: align in a local frame (the origin subtracted in float64), write map-frame
    # poses; an already-local map has origin 0 and the float32 points it always had.
    prior = read_pcd(map_path, points_dtype=np.float64)
    origin = choose_origin(prior.points)
    keep = within_extent(prior.points, origin)
    config = AlignConfig(odometry=odometry)
    with console.status("indexing the prior map"):
        index = MapIndex((prior.points[keep] - origin).astype(np.float32), voxel=config.map_voxel)
    if seed is not None:
        seed = seed.copy()
        seed[:3, 3] -= origin
    sess = open_session(session, topic=topic, poses=poses, pose_topic=pose_topic)
    scans: Iterator[Scan]
    if ignore_poses:
        scans = (_without_pose(s) for s in sess)
    else:
        scans = iter(sess)
    if max_scans is not None:
        scans = itertools.islice(scans, max_scans)
    scans = (_to_local(s, origin) for s in scans)
    total = getattr(sess, "num_messages", None)
    if max_scans is not None and total:
        total = min(total, max_scans)

    progress = Progress(
        TextColumn("aligning"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} scans"),
        TextColumn("{task.fields[rate]}"),
        TextColumn("fallbacks {task.fields[fallbacks]}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
        disable=quiet or not console.is_terminal,  # no stray lines on stderr when piped
    )
    state = {"n": 0, "fallbacks": 0, "t": 0.0}

    with progress:
        task = progress.add_task("align", total=total, rate="", fallbacks=0)

        def on_scan(row) -> None:
            state["n"] += 1
            state["fallbacks"] += int(row.fallback)
            state["t"] += row.seconds
            rate = f"{state['n'] / state['t']:.1f} scans/s" if state["t"] > 0 else ""
            progress.update(task, advance=1, rate=rate, fallbacks=state["fallbacks"])

        result = align_session(scans, index, initial_pose=seed, config=config, on_scan=on_scan)

    aligned = result.poses.copy()
    if np.any(origin):
        aligned[:, :3, 3] += origin
    write_tum(output, result.stamps_ns, aligned)
    write_report(report, result)

    table = Table(title="chamelion align", show_header=False)
    table.add_row("scans aligned", str(len(result)))
    table.add_row("odometry", result.odometry)
    init = result.initial
    table.add_row(
        "initial alignment", f"{init.method} (structure fitness {init.fitness:.0%}, {init.seconds:.1f} s)"
    )
    table.add_row(
        "fallbacks to odometry", f"{result.fallbacks} ({result.fallbacks / max(len(result), 1):.0%})"
    )
    table.add_row("median fitness", f"{np.median(result.fitness):.3f}")
    table.add_row(
        "correction median / max",
        f"{np.median(result.corrections[:, 0]):.3f} / {result.corrections[:, 0].max():.3f} m, "
        f"{np.median(result.corrections[:, 1]):.2f} / {result.corrections[:, 1].max():.2f} deg",
    )
    table.add_row("speed", f"{len(result) / max(result.seconds, 1e-9):.1f} scans/s")
    skipped = getattr(sess, "skipped_no_pose", 0)
    if skipped:
        table.add_row("skipped (no pose)", str(skipped))
    table.add_row("poses", str(output))
    table.add_row("report", str(report))
    console.print(table)


def _tum_file(path: Path) -> bool:
    """Whether ``path`` starts like a TUM pose file: its first data row is 8 numbers."""
    from chamelion_cli.io.atomic import read_head

    for line in read_head(path).decode("utf-8", "replace").splitlines():
        fields = line.split()
        if fields and not fields[0].startswith("#"):
            numbers = [float(v) for v in fields]  # ValueError: not a TUM row
            return len(numbers) == 8
    return False


def _align_report(path: Path) -> bool:
    """Whether ``path`` starts with the header of align's per-scan report."""
    from chamelion_cli.align.output import REPORT_COLUMNS
    from chamelion_cli.io.atomic import read_head

    return read_head(path).decode("utf-8", "replace").split("\n", 1)[0] == ",".join(REPORT_COLUMNS)


def _check_outputs(output: Path, report: Path, *, force: bool, inputs: list[Path | None]) -> None:
    """What ``align --force`` may replace: a previous TUM poses file and report, never an input."""
    from chamelion_cli.io.atomic import check_output, file_marker

    poses = file_marker("a TUM poses file", "no row of 8 numbers first", _tum_file)
    check_output(output, force=force, marker=poses, inputs=inputs)
    check_output(
        report,
        force=force,
        marker=file_marker("an align report", "no report header", _align_report),
        inputs=inputs,
    )


def _to_local(scan: Scan, origin: np.ndarray) -> Scan:
    """``scan`` with its pose minus ``origin`` (a pose that is not finite dropped: odometry predicts it)."""
    import numpy as np

    if scan.pose is None:
        return scan
    if not np.isfinite(scan.pose).all():
        scan.pose = None
    elif np.any(origin):
        pose = np.array(scan.pose, dtype=np.float64)
        pose[:3, 3] -= origin
        scan.pose = pose
    return scan


def _without_pose(scan: Scan) -> Scan:
    scan.pose = None
    return scan
