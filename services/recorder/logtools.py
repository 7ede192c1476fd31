"""Looking into recordings and rescuing the ones a crash left unfinished.

`info` summarises a file: from its summary section when it has a valid one (instant, whatever the
file size), otherwise by reading it from the start up to the first broken record, so it also
answers for a file whose recorder is still running or was killed. `salvage` reads such a file
with the streaming reader and rewrites everything readable into a valid MCAP file.

How far a broken file can be read: the recorder closes a chunk at least once a second (core.py),
and a chunk is all or nothing: it is compressed as a whole and carries a CRC of its content. So
a crash mid-chunk loses that chunk, about the last second, and everything before it is
recovered. Reading stops at the first record that is cut short, fails its CRC, does not parse or
refers to a schema or channel that was never defined; nothing after it is trusted, because a
record's length field is what finds the next one.

Bad input (a missing file, a file that is not MCAP, one broken before its first record) raises
LogError, whose message names the file and what is wrong, so the command line can print one line
instead of a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from schemas import topics

__all__ = ["MAGIC", "SALVAGE_METADATA", "LogError", "LogScan", "format_info", "info", "main",
           "salvage"]

MAGIC = b"\x89MCAP0\r\n"
SALVAGE_METADATA = "rampguide.salvage"


class LogError(ValueError):
    """A file that cannot be read as a recording; the message names the file and the problem."""


def _size(path: Path) -> int:
    try:
        if not path.is_file():
            raise LogError(f"{path}: no such file" if not path.exists() else
                           f"{path}: not a regular file")
        return path.stat().st_size
    except OSError as e:
        raise LogError(f"{path}: cannot read: {e.strerror or e}") from None


def _check_magic(path: Path, size: int) -> None:
    try:
        with open(path, "rb") as f:
            start = f.read(len(MAGIC))
    except OSError as e:
        raise LogError(f"{path}: cannot read: {e.strerror or e}") from None
    if size == 0:
        raise LogError(f"{path}: empty file, not an MCAP recording")
    if start != MAGIC:
        if MAGIC.startswith(start):
            raise LogError(f"{path}: only {size} bytes, cut short inside the MCAP magic")
        raise LogError(f"{path}: not an MCAP file (it starts with {start!r}, an MCAP file with "
                       f"{MAGIC!r})")


def _opcode_name(op: int) -> str:
    try:
        return Opcode(op).name
    except ValueError:
        return f"unknown (opcode 0x{op:02x})"


class LogScan:
    """The records of a file in file order, from the start up to the first broken record.

    Iterating yields the data-section records a copy needs (Header, Schema, Channel, Message,
    Metadata, Attachment; chunks are opened, indexes and the summary skipped). Afterwards:
    complete is True if the file read cleanly to its footer and closing magic; has_summary if
    that footer points at a summary; read_up_to is the byte offset up to which every record
    was sound; problem says why reading stopped early (None if it did not)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.size = _size(self.path)
        _check_magic(self.path, self.size)
        self.header: Header | None = None
        self.complete = False
        self.has_summary = False
        self.read_up_to = len(MAGIC)
        self.problem: str | None = None
        self.messages = 0

    def __iter__(self) -> Iterator[McapRecord]:
        schemas: set[int] = set()
        channels: dict[int, int] = {}
        in_data = True
        try:
            f = open(self.path, "rb")
        except OSError as e:
            raise LogError(f"{self.path}: cannot read: {e.strerror or e}") from None
        with f:
            reader = StreamReader(f, emit_chunks=True, record_size_limit=max(self.size, 1))
            records = reader.records
            footer_seen = False
            while True:
                start = f.tell() if self.header is not None else len(MAGIC)
                try:
                    record = next(records)
                    if self.header is not None and isinstance(record, Header):
                        raise ValueError("a second Header record")
                    out = self._check(record, schemas, channels, in_data)
                except StopIteration:
                    self.complete = footer_seen
                    return
                except Exception as e:  # anything a broken record makes the parser raise
                    problem = self._describe(f, start, e, footer_seen)
                    if self.header is None:
                        raise LogError(f"{self.path}: broken before its first record ends: "
                                       f"{problem}") from None
                    if not footer_seen:
                        self.problem = problem
                    return
                if self.header is None:
                    if not isinstance(record, Header):
                        raise LogError(f"{self.path}: the first record is a "
                                       f"{type(record).__name__}, not a Header: not a valid "
                                       "MCAP file")
                    self.header = record
                if isinstance(record, DataEnd):
                    in_data = False
                if isinstance(record, Footer):
                    footer_seen = True
                    self.has_summary = record.summary_start != 0
                if in_data:
                    self.read_up_to = f.tell()
                for r in out:
                    if isinstance(r, Message):
                        self.messages += 1
                    yield r

    def _check(self, record: McapRecord, schemas: set[int], channels: dict[int, int],
               in_data: bool) -> list[McapRecord]:
        """The records to yield for one file record; raises if it cannot be trusted."""
        if not in_data:  # the summary repeats schemas and channels: nothing new to copy
            return []
        if isinstance(record, Chunk):
            inner = breakup_chunk(record, validate_crc=True)
        elif isinstance(record, Schema | Channel | Message | Metadata | Attachment | Header):
            inner = [record]
        else:
            return []
        for r in inner:
            if isinstance(r, Schema):
                schemas.add(r.id)
            elif isinstance(r, Channel):
                if r.schema_id != 0 and r.schema_id not in schemas:
                    raise ValueError(f"channel {r.id} ({r.topic}) refers to schema "
                                     f"{r.schema_id}, which was never defined")
                channels[r.id] = r.schema_id
            elif isinstance(r, Message) and r.channel_id not in channels:
                raise ValueError(f"a message on channel {r.channel_id}, which was never defined")
        return inner

    def _describe(self, f: Any, start: int, e: BaseException, footer_seen: bool) -> str:
        if footer_seen:
            return f"no closing magic after the footer ({e})"
        try:
            f.seek(start)
            head = f.read(9)
        except (OSError, ValueError):
            head = b""
        if start >= self.size:
            return f"the file ends at byte {start} without a footer (an unfinished recording)"
        if len(head) < 9:
            return (f"the file ends inside a record header at byte {start} (cut short, e.g. by "
                    "a crash)")
        op, length = struct.unpack("<BQ", head)
        name = _opcode_name(op)
        if op == 0:
            return f"zero bytes from byte {start} on (space never written, e.g. after a crash)"
        if start + 9 + length > self.size:
            return (f"the file ends inside a {name} record that starts at byte {start} (cut "
                    "short, e.g. by a crash)")
        what = str(e) or type(e).__name__
        if isinstance(e, EndOfFile):
            what = "record extends beyond the end of the file"
        return f"corrupt {name} record at byte {start}: {what}"


# ---------------------------------------------------------------------------------------------
# info


def _utc(t_ns: int | None) -> str | None:
    if t_ns is None:
        return None
    s, ns = divmod(t_ns, 1_000_000_000)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(s)) + f".{ns // 1_000_000:03d}Z"


def _topic_name(channel: Channel) -> str:
    name = channel.metadata.get("topic")
    if name:
        return name
    hit = topics.match(channel.topic)
    return hit[0].name if hit else ""


def _trailing_magic_ok(path: Path, size: int) -> bool:
    if size < 2 * len(MAGIC):
        return False
    with open(path, "rb") as f:
        f.seek(size - len(MAGIC))
        return f.read(len(MAGIC)) == MAGIC


def _from_summary(path: Path, size: int) -> dict[str, Any] | None:
    """What the summary says, or None when there is no summary to trust."""
    try:
        if not _trailing_magic_ok(path, size):
            return None
        with open(path, "rb") as f:
            reader = SeekingReader(f, record_size_limit=max(size, 1))
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except Exception:  # a footer or summary that does not parse: read the file instead
        return None
    stats = summary.statistics
    counts = dict(stats.channel_message_counts)
    return _report(path, size, header, summary.schemas, summary.channels, counts,
                   stats.message_start_time if stats.message_count else None,
                   stats.message_end_time if stats.message_count else None,
                   stats.chunk_count, metadata, valid_summary=True, complete=True,
                   read_up_to=None, problem=None)


def _from_scan(path: Path, size: int) -> dict[str, Any]:
    scan = LogScan(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[int, int] = {}
    metadata: dict[str, dict[str, str]] = {}
    start = end = None
    for r in scan:
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            channels[r.id] = r
        elif isinstance(r, Message):
            counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
            start = r.log_time if start is None else min(start, r.log_time)
            end = r.log_time if end is None else max(end, r.log_time)
        elif isinstance(r, Metadata):
            metadata[r.name] = dict(r.metadata)
    assert scan.header is not None
    return _report(path, size, scan.header, schemas, channels, counts, start, end, None,
                   metadata, valid_summary=scan.complete and scan.has_summary,
                   complete=scan.complete, read_up_to=scan.read_up_to, problem=scan.problem)


def _report(path: Path, size: int, header: Header, schemas: dict[int, Schema],
            channels: dict[int, Channel], counts: dict[int, int], start: int | None,
            end: int | None, chunks: int | None, metadata: dict[str, dict[str, str]], *,
            valid_summary: bool, complete: bool, read_up_to: int | None,
            problem: str | None) -> dict[str, Any]:
    duration_s = (end - start) / 1e9 if start is not None and end is not None else 0.0
    rows = []
    by_topic: dict[str, int] = {}
    for cid, ch in sorted(channels.items()):
        n = counts.get(cid, 0)
        schema = schemas.get(ch.schema_id)
        topic = _topic_name(ch)
        by_topic[topic] = by_topic.get(topic, 0) + n
        rows.append({
            "id": cid, "key": ch.topic, "topic": topic, "message_encoding": ch.message_encoding,
            "schema": schema.name if schema else "", "messages": n,
            "rate_hz": n / duration_s if duration_s > 0 else None,
        })
    total = sum(counts.values())
    return {
        "path": str(path),
        "size_bytes": size,
        "valid_summary": valid_summary,
        "complete": complete,
        "profile": header.profile,
        "library": header.library,
        "messages": total,
        "start_ns": start,
        "end_ns": end,
        "start_utc": _utc(start),
        "end_utc": _utc(end),
        "duration_s": duration_s,
        "rate_hz": total / duration_s if duration_s > 0 else None,
        "chunks": chunks,
        "channels": rows,
        "topics": dict(sorted(by_topic.items())),
        "schemas": sorted({s.name for s in schemas.values()}),
        "metadata": metadata,
        "read_up_to": read_up_to,
        "problem": problem,
    }


def info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A summary of one recording (see format_info for the fields in words). valid_summary
    says whether the file has a valid summary and footer; if not, the numbers come from reading
    it up to read_up_to, and problem says why reading stopped there (a file still being
    written, or left by a crash, simply ends without a footer)."""
    p = Path(path)
    size = _size(p)
    _check_magic(p, size)
    return _from_summary(p, size) or _from_scan(p, size)


def format_info(d: dict[str, Any]) -> str:
    """info() as text for a terminal."""
    lines = [f"{d['path']}  ({d['size_bytes']} bytes, written by {d['library'] or '?'})"]
    if d["valid_summary"]:
        lines.append("  complete: valid summary and footer")
    else:
        lines.append("  UNFINISHED: no valid summary or footer; read up to byte "
                     f"{d['read_up_to']}: {d['problem'] or 'the file ends there'}")
        lines.append("  (rampguide log salvage SRC DST rewrites what is readable into a valid "
                     "file)")
    if d["messages"]:
        rate = f", {d['rate_hz']:.1f} msg/s" if d["rate_hz"] else ""
        lines.append(f"  {d['start_utc']} .. {d['end_utc']}  ({d['duration_s']:.3f} s)")
        n = len(d["channels"])
        lines.append(f"  {d['messages']} messages on {n} channel{'' if n == 1 else 's'}{rate}"
                     + (f", {d['chunks']} chunks" if d["chunks"] is not None else ""))
    else:
        lines.append("  no messages")
    for name, fields in d["metadata"].items():
        pairs = ", ".join(f"{k}={v}" for k, v in sorted(fields.items()))
        lines.append(f"  metadata {name}: {pairs}")
    if d["channels"]:
        width = max(len(r["key"]) for r in d["channels"])
        tw = max(len(r["topic"]) for r in d["channels"])
        lines.append(f"  {'key':<{width}}  {'topic':<{tw}}  {'messages':>8}  {'rate':>9}  schema")
        for r in d["channels"]:
            rate = f"{r['rate_hz']:7.2f}/s" if r["rate_hz"] is not None else f"{'-':>9}"
            lines.append(f"  {r['key']:<{width}}  {r['topic']:<{tw}}  {r['messages']:>8}  "
                         f"{rate}  {r['schema']}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# salvage


def salvage(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
            overwrite: bool = False) -> dict[str, Any]:
    """Rewrite everything readable of src (typically a recording a crash left without summary
    and footer) into a valid MCAP file dst, and say how much was recovered and where and why
    reading stopped. dst is written under a temporary name and renamed when complete, so a
    failed salvage never leaves a half-written dst."""
    s, d = Path(src), Path(dst)
    scan = LogScan(s)  # checks src before anything is written
    if d.exists() and d.resolve() == s.resolve():
        raise LogError(f"{d}: the destination is the source; salvage writes a new file")
    if d.exists() and not overwrite:
        raise LogError(f"{d}: already exists (pass overwrite=True / --force to replace it)")
    tmp = d.with_name(d.name + ".partial")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    try:
        with open(tmp, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            for r in scan:
                if isinstance(r, Header):
                    writer.start(profile=r.profile, library=r.library)
                elif isinstance(r, Schema):
                    if r.id not in schema_ids:
                        schema_ids[r.id] = writer.register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel):
                    if r.id not in channel_ids:
                        channel_ids[r.id] = writer.register_channel(
                            r.topic, r.message_encoding, schema_ids.get(r.schema_id, 0),
                            dict(r.metadata))
                elif isinstance(r, Message):
                    writer.add_message(channel_ids[r.channel_id], log_time=r.log_time,
                                       data=r.data, publish_time=r.publish_time,
                                       sequence=r.sequence)
                elif isinstance(r, Metadata):
                    writer.add_metadata(r.name, dict(r.metadata))
                elif isinstance(r, Attachment):
                    writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type,
                                          r.data)
            writer.add_metadata(SALVAGE_METADATA, {
                "source": str(s), "source_size": str(scan.size),
                "read_up_to": str(scan.read_up_to), "problem": scan.problem or "",
            })
            writer.finish()
        os.replace(tmp, d)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise LogError(f"{d}: cannot write: {e.strerror or e}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return {
        "source": str(s),
        "destination": str(d),
        "messages": scan.messages,
        "channels": len(channel_ids),
        "schemas": len(schema_ids),
        "source_complete": scan.complete,
        "source_size": scan.size,
        "read_up_to": scan.read_up_to,
        "bytes_lost": scan.size - scan.read_up_to if not scan.complete else 0,
        "problem": scan.problem,
    }


# ---------------------------------------------------------------------------------------------
# Command line


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The `log` commands (info, salvage), on parser if given (for `rampguide log`)."""
    p = parser or argparse.ArgumentParser(prog="rampguide log",
                                          description="inspect and repair recordings")
    sub = p.add_subparsers(dest="log_command", required=True)
    i = sub.add_parser("info", help="summarise recordings (duration, messages per channel, "
                                    "whether the file is complete)")
    i.add_argument("files", nargs="+", type=Path)
    i.add_argument("--json", action="store_true", help="one JSON object per file")
    s = sub.add_parser("salvage", help="rewrite what is readable of an unfinished or damaged "
                                       "recording into a valid file")
    s.add_argument("src", type=Path)
    s.add_argument("dst", type=Path)
    s.add_argument("--force", action="store_true", help="replace dst if it exists")
    return p


def run(args: argparse.Namespace) -> int:
    """Run parsed `log` arguments; 0 on success, 2 when a file cannot be read."""
    try:
        if args.log_command == "info":
            for n, path in enumerate(args.files):
                d = info(path)
                if args.json:
                    sys.stdout.write(json.dumps(d, sort_keys=True) + "\n")
                else:
                    sys.stdout.write(("\n" if n else "") + format_info(d) + "\n")
            return 0
        r = salvage(args.src, args.dst, overwrite=args.force)
        stop = (f"read stopped at byte {r['read_up_to']} of {r['source_size']}: {r['problem']}"
                if r["problem"] else "the source was read to its end")
        sys.stdout.write(f"recovered {r['messages']} messages on {r['channels']} channels into "
                         f"{r['destination']}; {stop}\n")
        return 0
    except LogError as e:
        sys.stderr.write(f"rampguide log: error: {e}\n")
        return 2


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

