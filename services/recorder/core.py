"""The recorder's log writer: bus samples in (key, payload bytes, receive time), MCAP files out.

Pure in the sense the services use the word: no Zenoh and no clock. Every time it acts on comes in
with the samples (and with `tick`), so tests drive rotation and flushing with made-up timestamps
and the same code runs live and offline.

What a file holds, and why
--------------------------
* The payload exactly as it was on the bus, never re-encoded: a log is evidence of what the
  services saw, including fields a newer producer added that this code does not know.
* One MCAP channel per concrete key (`rampguide/a12/cam/c1/tracks`), not per topic, because the
  key is what a subscriber chose and what replay must publish on again. The channel metadata
  names the registry topic and its field values ({"topic": "cam.tracks", "site": "a12",
  "camera": "c1"}) so a reader needs no key parsing; message encoding `msgpack`.
* One schema per message type, JSON Schema generated from the struct (schemas.messages), so a
  recording stays readable without this code base.
* log_time is the receive time, publish_time the message's own `t_ns` (the time its content
  refers to), sequence the bus `seq` (MCAP keeps 32 bits of it).
* zstd-compressed chunks, and a metadata record `rampguide.recording` describing the run.

Crash safety
------------
MCAP writers collect messages in an in-memory chunk and write it when it is full, and the summary
only at `finish`. A recorder killed mid-chunk loses the whole chunk, and at a low message rate a
chunk of the default 1 MiB takes minutes to fill. The mcap writer's `Writer.flush()` (present in
mcap 1.6.0) closes the chunk in progress and flushes the stream, so this writer calls it once the
oldest unwritten message is `flush_s` (1 s) old, judged by receive times and by `tick(now)`
between samples; it also closes chunks at `chunk_bytes` of uncompressed data, which bounds memory
at high rates. After every flush the file is fsynced (unless fsync=False), so a crash of the
process, or of the machine, loses at most about one second of data. The file left behind has no
summary and no footer; logtools.salvage turns it into a valid file. Closing chunks every second
costs some compression (each chunk compresses on its own) and one fsync per second.

Rotation
--------
A file is closed (finished: summary and footer written) once it reaches `rotate_bytes` on disk
(checked after each chunk, so it may exceed the limit by one compressed chunk plus the summary)
or once `rotate_s` has passed since its first message; the next message opens
`<prefix>-<UTC time of its receive time>-<index>.mcap`. Files are opened lazily, so an idle
recorder leaves no empty files. Each file is self-contained (its own schemas and channels).

Accounting
----------
Samples on keys that are not in the registry, or whose topic is not `recorded`, are counted and
skipped. Of the rest, only the header is decoded on the fast path (`_Header`: t_ns, seq, source,
replay) to count losses: a gap in `seq` per key and source (each publishing bus numbers its own
messages) counts as one gap and as many missing messages as it skips; a seq that does not
increase counts as `seq_backwards` (a restarted publisher, or a duplicate). With validate=True
(the default) the payload is also decoded as its topic's full type, and what fails (header or
body) is counted as undecodable or rejected and not written; with validate=False it is written
anyway, so a broken producer can be debugged from the log.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, BinaryIO, Literal

import msgspec
from mcap.writer import CompressionType, Writer

from schemas import messages, topics
from schemas.messages import SchemaError

__all__ = [
    "DEFAULT_CHUNK_BYTES",
    "DEFAULT_FLUSH_S",
    "FILE_METADATA",
    "LIBRARY",
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "ChannelStats",
    "LogWriter",
    "Outcome",
    "schema_name",
]

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
LIBRARY = "rampguide-recorder/1"
FILE_METADATA = "rampguide.recording"
DEFAULT_CHUNK_BYTES = 256 * 1024
DEFAULT_FLUSH_S = 1.0
# Per-key state (loss detection, per-channel stats) is kept for at most this many keys: keys with
# a vehicle in them come and go all day, and the recorder must not grow without bound. The
# least recently seen key is forgotten first; the totals are kept regardless.
MAX_TRACKED_KEYS = 50_000
# MCAP channel ids are 16 bits: a file that would need more channels is rotated.
MAX_CHANNELS = 65_535

Outcome = Literal["written", "unregistered", "unrecorded", "undecodable", "rejected"]

_U32 = 2**32


class _Header(msgspec.Struct):
    """The common header alone: decoding it skips the body without building it."""

    t_ns: Annotated[int, msgspec.Meta(ge=0)] = 0
    seq: Annotated[int, msgspec.Meta(ge=0)] = 0
    source: str = ""
    replay: bool = False


_HEADER = msgspec.msgpack.Decoder(_Header)
_SCHEMA_DATA: dict[type, bytes] = {}


def schema_name(type_: type) -> str:
    """The MCAP schema name of a message type: where its definition lives."""
    return f"{type_.__module__}.{type_.__qualname__}"


def _schema_data(type_: type[messages.Message]) -> bytes:
    data = _SCHEMA_DATA.get(type_)
    if data is None:
        data = _SCHEMA_DATA[type_] = json.dumps(messages.json_schema(type_),
                                                sort_keys=True).encode()
    return data


@dataclasses.dataclass
class ChannelStats:
    """What arrived on one concrete key. seq_gaps: how often seq jumped; seq_missing: how many
    messages those jumps skipped; seq_backwards: seq did not increase (restart or duplicate)."""

    key: str
    topic: str
    received: int = 0
    written: int = 0
    undecodable: int = 0
    rejected: int = 0
    seq_gaps: int = 0
    seq_missing: int = 0
    seq_backwards: int = 0


def _positive(name: str, value: float | None, *, allow_none: bool = True) -> None:
    if value is None and allow_none:
        return
    if (isinstance(value, bool) or not isinstance(value, int | float)
            or not math.isfinite(value) or value <= 0):
        raise ValueError(f"{name} must be a positive number{' or None' if allow_none else ''}, "
                         f"not {value!r}")


class LogWriter:
    """Writes bus samples into rotating MCAP files in out_dir. Not thread-safe: one thread (the
    recorder's writer thread) owns it.

    rotate_bytes / rotate_s: close a file at this size / age (None: never). metadata: extra
    string pairs for the `rampguide.recording` record of every file (site, instance...)."""

    def __init__(self, out_dir: str | os.PathLike[str], *, prefix: str = "rampguide",
                 rotate_bytes: int | None = None, rotate_s: float | None = None,
                 flush_s: float = DEFAULT_FLUSH_S, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 validate: bool = True, fsync: bool = True,
                 metadata: Mapping[str, str] | None = None) -> None:
        if not prefix or any(c in prefix for c in "/\\") or prefix.startswith("."):
            raise ValueError(f"prefix {prefix!r} must be a plain, non-hidden file name part")
        _positive("rotate_bytes", rotate_bytes)
        _positive("rotate_s", rotate_s)
        _positive("flush_s", flush_s, allow_none=False)
        _positive("chunk_bytes", chunk_bytes, allow_none=False)
        extra = dict(metadata or {})
        for k, v in extra.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise ValueError(f"metadata must map str to str, not {k!r}: {v!r}")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.rotate_bytes = None if rotate_bytes is None else int(rotate_bytes)
        self._rotate_ns = None if rotate_s is None else int(rotate_s * 1e9)
        self._flush_ns = int(flush_s * 1e9)
        self.chunk_bytes = int(chunk_bytes)
        self.validate = validate
        self.fsync = fsync
        self.metadata = extra
        self.files: list[Path] = []
        self._counters: dict[str, int] = {}
        self._stats: dict[str, ChannelStats] = {}
        self._last_seq: dict[tuple[str, str], int] = {}
        self._next_index = 0
        self._closed = False
        # The open file, if any.
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self._file_start_ns = 0
        self._channels: dict[str, int] = {}
        self._schemas: dict[type, int] = {}
        self._pending = 0           # messages in the chunk the writer has not written yet
        self._pending_since = 0     # receive time of the oldest of them

    # -- reports -----------------------------------------------------------------------------

    @property
    def counters(self) -> dict[str, int]:
        """Totals (received, written, unregistered, unrecorded, undecodable, rejected, seq_gaps,
        seq_missing, seq_backwards, files, write_errors) and the same per topic as
        '<counter>.<topic>'."""
        return dict(self._counters)

    def channels(self) -> dict[str, ChannelStats]:
        """Per concrete key, a copy of its stats (the most recently seen MAX_TRACKED_KEYS)."""
        return {k: dataclasses.replace(s) for k, s in self._stats.items()}

    @property
    def current_path(self) -> Path | None:
        """The file being written, or None between files."""
        return self.files[-1] if self._writer is not None else None

    def _bump(self, counter: str, topic_name: str | None = None, n: int = 1) -> None:
        self._counters[counter] = self._counters.get(counter, 0) + n
        if topic_name is not None:
            per = f"{counter}.{topic_name}"
            self._counters[per] = self._counters.get(per, 0) + n

    # -- input -------------------------------------------------------------------------------

    def write(self, key_expr: str, payload: bytes | bytearray | memoryview,
              recv_ns: int) -> Outcome:
        """Record one sample received at recv_ns (ns since the Unix epoch) and say what became
        of it. An OSError from the file system abandons the open file (the next sample opens a
        new one), is counted as write_errors and propagates."""
        if self._closed:
            raise RuntimeError("the log writer is closed")
        if not isinstance(recv_ns, int) or recv_ns < 0:
            raise ValueError(f"recv_ns must be a non-negative int, not {recv_ns!r}")
        data = bytes(payload)
        hit = topics.match(key_expr)
        if hit is None:
            self._bump("received")
            self._bump("unregistered")
            return "unregistered"
        topic, fields = hit
        self._bump("received", topic.name)
        if not topic.recorded or topic.type is None:
            self._bump("unrecorded", topic.name)
            return "unrecorded"
        stats = self._channel_stats(key_expr, topic.name)
        stats.received += 1
        try:
            header: _Header | None = _HEADER.decode(data)
        except msgspec.DecodeError:
            header = None
        if header is None:
            stats.undecodable += 1
            self._bump("undecodable", topic.name)
            if self.validate:
                return "undecodable"
        else:
            self._check_seq(key_expr, header, stats, topic.name)
            if self.validate:
                try:
                    messages.decode(data, topic.type)
                except SchemaError:
                    stats.rejected += 1
                    self._bump("rejected", topic.name)
                    return "rejected"
        t_ns = header.t_ns if header is not None else 0
        seq = header.seq % _U32 if header is not None else 0
        try:
            self._append(key_expr, topic, fields, data, recv_ns, t_ns, seq)
        except OSError:
            self._abandon()
            self._bump("write_errors")
            raise
        stats.written += 1
        self._bump("written", topic.name)
        return "written"

    def tick(self, now_ns: int) -> None:
        """Let time pass without a sample: flush a chunk that has waited flush_s, finish a file
        that has reached rotate_s. The owner calls it a few times a second."""
        if self._writer is None:
            return
        try:
            if self._rotation_due(now_ns):
                self._finish_file()
            else:
                self._maybe_flush(now_ns)
        except OSError:
            self._abandon()
            self._bump("write_errors")
            raise

    def close(self) -> None:
        """Finish the open file (summary and footer). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._writer is not None:
            try:
                self._finish_file()
            except OSError:
                self._abandon()
                self._bump("write_errors")
                raise

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- loss detection ----------------------------------------------------------------------

    def _channel_stats(self, key: str, topic_name: str) -> ChannelStats:
        stats = self._stats.pop(key, None)  # re-inserted last: the dict is in recency order
        if stats is None:
            stats = ChannelStats(key=key, topic=topic_name)
            if len(self._stats) >= MAX_TRACKED_KEYS:
                del self._stats[next(iter(self._stats))]
        self._stats[key] = stats
        return stats

    def _check_seq(self, key: str, header: _Header, stats: ChannelStats, topic_name: str) -> None:
        if header.seq == 0:  # not stamped by a bus: nothing to count
            return
        k = (key, header.source)
        last = self._last_seq.pop(k, None)
        if last is None and len(self._last_seq) >= MAX_TRACKED_KEYS:
            del self._last_seq[next(iter(self._last_seq))]
        self._last_seq[k] = header.seq
        if last is None:
            return
        if header.seq > last + 1:
            stats.seq_gaps += 1
            stats.seq_missing += header.seq - last - 1
            self._bump("seq_gaps", topic_name)
            self._bump("seq_missing", topic_name, header.seq - last - 1)
        elif header.seq <= last:
            stats.seq_backwards += 1
            self._bump("seq_backwards", topic_name)

    # -- files -------------------------------------------------------------------------------

    def _rotation_due(self, now_ns: int) -> bool:
        # A clock stepped backwards also closes the file, so file names stay in time order.
        return self._rotate_ns is not None and (now_ns - self._file_start_ns >= self._rotate_ns
                                                or now_ns < self._file_start_ns)

    def _append(self, key: str, topic: topics.Topic, fields: dict[str, str], data: bytes,
                recv_ns: int, t_ns: int, seq: int) -> None:
        if self._writer is not None and self._rotation_due(recv_ns):
            self._finish_file()
        if self._writer is None:
            self._open_file(recv_ns)
        assert self._writer is not None and self._file is not None
        channel_id = self._channels.get(key)
        if channel_id is None:
            if len(self._channels) >= MAX_CHANNELS:
                self._finish_file()
                self._open_file(recv_ns)
            channel_id = self._register(key, topic, fields)
        before = self._file.tell()
        self._writer.add_message(channel_id, log_time=recv_ns, data=data, publish_time=t_ns,
                                 sequence=seq)
        if self._file.tell() != before:
            # The writer closed a full chunk (this message included): push it to disk too.
            self._file.flush()
            self._sync()
            self._pending = 0
        else:
            if self._pending == 0:
                self._pending_since = recv_ns
            self._pending += 1
            self._maybe_flush(recv_ns)
        if self.rotate_bytes is not None and self._file.tell() >= self.rotate_bytes:
            self._finish_file()

    def _maybe_flush(self, now_ns: int) -> None:
        if self._pending and (now_ns - self._pending_since >= self._flush_ns
                              or now_ns < self._pending_since):
            assert self._writer is not None
            self._writer.flush()
            self._sync()
            self._pending = 0

    def _sync(self) -> None:
        if self.fsync and self._file is not None:
            os.fsync(self._file.fileno())

    def _open_file(self, t_ns: int) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t_ns // 1_000_000_000))
        while True:
            path = self.out_dir / f"{self.prefix}-{stamp}-{self._next_index:04d}.mcap"
            self._next_index += 1
            try:
                f = open(path, "xb")
            except FileExistsError:
                continue
            break
        try:
            writer = Writer(f, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
            writer.start(profile="", library=LIBRARY)
            writer.add_metadata(FILE_METADATA, {
                **self.metadata,
                "file_index": str(self._next_index - 1),
                "schema_version": str(messages.SCHEMA_VERSION),
                "first_receive_ns": str(t_ns),
            })
            f.flush()
        except BaseException:
            f.close()
            raise
        self._file, self._writer = f, writer
        self._file_start_ns = t_ns
        self._channels, self._schemas = {}, {}
        self._pending = 0
        self.files.append(path)
        self._bump("files")
        self._sync()

    def _register(self, key: str, topic: topics.Topic, fields: dict[str, str]) -> int:
        assert self._writer is not None and topic.type is not None
        schema_id = self._schemas.get(topic.type)
        if schema_id is None:
            schema_id = self._schemas[topic.type] = self._writer.register_schema(
                name=schema_name(topic.type), encoding=SCHEMA_ENCODING,
                data=_schema_data(topic.type))
        channel_id = self._channels[key] = self._writer.register_channel(
            topic=key, message_encoding=MESSAGE_ENCODING, schema_id=schema_id,
            metadata={"topic": topic.name, **fields})
        return channel_id

    def _finish_file(self) -> None:
        writer, f = self._writer, self._file
        assert writer is not None and f is not None
        writer.finish()
        f.flush()
        self._sync()
        f.close()
        self._writer = self._file = None
        self._pending = 0

    def _abandon(self) -> None:
        """Drop the open file after an I/O error: what reached it can be salvaged."""
        f, self._file, self._writer = self._file, None, None
        self._pending = 0
        if f is not None:
            try:
                f.close()
            except OSError:
                pass
