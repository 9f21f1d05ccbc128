"""`chamelion augment`: compose pseudo-change training samples from one session, its map and object database."""

from __future__ import annotations

from pathlib import Path

import typer

from chamelion_cli.commands._common import PANEL_TRAIN
from chamelion_cli.commands._options import Poses, Topic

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
        force: bool = typer.Option(False, "--force", "-f", help="Replace an existing training directory."),
    ) -> None:
        from chamelion_cli.augment.cli_impl import run_augment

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
