"""`chamelion train`: train the dual-head change network on augmented samples."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from chamelion_cli.commands._common import PANEL_TRAIN
from chamelion_cli.errors import InputError, OutputExistsError

if TYPE_CHECKING:
    from chamelion_cli.model.trainer import TrainResult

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
        force: bool = typer.Option(
            False, "--force", "-f", help="Replace an earlier model and its training state (only those)."
        ),
    ) -> None:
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


def _int_list(text: str, flag: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{flag} must be comma-separated integers, got {text!r}") from None


def run_train(
    train_dirs: Sequence[Path],
    output: Path,
    epochs: int,
    epoch_size: int,
    lr: float,
    alpha: float,
    voxel: float,
    crop: float,
    widths: str,
    val_fraction: float,
    seed: int,
    device: str,
    threads: int,
    max_steps: int,
    max_minutes: float,
    resume: bool,
    force: bool,
    decoder_convs: str = "",
    init: Path | None = None,
    map_thin: int = 0,
    map_holdout: int = 0,
    select: str = "best",
    nc_carve: float = 0.0,
) -> TrainResult:
    """The body of ``chamelion train``: a progress bar with loss and samples/s, a table per epoch."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from chamelion_cli.model.examples import ExampleConfig
    from chamelion_cli.model.train_state import check_outputs, last_path
    from chamelion_cli.model.trainer import TrainConfig, train

    output = Path(output)
    if output.exists() and not (force or resume):
        raise OutputExistsError(f"{output} exists (use --force to overwrite or --resume to continue)")
    check_outputs(output, force=force or resume, inputs=[*train_dirs, init])
    w = _int_list(widths, "--widths")
    if not w or min(w) < 1:
        raise InputError(f"--widths must be positive integers, got {widths!r}")
    dconvs = _int_list(decoder_convs, "--decoder-convs") if decoder_convs else None
    if dconvs is not None and (len(dconvs) != len(w) or any(c not in (0, 1, 2) for c in dconvs)):
        raise InputError(f"--decoder-convs needs {len(w)} values, each 0, 1 or 2, got {decoder_convs!r}")
    if voxel <= 0 or crop <= 0:
        raise InputError("--voxel and --crop must be positive")
    if map_thin < 0:
        raise InputError("--map-thin must be >= 0")
    if map_holdout < 0:
        raise InputError("--map-holdout must be >= 0")
    if not 0.0 <= nc_carve <= 1.0:
        raise InputError(f"--nc-carve must be in [0, 1], got {nc_carve}")
    if select not in ("best", "last"):
        raise InputError(f"--select must be best or last, got {select!r}")
    if init is not None and not Path(init).is_file():
        raise InputError(f"--init: no checkpoint at {init}")
    if not 0.0 <= val_fraction < 1.0:
        raise InputError("--val-fraction must be in [0, 1)")
    cfg = TrainConfig(
        epochs=epochs,
        epoch_size=epoch_size,
        lr=lr,
        alpha=alpha,
        val_fraction=val_fraction,
        seed=seed,
        device=device,
        threads=threads,
        widths=w,
        decoder_convs=dconvs,
        init=str(init) if init is not None else "",
        max_steps=max_steps,
        max_minutes=max_minutes,
        select=select,
        example=ExampleConfig(
            voxel=voxel, crop=crop, map_thin_regions=map_thin, map_holdout=map_holdout, nc_carve=nc_carve
        ),
    )
    console = Console(stderr=True)
    table = Table(title=f"train → {output}")
    for col in ("epoch", "step", "loss", "IoU_PC", "PR", "RR", "F1", "time"):
        table.add_column(col, justify="right")
    with Progress(
        TextColumn("epoch {task.fields[epoch]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn(
            "loss {task.fields[loss]:.4f}  {task.fields[rate]:.2f} samples/s  step {task.fields[step]}"
        ),
        TimeElapsedColumn(),
        console=console,
    ) as bar:
        task = bar.add_task("train", total=None, epoch=0, loss=0.0, rate=0.0, step=0)

        def on(ev: dict[str, Any]) -> None:
            if ev["event"] == "step":
                if not console.is_terminal and ev["step"] % 25 == 0:
                    # No live bar in a log file: a plain line now and then instead.
                    console.print(
                        f"step {ev['step']} epoch {ev['epoch'] + 1} {ev['done']}/{ev['total']} "
                        f"loss {ev['loss']:.4f} (cls {ev['cls']:.4f} conf {ev['conf']:.4f}) "
                        f"{ev['samples_per_s']:.2f} samples/s"
                    )
                bar.update(
                    task,
                    completed=ev["done"],
                    total=ev["total"],
                    epoch=ev["epoch"] + 1,
                    loss=ev["loss"],
                    rate=ev["samples_per_s"],
                    step=ev["step"],
                )
            else:
                table.add_row(
                    str(ev["epoch"] + 1),
                    str(ev["step"]),
                    f"{ev['loss']:.4f}" if ev["loss"] is not None else "-",
                    f"{ev['iou_pc']:.3f}",
                    f"{ev['pr']:.3f}",
                    f"{ev['rr']:.3f}",
                    f"{ev['f1']:.3f}",
                    f"{ev['seconds']:.0f} s",
                )
                bar.console.print(
                    f"epoch {ev['epoch'] + 1}: loss {ev['loss'] or 0:.4f}  IoU_PC {ev['iou_pc']:.3f}  "
                    f"PR {ev['pr']:.3f}  RR {ev['rr']:.3f}  F1 {ev['f1']:.3f}"
                )

        result = train(train_dirs, output, cfg, resume=resume, progress=on)
    Console().print(table)
    b = result.best
    Console().print(
        f"best: epoch {b.get('epoch', 0) + 1}, IoU_PC {b.get('iou_pc', 0):.3f}, F1 {b.get('f1', 0):.3f} "
        f"→ {output}; "
        f"resumable state: {last_path(output)} ({result.steps} steps, {result.seconds / 60:.1f} min)"
    )
    return result
