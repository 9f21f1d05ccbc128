"""`chamelion info`: show what a bag, bag directory, MCAP, scan folder, PCD map or KITTI scan holds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from chamelion_cli.commands._common import PANEL_INSPECT
from chamelion_cli.commands._options import MAP_FRAME, map_frame_option, poses_option, topic_option

HELP = """Show what a bag, bag directory, MCAP, scan folder, PCD map or KITTI scan holds: topics,
clouds, fields, pose sources.

Like `ros2 bag info`, for what chamelion needs: duration and messages per topic; for each
PointCloud2 topic its frame, fields (name, type, count), points per message (min/median/max) and
whether a ground-truth `label` field exists; the pose sources found (odometry / pose topics, tf
chains) and which one `detect` / `build-map` would pick by themselves.

A single KITTI `.bin` scan shows its points and the folder it belongs to; a KITTI sequence folder
(`velodyne/` beside `poses.txt`) shows its scans, the pose file found, and how to read it.

[bold]Examples[/bold]

  chamelion info drive.bag
  chamelion info rosbag2_dir --topic /points --json
  chamelion info kitti_seq/ --poses poses.txt
  chamelion info sequences/00/velodyne/000000.bin
  chamelion info prior.pcd
"""


def _time(ns: int | None) -> str:
    if ns is None:
        return "-"
    import datetime as dt

    t = dt.datetime.fromtimestamp(ns / 1e9, tz=dt.timezone.utc)
    return f"{t:%Y-%m-%d %H:%M:%S}.{(ns % 10**9) // 10**6:03d} UTC ({ns / 1e9:.3f})"


def _fields(fields: list[dict[str, Any]]) -> str:  # one line, for the PCD summary
    return ", ".join(
        f"{f['name']}:{f['type']}" + (f"[{f['count']}]" if f["count"] > 1 else "") for f in fields
    )


def render(info: dict[str, Any]) -> None:
    """Print ``info`` (from :func:`chamelion_cli.io.inspect.inspect_path`) as rich tables."""
    from rich.console import Console
    from rich.table import Table

    console = Console(soft_wrap=False)
    console.print(f"[bold]{info['path']}[/bold]  ({info['container']})")
    if "points" in info:  # a PCD map
        console.print(f"points: {info['points']:,} ({info['finite_points']:,} finite)")
        console.print(f"fields: {_fields(info['fields'])}")
        if info["bounds_min"] is not None:
            console.print(f"bounds: {info['bounds_min']} .. {info['bounds_max']}")
        if info["ground_truth_labels"]:
            console.print(f"ground-truth label counts: {info['label_counts']}")
        else:
            console.print("ground-truth labels: no `label` field")
        if "scan_folder" in info:  # one KITTI scan: the commands read the folder it lies in
            sf = info["scan_folder"]
            # paths and commands unwrapped, so that they can be copied
            folder = f"one of {sf['scans']:,} .bin scans in {sf['folder']}"
            console.print(folder, markup=False, soft_wrap=True)
            console.print(f"pose file: {sf['pose_file'] or 'none found'}", markup=False, soft_wrap=True)
            console.print(f"read the scans as: {sf['read_as']}", markup=False, soft_wrap=True)
        return
    if info.get("stamps_from") == "synthetic":
        console.print("stamps: none in the folder (synthetic, 10 Hz from 0; add times.txt for real ones)")
    else:
        console.print(f"start: {_time(info['start_ns'])}")
        console.print(f"end:   {_time(info['end_ns'])}")
    console.print(f"duration: {info['duration_s']:.3f} s   messages: {info['messages']:,}")
    if info.get("stamps_from") not in (None, "synthetic"):
        console.print(f"stamps from: {info['stamps_from']}")
    if info["topics"]:
        t = Table(title="Topics", title_justify="left")
        t.add_column("topic")
        t.add_column("type")
        t.add_column("messages", justify="right")
        for row in info["topics"]:
            t.add_row(row["topic"], row["type"], f"{row['messages']:,}")
        console.print(t)
    for pc in info["point_clouds"]:
        st = pc["points_per_message"]
        t = Table(
            title=f"Point cloud {pc['topic'] or '(scan files)'}", title_justify="left", show_header=False
        )
        t.add_column("key", style="bold")
        t.add_column("value")
        t.add_row(
            "frame",
            pc["frame_id"]
            + ("" if len(pc.get("frames", {})) <= 1 else f" (also {', '.join(list(pc['frames'])[1:])})"),
        )
        t.add_row(
            "messages",
            f"{pc['messages']:,}" + ("" if pc.get("rate_hz") is None else f" at {pc['rate_hz']:.2f} Hz"),
        )
        t.add_row("points per message", f"min {st['min']:,}  median {st['median']:,}  max {st['max']:,}")
        t.add_row(
            "ground-truth labels",
            f"yes (`label` {pc['label_type']})" if pc["ground_truth_labels"] else "no `label` field",
        )
        flags = [
            n for n, on in (("organized", pc.get("organized")), ("big-endian", pc.get("big_endian"))) if on
        ]
        if flags:
            t.add_row("layout", ", ".join(flags))
        console.print(t)
        ft = Table(title_justify="left")
        ft.add_column("field")
        ft.add_column("type")
        ft.add_column("count", justify="right")
        for f in pc["fields"]:
            ft.add_row(f["name"], f["type"], str(f["count"]))
        console.print(ft)
    if info["pose_topics"]:
        t = Table(title="Pose topics", title_justify="left")
        for col in ("topic", "type", "msgs", "frames", "time range (s)"):
            t.add_column(col)
        for p in info["pose_topics"]:
            rng = (
                "-"
                if p["first_stamp_ns"] is None
                else f"{p['first_stamp_ns'] / 1e9:.3f} .. {p['last_stamp_ns'] / 1e9:.3f}"
            )
            t.add_row(
                p["topic"],
                p["type"].split("/")[-1],
                f"{p['messages']:,}",
                f"{p['frame_id']} -> {p['child_frame_id'] or '?'}",
                rng,
            )
        console.print(t)
    if info["tf"]:
        console.print(f"[bold]tf[/bold] ({', '.join(info['tf']['topics'])}):")
        for chain in info["tf"]["chains"]:
            console.print(f"  {chain}")
    for pc in info["point_clouds"]:
        pose = pc["poses"]
        name = pc["topic"] or "scans"
        if pose["source"] and pose["source"] != "none":
            console.print(f"poses for {name}: {pose['source']}")
        else:
            console.print(f"poses for {name}: none ({pose['reason']})")
    if "kitti" in info:
        k = info["kitti"]
        console.print(f"pose file: {k['pose_file'] or 'none found'}", markup=False, soft_wrap=True)
        for key, what in (("times", "scan times"), ("calib", "calibration"), ("labels", "labels")):
            if k[key]:
                console.print(f"{what}: {k[key]}", markup=False, soft_wrap=True)
        console.print(f"read the scans as: {k['read_as']}", markup=False, soft_wrap=True)
    if info["metadata"]:
        console.print("metadata:")
        for k, v in info["metadata"].items():
            short = v if len(v) <= 100 else v[:97] + "..."
            console.print(f"  {k}: {short}", markup=False)


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("info", rich_help_panel=PANEL_INSPECT, help=HELP)
    def _cmd(
        path: Path = typer.Argument(
            ...,
            help="A .bag, .mcap, rosbag2 directory, split-bag directory, scan folder, .pcd, KITTI .bin "
            "or KITTI sequence folder.",
        ),
        topic: Annotated[str | None, topic_option("Only this PointCloud2 topic.")] = None,
        poses: Annotated[
            Path | None, poses_option("Check a TUM / KITTI poses file against the scans.")
        ] = None,
        map_frame: Annotated[str, map_frame_option("Map frame for /tf chains.")] = MAP_FRAME,
        as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON instead of tables."),
    ) -> None:
        from chamelion_cli.io.inspect import inspect_path

        info = inspect_path(path, topic=topic, map_frame=map_frame, poses=poses)
        if as_json:
            import json

            typer.echo(json.dumps(info, indent=2))
        else:
            render(info)
