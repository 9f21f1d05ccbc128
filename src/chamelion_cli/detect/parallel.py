"""``detect --workers N``: scans inferred on Ray actors, decided and written here in input order.

Given the prior map, a scan's inference does not depend on the scans before it once its anchors
are fixed (:meth:`~chamelion_cli.detect.processor.FrameProcessor.advance`, a cheap sequential rule
on the sensor positions that the driver runs). Everything else is sequential and stays in the
driver: reading, alignment and high-dynamic flagging before; the decision, the log-odds update,
the map's growth and writing after (:meth:`~chamelion_cli.detect.processor.FrameProcessor.conclude`).
So the labels, the map and run.json are those of the single-process run, bit for bit.

:class:`RayInference` holds ``workers`` actors. Each loads the model and builds the map-side index
once, from the work map put once in Ray's object store (not copied per task), and infers
order-preserving chunks of scans; the driver keeps at most :data:`IN_FLIGHT` chunks per worker
queued (memory stays flat) and folds the results in input order. A worker that dies has its chunks
re-run on another worker and is replaced; a scan that fails on :data:`MAX_ATTEMPTS` workers in turn
stops the run (:class:`~chamelion_cli.errors.ClusterError`). An error of the input inside a worker
(a :class:`~chamelion_cli.errors.ChamelionError`) is raised here as it is.
"""

from __future__ import annotations

import dataclasses
import os
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.processor import Anchors, FrameProcessor, Inferred
from chamelion_cli.errors import ChamelionError, ClusterError
from chamelion_cli.types import PriorMap, Scan

__all__ = ["CHUNK", "IN_FLIGHT", "KILL_WORKER_AT", "MAX_ATTEMPTS", "RayInference", "WorkerStats"]

# Scans per task. A task's own cost in Ray is of the order of a millisecond, a scan's inference
# 150-400 ms here, so 4 keeps the overhead far below 1 %, while a chunk is still small against a
# session (a chunk's scans reach the driver together, so bigger chunks mean burstier output).
CHUNK = 4
# Chunks queued per worker: one running, one waiting, so a worker never idles while the driver
# folds; more would only hold more scans in memory.
IN_FLIGHT = 2
# Workers a chunk may die on before the run stops: one death is a lost machine or an OOM kill;
# the same chunk killing three workers in turn is the input or the code, not bad luck.
MAX_ATTEMPTS = 3
# Test hook: the number of the chunk (0-based) whose worker the driver kills with ray.kill right
# after submitting it (unset: never). Only the fault tests set it.
KILL_WORKER_AT = "CHAMELION_TEST_KILL_WORKER_AT"
# How often a wait on a worker looks at the signals that came meanwhile (s): a stop within a
# fraction of a second, at a cost of a few wake-ups a second.
_POLL_S = 0.25


@dataclass
class WorkerStats:
    """What the workers did: how many, threads each, chunks run, chunks re-run after a worker died,
    workers that died (run.json's ``workers``, with the address)."""

    workers: int
    threads: int
    address: str | None
    chunks: int = 0
    reruns: int = 0
    deaths: int = 0

    def record(self) -> dict[str, Any]:
        """The run.json record."""
        return dataclasses.asdict(self)


@dataclass
class _Item:
    """One scan on its way: what the worker needs, and what the driver keeps until it comes back."""

    scan: Scan
    moving: np.ndarray | None
    anchors: Anchors
    t_read: float
    t_dynamic: float


@dataclass
class _Chunk:
    number: int
    items: list[_Item]
    actor: int = -1
    ref: Any = None
    attempts: int = 0
    tried: set[int] = field(default_factory=set)


class _InferWorker:
    """The actor: a processor of the work map that only infers (see the module docstring)."""

    def __init__(self, work_map: PriorMap, config: DetectConfig, threads: int, detector_cls: type) -> None:
        import numba
        import torch

        # in the worker itself, not through a runtime environment: one with its own variables makes
        # Ray start fresh worker processes instead of its prestarted ones
        torch.set_num_threads(threads)
        numba.set_num_threads(min(threads, numba.get_num_threads()))
        # the driver's detector class itself, not its name: a detector registered at run time in the
        # driver (a plugin, a notebook's) is not in a worker's registry
        self.processor = FrameProcessor(work_map, detector_cls(**config.options), config)

    def infer(self, items: list[tuple[Scan, np.ndarray | None, Anchors]]) -> list[Inferred]:
        """Each scan inferred at its anchors, in order."""
        return [self.processor.infer_scan(scan, moving, anchors) for scan, moving, anchors in items]

    def ready(self) -> int:
        """The worker's process id, once it is built."""
        return os.getpid()


class RayInference:
    """``workers`` Ray actors inferring for one run (see the module docstring).

    ``processor``: the driver's (unprepared) processor: its work map and resolved config are what
    the actors build from. Ray must be initialised (:func:`chamelion_cli.distributed.ray_session`).
    """

    def __init__(
        self,
        processor: FrameProcessor,
        workers: int,
        threads: int,
        address: str | None,
        handlers: dict[int, Any] | None = None,
    ) -> None:
        from chamelion_cli.distributed import require_ray

        self._ray = require_ray()
        self._handlers = dict(handlers or {})  # the command's SIGINT/SIGTERM handlers (see _wait)
        self._config = processor.config
        self._detector_cls = type(processor.detector)
        self._threads = int(threads)
        self._map_ref = self._ray.put(processor.work_map)  # once: every actor reads the same object
        self.stats = WorkerStats(int(workers), self._threads, address)
        self._actors = [self._spawn() for _ in range(int(workers))]
        self._busy = [0] * len(self._actors)
        self._last_anchor: list[np.ndarray | None] = [None] * len(self._actors)
        kill = os.environ.get(KILL_WORKER_AT)
        self._kill_at = int(kill) if kill else None
        # the actors load the model in parallel; wait here so a broken install fails before any scan
        self._get([a.ready.remote() for a in self._actors])

    def _spawn(self) -> Any:
        actor_cls = self._ray.remote(_InferWorker)
        return actor_cls.options(num_cpus=self._threads).remote(
            self._map_ref, self._config, self._threads, self._detector_cls
        )

    def close(self) -> None:
        """Stop the actors."""
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []

    def run(
        self, items: Iterator[tuple[Scan, np.ndarray | None, float, float, Anchors]]
    ) -> Iterator[tuple[Scan, Inferred, float, float]]:
        """Every item inferred, in input order: (scan, inferred, read seconds, dynamic seconds)."""
        source = iter(items)
        queued: deque[_Chunk] = deque()
        exhausted = False
        number = 0
        while True:
            while not exhausted and len(queued) < IN_FLIGHT * len(self._actors):
                chunk_items = []
                for scan, moving, t_read, t_dynamic, anchors in source:
                    chunk_items.append(_Item(scan, moving, anchors, t_read, t_dynamic))
                    if len(chunk_items) == CHUNK:
                        break
                if len(chunk_items) < CHUNK:
                    exhausted = True
                if not chunk_items:
                    break
                chunk = _Chunk(number, chunk_items)
                number += 1
                self._submit(chunk)
                queued.append(chunk)
            if not queued:
                return
            head = queued.popleft()
            results = self._collect(head, queued)
            for item, inferred in zip(head.items, results, strict=True):
                yield item.scan, inferred, item.t_read, item.t_dynamic

    def _submit(self, chunk: _Chunk) -> None:
        """Send ``chunk`` to the least busy worker it has not died on (the one that last had the
        same detector anchor first: it has that map-side cache built)."""
        anchor = chunk.items[0].anchors.detector
        candidates = [i for i in range(len(self._actors)) if i not in chunk.tried] or list(
            range(len(self._actors))
        )

        def rank(i: int) -> tuple[int, int]:
            last = self._last_anchor[i]
            same = anchor is not None and last is not None and np.array_equal(anchor, last)
            return (self._busy[i], 0 if same else 1)

        worker = min(candidates, key=rank)
        payload = [(it.scan, it.moving, it.anchors) for it in chunk.items]
        chunk.actor = worker
        chunk.ref = self._actors[worker].infer.remote(payload)
        chunk.attempts += 1
        self._busy[worker] += 1
        self._last_anchor[worker] = chunk.items[-1].anchors.detector
        if chunk.attempts == 1:
            self.stats.chunks += 1
        if self._kill_at is not None and chunk.number == self._kill_at and chunk.attempts == 1:
            self._ray.kill(self._actors[worker], no_restart=True)

    def _collect(self, chunk: _Chunk, queued: deque[_Chunk]) -> list[Inferred]:
        """The results of ``chunk``, re-running it (and the other chunks of a worker that died)
        elsewhere until it succeeds or has died on :data:`MAX_ATTEMPTS` workers."""
        from ray.exceptions import RayActorError, RayTaskError

        while True:
            try:
                self._wait(chunk.ref)
                results: list[Inferred] = self._ray.get(chunk.ref)
            except RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, ChamelionError):
                    raise cause from None
                raise
            except RayActorError:
                if chunk.attempts >= MAX_ATTEMPTS:  # checked before sending it to yet another worker
                    first = chunk.items[0].scan.index
                    raise ClusterError(
                        f"scans {first}..{chunk.items[-1].scan.index}: the worker died on each of "
                        f"{chunk.attempts} attempts (out of memory? see `ray logs` / dmesg)"
                    ) from None
                self._replace(chunk.actor, [chunk, *queued])
                continue
            self._busy[chunk.actor] -= 1
            return results

    def _wait(self, ref: Any) -> None:
        """Until ``ref`` is ready; a SIGINT/SIGTERM meanwhile stops the run between two waits with
        the command's own handler (raised inside Ray's blocking call it would come out as a
        SystemError, see :func:`chamelion_cli.distributed.signals_between_waits`)."""
        from chamelion_cli.distributed import signals_between_waits

        with signals_between_waits(dict(self._handlers)) as check:
            while True:
                ready, _ = self._ray.wait([ref], num_returns=1, timeout=_POLL_S)
                check()
                if ready:
                    return

    def _replace(self, dead: int, pending: list[_Chunk]) -> None:
        """Replace the dead worker ``dead`` and send its pending chunks to the others."""
        self.stats.deaths += 1
        self._actors[dead] = self._spawn()
        self._busy[dead] = 0
        self._last_anchor[dead] = None
        for chunk in pending:
            if chunk.actor != dead:
                continue
            chunk.tried.add(dead)
            self.stats.reruns += 1
            self._submit(chunk)

    def _get(self, refs: list[Any]) -> list[Any]:
        from ray.exceptions import RayActorError, RayTaskError

        try:
            return list(self._ray.get(refs))
        except RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, ChamelionError):
                raise cause from None
            raise ClusterError(f"a worker could not start: {cause or exc}") from None
        except RayActorError as exc:
            raise ClusterError(f"a worker could not start: {str(exc).splitlines()[0]}") from None
