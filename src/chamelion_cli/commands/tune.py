"""`chamelion tune`: choose a detector's decision thresholds, map-update bounds and fusion weights."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from chamelion_cli.commands._common import PANEL_TRAIN
from chamelion_cli.detect.detectors import DEFAULT_METHOD

HELP = """Choose a detector's decision thresholds, map-update bounds and evidence-fusion weights on labelled
scenarios.

Runs the detector (and the visibility detector it is fused with) once over session B of each
scenario, then replays the scan decision, the free-space gate and the log-odds map update for every
setting of a grid, in stages: tau_scan and tau_map alone, tau_change with tau_scan (mean IoU_PC),
tau_map with the observation bounds (mean map F1, static map kept), then the fusion weights. Prints
the tables and the values it recommends; --apply records them in the model's metadata
(training.recommended_thresholds), which `chamelion detect` uses by default. See docs/model-card.md.

A scenario is a folder as `chamelion simulate` writes it; --seeds simulates the tuning set (site and
office, 16/32/64-beam and solid-state sensors, one scenario each per seed) under --work.

[bold]Example[/bold]

  chamelion tune --seeds 201,202 --frames 40 --work tuning --model model.pt --apply
"""


def _seeds(text: str | None) -> list[int]:
    from chamelion_cli.errors import InputError

    if not text:
        return []
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise InputError(f"--seeds expects comma-separated integers, got {text!r}") from None
    if not seeds:
        raise InputError("--seeds is empty")
    return seeds


def register(app: typer.Typer) -> None:
    """Add the command to the app."""

    @app.command("tune", rich_help_panel=PANEL_TRAIN, help=HELP)
    def _cmd(
        scenarios: list[Path] = typer.Argument(
            None,
            help="Scenario folders (session_b/ and prior_map.pcd with ground truth).",
            show_default=False,
        ),
        seeds: str | None = typer.Option(
            None, "--seeds", help="Also simulate the tuning set for these seeds (e.g. 201,202,203)."
        ),
        frames: int = typer.Option(40, "--frames", help="With --seeds: frames per simulated session."),
        work: Path | None = typer.Option(
            None, "--work", help="With --seeds: folder of the simulated scenarios."
        ),
        method: str = typer.Option(DEFAULT_METHOD, "--method", help="Detector to tune."),
        model: Path | None = typer.Option(
            None, "--model", help="Weights for --method chamelion (default: the shipped model)."
        ),
        opt: list[str] = typer.Option([], "--opt", help="Detector option KEY=VALUE (repeatable)."),
        no_fusion: bool = typer.Option(
            False, "--no-fusion", help="Leave evidence fusion out (no stage 3; weights 0)."
        ),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the sweep's tables as JSON."),
        apply: bool = typer.Option(
            False, "--apply", help="Record the chosen values in --model's metadata (the model must be named)."
        ),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="Print only the chosen values."),
    ) -> None:
        from chamelion_cli.commands.detect import parse_opts
        from chamelion_cli.errors import InputError

        seed_list = _seeds(seeds)
        folders = list(scenarios or [])
        if not folders and not seed_list:
            raise InputError("give scenario folders or --seeds")
        if seed_list and work is None:
            raise InputError("--seeds needs --work (the folder for the simulated scenarios)")
        if frames < 1:
            raise InputError(f"--frames must be >= 1, got {frames}")
        if apply and (model is None or method != "chamelion"):
            raise InputError(
                "--apply writes a model's metadata: name it with --model (and --method chamelion)"
            )
        for folder in folders:
            if not folder.is_dir():
                raise InputError(f"{folder}: no such scenario folder")
        options: dict[str, Any] = dict(parse_opts(opt))
        if model is not None:
            options["model"] = str(model)
        if apply:
            from chamelion_cli.model.checkpoint import read_metadata

            assert model is not None
            read_metadata(model)  # a bad target fails now, not after the recording
        from chamelion_cli.detect.config import DetectConfig
        from chamelion_cli.detect.tune import record, tune, tuning_scenarios

        fusion = not no_fusion
        base = DetectConfig(method=method, options=options, fuse_scan=0.0, fuse_map=1.0 if fusion else 0.0)
        named = [(f.name, f) for f in folders]
        if seed_list:
            assert work is not None
            named += tuning_scenarios(work, seed_list, frames)
        recs = []
        for name, folder in named:
            recs.append(record(folder, base, fusion=fusion, name=name))
            if not quiet:
                typer.echo(f"recorded {name} ({len(recs[-1].frames)} frames)")
        what = [*(f.name for f in folders), *([f"--seeds {seeds} --frames {frames}"] if seed_list else [])]
        chosen_by = "chamelion tune " + " ".join([*what, *(["--no-fusion"] if no_fusion else [])])
        result = tune(recs, base, fusion=fusion, chosen_by=chosen_by)
        if not quiet:  # plain lines: markdown tables to paste, never wrapped
            typer.echo("\n".join(report_lines(result.sweep, fusion)))
        typer.echo("recommended: " + ", ".join(f"{k} {v:g}" for k, v in result.chosen.items()))
        if json_out is not None:
            import json

            from chamelion_cli.io.atomic import atomic_write_text

            atomic_write_text(json_out, json.dumps(result.sweep, indent=1) + "\n")
        if apply:
            from chamelion_cli.model.checkpoint import metadata_path, update_training_metadata

            assert model is not None
            update_training_metadata(
                model, {"recommended_thresholds": result.chosen, "threshold_sweep": result.sweep}
            )
            typer.echo(f"recorded in {metadata_path(model)}")


def _fmt(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return " / ".join(f"{v:g}" for v in value)
    return f"{value:g}"


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "",
        "| " + " | ".join(head) + " |",
        "|---|" + "---:|" * (len(head) - 1),
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def _grid(cells: dict[tuple[Any, Any], tuple[float, float]], row: str, col: str) -> list[str]:
    """A table of ``cells[(row, col)] = (score, other)``, rows and columns in their first order."""
    rows = list(dict.fromkeys(r for r, _ in cells))
    cols = list(dict.fromkeys(c for _, c in cells))
    body = [[_fmt(r), *(f"{cells[(r, c)][0]:.3f} ({cells[(r, c)][1]:.3f})" for c in cols)] for r in rows]
    return _table([row, *(f"{col} {_fmt(c)}" for c in cols)], body)


def report_lines(sweep: dict[str, Any], fusion: bool) -> list[str]:
    """The sweep's tables as markdown (score, with the second score in brackets)."""
    lines = ["", "Stage 1, the other threshold at its fallback, no bounds; counts pooled over the scenarios:"]
    lines += _table(
        ["tau", "IoU_PC (tau_scan)", "PR (tau_map)", "RR (tau_map)", "F1 (tau_map)"],
        [[f"{float(t):.1f}", *(f"{v:.3f}" for v in vals)] for t, vals in sweep["stage1"].items()],
    )
    lines += ["", "Stage 1b, mean IoU_PC over the scenarios (pooled in brackets):"]
    lines += _grid({(tc, ts): (m, p) for tc, ts, m, p in sweep["stage1b"]}, "tau_change", "tau_scan")
    lines += ["", "Stage 2, mean map F1 over the scenarios (mean PR in brackets):"]
    lines += _grid(
        {((lo, hi), tm): (f1, pr) for lo, hi, tm, f1, pr in sweep["stage2"]}, "obs bounds", "tau_map"
    )
    if fusion:
        for ts in dict.fromkeys(s for *_, s in sweep["stage3a"]):
            lines += ["", f"Stage 3a, evidence fusion, tau_scan {ts:g}: mean IoU_PC (pooled in brackets):"]
            cells = {(fs, tc): (m, p) for fs, tc, m, p, s in sweep["stage3a"] if s == ts}
            lines += _grid(cells, "fuse_scan", "tau_change")
        lines += [
            "",
            f"Stage 3b, evidence fusion, tau_map {sweep['tau_map']:g}: mean map F1 (mean PR in brackets):",
        ]
        lines += _grid(
            {(fm, (lo, hi)): (f1, pr) for fm, lo, hi, f1, pr in sweep["stage3b"]},
            "fuse_map",
            "bounds",
        )
    return [*lines, ""]
