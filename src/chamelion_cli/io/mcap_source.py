"""The fast bag reader: MCAP files, split MCAP and rosbag2 directories with MCAP storage.

:class:`McapSource` opens each file with the raw ``mcap`` reader (its summary section, or one
linear pass where a writer left none), walks the chunks of a memory-mapped file itself, and hands
PointCloud2 payloads to the hand-written CDR parser of :mod:`chamelion_cli.io.cdr`; other
messages go through rosbags' typestore. :func:`chamelion_cli.io.bags.open_bag` chooses it.
"""

from __future__ import annotations

import bisect
import contextlib
import heapq
import mmap
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from chamelion_cli.errors import InputError
from chamelion_cli.io.bags import MCAP_MAGIC, BagSource, TopicInfo, normalize_msgtype, typestore

if TYPE_CHECKING:
    from mcap.summary import Summary

__all__ = ["McapSource"]


def _check_mcap_file(path: Path) -> None:
    try:
        size = path.stat().st_size
        with path.open("rb") as fh:
            head = fh.read(8)
            if head != MCAP_MAGIC:
                raise InputError(f"{path}: not an MCAP file (bad magic bytes)")
            fh.seek(max(0, size - 8))
            tail = fh.read(8)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if size < 16 or tail != MCAP_MAGIC:
        raise InputError(
            f"{path}: MCAP file is truncated "
            "(no footer: the recording was cut short or is still being written)"
        )


class McapSource(BagSource):
    """The fast path: ``mcap`` reader + hand-written PointCloud2 CDR parsing."""

    def __init__(
        self,
        path: Path,
        files: list[Path],
        kind: str,
        metadata_loader: Callable[[], dict[str, str]] | None = None,
    ):
        super().__init__(path=path, kind=kind)
        from mcap.exceptions import McapError

        self._metadata_loader = metadata_loader
        from mcap.reader import make_reader

        self.files = files
        self._handles: list[Any] = []
        self._readers: list[Any] = []
        self._summaries: list[Any] = []
        self._maps: list[Any] = []
        self._meta_records: list[tuple[str, dict[str, str]]] = []
        self._schemas: dict[str, str] = {}
        self._ts: Any = None
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        encodings: dict[str, str] = {}
        starts, ends = [], []
        try:
            for f in files:
                _check_mcap_file(f)
                fh = f.open("rb")
                self._handles.append(fh)
                try:
                    reader = make_reader(fh)
                    summary: Summary | _LinearSummary | None = reader.get_summary()
                    if summary is None:
                        # A valid file written without a summary section: one linear pass for the index.
                        summary = _scan_summary(fh)
                        if metadata_loader is None:
                            self._meta_records.extend(summary.metadata)
                    elif metadata_loader is None:  # else metadata.yaml gives custom_data
                        self._meta_records.extend((md.name, md.metadata) for md in reader.iter_metadata())
                except McapError as exc:
                    raise InputError(f"{f}: MCAP file is corrupt ({exc})") from None
                except (ValueError, KeyError, OSError, EOFError) as exc:
                    raise InputError(
                        f"{f}: MCAP file is corrupt or truncated ({type(exc).__name__}: {exc})"
                    ) from None
                self._readers.append(reader)
                self._summaries.append(summary)
                per_channel = summary.statistics.channel_message_counts if summary.statistics else {}
                for cid, ch in summary.channels.items():
                    schema = summary.schemas.get(ch.schema_id)
                    name = normalize_msgtype(schema.name) if schema else "(no schema)"
                    types.setdefault(ch.topic, name)
                    encodings.setdefault(ch.topic, ch.message_encoding)
                    counts[ch.topic] = counts.get(ch.topic, 0) + int(per_channel.get(cid, 0))
                if summary.statistics and summary.statistics.message_count:
                    starts.append(summary.statistics.message_start_time)
                    ends.append(summary.statistics.message_end_time)
        except BaseException:
            self.close()  # do not leak the handles of the files opened so far
            raise
        self.topics = {t: TopicInfo(t, types[t], counts[t], encodings[t]) for t in types}
        self.start_ns = min(starts) if starts else None
        self.end_ns = max(ends) if ends else None

    def custom_metadata(self) -> dict[str, str]:
        """Custom metadata, parsed on first use (the embedded rosbag2 YAML costs ~20 ms to parse)."""
        if self._metadata_loader is not None:
            loader, self._metadata_loader = self._metadata_loader, None
            self.metadata.update(loader())
        records, self._meta_records = self._meta_records, []
        for name, md in records:
            self._take_metadata(name, md)
        return self.metadata

    def _take_metadata(self, name: str, md: dict[str, str]) -> None:
        if name == "rosbag2" and "serialized_metadata" in md:
            # rosbag2 embeds its metadata.yaml here; its custom_data is our bag metadata.
            from ruamel.yaml import YAML

            try:
                info = YAML(typ="safe").load(md["serialized_metadata"]) or {}
            except Exception:  # unreadable embedded YAML: the messages are still fine
                return
            for k, v in (info.get("custom_data") or {}).items():
                self.metadata.setdefault(str(k), str(v))
        else:
            for k, v in md.items():
                self.metadata.setdefault(f"{name}.{k}" if name else k, v)

    def read(self, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
        """Messages of ``topics`` from every file, merged by log time.

        Payloads are zero-copy memoryviews into the memory-mapped file where the chunk is
        uncompressed (bytes of the decompressed chunk otherwise).
        """
        wanted = [t for t in topics if t in self.topics]
        for t in wanted:
            enc = self.topics[t].encoding
            if enc != "cdr":
                raise InputError(
                    f"{self.path}: topic {t} is encoded as {enc!r}; chamelion reads ROS 2 (cdr) MCAP"
                )
        if not wanted:
            return
        streams = [self._read_file(k, set(wanted)) for k in range(len(self.files))]
        merged = streams[0] if len(streams) == 1 else heapq.merge(*streams, key=lambda m: (m[0], m[1]))
        for log_time, _, topic, data in merged:
            yield topic, log_time, data

    def _read_file(self, k: int, wanted: set[str]) -> Iterator[tuple[int, int, str, Any]]:
        from mcap.exceptions import McapError

        f, summary = self.files[k], self._summaries[k]
        try:
            if summary.chunk_indexes:
                yield from self._chunked(k, wanted)
                return
            # Messages outside chunks (an unchunked writer): the mcap library's reader handles it.
            for n, (_, channel, message) in enumerate(
                self._readers[k].iter_messages(topics=sorted(wanted), log_time_order=True)
            ):
                yield message.log_time, n, channel.topic, message.data
        except McapError as exc:
            raise InputError(f"{f}: MCAP file is corrupt ({exc})") from None
        except (ValueError, KeyError, OSError, EOFError, struct.error, IndexError) as exc:
            raise InputError(
                f"{f}: MCAP file is corrupt or truncated ({type(exc).__name__}: {exc})"
            ) from None

    def _mmap(self, k: int) -> memoryview:
        while len(self._maps) <= k:
            self._maps.append(None)
        if self._maps[k] is None:
            fh = self._handles[k]
            self._maps[k] = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        return memoryview(self._maps[k])

    def _release(self, k: int, chunk: Any) -> None:
        """Let the kernel drop the mapped pages of a chunk read two chunks ago.

        Without this, every page read stays mapped, so RSS grows by the bytes read (~210 MB over a
        1000-scan session, measured in bench/detect.py). Dropping pages of a read-only file mapping
        is always safe: a view still pointing there faults them back in from the file.
        """
        mm = self._maps[k] if k < len(self._maps) else None
        if mm is None or not hasattr(mmap, "MADV_DONTNEED"):
            return
        page = mmap.PAGESIZE
        start = -(-chunk.chunk_start_offset // page) * page
        end = ((chunk.chunk_start_offset + chunk.chunk_length) // page) * page
        if end > start:
            with contextlib.suppress(OSError, ValueError):  # advice only: never fail a read over it
                mm.madvise(mmap.MADV_DONTNEED, start, end - start)

    def _chunked(self, k: int, wanted: set[str]) -> Iterator[tuple[int, int, str, Any]]:
        """Walk the chunks of file ``k`` directly (the mcap library copies every record twice).

        Chunk record: opcode u8, length u64, then start u64, end u64, uncompressed size u64,
        crc u32, compression (u32-prefixed string), records (u64-prefixed). Message record inside:
        opcode 0x05, length u64, channel u16, sequence u32, log_time u64, publish_time u64, data.
        """
        summary = self._summaries[k]
        ids = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in wanted}
        chunks = sorted(
            (c for c in summary.chunk_indexes if ids.keys() & c.message_index_offsets.keys()),
            key=lambda c: (c.message_start_time, c.chunk_start_offset),
        )
        mm = self._mmap(k)
        u32, u64 = struct.Struct("<I"), struct.Struct("<Q")
        head = struct.Struct("<BQ")
        msg_head = struct.Struct("<HIQQ")
        seq = 0
        pending: list[tuple[int, int, str, Any]] = []
        for i, c in enumerate(chunks):
            pos = c.chunk_start_offset
            op, _ = head.unpack_from(mm, pos)
            if op != 0x06:
                raise InputError(f"{self.files[k]}: MCAP chunk index points at a record of type {op:#x}")
            pos += 9 + 28
            (clen,) = u32.unpack_from(mm, pos)
            compression = bytes(mm[pos + 4 : pos + 4 + clen]).decode()
            pos += 4 + clen
            (rlen,) = u64.unpack_from(mm, pos)
            pos += 8
            if compression == "":
                records: Any = mm[pos : pos + rlen]
            else:
                records = memoryview(_decompress(compression, mm[pos : pos + rlen], c.uncompressed_size))
            out: list[tuple[int, int, str, Any]] = []
            p, end = 0, len(records)
            while p + 9 <= end:
                op, length = head.unpack_from(records, p)
                if op == 0x05:
                    cid, _, log_time, _ = msg_head.unpack_from(records, p + 9)
                    topic = ids.get(cid)
                    if topic is not None:
                        out.append((log_time, seq, topic, records[p + 9 + 22 : p + 9 + length]))
                        seq += 1
                p += 9 + length
            if p != end:
                raise InputError(f"{self.files[k]}: MCAP chunk at byte {c.chunk_start_offset} is malformed")
            out.sort(key=lambda m: (m[0], m[1]))
            if pending:
                out = list(heapq.merge(pending, out, key=lambda m: (m[0], m[1])))
            # Chunks may overlap in time: hold back what is not earlier than the next chunk's start.
            nxt = chunks[i + 1].message_start_time if i + 1 < len(chunks) else None
            cut = len(out) if nxt is None else bisect.bisect_left(out, nxt, key=lambda m: m[0])
            yield from out[:cut]
            pending = out[cut:]
            if i >= 1:
                self._release(k, chunks[i - 1])
        yield from pending

    def decode(self, topic: str, payload: Any) -> Any:
        """rosbags' CDR deserializer for everything that is not a point cloud."""
        if self._ts is None:
            self._ts = typestore()
        msgtype = self.topics[topic].msgtype
        try:
            return self._ts.deserialize_cdr(payload, msgtype)
        except KeyError:
            raise InputError(f"{self.path}: message type {msgtype} on {topic} is not known") from None
        except Exception as exc:
            raise InputError(f"{self.path}: cannot decode a {msgtype} message on {topic} ({exc})") from None

    def cloud(self, topic: str, payload: Any) -> Any:
        """Parse a PointCloud2 without copying its point data."""
        from chamelion_cli.io.cdr import parse_pointcloud2

        return parse_pointcloud2(payload)

    def close(self) -> None:
        """Close every file handle (a memory map still viewed by live arrays is left to the GC)."""
        for m in self._maps:
            if m is not None:
                with contextlib.suppress(BufferError):
                    m.close()
        self._maps.clear()
        for fh in self._handles:
            fh.close()
        self._handles.clear()
        self._readers.clear()


@dataclass
class _Stats:
    message_count: int = 0
    message_start_time: int = 0
    message_end_time: int = 0
    channel_message_counts: dict[int, int] = field(default_factory=dict)


@dataclass
class _LinearSummary:
    """What a summary section would say, gathered by reading an unindexed MCAP file once."""

    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    statistics: _Stats = field(default_factory=_Stats)
    chunk_indexes: list[Any] = field(default_factory=list)  # empty: read with the mcap library
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)


def _scan_summary(fh: Any) -> _LinearSummary:
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    out = _LinearSummary()
    st = out.statistics
    fh.seek(0)
    for rec in StreamReader(fh).records:
        if isinstance(rec, Schema):
            out.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            out.channels[rec.id] = rec
        elif isinstance(rec, Message):
            st.channel_message_counts[rec.channel_id] = st.channel_message_counts.get(rec.channel_id, 0) + 1
            st.message_start_time = (
                rec.log_time if not st.message_count else min(st.message_start_time, rec.log_time)
            )
            st.message_end_time = max(st.message_end_time, rec.log_time)
            st.message_count += 1
        elif isinstance(rec, Metadata):
            out.metadata.append((rec.name, dict(rec.metadata)))
    fh.seek(0)
    return out


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        raw: bytes = lz4.frame.decompress(data)
        return raw
    raise InputError(f"MCAP chunk compression {compression!r} is not supported (zstd, lz4)")
