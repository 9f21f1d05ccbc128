"""`chamelion detect`: detect positive/negative changes in a later session and update the prior map."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from chamelion_cli.commands._common import PANEL_DETECT
from chamelion_cli.commands._options import (
    MAP_FRAME,
    Poses,
    PoseTopic,
    RayAddress,
    Topic,
    Workers,
    map_frame_option,
)
from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors import DEFAULT_METHOD

if TYPE_CHECKING:
    from rich.console import Console

    from chamelion_cli.detect.rundir import RunSummary

HELP = """Detect positive/negative changes in a later session and update the prior map.

Streams the scans of SESSION, compares each with the prior map around the sensor, labels every scan \
point (0 static, 1 positive change, 255 not judged), folds the map-side evidence into a \
confidence-gated log-odds filter and writes RUN_DIR: an MCAP bag (annotated scans, updated map, /tf), \
map_updated.pcd, map_labels.pcd, frames.csv and run.json.

[bold]Example[/bold]

  chamelion detect demo/session_b --map demo/prior_map.pcd -o demo/run --method visibility
"""


def _d(name: str) -> object:
    """DetectConfig's default of ``name``, for the help text (the config is the only place of defaults)."""
    return DetectConfig.default(name)


def _rec(name: str) -> str:
    """Help text of a recommendable option's default."""
    return f"Default: the model's recommended value for chamelion, {_d(name):g} otherwise."


def _dflt(name: str) -> str:
    """Help text of an option's default."""
    return f"Default: {_d(name):g}."


def _opt(flag: str, text: str) -> Any:
    """An option that is None unless given (DetectConfig then keeps its default), with help ``text``."""
    return typer.Option(None, flag, help=text, show_default=False)


def parse_opts(items: list[str]) -> dict[str, str]:
    """``--opt KEY=VALUE`` items as a dict (dashes in keys become underscores); raises InputError."""
    from chamelion_cli.errors import InputError

    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--opt expects KEY=VALUE, got {item!r}")
        out[key.strip().replace("-", "_")] = value.strip()
    return out


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("detect", rich_help_panel=PANEL_DETECT, help=HELP)
    def _cmd(
        session: Path = typer.Argument(..., help="The later session: bag, rosbag2 dir, MCAP or scan folder."),
        map_path: Path = typer.Option(..., "--map", "-m", help="Prior map PCD (map frame)."),
        output: Path = typer.Option(..., "--output", "-o", help="Run directory to write."),
        method: str = typer.Option(DEFAULT_METHOD, "--method", help="Detector: occupancy, visibility, ..."),
        topic: Topic = None,
        poses: Poses = None,
        pose_topic: PoseTopic = None,
        map_frame: Annotated[str, map_frame_option("Frame of the prior map and poses.")] = MAP_FRAME,
        max_range: float | None = _opt(
            "--max-range", "Judge scan points and crop the map to this range (m). " + _dflt("max_range")
        ),
        min_range: float | None = _opt(
            "--min-range", "Scan points nearer than this are not judged (m). " + _dflt("min_range")
        ),
        tau_scan: float | None = _opt(
            "--tau-scan",
            "Scan point is a change iff p > tau-change and confidence < this. " + _rec("tau_scan"),
        ),
        tau_change: float | None = _opt(
            "--tau-change",
            "Scan point is a change iff p > this and confidence < tau-scan. " + _rec("tau_change"),
        ),
        tau_map: float | None = _opt(
            "--tau-map", "Map update uses observations with confidence > this. " + _rec("tau_map")
        ),
        model: Path | None = typer.Option(
            None, "--model", help="Weights for --method chamelion (default: the shipped model)."
        ),
        prior: float | None = _opt("--prior", "Prior P(gone) of a map point, in (0, 0.5]. " + _dflt("prior")),
        clamp_min: float | None = _opt("--clamp-min", "Lower log-odds bound. " + _dflt("clamp_min")),
        clamp_max: float | None = _opt("--clamp-max", "Upper log-odds bound. " + _dflt("clamp_max")),
        no_clamp: bool = typer.Option(False, "--no-clamp", help="Do not bound the log-odds."),
        obs_min: float | None = _opt(
            "--obs-min",
            "Clip each frame's P(gone) to at least this before the log-odds step. " + _rec("obs_min"),
        ),
        obs_max: float | None = _opt(
            "--obs-max", "Clip each frame's P(gone) to at most this. " + _rec("obs_max")
        ),
        fuse_scan: float | None = _opt(
            "--fuse-scan",
            "Evidence fusion: weight in [0, 1] of the visibility detector's P(change) in each "
            "scan point's P(change). " + _rec("fuse_scan"),
        ),
        fuse_map: float | None = _opt(
            "--fuse-map",
            "Evidence fusion: weight in [0, 10] of the visibility detector's map observations in "
            "the log-odds update. " + _rec("fuse_map"),
        ),
        fuse_map_range: float | None = _opt(
            "--fuse-map-range",
            "Evidence fusion: the visibility detector's map observations count only within this "
            "many metres of the sensor (0: no limit). " + _dflt("fuse_map_range"),
        ),
        free_space: Path | None = _opt(
            "--free-space",
            "The mapping session's free space (from build-map); a point is called new only where "
            "that session's rays passed. Default: the .free.npz beside the map when there is one.",
        ),
        no_free_space: bool = typer.Option(
            False, "--no-free-space", help="No free-space gate, even with a .free.npz beside the map."
        ),
        publish_every: int | None = _opt(
            "--publish-every",
            "Also publish the updated map every K scans (0: only at the end). "
            f"Default: {_d('publish_every')}.",
        ),
        insert: bool | None = typer.Option(
            None,
            "--insert/--no-insert",
            help="Grow the updated map with positive changes confirmed over several scans (best with "
            "--dynamic, so walkers stay out), or keep only the prior's points in map_updated.pcd. "
            f"Default: {'on' if _d('insert') else 'off'} (on in `chamelion track`).",
            show_default=False,
        ),
        dynamic: bool | None = typer.Option(
            None,
            "--dynamic/--no-dynamic",
            help="Flag moving things (walkers, vehicles) as 251, never as changes, and keep them out "
            f"of the map; or judge their points like any other. Default: {'on' if _d('dynamic') else 'off'}.",
            show_default=False,
        ),
        lookahead: int | None = typer.Option(
            None,
            "--lookahead",
            help="Scans held back to tell moving things (251) from static ones: each scan's labels come "
            f"out this many scans late. Default: {_d('lookahead')}.",
            show_default=False,
        ),
        keyframe: float | None = _opt(
            "--keyframe",
            "Run the detector only once the sensor has moved this far (m) since it last ran, or turned "
            f"{_d('keyframe_angle'):g} deg, or {_d('keyframe_interval'):g} s passed; the scans between take "
            "its results through the map frame (0: every scan). " + _dflt("keyframe_distance"),
        ),
        opt: list[str] = typer.Option([], "--opt", help="Detector option KEY=VALUE (repeatable)."),
        align: bool | None = typer.Option(
            None,
            "--align/--no-align",
            help="Align the session to the prior map first (see `chamelion align`), or use its poses as "
            "they are. Default (auto): align, with a notice, when the poses are missing or the first "
            "scans do not fit the map at them (off by more than a few cm or tenths of a degree).",
            show_default=False,
        ),
        initial_pose: str | None = typer.Option(
            None, "--initial-pose", help="With alignment: first scan's pose in the map, x,y,z,yaw (deg)."
        ),
        force: bool = typer.Option(
            False, "--force", "-f", help="Replace an earlier run directory (only that: one with run.json)."
        ),
        workers: Workers = 1,
        ray_address: RayAddress = None,
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar or summary."),
    ) -> None:
        from rich.console import Console

        from chamelion_cli.detect.config import DetectConfig
        from chamelion_cli.detect.pipeline import detect
        from chamelion_cli.errors import InputError

        def notice(text: str) -> None:
            Console(stderr=True, quiet=quiet, soft_wrap=True).print(f"[yellow]notice:[/yellow] {text}")

        if free_space is not None and no_free_space:
            raise InputError("--free-space and --no-free-space exclude each other")
        options: dict[str, object] = dict(parse_opts(opt))
        if model is not None:
            options["model"] = str(model)
        # Options not given keep DetectConfig's defaults (the recommendable ones: the detector's
        # recommended values, else the fallbacks).
        given: dict[str, Any] = {
            "max_range": max_range,
            "min_range": min_range,
            "tau_scan": tau_scan,
            "tau_change": tau_change,
            "tau_map": tau_map,
            "prior": prior,
            "clamp_min": clamp_min,
            "clamp_max": clamp_max,
            "obs_min": obs_min,
            "obs_max": obs_max,
            "fuse_scan": fuse_scan,
            "fuse_map": fuse_map,
            "fuse_map_range": fuse_map_range,
            "publish_every": publish_every,
            "lookahead": lookahead,
            "keyframe_distance": keyframe,
        }
        values = {k: v for k, v in given.items() if v is not None}
        if no_clamp:
            values["clamp_min"] = values["clamp_max"] = None
        if dynamic is not None:
            values["dynamic"] = dynamic
        if insert is not None:
            values["insert"] = insert
        config = DetectConfig(method=method, options=options, **values)
        summary = detect(
            session,
            map_path,
            output,
            config,
            topic=topic,
            poses=poses,
            pose_topic=pose_topic,
            map_frame=map_frame,
            force=force,
            progress=not quiet,
            align=align,
            initial_pose=initial_pose,
            notice=notice,
            free_space=False if no_free_space else free_space,
            workers=workers,
            ray_address=ray_address,
        )
        if not quiet:
            print_summary(Console(), summary)


def print_summary(console: Console, summary: RunSummary) -> None:
    """The end-of-run table."""
    from rich.table import Table

    s = summary
    table = Table(title=f"detect: {s.method} -> {s.run_dir}", show_header=False)
    table.add_column("what")
    table.add_column("value", justify="right")
    table.add_row("pose source", s.pose_source)
    table.add_row(
        "scans", f"{s.num_scans}" + (f" ({s.skipped_no_pose} skipped: no pose)" if s.skipped_no_pose else "")
    )
    if s.skipped_bad_pose:
        table.add_row("scans skipped: pose not finite or far from the map", f"{s.skipped_bad_pose:,}")
    table.add_row("scan points (judged)", f"{s.num_points:,} ({s.num_valid:,})")
    if any(s.local_origin):
        table.add_row("local origin (map frame)", ", ".join(f"{v:.0f}" for v in s.local_origin))
    for why, n in s.skipped_map_points.items():
        if n:
            table.add_row(f"map points skipped ({why.replace('_', ' ')})", f"{n:,}")
    table.add_row("positive-change points", f"{s.num_pc:,}")
    if s.free_space is not None:
        table.add_row("kept static: unseen when mapped", f"{s.num_pc_unseen:,}")
    table.add_row("map points observed", f"{s.num_map_observed:,} of {s.num_map_points:,}")
    table.add_row("map points removed", f"{s.num_removed:,}")
    table.add_row("speed", f"{s.scans_per_second:.1f} scans/s ({s.seconds:.1f} s)")
    n = max(s.num_scans, 1)
    stages = ", ".join(f"{k} {1000 * v / n:.1f}" for k, v in s.stage_seconds.items() if k != "prepare")
    table.add_row("ms per scan", stages)
    console.print(table)
