"""`chamelion track`: one map of one place kept true over many sessions (a site directory)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from chamelion_cli.commands._common import PANEL_DETECT
from chamelion_cli.commands._options import PoseTopic, RayAddress, Topic, Workers, map_frame_option

HELP = """Keep one map of one place true over many sessions: build it, then detect and update per session.

[bold]chamelion track S1 S2 ... -o SITE[/bold] builds the prior map from S1 (as build-map does), then runs \
detect for each later session against the map the session before it left (aligning by itself when \
the poses do not fit), and writes SITE: site.json (the manifest), map_K.pcd + map_K.free.npz after \
every session, session_K/ (the detect run of session K), history.npz + history.csv (when each map \
voxel appeared and went), report.md with a bird's-eye picture per session (bev_K.png).

[bold]chamelion track SITE --add S_next[/bold] continues a site from its last map. Running the same \
command again resumes a run that was stopped: finished steps are kept, the one cut short is redone, \
and no map is ever half written. Layout: docs/data-contract.md, "Site directory".

[bold]Examples[/bold]

  chamelion track demo/session_a demo/session_b -o demo/site
  chamelion track demo/site --add demo/session_c
  chamelion track demo/site                   (resume after a stop)
  chamelion track a.bag b.bag --poses a.tum --poses b.tum -o site --method visibility
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("track", rich_help_panel=PANEL_DETECT, help=HELP)
    def _cmd(
        sessions: list[Path] = typer.Argument(
            ..., help="The sessions in order (with -o), or the site to continue (without)."
        ),
        output: Path | None = typer.Option(None, "--output", "-o", help="The site directory to make."),
        add: list[Path] = typer.Option([], "--add", help="A session to add to the site (repeatable)."),
        method: str | None = typer.Option(
            None, "--method", help="Detector of the later sessions. Default: detect's default."
        ),
        opt: list[str] = typer.Option([], "--opt", help="Detector option KEY=VALUE (repeatable)."),
        voxel: float | None = typer.Option(
            None, "--voxel", help="Voxel of the prior map and of the history (m). Default: build-map's."
        ),
        hd_removal: str | None = typer.Option(
            None, "--hd-removal", help="build-map's high-dynamic removal for the prior. Default: build-map's."
        ),
        free_voxel: float | None = typer.Option(
            None, "--free-voxel", help="Voxel of the prior's free space (m; 0: none). Default: build-map's."
        ),
        topic: Topic = None,
        poses: list[Path] = typer.Option(
            [], "--poses", help="Pose file (TUM or KITTI) per session of this call, in order (repeatable)."
        ),
        pose_topic: PoseTopic = None,
        map_frame: Annotated[
            str | None, map_frame_option("Frame of the maps and poses. Default: detect's.")
        ] = None,
        force: bool = typer.Option(
            False, "--force", "-f", help="Start the site over (replaces only a site: a folder with site.json)"
        ),
        workers: Workers = 1,
        ray_address: RayAddress = None,
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or summary."),
    ) -> None:
        run_track(**locals())


def run_track(
    sessions: list[Path],
    output: Path | None = None,
    add: list[Path] | None = None,
    method: str | None = None,
    opt: list[str] | None = None,
    voxel: float | None = None,
    hd_removal: str | None = None,
    free_voxel: float | None = None,
    topic: str | None = None,
    poses: list[Path] | None = None,
    pose_topic: str | None = None,
    map_frame: str | None = None,
    force: bool = False,
    workers: int = 1,
    ray_address: str | None = None,
    quiet: bool = False,
) -> None:
    """Body of ``chamelion track`` (heavy imports stay here so ``--help`` is instant)."""
    from rich.console import Console
    from rich.table import Table

    from chamelion_cli.commands.detect import parse_opts
    from chamelion_cli.errors import InputError
    from chamelion_cli.track import SessionInput, track

    add, poses = list(add or []), list(poses or [])
    if output is not None:
        if add:
            raise InputError("--add continues an existing site: `chamelion track SITE --add SESSION` (no -o)")
        site, new = output, sessions
    else:
        if len(sessions) != 1:
            raise InputError("give the site's sessions with -o SITE, or one site to continue (`track SITE`)")
        site, new = sessions[0], add
        if force:
            raise InputError("--force starts a site over: give its sessions again with -o SITE")
    if poses and len(poses) != len(new):
        raise InputError(f"--poses given {len(poses)} times for {len(new)} sessions: give one per session")
    console = Console(stderr=True, quiet=quiet)
    inputs = [
        SessionInput(s, topic=topic, poses=poses[i] if poses else None, pose_topic=pose_topic)
        for i, s in enumerate(new)
    ]
    given: dict[str, Any] = {
        "voxel": voxel,
        "hd_removal": hd_removal,
        "free_voxel": free_voxel,
        "method": method,
        "detect_options": parse_opts(opt) if opt else None,
        "map_frame": map_frame,
    }
    manifest = track(
        site,
        inputs,
        add=output is None,
        force=force,
        notice=lambda text: console.print(f"[bold]track:[/bold] {text}"),
        progress=not quiet,
        workers=workers,
        ray_address=ray_address,
        **given,
    )
    table = Table(title=f"chamelion track: {site}")
    for column in ("session", "input", "map points", "appeared", "removed", "scan PC points"):
        table.add_column(column, justify="left" if column == "input" else "right")
    for s in manifest.sessions:
        st = s.stats
        table.add_row(
            str(s.index),
            Path(s.input).name,
            *(f"{st[k]:,}" if k in st else "–" for k in ("map_points", "appeared", "removed", "num_pc")),
        )
    console.print(table)
    console.print(f"report: {Path(site) / 'report.md'}")
