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
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Chunk, Footer, Message, Metadata, Schema, Channel
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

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

_COMPRESSION = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}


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
    """

    def __init__(self, path: str | Path, dtypes: dict[str, np.dtype], metadata: dict[str, str], *,
                 compression: str = "lz4", opener: Callable[[Path], IO[bytes]] | None = None) -> None:
        self.path = Path(path)
        self._fh = opener(self.path) if opener is not None else open(self.path, "xb")
        self._w = Writer(self._fh, chunk_size=CHUNK_BYTES, compression=_COMPRESSION[compression])
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._dtypes = dict(dtypes)
        self._channels: dict[str, int] = {}
        for topic, dt in self._dtypes.items():
            sid = self._w.register_schema(SCHEMA_NAMES.get(topic, "needle_console" + topic.replace("/", "_")),
                                          "ros1msg", ros1_schema(dt).encode())
            self._channels[topic] = self._w.register_channel(topic, "ros1", sid)
        self._w.add_metadata(METADATA_NAME, metadata)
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
        cid = self._channels[topic]
        size = dt.itemsize
        blob = rows.tobytes()
        times = np.rint(rows["t_s"] * 1e9).astype(np.int64).tolist()
        seqs = (rows["seq"] & 0xFFFFFFFF).tolist()  # MCAP message sequence is uint32
        add = self._w.add_message
        for i in range(n):
            t = times[i]
            add(cid, t, blob[i * size:(i + 1) * size], t, seqs[i])
        self.rows_written[topic] += n

    def flush(self) -> None:
        self._w.flush()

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

    def close(self) -> None:
        """Write the summary and close (idempotent). The file handle is closed even on error."""
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()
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
