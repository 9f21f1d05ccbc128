"""A site's timeline: ``report.md`` (one row per session) and one bird's-eye picture per session.

The picture of session K (``bev_K.png``) shows map K from above in grey, the voxels that appeared
in it in green and those that went in it in red (from the history right after session K was
folded in). Pictures use matplotlib's Agg backend, imported only here.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.io.atomic import atomic_path, atomic_write_text
from chamelion_cli.track.history import History
from chamelion_cli.track.site import SiteManifest

__all__ = ["plot_session", "write_report"]

# Points drawn per layer at most: a 7-inch picture at 120 dpi has under a million pixels, so a
# denser layer only overdraws (and costs time and file size without changing what is seen).
_MAX_DRAWN = 200_000

_COLORS = {"map": "#b4b4b4", "appeared": "#1a9850", "removed": "#d73027"}


def _thin(xy: np.ndarray) -> np.ndarray:
    """At most :data:`_MAX_DRAWN` rows of ``xy``, evenly spaced (the same ones every time)."""
    if len(xy) <= _MAX_DRAWN:
        return xy
    return xy[np.linspace(0, len(xy) - 1, _MAX_DRAWN).astype(np.int64)]


def plot_session(
    path: str | os.PathLike[str], session: int, map_points: np.ndarray, history: History
) -> Path:
    """Write the bird's-eye picture of ``session``: its map (``map_points``), what appeared, what went."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
    layers = {
        "map": pts[np.isfinite(pts).all(axis=1)],
        "appeared": history.centres(history.appeared_in(session)) if session > 1 else np.zeros((0, 3)),
        "removed": history.centres(history.removed_in(session)),
    }
    fig, ax = plt.subplots(figsize=(7, 7), dpi=120)
    for name, xyz in layers.items():
        xy = _thin(xyz[:, :2])
        ax.scatter(
            xy[:, 0],
            xy[:, 1],
            s=0.3 if name == "map" else 1.5,
            c=_COLORS[name],
            linewidths=0,
            label=f"{name} ({len(xyz):,})",
            rasterized=True,
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"map after session {session}")
    ax.legend(loc="upper right", fontsize=7, markerscale=6)
    fig.tight_layout()
    target = Path(path)
    with atomic_path(target, suffix=".png") as tmp:  # matplotlib picks the format from the suffix
        fig.savefig(tmp, format="png", metadata={"Software": None})
    plt.close(fig)
    return target


def _cell(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, int):
        return f"{value:,}"
    return str(value)


def write_report(site: str | os.PathLike[str], manifest: SiteManifest) -> Path:
    """Write ``SITE/report.md``: the site's options, the timeline table and the pictures so far."""
    opts = manifest.options
    lines = [
        "# chamelion track: site report",
        "",
        f"{len(manifest.sessions)} sessions, {sum(s.status == 'done' for s in manifest.sessions)} done; "
        f"detector `{opts.method}`, map voxel {opts.voxel:g} m, high-dynamic removal `{opts.hd_removal}`.",
        "",
        "Voxels are the history's (map voxel); points are the map files'. Session 1 builds the prior.",
        "",
        "| session | input | status | map points | voxels | appeared | removed | scan PC points "
        "| map points removed | poses |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in manifest.sessions:
        st = s.stats
        lines.append(
            "| "
            + " | ".join(
                [
                    str(s.index),
                    f"`{Path(s.input).name}`",
                    s.status,
                    *(_cell(st.get(k)) for k in ("map_points", "voxels", "appeared", "removed", "num_pc")),
                    _cell(st.get("num_removed")),
                    _cell(st.get("pose_source")),
                ]
            )
            + " |"
        )
    pictures = [s for s in manifest.sessions if "picture" in s.outputs]
    if pictures:
        lines += ["", "## Maps after each session", ""]
        lines += ["Grey: the map; green: voxels that appeared in the session; red: voxels that went.", ""]
        for s in pictures:
            picture = f"![map after session {s.index}]({s.outputs['picture']})"
            lines += [f"### Session {s.index}", "", picture, ""]
    path = Path(site) / "report.md"
    atomic_write_text(path, "\n".join(lines).rstrip() + "\n")
    return path
