"""score.json, report.md with pictures, the comparison table, and their terminal tables.

Pictures (matplotlib, Agg backend, imported only here): per-frame IoU_PC over time; a bird's-eye
image of the prior map coloured by outcome (kept static, true removal, false removal, missed
removal); one of accumulated scan points (true / false / missed positive changes over static grey)
— the paper's qualitative figures. Every file is written atomically (temp file, then rename).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.io.atomic import atomic_path
from chamelion_cli.io.write_errors import make_parent
from chamelion_cli.score.compare import MAP_OUTCOMES, SCAN_OUTCOMES, RunScore

__all__ = [
    "comparison_markdown",
    "print_comparison",
    "print_score",
    "write_comparison",
    "write_report",
]

_MAP_COLORS = {0: "#b4b4b4", 1: "#1a9850", 2: "#d73027", 3: "#4575b4", 4: "#e0e0e0"}
_SCAN_COLORS = {0: "#c8c8c8", 1: "#1a9850", 2: "#d73027", 3: "#4575b4"}


def _atomic(path: Path, write: Callable[[Path], object]) -> Path:
    make_parent(path)  # a file or a refusing folder in the way: one line, exit 2
    # The temporary name keeps the target's suffix: matplotlib picks its format from it.
    with atomic_path(path, suffix=path.suffix) as tmp:
        write(tmp)
    return path


def _write_text(path: Path, text: str) -> Path:
    return _atomic(path, lambda p: p.write_text(text))


def _fmt(x: float, pct: bool = True) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{100 * x:.1f}" if pct else f"{x:.1f}"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_iou(score: RunScore, path: Path) -> None:
    plt = _pyplot()
    idx = [f["index"] for f in score.frames]
    iou = [np.nan if f["iou"] is None else f["iou"] for f in score.frames]
    fig, ax = plt.subplots(figsize=(8, 3), dpi=110)
    ax.plot(idx, iou, ".-", color="#1a9850", lw=1, ms=3, label="per frame")
    ax.axhline(score.scan.iou, color="k", ls="--", lw=1, label=f"micro average {_fmt(score.scan.iou)} %")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("scan index")
    ax.set_ylabel("IoU$_{PC}$")
    ax.set_title(f"{score.method}: scan-wise IoU of positive changes (NaN: no change in frame)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    _atomic(path, lambda p: fig.savefig(p, format="png"))
    plt.close(fig)


def _plot_bev(
    xy: np.ndarray, outcome: np.ndarray, names: dict[int, str], colors: dict[int, str], title: str, path: Path
) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7), dpi=120)
    # background classes first so the interesting ones are drawn on top
    # background classes first, then errors, then the true outcomes on top (they overlap the errors
    # where an object was detected in some frames and missed in others)
    for code in sorted(names, key=lambda c: (c not in (0, 4), -c)):
        sel = outcome == code
        if not sel.any():
            continue
        big = code not in (0, 4)
        ax.scatter(
            xy[sel, 0],
            xy[sel, 1],
            s=1.5 if big else 0.3,
            alpha=0.8 if big else 1.0,
            c=colors[code],
            linewidths=0,
            label=f"{names[code]} ({int(sel.sum()):,})",
            rasterized=True,
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=7, markerscale=6)
    fig.tight_layout()
    _atomic(path, lambda p: fig.savefig(p, format="png"))
    plt.close(fig)


def write_report(score: RunScore, out_dir: str | os.PathLike[str], plots: bool = True) -> dict[str, Path]:
    """Write score.json, report.md and (with ``plots``) the pictures into ``out_dir``."""
    out = Path(out_dir)
    written: dict[str, Path] = {}
    written["score.json"] = _write_text(out / "score.json", json.dumps(score.to_dict(), indent=2) + "\n")
    images: list[tuple[str, str]] = []
    if plots:
        _plot_iou(score, out / "iou_per_frame.png")
        images.append(("Scan-wise IoU_PC per frame", "iou_per_frame.png"))
        if score.map_xy is not None and score.map_outcome is not None:
            _plot_bev(
                score.map_xy,
                score.map_outcome,
                MAP_OUTCOMES,
                _MAP_COLORS,
                f"{score.method}: prior map by outcome",
                out / "map_bev.png",
            )
            images.append(("Prior map by outcome (bird's eye)", "map_bev.png"))
        if score.scan_xy is not None and score.scan_outcome is not None:
            _plot_bev(
                score.scan_xy,
                score.scan_outcome,
                SCAN_OUTCOMES,
                _SCAN_COLORS,
                f"{score.method}: accumulated scan points",
                out / "scans_bev.png",
            )
            images.append(("Accumulated scan points (bird's eye, static subsampled)", "scans_bev.png"))
        for _, name in images:
            written[name] = out / name
    written["report.md"] = _write_text(out / "report.md", _report_markdown(score, images))
    return written


def _report_markdown(score: RunScore, images: list[tuple[str, str]]) -> str:
    s, m = score.scan, score.map
    lines = [
        f"# Change detection report: `{score.method}`",
        "",
        f"Run: `{score.run_dir}` — {len(score.frames)} scans scored"
        + (
            f", {score.missing_frames} without prediction (counted as all static)"
            if score.missing_frames
            else ""
        )
        + ".",
        "",
        "| Scan IoU_PC | PC precision | PC recall | Map PR | Map RR | Map F1 |",
        "|---:|---:|---:|---:|---:|---:|",
        f"| {_fmt(s.iou)} | {_fmt(s.precision)} | {_fmt(s.recall)} "
        f"| {_fmt(m.pr)} | {_fmt(m.rr)} | {_fmt(m.f1)} |",
        "",
        f"Map ground truth: {score.map_gt}." if score.map_gt else "",
        "",
        "All values in %. IoU_PC = TC/(TC+FC+FS) summed over all frames, over scan points with ground truth",
        "0 or 1 (prediction 255 counts as static). PR/RR over prior-map points with ground truth 0 or 2.",
        "",
        "| counts | value |",
        "|---|---:|",
        f"| true / false / missed change points | {s.tc:,} / {s.fc:,} / {s.fs:,} |",
        f"| scan points left out (unlabelled GT) | {s.ignored:,} |",
        f"| map: kept static / false removals | {m.kept_static:,} / {m.removed_static:,} |",
        f"| map: true removals / missed removals | {m.removed_nc:,} / {m.kept_nc:,} |",
        f"| map points left out (unlabelled GT) | {m.ignored:,} |",
    ]
    if score.timings:
        lines += ["", "| timing | value |", "|---|---:|"]
        for k, v in score.timings.items():
            lines.append(
                f"| {k.replace('_', ' ')} | {_fmt(v, pct=False) if 'ms' in k or 'per' in k else v} |"
            )
    for title, name in images:
        lines += ["", f"## {title}", "", f"![{title}]({name})"]
    return "\n".join(lines) + "\n"


def comparison_markdown(scores: list[RunScore]) -> str:
    """One table across runs, like the paper's Tables II–III."""
    lines = [
        "| Method | Run | Scan IoU_PC | PC precision | PC recall | Map PR | Map RR | Map F1 | scans/s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for sc in scores:
        h = sc.headline()
        lines.append(
            f"| {sc.method} | `{sc.run_dir.name}` | {_fmt(h['iou_pc'])} | {_fmt(h['precision_pc'])} | "
            f"{_fmt(h['recall_pc'])} | {_fmt(h['pr'])} | {_fmt(h['rr'])} | {_fmt(h['f1'])} | "
            f"{_fmt(h['scans_per_second'], pct=False)} |"
        )
    return "\n".join(lines) + "\n"


def write_comparison(scores: list[RunScore], out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """comparison.md and comparison.json in ``out_dir``."""
    out = Path(out_dir)
    md = "# Comparison\n\nAll rates in %.\n\n" + comparison_markdown(scores)
    data = [
        {
            "run": str(s.run_dir),
            "method": s.method,
            **{k: (None if math.isnan(v) else v) for k, v in s.headline().items()},
        }
        for s in scores
    ]
    return {
        "comparison.md": _write_text(out / "comparison.md", md),
        "comparison.json": _write_text(out / "comparison.json", json.dumps(data, indent=2) + "\n"),
    }


def print_score(console: Any, score: RunScore) -> None:
    """Rich table of one run."""
    from rich.table import Table

    s, m = score.scan, score.map
    t = Table(title=f"score: {score.method} ({score.run_dir})")
    for col in ("IoU_PC", "PC prec", "PC rec", "PR", "RR", "F1"):
        t.add_column(col, justify="right")
    t.add_row(_fmt(s.iou), _fmt(s.precision), _fmt(s.recall), _fmt(m.pr), _fmt(m.rr), _fmt(m.f1))
    console.print(t)
    console.print(
        f"scans {len(score.frames)} (missing {score.missing_frames}); TC/FC/FS {s.tc:,}/{s.fc:,}/{s.fs:,}; "
        "map kept-static/false-rem/true-rem/missed "
        f"{m.kept_static:,}/{m.removed_static:,}/{m.removed_nc:,}/{m.kept_nc:,}"
    )


def print_comparison(console: Any, scores: list[RunScore]) -> None:
    """Rich comparison table across runs (best value per column in bold)."""
    from rich.table import Table

    cols = [
        ("iou_pc", "IoU_PC"),
        ("precision_pc", "PC prec"),
        ("recall_pc", "PC rec"),
        ("pr", "PR"),
        ("rr", "RR"),
        ("f1", "F1"),
    ]
    heads = [s.headline() for s in scores]
    best = {
        k: np.nanmax([h[k] for h in heads]) if any(not math.isnan(h[k]) for h in heads) else math.nan
        for k, _ in cols
    }
    t = Table(title="comparison (%)")
    t.add_column("method")
    t.add_column("run")
    for _, name in cols:
        t.add_column(name, justify="right")
    t.add_column("scans/s", justify="right")
    for sc, h in zip(scores, heads, strict=True):
        cells = []
        for k, _ in cols:
            txt = _fmt(h[k])
            cells.append(f"[bold]{txt}[/bold]" if len(scores) > 1 and h[k] == best[k] else txt)
        t.add_row(sc.method, sc.run_dir.name, *cells, _fmt(h["scans_per_second"], pct=False))
    console.print(t)
