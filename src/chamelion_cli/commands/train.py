"""`chamelion train`: train the dual-head change network on augmented samples."""

from __future__ import annotations

from pathlib import Path

import typer

from chamelion_cli.commands._common import PANEL_TRAIN

HELP = """Train the dual-head change network on samples from `chamelion augment`.

Writes the best checkpoint by validation score to MODEL (.pt + .json metadata) and the resumable
training state to MODEL's stem + .last.pt. Runs on the CPU; uses CUDA when present (--device auto).

[bold]Example[/bold]

  chamelion train demo/train_a demo/train_b -o demo/model.pt --epochs 8
  chamelion train demo/train_a demo/train_b -o demo/model.pt --epochs 12 --resume
"""


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("train", rich_help_panel=PANEL_TRAIN, help=HELP)
    def _cmd(
        train_dirs: list[Path] = typer.Argument(
            ..., help="One or more training directories (`chamelion augment -o`)."
        ),
        output: Path = typer.Option(..., "--output", "-o", help="Model file to write (.pt)."),
        epochs: int = typer.Option(
            10, "--epochs", min=1, help="Epochs in total (a resumed run continues up to this)."
        ),
        epoch_size: int = typer.Option(
            0, "--epoch-size", min=0, help="Samples per epoch (0: all training samples)."
        ),
        lr: float = typer.Option(2e-3, "--lr", help="Adam learning rate."),
        alpha: float = typer.Option(0.5, "--alpha", help="Weight of the confidence loss."),
        voxel: float = typer.Option(0.2, "--voxel", help="Network voxel size (m)."),
        crop: float = typer.Option(
            12.0, "--crop", help="Half side of the training crop around the sensor (m)."
        ),
        widths: str = typer.Option("8,16,32,64", "--widths", help="Encoder widths, comma-separated."),
        init: Path = typer.Option(
            None, "--init", help="Start from this model's weights (fine-tuning; same architecture)."
        ),
        map_thin: int = typer.Option(
            0,
            "--map-thin",
            min=0,
            help="Thin the map in up to N random discs per sample (teaches that thinly mapped is not new).",
        ),
        map_holdout: int = typer.Option(
            0,
            "--map-holdout",
            min=0,
            help="Drop from each sample's map what only scans within K (0..N, random) of its own scan saw.",
        ),
        nc_carve: float = typer.Option(
            0.0,
            "--nc-carve",
            min=0.0,
            max=1.0,
            help="Probability that a map-inserted object has the map's floor under it removed"
            " (a real prior map has no floor beneath a standing object).",
        ),
        decoder_convs: str = typer.Option(
            "",
            "--decoder-convs",
            help="Convolutions per decoder stage, coarse to fine (2 residual block, 1 one conv, 0 a 1x1);"
            " default 2 everywhere (the authors' design).",
        ),
        select: str = typer.Option(
            "best", "--select", help="Model file holds the best validation epoch (best) or the last (last)."
        ),
        val_fraction: float = typer.Option(
            0.1, "--val-fraction", help="Share of samples held out for validation."
        ),
        seed: int = typer.Option(0, "--seed", help="Random seed (split, order, augmentation, init)."),
        device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
        threads: int = typer.Option(
            0, "--threads", min=0, help="CPU threads for torch (0: torch's default)."
        ),
        max_steps: int = typer.Option(
            0, "--max-steps", min=0, help="Stop after this many steps in total (0: none)."
        ),
        max_minutes: float = typer.Option(
            0.0, "--max-minutes", min=0.0, help="Stop this run after this long (0: none)."
        ),
        resume: bool = typer.Option(False, "--resume", help="Continue from MODEL's .last.pt training state."),
        force: bool = typer.Option(False, "--force", "-f", help="Overwrite an existing model file."),
    ) -> None:
        from chamelion_cli.model.train import run_train

        run_train(
            train_dirs=train_dirs,
            output=output,
            epochs=epochs,
            epoch_size=epoch_size,
            lr=lr,
            alpha=alpha,
            voxel=voxel,
            crop=crop,
            widths=widths,
            decoder_convs=decoder_convs,
            init=init,
            map_thin=map_thin,
            map_holdout=map_holdout,
            nc_carve=nc_carve,
            select=select,
            val_fraction=val_fraction,
            seed=seed,
            device=device,
            threads=threads,
            max_steps=max_steps,
            max_minutes=max_minutes,
            resume=resume,
            force=force,
        )
