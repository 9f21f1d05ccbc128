"""`chamelion simulate`: generate a synthetic two-session scenario with ground-truth change labels."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import typer

from chamelion_cli.commands._common import PANEL_SIMULATE
from chamelion_cli.errors import InputError

HELP = """Generate a synthetic two-session scenario with ground-truth change labels.

Writes OUT_DIR/session_a and session_b (rosbag2 MCAP: /lidar/points with x y z intensity label,
/odom, /tf), prior_map.pcd (session A's static map, label 0 or 2), prior_map_raw.pcd (with 251
on pedestrians), true poses as TUM files and scenario.json. The same arguments give the same
points bit for bit.

[bold]Examples[/bold]

  chamelion simulate demo --scene site --frames 40
  chamelion simulate lab --scene office --sensor livox --pose-noise 1
  chamelion simulate train_a --single-session --frames 200 --seed 7
  chamelion simulate chain --sessions 5 --own-frames --frames 100

With --sessions N (3 or more) one scene evolves over N sessions: OUT_DIR/session_1 .. session_N
(labels relative to the session before), world_K.pcd (session K's true static world), poses_K.tum;
see docs/simulate.md.
"""


def _check_sessions(
    sessions: int, own_frames: bool, pose_noise: float, single: bool, frames_b: int | None
) -> None:
    """One-line errors for options the chosen layout does not take."""
    from chamelion_cli.sim.sessions import MAX_SESSIONS

    if not (2 <= sessions <= MAX_SESSIONS):
        raise InputError(f"--sessions must be between 2 and {MAX_SESSIONS}, got {sessions}")
    if sessions == 2 and own_frames:
        raise InputError("--own-frames needs --sessions 3 or more (two sessions: use --pose-noise)")
    if sessions > 2:
        if pose_noise > 0:
            raise InputError("--pose-noise is for two sessions; with --sessions N use --own-frames")
        if single:
            raise InputError("--single-session and --sessions N exclude each other")
        if frames_b is not None:
            raise InputError("--frames-b is for two sessions; with --sessions N every session has --frames")


def _parse_mix(text: str) -> tuple[float, float, float]:
    parts = [p for p in text.replace(":", ",").split(",") if p.strip()]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(f"--mix takes three numbers ADDED,REMOVED,MOVED, got {text!r}") from None
    if len(vals) != 3 or any(v < 0 for v in vals) or sum(vals) <= 0:
        raise InputError(f"--mix takes three non-negative weights ADDED,REMOVED,MOVED, got {text!r}")
    return vals


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("simulate", rich_help_panel=PANEL_SIMULATE, help=HELP)
    def _cmd(
        out_dir: Path = typer.Argument(..., help="Output directory (created; must be empty unless --force)."),
        scene: str = typer.Option(
            "site", "--scene", help="Scene family: site (construction site) or office."
        ),
        sensor: str = typer.Option(
            "os1-32", "--sensor", help="vlp16, os1-32, hdl32, vlp32, os1-64, hdl64, livox, livox-avia."
        ),
        seed: int = typer.Option(0, "--seed", help="Random seed: same seed and options, same data."),
        frames: int = typer.Option(60, "--frames", help="Scans per session (10 Hz)."),
        frames_b: int | None = typer.Option(
            None, "--frames-b", help="Scans of session B (default: --frames)."
        ),
        pose_noise: float = typer.Option(
            0.0,
            "--pose-noise",
            help="Perturb session B's published poses; level 1 = 0.05 m, 1 deg roll/pitch, 2 deg yaw.",
        ),
        single_session: bool = typer.Option(
            False, "--single-session", help="Write only session A (input for build-map and augment)."
        ),
        changes: int = typer.Option(8, "--changes", help="Number of object changes between the sessions."),
        mix: str = typer.Option("0.4,0.4,0.2", "--mix", help="Weights of added,removed,moved changes."),
        pedestrians: int | None = typer.Option(
            None, "--pedestrians", help="Pedestrians per session (site 4, office 3)."
        ),
        vehicles: int | None = typer.Option(
            None, "--vehicles", help="Vehicles per session (site only; default 1)."
        ),
        platform: str | None = typer.Option(
            None,
            "--platform",
            help="walk (1.3 m/s, sensor at 1.8 m) or drive (4 m/s, 2 m); default by scene.",
        ),
        size: str = typer.Option("small", "--size", help="small or large layout."),
        voxel: float = typer.Option(0.1, "--voxel", help="Prior-map voxel size in metres."),
        sessions: int = typer.Option(
            2, "--sessions", help="Sessions of one evolving scene (2: session_a/session_b; 3+: session_1..N)."
        ),
        own_frames: bool = typer.Option(
            False,
            "--own-frames",
            help="Sessions 2..N publish poses in their own odometry frame (--sessions 3+).",
        ),
        force: bool = typer.Option(
            False, "--force", help="Replace an earlier scenario at OUT_DIR (only that)."
        ),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar or summary table."),
    ) -> None:
        import functools

        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TaskID,
            TextColumn,
            TimeRemainingColumn,
        )
        from rich.table import Table

        from chamelion_cli.sim.chain_writer import simulate_chain
        from chamelion_cli.sim.writer import simulate_scenario

        mix_w = _parse_mix(mix)
        _check_sessions(sessions, own_frames, pose_noise, single_session, frames_b)
        console = Console(stderr=True)
        simulate: Callable[..., dict]
        if sessions > 2:
            simulate = functools.partial(
                simulate_chain, out_dir, sessions,
                scene=scene, sensor=sensor, seed=seed, frames=frames, changes=changes, mix=mix_w,
                pedestrians=pedestrians, vehicles=vehicles, platform=platform, size=size, voxel=voxel,
                own_frames=own_frames, force=force,
            )  # fmt: skip
        else:
            simulate = functools.partial(
                simulate_scenario, out_dir,
                scene=scene, sensor=sensor, seed=seed, frames=frames, frames_b=frames_b,
                pose_noise=pose_noise, single_session=single_session, changes=changes, mix=mix_w,
                pedestrians=pedestrians, vehicles=vehicles, platform=platform, size=size, voxel=voxel,
                force=force,
            )  # fmt: skip
        if quiet:
            summary = simulate()
        else:
            bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("scans"),
                TimeRemainingColumn(),
                console=console,
                transient=False,
            )
            tasks: dict[str, TaskID] = {}

            def on_progress(stage: str, done: int, total: int) -> None:
                # started on the first frame, so option errors print without a stray bar
                if not tasks:
                    bar.start()
                if stage not in tasks:
                    tasks[stage] = bar.add_task(stage, total=total)
                bar.update(tasks[stage], completed=done)

            try:
                summary = simulate(progress=on_progress)
            finally:
                if tasks:
                    bar.stop()
        if quiet:
            return
        if sessions > 2:
            _print_chain(out_dir, summary)
            return
        table = Table(title=f"chamelion simulate -> {out_dir}", show_header=True, header_style="bold")
        table.add_column("item")
        table.add_column("value", justify="right")
        sens = summary["sensor"]
        table.add_row("scene / sensor / seed", f"{summary['scene']} / {sens['name']} / {summary['seed']}")
        table.add_row("frames", ", ".join(f"{k.upper()}: {v}" for k, v in summary["frames"].items()))
        ch = summary["changes"]
        table.add_row(
            "changes (added / removed / moved)",
            f"{len(ch['added'])} / {len(ch['removed'])} / {len(ch['moved'])}",
        )
        names = {"0": "static", "1": "positive", "2": "negative", "251": "high-dynamic"}
        for key, counts in summary["labels"].items():
            text = "  ".join(f"{names.get(k, k)} {v:,}" for k, v in counts.items())
            table.add_row(f"points {key}", text)
        if summary["pose_noise"]["level"] > 0:
            table.add_row("pose noise level (session B published)", str(summary["pose_noise"]["level"]))
        if summary.get("scans_per_s"):
            table.add_row("speed", f"{summary['scans_per_s']:.1f} scans/s")
        Console().print(table)


def _print_chain(out_dir: Path, summary: dict) -> None:
    """The summary table of a multi-session scenario: per session its changes and labelled points."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"chamelion simulate -> {out_dir}", show_header=True, header_style="bold")
    for col in ("session", "scans", "added / removed / moved", "new (1)", "static (0)", "high-dyn. (251)"):
        table.add_column(col, justify="right")
    changes = {c["to_session"]: c for c in summary["changes"]}
    for rec in summary["sessions"]:
        ch = changes.get(rec["index"])
        text = f"{len(ch['added'])} / {len(ch['removed'])} / {len(ch['moved'])}" if ch else "-"
        lab = rec["labels"]
        counts = (f"{lab.get(c, 0):,}" for c in ("1", "0", "251"))
        table.add_row(str(rec["index"]), str(rec["frames"]), text, *counts)
    Console().print(table)
