"""MCAP files of a recording: ros1msg schemas derived from the ring dtypes, a chunk-per-flush writer, a truncation-tolerant reader.

Each structured numpy row (SAMPLE_DTYPE, EVENT_DTYPE: packed little-endian fields) is byte
for byte a ROS 1 message whose definition lists the same fields in the same order, so a
row's raw bytes are the message payload (no per-sample encoding) and Foxglove/Lichtblick
decode the channels from the schema text. The schema is derived from the dtype at run
time, so columns added to the dtypes are recorded without touching this module; the reader
rebuilds the dtype from the file's own schema, so old recordings stay readable.

A kill -9 leaves a file without summary (and maybe a torn last record): `read_recording`
keeps every complete, CRC-valid chunk and reports `truncated`; `recover` rewrites such a
file into a finished one.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message, Metadata, MetadataIndex, Schema, Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader, breakup_chunk

from backend import __version__

SAMPLES_TOPIC = "/samples"
EVENTS_TOPIC = "/events"
SCHEMA_NAMES = {SAMPLES_TOPIC: "needle_console/Sample", EVENTS_TOPIC: "needle_console/Event"}
METADATA_NAME = "needle-console"
PROFILE = "ros1"
LIBRARY = f"needle-console/{__version__}"
_MAGIC = b"\x89MCAP0\r\n"

# numpy kind+size -> ROS 1 primitive (ROS 1 serialises primitives little-endian, unpadded).
_TO_ROS1 = {
    ("f", 8): "float64", ("f", 4): "float32",
    ("i", 8): "int64", ("i", 4): "int32", ("i", 2): "int16", ("i", 1): "int8",
    ("u", 8): "uint64", ("u", 4): "uint32", ("u", 2): "uint16", ("u", 1): "uint8",
    ("b", 1): "bool",
}
_FROM_ROS1 = {v: (k[0] if k[0] != "b" else "b", k[1]) for k, v in _TO_ROS1.items()}
_FIELD_RE = re.compile(r"^([a-z0-9]+)(?:\[(\d+)\])?\s+([A-Za-z_][A-Za-z0-9_]*)$")

# A chunk ends at every flush (the recorder flushes every few ms) and at this size at the latest,
# so catching up after a stall also leaves the file in small, individually readable pieces:
# a kill loses at most the chunk in progress (issue 8: 1 MiB chunks lost up to 2.4 s of 5 kHz data).
CHUNK_BYTES = 16 * 1024

_COMPRESSORS = {"lz4": lz4.frame.compress, "zstd": zstandard.compress, "none": bytes}
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])  # one (time, offset) pair of a message index


class RecordingFormatError(ValueError):
    """A file is not a readable needle-console recording; the message says why in one line."""


def ros1_schema(dtype: np.dtype) -> str:
    """ROS 1 message definition whose serialisation equals the packed bytes of one `dtype` row."""
    if dtype.fields is None:
        raise ValueError("ros1_schema: dtype must be structured")
    lines = []
    offset = 0
    for name in dtype.names:
        ft, off = dtype.fields[name][:2]
        if off != offset:
            raise ValueError(f"ros1_schema: field {name!r} is padded/reordered; rows must be packed")
        base, shape = (ft.subdtype if ft.subdtype else (ft, ()))
        if base.byteorder == ">" or (base.kind, base.itemsize) not in _TO_ROS1:
            raise ValueError(f"ros1_schema: field {name!r} has unsupported type {ft.str}")
        if len(shape) > 1:
            raise ValueError(f"ros1_schema: field {name!r}: only 1-D fixed arrays are supported")
        suffix = f"[{shape[0]}]" if shape else ""
        lines.append(f"{_TO_ROS1[(base.kind, base.itemsize)]}{suffix} {name}")
        offset += ft.itemsize
    return "\n".join(lines) + "\n"


def dtype_from_ros1(text: str) -> np.dtype:
    """Inverse of `ros1_schema` (comments and blank lines ignored)."""
    fields = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _FIELD_RE.match(line)
        if m is None or m.group(1) not in _FROM_ROS1:
            raise RecordingFormatError(f"unsupported schema line {raw.strip()!r}")
        kind, size = _FROM_ROS1[m.group(1)]
        code = "?" if kind == "b" else f"<{kind}{size}"
        fields.append((m.group(3), code, (int(m.group(2)),)) if m.group(2) else (m.group(3), code))
    if not fields:
        raise RecordingFormatError("empty message schema")
    return np.dtype(fields)


class RecordingWriter:
    """One MCAP file with a `/samples` and an `/events` channel (rows of the given dtypes).

    `write(topic, rows)` buffers rows in the current chunk; `flush()` ends the chunk and hands
    it to the OS (what a kill -9 keeps); `fsync()` asks the disk to keep it (power loss);
    `close()` writes the summary. Any OSError from the file propagates to the caller.

    The records are those of mcap's own Writer (chunked, compressed, message indexes, summary
    with statistics and chunk/metadata indexes, CRCs), except that schemas and channels sit
    before the first chunk rather than inside it, so even a file killed before its first flush
    names its channels. Why not mcap's Writer: it encodes, indexes and counts each message in
    Python (~14 µs per row, 7 % of a core at 5 kHz plus ~150 µs per flush; benchmarks/stack_cpu.py);
    here a whole batch of rows becomes its message records and index in a few numpy operations.
    """

    def __init__(self, path: str | Path, dtypes: dict[str, np.dtype], metadata: dict[str, str], *,
                 compression: str = "lz4", opener: Callable[[Path], IO[bytes]] | None = None) -> None:
        if compression not in _COMPRESSORS:
            raise ValueError(f"compression must be one of {', '.join(_COMPRESSORS)}, got {compression!r}")
        self.path = Path(path)
        self._fh = opener(self.path) if opener is not None else open(self.path, "xb")
        self._compression = "" if compression == "none" else compression
        self._compress = _COMPRESSORS[compression]
        self._pos = 0  # bytes handed to the file: the offsets the summary points at
        self._dtypes = dict(dtypes)
        self._schemas: list[Schema] = []
        self._channels: dict[str, Channel] = {}
        self._records: dict[str, np.dtype] = {}  # topic -> dtype of one message record of its rows
        b = RecordBuilder()
        Header(profile=PROFILE, library=LIBRARY).write(b)
        for i, (topic, dt) in enumerate(self._dtypes.items(), start=1):
            schema = Schema(id=i, name=SCHEMA_NAMES.get(topic, "needle_console" + topic.replace("/", "_")),
                            encoding="ros1msg", data=ros1_schema(dt).encode())
            channel = Channel(id=i, topic=topic, message_encoding="ros1", schema_id=i, metadata={})
            schema.write(b)
            channel.write(b)
            self._schemas.append(schema)
            self._channels[topic] = channel
            self._records[topic] = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"),
                                             ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8"),
                                             ("data", "V%d" % dt.itemsize)])
        self._emit(_MAGIC + b.end())
        Metadata(name=METADATA_NAME, metadata=dict(metadata)).write(b)
        record = b.end()
        self._metadata_index = MetadataIndex(offset=self._pos, length=len(record), name=METADATA_NAME)
        self._emit(record)
        self._pending: list[tuple[int, np.ndarray]] = []  # (channel id, message records) of the open chunk
        self._pending_bytes = 0
        # Per written chunk: (start time, end time, offset, length, message index offsets, their length,
        # compressed size, uncompressed size), as the summary's ChunkIndex records want them.
        self._chunks: list[tuple] = []
        self._counts: dict[int, int] = {}  # channel id -> messages written
        self._t_range: tuple[int, int] | None = None  # (first, last) log time ns over the file
        self.rows_written = {t: 0 for t in self._dtypes}
        self.closed = False
        self.flush()

    def write(self, topic: str, rows: np.ndarray) -> None:
        """Add `rows` (structured, with `t_s` and `seq`) as one message each; log time = t_s in ns."""
        n = len(rows)
        if n == 0:
            return
        dt = self._dtypes[topic]
        if rows.dtype != dt:
            raise ValueError(f"{topic}: rows have dtype {rows.dtype}, channel has {dt}")
        t_ns = np.rint(rows["t_s"] * 1e9).astype(np.int64)
        if t_ns.min() < 0:
            raise ValueError(f"{topic}: negative loop time in rows")
        recs = np.empty(n, self._records[topic])
        recs[["opcode", "length", "channel_id"]] = (Opcode.MESSAGE, recs.dtype.itemsize - 9,  # length: after opcode+length
                                                    self._channels[topic].id)
        recs["sequence"] = rows["seq"] & 0xFFFFFFFF  # MCAP message sequence is uint32
        recs["log_time"] = t_ns
        recs["publish_time"] = t_ns
        recs["data"] = np.ascontiguousarray(rows).view(np.dtype((np.void, dt.itemsize)))
        size = recs.dtype.itemsize
        cid = self._channels[topic].id
        i = 0
        while i < n:
            # As mcap's Writer: a chunk ends at the first message that takes it past CHUNK_BYTES.
            take = min(n - i, max(0, CHUNK_BYTES - self._pending_bytes) // size + 1)
            self._pending.append((cid, recs[i:i + take] if take < n else recs))
            self._pending_bytes += take * size
            i += take
            if self._pending_bytes > CHUNK_BYTES:
                self._end_chunk()
        self.rows_written[topic] += n

    def _emit(self, data: bytes) -> None:
        self._fh.write(data)
        self._pos += len(data)

    def _end_chunk(self) -> None:
        """Write the open chunk (if it holds a message) and its message indexes as one write.

        Runs every flush (200 times a second in the recorder), so it keeps to a few numpy and
        struct calls per channel; the chunk index entries become records only at close."""
        if not self._pending:
            return
        pending, self._pending, self._pending_bytes = self._pending, [], 0
        data = pending[0][1].tobytes() if len(pending) == 1 else b"".join(r.tobytes() for _, r in pending)
        index: dict[int, list[np.ndarray]] = {}
        offset = 0
        t0 = t1 = None
        for cid, r in pending:
            n = len(r)
            entries = np.empty(n, _INDEX_ENTRY)
            times = r["log_time"]
            entries["log_time"] = times
            entries["offset"] = np.arange(offset, offset + n * r.dtype.itemsize, r.dtype.itemsize, dtype=np.uint64)
            index.setdefault(cid, []).append(entries)
            offset += r.nbytes
            lo, hi = int(times.min()), int(times.max())
            t0 = lo if t0 is None or lo < t0 else t0
            t1 = hi if t1 is None or hi > t1 else t1
            self._counts[cid] = self._counts.get(cid, 0) + n
        compressed = self._compress(data)
        comp = self._compression.encode()
        # Chunk record: start/end time, uncompressed size and CRC, compression, the records.
        head = struct.pack("<BQQQQII", Opcode.CHUNK, 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(compressed), t0, t1,
                           len(data), zlib.crc32(data), len(comp))
        chunk_len = len(head) + len(comp) + 8 + len(compressed)
        start = self._pos
        parts = [head, comp, struct.pack("<Q", len(compressed)), compressed]
        offsets = {}
        at = start + chunk_len
        for cid, arrays in index.items():
            entries = arrays[0] if len(arrays) == 1 else np.concatenate(arrays)
            offsets[cid] = at
            parts.append(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + entries.nbytes, cid, entries.nbytes))
            parts.append(entries.tobytes())
            at += 15 + entries.nbytes
        self._emit(b"".join(parts))
        self._chunks.append((t0, t1, start, chunk_len, offsets, at - start - chunk_len, len(compressed), len(data)))
        self._t_range = (t0, t1) if self._t_range is None else (min(self._t_range[0], t0), max(self._t_range[1], t1))

    def flush(self) -> None:
        self._end_chunk()
        self._fh.flush()

    def lock(self) -> None:
        """Hold an exclusive flock while writing: recovery skips files whose writer is alive."""
        try:
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except (AttributeError, OSError, ValueError):
            pass  # an injected file layer without a descriptor

    def fileno(self) -> int:
        return self._fh.fileno()

    def fsync(self) -> None:
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def _finish(self) -> None:
        """The open chunk, then DataEnd, the summary (schemas, channels, statistics, chunk and
        metadata indexes, each group listed in a summary offset), the footer and the magic."""
        self._end_chunk()
        b = RecordBuilder()
        DataEnd(data_section_crc=0).write(b)
        self._emit(b.end())
        summary_start = self._pos
        t0, t1 = self._t_range or (0, 0)
        stats = Statistics(message_count=sum(self._counts.values()), schema_count=len(self._schemas),
                           channel_count=len(self._channels), attachment_count=0, metadata_count=1,
                           chunk_count=len(self._chunks), message_start_time=t0, message_end_time=t1,
                           channel_message_counts=dict(self._counts))
        chunk_indexes = [ChunkIndex(message_start_time=c0, message_end_time=c1, chunk_start_offset=at,
                                    chunk_length=length, message_index_offsets=offsets, message_index_length=mi_len,
                                    compression=self._compression, compressed_size=csize, uncompressed_size=usize)
                         for c0, c1, at, length, offsets, mi_len, csize, usize in self._chunks]
        groups = ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, list(self._channels.values())),
                  (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, chunk_indexes),
                  (Opcode.METADATA_INDEX, [self._metadata_index]))
        offsets = []
        for opcode, records in groups:
            if not records:
                continue
            at = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + at, group_length=b.count - at))
        offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), zlib.crc32(summary))
        Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc).write(b)
        self._emit(summary + b.end() + _MAGIC)

    def close(self) -> None:
        """Write the summary and close (idempotent). The file handle is closed even on error."""
        if self.closed:
            return
        self.closed = True
        try:
            self._finish()
            self.fsync()
        finally:
            self._fh.close()

    def abandon(self) -> None:
        """Close the handle without a summary (after an I/O error; `recover` finishes it later)."""
        if self.closed:
            return
        self.closed = True
        try:
            self._fh.close()
        except OSError:
            pass


@dataclass
class RecordingData:
    """What a recording file holds: rows per topic, its metadata, whether it was cut short.

    `rewritten` is True only on what `recover` returns when that call rewrote the file (the
    "recovered" metadata flag, by contrast, stays in the file for good)."""

    path: Path
    rows: dict[str, np.ndarray]
    metadata: dict[str, str]
    truncated: bool
    schemas: dict[str, str] = field(default_factory=dict)
    tail_error: str = ""
    rewritten: bool = False

    @property
    def samples(self) -> np.ndarray:
        return self.rows[SAMPLES_TOPIC]

    @property
    def events(self) -> np.ndarray:
        return self.rows[EVENTS_TOPIC]

    @property
    def configuration(self) -> dict:
        text = self.metadata.get("configuration", "")
        return json.loads(text) if text else {}


def read_recording(path: str | Path) -> RecordingData:
    """Read every complete chunk of a needle-console MCAP file, with or without its summary.

    Raises RecordingFormatError (one line) for a missing, foreign or corrupt file.
    A torn or missing tail (kill -9) is not an error: `truncated` is set instead.
    """
    path = Path(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise RecordingFormatError(f"{path}: cannot open: {exc.strerror or exc}") from None
    with fh:
        if fh.read(8) != _MAGIC:
            raise RecordingFormatError(f"{path}: not an MCAP file (bad magic)")
        fh.seek(0)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        parts: dict[int, list[bytes]] = {}
        metadata: dict[str, str] = {}
        truncated = True
        tail_error = ""

        def take(rec) -> None:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                parts.setdefault(rec.channel_id, []).append(rec.data)

        reader = StreamReader(fh, emit_chunks=True, validate_crcs=False, record_size_limit=1 << 30)
        it = reader.records
        while True:
            try:
                rec = next(it)
                if isinstance(rec, Chunk):
                    # Decode the whole chunk before using any of it: a torn chunk adds nothing.
                    inner = breakup_chunk(rec, validate_crc=True)
                    for r in inner:
                        take(r)
                    continue
            except StopIteration:
                truncated = False
                break
            except (McapError, ValueError, EOFError, RuntimeError, OSError, MemoryError, struct.error) as exc:
                # Anything after the last good record is a torn tail: stop there.
                tail_error = f"{type(exc).__name__}: {exc}"
                break
            take(rec)
            if isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                metadata = dict(rec.metadata)
            if isinstance(rec, Footer):
                truncated = False
                break

    by_topic = {c.topic: c for c in channels.values()}
    if SAMPLES_TOPIC not in by_topic:
        if not channels and truncated:
            raise RecordingFormatError(f"{path}: corrupt or empty MCAP file ({tail_error or 'no channels'})")
        raise RecordingFormatError(f"{path}: not a needle-console recording (no {SAMPLES_TOPIC} channel)")
    rows: dict[str, np.ndarray] = {}
    schema_text: dict[str, str] = {}
    for topic in (SAMPLES_TOPIC, EVENTS_TOPIC):
        ch = by_topic.get(topic)
        if ch is None:
            raise RecordingFormatError(f"{path}: not a needle-console recording (no {topic} channel)")
        sch = schemas.get(ch.schema_id)
        if sch is None or sch.encoding != "ros1msg" or ch.message_encoding != "ros1":
            raise RecordingFormatError(f"{path}: channel {topic} is not ros1-encoded")
        text = sch.data.decode("utf-8", "replace")
        dt = dtype_from_ros1(text)
        chunks = parts.get(ch.id, [])
        bad = next((len(d) for d in chunks if len(d) != dt.itemsize), None)
        if bad is not None:
            raise RecordingFormatError(f"{path}: {topic} message of {bad} bytes, schema says {dt.itemsize}")
        rows[topic] = np.frombuffer(b"".join(chunks), dtype=dt).copy() if chunks else np.zeros(0, dt)
        schema_text[topic] = text
    return RecordingData(path, rows, metadata, truncated, schema_text, tail_error)


def recover(path: str | Path, compression: str = "lz4") -> RecordingData:
    """Finish a file that lost its summary (kill -9): rewrite its complete chunks with a summary.

    The rewrite goes to a temporary file that replaces the original only once it is fsynced,
    so a crash during recovery leaves the truncated original intact. Returns what was kept, with
    `rewritten` set if this call rewrote the file (a finished file is returned as read, unchanged).
    """
    path = Path(path)
    data = read_recording(path)
    if not data.truncated:
        return data
    tmp = path.with_suffix(path.suffix + ".recovering")
    tmp.unlink(missing_ok=True)
    meta = dict(data.metadata, recovered="true")
    w = RecordingWriter(tmp, {t: r.dtype for t, r in data.rows.items()}, meta, compression=compression)
    try:
        for topic, rows in data.rows.items():
            w.write(topic, rows)
        w.close()
    except BaseException:
        w.abandon()
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return RecordingData(path, data.rows, meta, False, data.schemas, data.tail_error, rewritten=True)
