"""``track``: one place over many sessions: the prior from session 1, then detect and update per session.

Session 1 is mapped with :func:`~chamelion_cli.mapping.build.build_map` into ``map_1.pcd`` (+ its
free space); each later session K is run through :func:`~chamelion_cli.detect.pipeline.detect`
against ``map_{K-1}`` (alignment as detect decides by itself) into ``session_K/``, whose updated map
becomes ``map_K.pcd``. Then the history, the session's picture and the report are brought up to date.

Resuming: every step writes its outputs atomically (:mod:`chamelion_cli.io.atomic`) and only then
records itself in ``site.json``; a step recorded there is never redone, and a step that was cut
short is redone from its start (its temporaries are cleaned by the atomic writers, and its
final names are the site's own, so they are replaced). Folding a map into the history is the one
step that is not a plain rewrite; the history records the last session it holds, so a fold that
was written but not recorded is not folded twice.

The free space of ``map_K``: detect's ``map_updated.free.npz`` when it writes one; else the free
space of ``map_{K-1}``, tied to ``map_K.pcd``'s bytes (``map_sha256``), since the map it belongs
to differs from ``map_{K-1}`` only by what session K removed; none when ``map_{K-1}`` has none.
"""

from __future__ import annotations

import inspect
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.pipeline import detect
from chamelion_cli.errors import InputError, OutputExistsError
from chamelion_cli.io.atomic import atomic_path, check_output, clean_stale
from chamelion_cli.mapping.build import build_map
from chamelion_cli.mapping.free_space import free_space_path, map_sha256, read_free_space, write_free_space
from chamelion_cli.testhooks import pause_point
from chamelion_cli.track.history import History, read_history, write_history
from chamelion_cli.track.report import plot_session, write_report
from chamelion_cli.track.site import (
    MANIFEST,
    SITE_MARKER,
    SessionEntry,
    SiteManifest,
    SiteOptions,
    read_manifest,
    write_manifest,
)

__all__ = ["HISTORY", "SessionInput", "site_options", "track"]

HISTORY = "history.npz"


@dataclass(frozen=True)
class SessionInput:
    """One session to add to a site: the recording and how its scans and poses are read."""

    path: str | os.PathLike[str]
    topic: str | None = None
    poses: str | os.PathLike[str] | None = None
    pose_topic: str | None = None


def _default(function: Callable[..., Any], name: str) -> Any:
    """The default of parameter ``name`` of ``function`` (build-map and detect hold theirs)."""
    return inspect.signature(function).parameters[name].default


def site_options(
    voxel: float | None = None,
    hd_removal: str | None = None,
    free_voxel: float | None = None,
    method: str | None = None,
    detect_options: dict[str, Any] | None = None,
    map_frame: str | None = None,
) -> SiteOptions:
    """The options of a new site: the given ones, the others at build-map's and detect's defaults."""
    return SiteOptions(
        voxel=_default(build_map, "voxel") if voxel is None else float(voxel),
        hd_removal=_default(build_map, "hd_removal") if hd_removal is None else hd_removal,
        free_voxel=_default(build_map, "free_voxel") if free_voxel is None else float(free_voxel),
        method=DetectConfig.default("method") if method is None else method,
        detect_options=dict(detect_options or {}),
        map_frame=_default(detect, "map_frame") if map_frame is None else map_frame,
    )


def _check_given(options: SiteOptions, given: dict[str, Any]) -> None:
    """InputError when an option given for an existing site differs from the one it was made with."""
    for name, value in given.items():
        if value is None:
            continue
        have = getattr(options, name)
        if (float(value) != have) if isinstance(have, float) else (value != have):
            flag = "--opt" if name == "detect_options" else "--" + name.replace("_", "-")
            raise InputError(
                f"the site was made with {flag} {have!r}, not {value!r} (a site keeps its options)"
            )


def _entries(sessions: Sequence[SessionInput], first_index: int) -> list[SessionEntry]:
    out = []
    for i, s in enumerate(sessions, start=first_index):
        path = Path(s.path)
        if not path.exists():
            raise InputError(f"session not found: {path}")
        if s.poses is not None and not Path(s.poses).is_file():
            raise InputError(f"poses file not found: {s.poses}")
        poses = None if s.poses is None else str(Path(s.poses).resolve())
        out.append(SessionEntry(i, str(path.resolve()), s.topic, poses, s.pose_topic))
    return out


def _start_over(site: Path) -> None:
    """Take an old site out of the way: renamed to a temporary of this process first, so a kill while
    removing it leaves nothing under ``site`` that could pass for a site."""
    import secrets

    trash = site.parent / f".{site.name}.{os.getpid()}.{secrets.token_hex(4)}.partial"
    os.replace(site, trash)
    shutil.rmtree(trash, ignore_errors=True)


def track(
    site: str | os.PathLike[str],
    sessions: Sequence[SessionInput] = (),
    *,
    add: bool = False,
    force: bool = False,
    notice: Callable[[str], None] | None = None,
    progress: bool = False,
    workers: int = 1,
    ray_address: str | None = None,
    **given: Any,
) -> SiteManifest:
    """Make the site ``site`` of ``sessions`` (or, with ``add``, append them to an existing site) and
    run every session not done yet; return the manifest.

    ``given``: the site's options (:func:`site_options`'s arguments); for an existing site they
    must match the ones it was made with. Without ``add``, a ``site`` that is already a site of
    the same sessions is resumed; one of other sessions is refused unless ``force`` (which starts
    it over); any other non-empty folder is refused (:func:`~chamelion_cli.io.atomic.check_output`).
    ``notice`` is told what each step does; ``progress`` shows detect's progress bar. ``workers``:
    detect's, the scans of each later session across that many workers (1: in this process), on
    the Ray cluster at ``ray_address`` (None: a local instance).
    """
    _check_workers(workers)
    site = Path(site)
    say = notice or (lambda _msg: None)
    clean_stale(site)  # what a killed --force left while removing an old site
    if add:
        manifest = read_manifest(site)
        _check_given(manifest.options, given)
        entries = _entries(sessions, len(manifest.sessions) + 1)
        manifest.sessions.extend(entries)
        if entries:
            write_manifest(site, manifest)
    else:
        if not sessions:
            raise InputError("track needs at least one session")
        entries = _entries(sessions, 1)
        inputs = [e.input for e in entries] + [e.poses for e in entries]
        manifest_path = site / MANIFEST
        resumed = None
        if manifest_path.is_file() and not force:
            old = read_manifest(site)
            same = len(old.sessions) == len(entries) and all(
                a.same_input(b) for a, b in zip(old.sessions, entries, strict=True)
            )
            if not same:
                raise OutputExistsError(
                    f"{site} is a site of other sessions (use `chamelion track {site} --add SESSION` to "
                    "add some, or --force to start over)"
                )
            _check_given(old.options, given)
            resumed = old
        if resumed is None:
            check_output(site, force=force, marker=SITE_MARKER, inputs=inputs, empty_ok=True)
            if site.exists() and any(site.iterdir()):
                _start_over(site)
            site.mkdir(parents=True, exist_ok=True)
            resumed = SiteManifest(site_options(**given), entries)
            write_manifest(site, resumed)
        manifest = resumed
    done = [s.index for s in manifest.sessions if s.status == "done"]
    if done:
        say(f"sessions {done[0]}..{done[-1]} already done")
    for entry in manifest.pending():
        _run_session(site, manifest, entry, say, progress, workers, ray_address)
    write_report(site, manifest)
    return manifest


def _record(site: Path, manifest: SiteManifest, entry: SessionEntry, status: str) -> None:
    """Mark ``entry``'s step ``status`` done in ``site.json`` (after its outputs are in place)."""
    entry.status = status
    write_manifest(site, manifest)
    pause_point(f"track:{entry.index}:{status}")


def _check_workers(workers: int) -> None:
    """InputError unless ``workers`` is a count of workers (checked before session 1's build-map,
    which does not take it, rather than at session 2's detect)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers must be a whole number of at least 1, got {workers!r}")


def _run_session(
    site: Path,
    manifest: SiteManifest,
    entry: SessionEntry,
    say: Callable[[str], None],
    progress: bool,
    workers: int = 1,
    ray_address: str | None = None,
) -> None:
    opts = manifest.options
    k = entry.index
    n = len(manifest.sessions)
    read = [entry.input, entry.poses]
    if k == 1 and not entry.reached("mapped"):
        say(f"session 1/{n}: building the prior map from {entry.input}")
        t0 = time.perf_counter()
        summary = build_map(
            entry.input,
            site / entry.map_name,
            voxel=opts.voxel,
            hd_removal=opts.hd_removal,
            topic=entry.topic,
            poses=entry.poses,
            pose_topic=entry.pose_topic,
            map_frame=opts.map_frame,
            force=True,  # a map_1.pcd here is the site's own, from a run cut short
            free_voxel=opts.free_voxel,
            inputs=read,
        )
        entry.outputs = {"map": entry.map_name, "free_space": entry.free_name if summary.free_space else None}
        entry.stats.update(scans=summary.scans, seconds_map=round(time.perf_counter() - t0, 3))
        _record(site, manifest, entry, "mapped")
    if k > 1:
        prev = manifest.sessions[k - 2]
        if not entry.reached("detected"):
            say(f"session {k}/{n}: detect {entry.input} against {prev.map_name}")
            # A site's map must grow, and walkers must stay out of it: both are opt-in for detect.
            config = DetectConfig(
                method=opts.method, options=dict(opts.detect_options), dynamic=True, insert=True
            )
            # only when asked for: with one worker, detect is called exactly as without workers
            scan_workers: dict[str, Any] = {"workers": workers} if workers > 1 else {}
            if ray_address is not None:
                scan_workers["ray_address"] = ray_address
            result = detect(
                entry.input,
                site / prev.map_name,
                site / entry.run_name,
                config,
                topic=entry.topic,
                poses=entry.poses,
                pose_topic=entry.pose_topic,
                map_frame=opts.map_frame,
                force=True,  # a session_K here is the site's own run, from a run cut short
                progress=progress,
                notice=say,
                **scan_workers,
            )
            entry.outputs = {"run": entry.run_name}
            entry.stats.update(
                scans=result.num_scans,
                num_pc=result.num_pc,
                num_removed=result.num_removed,
                pose_source=result.pose_source,
                seconds_detect=round(result.seconds, 3),
            )
            _record(site, manifest, entry, "detected")
        if not entry.reached("mapped"):
            entry.outputs.update(_install_map(site, entry, prev))
            _record(site, manifest, entry, "mapped")
    if not entry.reached("done"):
        t0 = time.perf_counter()
        _fold(site, entry, opts.voxel)
        entry.stats["seconds_history"] = round(time.perf_counter() - t0, 3)
        write_report(site, manifest)
        _record(site, manifest, entry, "done")


def _link(src: Path, dst: Path) -> None:
    """Put the file ``src`` at ``dst`` atomically: a hard link where the file system allows, else a copy."""
    if dst.is_file() and os.path.samefile(src, dst):
        # linked already (a run cut short after it): renaming a link over another link of the
        # same file does nothing and would leave the temporary behind
        return
    with atomic_path(dst, suffix=dst.suffix) as tmp:
        tmp.unlink()
        try:
            os.link(src, tmp)
        except OSError:  # another file system, or no hard links there
            shutil.copyfile(src, tmp)


def _install_map(site: Path, entry: SessionEntry, prev: SessionEntry) -> dict[str, Any]:
    """``map_K.pcd`` and its free space from session K's run; returns the names written."""
    run = site / entry.run_name
    target = site / entry.map_name
    free_target = free_space_path(target)
    _link(run / "map_updated.pcd", target)
    pause_point(f"track:{entry.index}:map-written")
    updated_free = free_space_path(run / "map_updated.pcd")
    prev_free = site / prev.free_name
    if updated_free.is_file():  # detect's updated free space: it names map_updated.pcd's bytes
        _link(updated_free, free_target)
    elif prev.outputs.get("free_space") and prev_free.is_file():
        carried = read_free_space(prev_free, site / prev.map_name)
        write_free_space(free_target, carried, map_sha256(target))
    else:
        free_target.unlink(missing_ok=True)
        return {"map": entry.map_name, "free_space": None}
    return {"map": entry.map_name, "free_space": entry.free_name}


def _fold(site: Path, entry: SessionEntry, voxel: float) -> None:
    """Fold ``map_K`` into the history (unless the history holds it already), draw the picture,
    and record the session's map statistics."""
    from chamelion_cli.io.pcd import read_pcd

    k = entry.index
    points = read_pcd(site / entry.map_name, points_dtype=np.float64).points
    path = site / HISTORY
    history: History | None = read_history(path) if (k > 1 or path.is_file()) else None
    if history is None or (k == 1 and history.sessions != 1):
        history = History.empty(voxel, points)
    if history.sessions == k - 1:
        history = history.fold(k, points)
        write_history(path, history)
    elif history.sessions != k:
        raise InputError(
            f"{path} holds sessions 1..{history.sessions}, not {k - 1} or {k}: the site is damaged"
        )
    plot_session(site / entry.picture_name, k, points, history)
    present, appeared, removed = (int(v) for v in history.counts[k - 1])
    entry.outputs["picture"] = entry.picture_name
    entry.stats.update(map_points=len(points), voxels=present, appeared=appeared, removed=removed)
