"""The body of ``chamelion augment`` (kept out of the command module so ``--help`` stays light)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from chamelion_cli.errors import InputError, OutputExistsError
from chamelion_cli.io.atomic import atomic_dir

__all__ = ["parse_range", "run_augment"]


def parse_range(text: str, name: str) -> tuple[int, int]:
    """``"2-5"`` -> (2, 5); ``"3"`` -> (3, 3)."""
    try:
        parts = [int(v) for v in text.split("-")]
    except ValueError:
        raise InputError(f"{name} must look like 2-5 or 3, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or parts[0] < 0 or parts[1] < parts[0]:
        raise InputError(f"{name} must look like 2-5 (min <= max, both >= 0), got {text!r}")
    return parts[0], parts[1]


def _prepare_output(output: Path, force: bool) -> None:
    if output.exists():
        if not output.is_dir():
            raise OutputExistsError(f"{output} exists and is not a directory")
        if any(output.iterdir()):
            if not force:
                raise OutputExistsError(f"{output} exists and is not empty (use --force)")
            if not (output / "manifest.json").is_file() and not (output / "shards").is_dir():
                raise InputError(f"refusing to replace {output}: it is not a training directory")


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
    map_ground_share: float = 0.5,
    min_range: float = 3.0,
) -> dict[str, Any]:
    """Read the inputs, compose, write, and print the summary table; returns the manifest."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from chamelion_cli.augment.compose import ComposeConfig
    from chamelion_cli.augment.run import augment_session, templates_from_db
    from chamelion_cli.geometry.ground import make_ground_segmenter
    from chamelion_cli.io.pcd import read_pcd
    from chamelion_cli.io.session import open_session
    from chamelion_cli.mapping.object_db import load_object_db

    console = Console(stderr=True)
    pc = parse_range(pc_range, "--pc")
    nc = parse_range(nc_range, "--nc")
    if not 0.0 <= map_ground_share <= 1.0:
        raise InputError(f"--map-ground-share must be in [0, 1], got {map_ground_share}")
    if not 0.0 <= min_range < max_range:
        raise InputError(
            f"--place-min-range must be >= 0 and below --place-range ({max_range}), got {min_range}"
        )
    output = Path(output)
    _prepare_output(output, force)
    prior = read_pcd(map_path)
    db = load_object_db(objects)
    templates = templates_from_db(db, map_points=prior.points)
    kwargs: dict[str, Any] = {}
    if topic is not None:
        kwargs["topic"] = topic
    if poses is not None:
        kwargs["poses"] = poses
    sess = open_session(session, **kwargs)
    scans = [s for s in sess if s.pose is not None]
    if not scans:
        raise InputError(f"{session}: no scan has a pose")
    cfg = ComposeConfig(
        pc_per_sample=pc,
        nc_per_sample=nc,
        min_range=min_range,
        max_range=max_range,
        map_ground_share=map_ground_share,
    )
    segmenter = make_ground_segmenter(ground)
    source = {
        "session": str(session),
        "map": str(map_path),
        "objects": str(objects),
        "scans": len(scans),
        "ground": ground,
    }
    # Compose into a temporary sibling and rename: an interrupted run leaves no half-written set.
    with (
        atomic_dir(output, force=force, empty_ok=True) as tmp,
        Progress(
            TextColumn("composing"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
        ) as bar,
    ):
        task = bar.add_task("compose", total=samples)
        result = augment_session(
            scans,
            prior.points,
            templates,
            tmp,
            samples=samples,
            seed=seed,
            config=cfg,
            ground=segmenter,
            source=source,
            progress=lambda done, total: bar.update(task, completed=done),
        )
    c = result.counts
    table = Table(title=f"augment → {output}", show_header=True)
    table.add_column("item")
    table.add_column("value", justify="right")
    rows = [
        ("scans in session", len(scans)),
        ("objects usable / in database", f"{len(templates)} / {len(db)}"),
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
