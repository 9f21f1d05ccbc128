"""``run_batch``: every site of a manifest through ``track``, sites side by side on Ray or one by one here.

Each site is one call of :func:`~chamelion_cli.track.track` into ``OUTPUT/NAME`` (the files
``chamelion track`` writes), its sessions in manifest order. With ``workers`` 1 and no Ray address
the sites run one after another in this process and Ray is never imported; otherwise each site is
one Ray task of one CPU on a local instance of ``workers`` CPUs or on the cluster at the address
(which then decides how many run at once). The sessions and the output root must be at the same
paths on every machine that runs a site (a shared file system).

A site that fails (any exception in its task, a worker that died) is recorded with its error and
the others go on. Running the manifest again redoes only what is missing: a site whose
``site.json`` lists the manifest's sessions, all done, is not touched; a site cut short or failed
is resumed by ``track`` (its finished steps kept); a site whose sessions are the first of the
manifest's gets the new ones added. ``OUTPUT/batch.json`` records every site's outcome; it is
rewritten atomically when the run starts and after every site.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from chamelion_cli.batch.board import BoardActor, SiteBoard
from chamelion_cli.batch.manifest import RECORD, BatchManifest, SiteSpec, read_batch_manifest
from chamelion_cli.errors import ChamelionError, InputError
from chamelion_cli.io.atomic import atomic_write_text
from chamelion_cli.track import SessionInput, track
from chamelion_cli.track.site import MANIFEST, SessionEntry, SiteManifest, read_manifest

__all__ = ["FORMAT", "BatchResult", "SitePlan", "SiteResult", "plan_batch", "run_batch"]

FORMAT = "chamelion-batch"
VERSION = 1
# How often the driver looks at the sites' progress while Ray runs them (s): a display refresh.
_POLL_S = 0.5

Post = Callable[[str, str, int], None]  # (site, state, sessions done)


@dataclass(frozen=True)
class SitePlan:
    """What a run does with one site.

    ``action``: ``new`` (no site yet), ``resume`` (its sessions, some not done), ``add`` (its
    sessions are the first of the manifest's: the rest are added), ``skip`` (all done already),
    ``refuse`` (the folder holds something else; ``error`` says what). ``sessions``: what is passed
    to ``track`` (for ``add``, the new ones only); ``done``, ``total``: sessions done before the
    run, and the manifest's count.
    """

    name: str
    site: str
    action: str
    sessions: tuple[SessionInput, ...]
    options: dict[str, Any]
    done: int
    total: int
    error: str | None = None
    session_workers: int = 1


@dataclass
class SiteResult:
    """The outcome of one site: ``status`` ``done`` or ``failed`` (with ``error``, one line).

    ``skipped``: it was done before this run and nothing was run. ``peak_rss_mb``: the peak
    resident memory of the process that ran it (a Ray worker, or this process with one worker),
    over that process's life so far. ``worker``: ``pid PID on HOST``. ``started``: seconds from
    the start of the batch to the start of the site's chain (a Ray worker's start-up included).
    """

    name: str
    status: str
    sessions: int
    sessions_done: int
    seconds: float
    error: str | None = None
    skipped: bool = False
    peak_rss_mb: float | None = None
    worker: str | None = None
    started: float | None = None


@dataclass
class BatchResult:
    """The outcome of a batch run: one :class:`SiteResult` per site run, in manifest order."""

    manifest: Path
    output: Path
    sites: list[SiteResult] = field(default_factory=list)
    seconds: float = 0.0
    workers: int = 1
    ray_address: str | None = None
    ray_start_seconds: float | None = None  # starting or joining Ray (None: not used)

    @property
    def failed(self) -> list[SiteResult]:
        """The sites that failed."""
        return [s for s in self.sites if s.status == "failed"]

    @property
    def record(self) -> Path:
        """``OUTPUT/batch.json``."""
        return self.output / RECORD


def plan_batch(
    manifest: str | os.PathLike[str] | BatchManifest,
    only: Iterable[str] | None = None,
    session_workers: int = 1,
) -> list[SitePlan]:
    """What running ``manifest`` would do with each site (``only``: these names), reading each site's
    ``site.json``; writes nothing. Raises :class:`InputError` for a bad manifest or an unknown name."""
    if not isinstance(manifest, BatchManifest):
        manifest = read_batch_manifest(manifest)
    return [_plan(manifest, site, session_workers) for site in _selected(manifest, only)]


def run_batch(
    manifest_path: str | os.PathLike[str],
    *,
    workers: int = 1,
    ray_address: str | None = None,
    only: Iterable[str] | None = None,
    notice: Callable[[str], None] | None = None,
    progress: bool = False,
    session_workers: int = 1,
) -> BatchResult:
    """Run every site of the manifest at ``manifest_path`` (``only``: these names) and return what
    became of each; write ``OUTPUT/batch.json``.

    ``workers``: sites run at once on a local Ray instance (1: one after another in this process,
    no Ray); ``ray_address``: run them on that cluster instead. ``session_workers``: ``track``'s
    ``workers``, the scans of each session across that many Ray workers (with ``workers`` 1 and no
    address only: the sites one at a time, each session's scans side by side). ``notice`` is told
    what the batch does; ``progress`` shows the per-site display. Raises :class:`InputError` for a
    bad manifest and :class:`~chamelion_cli.errors.ClusterError` when Ray is needed and missing or
    cannot start; a failing site is not an exception: see :attr:`BatchResult.failed`.
    """
    for name, value in (("workers", workers), ("session_workers", session_workers)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InputError(f"{name} must be a whole number of at least 1, got {value!r}")
    say = notice or (lambda _text: None)
    t0, began = time.perf_counter(), time.time()
    manifest = read_batch_manifest(manifest_path)
    plans = plan_batch(manifest, only, session_workers)
    use_ray = workers > 1 or bool(ray_address)
    if use_ray and session_workers > 1:
        # detect sizes its scan workers to the whole Ray instance, whose CPUs the site tasks hold:
        # inside a site task they could never all be placed
        raise InputError(
            "session_workers > 1 runs the sites one at a time: give it with workers 1 and no address"
        )
    if use_ray:
        from chamelion_cli.distributed import require_ray

        require_ray("batch --ray-address" if ray_address else "batch --workers > 1")
    manifest.output.mkdir(parents=True, exist_ok=True)
    result = BatchResult(manifest.path, manifest.output, workers=workers, ray_address=ray_address)
    record = _Record(manifest, result, [p.name for p in plans])
    board = SiteBoard([(p.name, p.total) for p in plans], enabled=progress)
    runnable = [p for p in plans if p.action not in ("skip", "refuse")]
    with board:
        for plan in plans:
            if plan.action in ("skip", "refuse"):  # nothing to run: done before, or not a site of these
                status = "done" if plan.action == "skip" else "failed"
                skipped = plan.action == "skip"
                _finish(
                    SiteResult(plan.name, status, plan.total, plan.done, 0.0, plan.error, skipped),
                    board,
                    record,
                    say,
                )
        record.write(t0)
        if runnable and use_ray:
            _run_on_ray(runnable, workers, ray_address, board, record, say, t0, began)
        elif runnable:
            for plan in runnable:
                outcome = _run_site(plan, board.set, began)
                outcome.peak_rss_mb, outcome.worker = _peak_rss_mb(), _worker()
                _finish(outcome, board, record, say)
                record.write(t0)
    result.sites.sort(key=lambda s: record.order[s.name])
    result.seconds = round(time.perf_counter() - t0, 3)
    record.write(t0, finished=True)
    return result


def _selected(manifest: BatchManifest, only: Iterable[str] | None) -> list[SiteSpec]:
    if only is None:
        return list(manifest.sites)
    wanted = list(dict.fromkeys(only))
    names = [s.name for s in manifest.sites]
    unknown = [n for n in wanted if n not in names]
    if unknown:
        raise InputError(f"{manifest.path}: no site named {unknown[0]!r} (its sites: {', '.join(names)})")
    return [s for s in manifest.sites if s.name in wanted]


def _entry(index: int, s: SessionInput) -> SessionEntry:
    """``s`` as ``track`` records it in ``site.json`` (the manifest's paths are absolute already)."""
    poses = None if s.poses is None else str(Path(s.poses).resolve())
    return SessionEntry(index, str(Path(s.path).resolve()), s.topic, poses, s.pose_topic)


def _plan(manifest: BatchManifest, spec: SiteSpec, session_workers: int) -> SitePlan:
    site = manifest.site_dir(spec)
    wanted = [_entry(i, s) for i, s in enumerate(spec.sessions, start=1)]
    total = len(wanted)

    def plan(
        action: str, sessions: Sequence[SessionInput], done: int = 0, error: str | None = None
    ) -> SitePlan:
        return SitePlan(
            spec.name,
            str(site),
            action,
            tuple(sessions),
            dict(spec.options),
            done,
            total,
            error,
            session_workers,
        )

    if not (site / MANIFEST).is_file():
        return plan("new", spec.sessions)
    try:
        have = read_manifest(site)
    except InputError:
        return plan("resume", spec.sessions)  # track says what is wrong with it, as the site's error
    done = sum(s.status == "done" for s in have.sessions)
    n = len(have.sessions)
    if n > total or not all(a.same_input(b) for a, b in zip(have.sessions, wanted[:n], strict=True)):
        why = (
            f"{site} is a site of other sessions than the manifest lists for it "
            "(its sessions must be the first of the manifest's, in order): move it away or rename the site"
        )
        return plan("refuse", (), done, why)
    if n < total:
        return plan("add", spec.sessions[n:], done)
    if done == total and _same_options(have, spec.options):
        return plan("skip", (), done)
    return plan("resume", spec.sessions, done)


def _same_options(have: SiteManifest, given: dict[str, Any]) -> bool:
    """Whether every option the manifest gives is the one the site was made with (else ``track``
    is run, and refuses the site with the difference as its error)."""
    for name, value in given.items():
        old = getattr(have.options, name)
        if (float(value) != old) if isinstance(old, float) else (value != old):
            return False
    return True


def _sessions_done(site: Path) -> int:
    try:
        return sum(s.status == "done" for s in read_manifest(site).sessions)
    except InputError:
        return 0


def _run_site(plan: SitePlan, post: Post, began: float) -> SiteResult:
    """One site's chain: ``track`` of its sessions; any exception becomes the site's error.
    ``began``: the batch's start (``time.time()``: comparable across processes, and across machines
    as far as their clocks agree)."""
    site = Path(plan.site)
    t0 = time.perf_counter()
    started = round(time.time() - began, 3)
    post(plan.name, "running", plan.done)
    try:
        track(
            site,
            plan.sessions,
            add=plan.action == "add",
            notice=lambda _text: post(plan.name, "running", _sessions_done(site)),
            workers=plan.session_workers,
            **plan.options,
        )
        status, error = "done", None
    except Exception as exc:  # the site fails, the batch goes on: whatever went wrong is its error
        status, error = "failed", _describe(exc, site)
    done = _sessions_done(site)
    post(plan.name, status, done)
    seconds = round(time.perf_counter() - t0, 3)
    return SiteResult(plan.name, status, plan.total, done, seconds, error, started=started)


def _describe(exc: BaseException, site: Path) -> str:
    """One line: the session that failed (the first not done) and the error."""
    text = (
        _first_line(exc) if isinstance(exc, ChamelionError) else f"{type(exc).__name__}: {_first_line(exc)}"
    )
    try:
        pending = read_manifest(site).pending()
    except InputError:
        return text
    if not pending:
        return text
    entry = pending[0]
    return f"session {entry.index} ({Path(entry.input).name}): {text}"


def _ray_site(plan: SitePlan, board: Any, began: float) -> SiteResult:
    """The Ray task of one site: :func:`_run_site`, posting progress to the driver's board actor."""
    outcome = _run_site(plan, lambda name, state, done: board.post.remote(name, state, done), began)
    outcome.peak_rss_mb, outcome.worker = _peak_rss_mb(), _worker()
    return outcome


def _run_on_ray(
    plans: list[SitePlan],
    workers: int,
    address: str | None,
    board: SiteBoard,
    record: _Record,
    say: Callable[[str], None],
    t0: float,
    began: float,
) -> None:
    from chamelion_cli.distributed import python_handlers, ray_session, require_ray, signals_between_waits

    ray = require_ray()
    t_ray = time.perf_counter()
    handlers = python_handlers()
    with ray_session(address, num_cpus=None if address else workers) as session:
        record.result.ray_start_seconds = round(time.perf_counter() - t_ray, 3)
        where = f"the Ray cluster at {address}" if address else "a local Ray instance"
        say(f"running {len(plans)} sites on {where} ({session.num_cpus} CPUs)")
        with signals_between_waits(handlers) as check:
            actor = ray.remote(num_cpus=0)(BoardActor).remote()
            # one CPU a site; a worker that dies is retried once (track resumes the site), a Python
            # error is not: it is the site's error, returned by the task
            task = ray.remote(num_cpus=1, max_retries=1)(_ray_site)
            refs = {task.remote(plan, actor, began): plan for plan in plans}
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=_POLL_S)
                check()
                for name, (state, done) in ray.get(actor.snapshot.remote()).items():
                    if board.states[name][0] not in ("done", "failed"):
                        board.set(name, state, done)
                for ref in ready:
                    plan = refs[ref]
                    try:
                        outcome = ray.get(ref)
                    except Exception as exc:  # the worker died twice, or Ray could not run the task
                        seconds = round(time.perf_counter() - t0, 3)
                        error = f"its Ray task failed: {type(exc).__name__}: {_first_line(exc)}"
                        done = _sessions_done(Path(plan.site))
                        outcome = SiteResult(plan.name, "failed", plan.total, done, seconds, error)
                    _finish(outcome, board, record, say)
                    record.write(t0)
            check()  # a signal during the last site's results


def _finish(outcome: SiteResult, board: SiteBoard, record: _Record, say: Callable[[str], None]) -> None:
    board.set(outcome.name, outcome.status, outcome.sessions_done)
    record.result.sites.append(outcome)
    if outcome.skipped:
        say(f"site {outcome.name}: all {outcome.sessions} sessions done already")
    elif outcome.status == "done":
        say(f"site {outcome.name}: done ({outcome.sessions} sessions, {outcome.seconds:.1f} s)")
    else:
        say(f"site {outcome.name}: failed: {outcome.error}")


class _Record:
    """``OUTPUT/batch.json``: this run's sites as they finish; the sites not run keep what the last
    record said of them."""

    def __init__(self, manifest: BatchManifest, result: BatchResult, names: list[str]) -> None:
        self.manifest = manifest
        self.result = result
        self.order = {s.name: i for i, s in enumerate(manifest.sites)}
        self.running = set(names)
        self.previous = _previous(result.record)

    def write(self, t0: float, finished: bool = False) -> None:
        from chamelion_cli import __version__

        done = {s.name: s for s in self.result.sites}
        sites = []
        for spec in self.manifest.sites:
            if spec.name in done:
                entry = asdict(done[spec.name])
            elif spec.name in self.running:
                entry = {"name": spec.name, "status": "waiting" if not finished else "not run"}
            else:
                entry = self.previous.get(spec.name, {"name": spec.name, "status": "not run"})
            sites.append(entry)
        data = {
            "format": FORMAT,
            "version": VERSION,
            "chamelion": __version__,
            "manifest": str(self.manifest.path),
            "workers": self.result.workers,
            "ray_address": self.result.ray_address,
            "ray_start_seconds": self.result.ray_start_seconds,
            "finished": finished,
            "seconds": round(time.perf_counter() - t0, 3),
            "sites": sites,
        }
        atomic_write_text(self.result.record, json.dumps(data, indent=1) + "\n")


def _previous(path: Path) -> dict[str, dict[str, Any]]:
    """The sites of an earlier ``batch.json`` by name (nothing when there is none or it is damaged:
    it is a record, the sites' own manifests say what is done)."""
    try:
        data = json.loads(path.read_text())
        return {s["name"]: s for s in data["sites"] if isinstance(s, dict) and "name" in s}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _peak_rss_mb() -> float | None:
    try:
        import resource
    except ImportError:  # not on this platform
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # kibibytes on Linux, bytes on macOS
    return round(peak / (1024 * 1024 if os.uname().sysname == "Darwin" else 1024), 1)


def _worker() -> str:
    return f"pid {os.getpid()} on {socket.gethostname()}"


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__
