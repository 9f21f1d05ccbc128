"""`chamelion score-map`: score a built map's high-dynamic removal (SA, DA, AA) against a raw map."""

from __future__ import annotations

from pathlib import Path

import typer

from chamelion_cli.commands._common import PANEL_SCORE

HELP = """Score a built map's high-dynamic removal (SA, DA, AA) against a raw ground-truth map.

The raw map (all scans accumulated, with a per-point [bold]label[/bold]: 0 static, 251 high-dynamic, e.g.
simulate's prior_map_raw.pcd) is the ground truth. As in the DynamicMap Benchmark, SA is the
share of static ground truth kept in the built map, DA the share of high-dynamic ground truth
removed, AA = sqrt(SA x DA). By default the unit is the ground-truth voxel (the raw map binned at
[bold]--voxel[/bold], each voxel labelled by the majority of its points) and a voxel is kept when the built
map has a point in it (exact for build-map output at the same voxel size). \
[bold]--unit point[/bold] counts raw
points instead, and [bold]--match nn --radius R[/bold] is the benchmark's own nearest-neighbour rule, for maps
that are not on this voxel grid.

[bold]Examples[/bold]

  chamelion score-map demo/prior.pcd --raw demo/prior_map_raw.pcd
  chamelion score-map other_method.pcd --raw raw.pcd --unit point --match nn --radius 0.05
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("score-map", rich_help_panel=PANEL_SCORE, help=HELP)
    def _cmd(
        built: Path = typer.Argument(..., help="The built (cleaned) map, PCD."),
        raw: Path = typer.Option(
            ..., "--raw", help="Raw accumulated map with a ground-truth 'label' field, PCD."
        ),
        voxel: float = typer.Option(
            0.1, "--voxel", help="Voxel size of the ground-truth voxels / voxel match (m)."
        ),
        unit: str = typer.Option(
            "voxel", "--unit", help="Count ground-truth voxels or points: voxel or point."
        ),
        match: str = typer.Option(
            "voxel", "--match", help="Kept test: voxel (same voxel) or nn (within --radius)."
        ),
        radius: float | None = typer.Option(
            None, "--radius", help="Radius for --match nn (default: --voxel)."
        ),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the scores as JSON."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No table."),
    ) -> None:
        run_score_map(built, raw, voxel, unit, match, radius, json_out, quiet)


def run_score_map(
    built: Path,
    raw: Path,
    voxel: float = 0.1,
    unit: str = "voxel",
    match: str = "voxel",
    radius: float | None = None,
    json_out: Path | None = None,
    quiet: bool = False,
) -> None:
    """Body of ``chamelion score-map``."""
    import json

    from rich.console import Console
    from rich.table import Table

    from chamelion_cli.errors import InputError
    from chamelion_cli.io.atomic import atomic_write_text
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.score.map_cleaning import score_map_cleaning

    if unit not in ("voxel", "point"):
        raise InputError(f"unknown --unit {unit!r}: use voxel or point")
    if match not in ("voxel", "nn"):
        raise InputError(f"unknown --match {match!r}: use voxel or nn")
    if not voxel > 0:
        raise InputError(f"--voxel must be positive, got {voxel}")
    if radius is not None and not radius > 0:
        raise InputError(f"--radius must be positive, got {radius}")
    for path, what in ((built, "built map"), (raw, "raw map")):
        if not path.is_file():
            raise InputError(f"{what} not found: {path}")
    raw_map = read_pcd(raw)
    if "label" not in raw_map.fields:
        raise InputError(f"{raw} has no 'label' field: the raw map must carry the ground truth")
    built_map = read_pcd(built)
    score = score_map_cleaning(
        built_map.points,
        raw_map.points,
        raw_map.fields["label"],
        unit=unit,
        match=match,
        voxel=voxel,
        radius=radius,
    )
    if score.static_total == 0 and score.dynamic_total == 0:
        raise InputError(f"{raw} has no point labelled static (0, 1, 2) or high-dynamic (251)")
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(score.to_dict(), indent=1) + "\n")
    console = Console(quiet=quiet)
    what = "voxels" if unit == "voxel" else "points"
    table = Table(title=f"chamelion score-map ({what}, match {match} {score.tolerance:g} m)")
    for col in (
        "SA",
        "DA",
        "AA",
        "HA",
        f"static {what} kept",
        f"high-dynamic {what} removed",
        "built points",
    ):
        table.add_column(col, justify="right")

    def pct(v: float) -> str:
        return "n/a" if v != v else f"{100 * v:.2f} %"

    table.add_row(
        pct(score.sa),
        pct(score.da),
        pct(score.aa),
        pct(score.ha),
        f"{score.static_kept:,} / {score.static_total:,}",
        f"{score.dynamic_removed:,} / {score.dynamic_total:,}",
        f"{score.built_points:,}",
    )
    console.print(table)
