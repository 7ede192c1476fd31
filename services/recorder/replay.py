"""Replay: publish a recording back onto the bus, as it happened or faster.

Services cannot tell a replay from the live system except by the header's `replay` flag, which
is the point: a guidance change is tried on a recorded morning by replaying it into the new
guidance service. What replay keeps and what it changes:

* the key: every message goes out on the key it was recorded on;
* the header: t_ns, seq and source stay as recorded (Bus.publish with keep_header), so latency
  and loss can be analysed downstream as they were live; only `replay` is set to True, so
  nothing downstream mistakes a replayed message for a live one (a replayed instruction must
  never reach a vehicle as if it were current);
* the body is decoded as the topic's type and re-encoded: that is what validates it (a corrupt
  message in the log is counted and skipped, the replay goes on), and the price is that fields
  this code does not know are dropped;
* the timing: the gaps between receive times are kept, divided by `rate` (rate 0 or inf: as
  fast as possible). Several files (say, the rotated files of one run, or the logs of two
  recorders) are merged in receive-time order.

Finished files are read through their index in time order. A file without a summary (a
recorder still running or killed) is read from the start in file order, which for our recorder
is receive order, up to the first broken record (see logtools).
"""

from __future__ import annotations

import argparse
import heapq
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import msgspec
import zenoh
from mcap.reader import SeekingReader
from mcap.records import Channel, Message

from rampguide.bus import Bus, add_zenoh_args, zenoh_config
from schemas import messages
from schemas import topics as registry
from schemas.messages import SchemaError
from services.recorder.logtools import LogError, LogScan, info

__all__ = ["build_parser", "main", "replay", "run"]

_log = logging.getLogger("rampguide.replay")
_ENCODING = zenoh.Encoding("application/msgpack")

# (log_time, file index, position in file, key, payload): tuples so heapq.merge orders by time
# and, for equal times, keeps each file's own order.
_Item = tuple[int, int, int, str, bytes]
_Selection = tuple[registry.Topic, dict[str, str]] | None


def _selector(wanted: Iterable[str] | None) -> Callable[[str], _Selection | bool]:
    """key -> (topic, fields) to publish, None for a key outside the registry, False for a key
    the filter leaves out. Filter entries are registry topic names or Zenoh key expressions
    (`rampguide/a12/cam/*/tracks`, `rampguide/*/guidance`)."""
    names: set[str] = set()
    exprs: list[zenoh.KeyExpr] = []
    if wanted is not None:
        for w in wanted:
            if w in registry.TOPICS:
                names.add(w)
            elif "/" in w:
                try:
                    exprs.append(zenoh.KeyExpr(w))
                except zenoh.ZError as e:
                    raise ValueError(f"topic filter {w!r} is not a valid key expression: "
                                     f"{str(e).split(' at ')[0]}") from None
            else:
                raise ValueError(f"topic filter {w!r} is neither a topic ("
                                 f"{', '.join(sorted(registry.TOPICS))}) nor a key expression")
    cache: dict[str, _Selection | bool] = {}

    def select(key: str) -> _Selection | bool:
        hit = cache.get(key)
        if hit is None and key not in cache:
            m = registry.match(key)
            if m is None or m[0].type is None:
                hit = None
            elif wanted is None or m[0].name in names or any(e.includes(key) for e in exprs):
                hit = m
            else:
                hit = False
            if len(cache) > 100_000:
                cache.clear()
            cache[key] = hit
        return hit

    return select


def _file_items(path: Path, index: int, indexed: bool, counters: dict[str, int]
                ) -> Iterator[_Item]:
    """The messages of one file as merge items; a read error ends the file, not the replay."""
    n = 0
    try:
        if indexed:
            with open(path, "rb") as f:
                reader = SeekingReader(f, validate_crcs=True)
                for _schema, channel, msg in reader.iter_messages(log_time_order=True):
                    n += 1
                    yield (msg.log_time, index, n, channel.topic, msg.data)
            return
        scan = LogScan(path)
        keys: dict[int, str] = {}
        for r in scan:
            if isinstance(r, Channel):
                keys[r.id] = r.topic
            elif isinstance(r, Message):
                n += 1
                yield (r.log_time, index, n, keys[r.channel_id], r.data)
        if scan.problem:
            _log.warning("%s: read %d messages, then stopped: %s", path, n, scan.problem)
    except Exception as e:  # a damaged chunk in an indexed file, a vanished file
        counters["read_errors"] = counters.get("read_errors", 0) + 1
        _log.warning("%s: stopped after %d messages: %s", path, n, e)


def _publisher(target: Bus | zenoh.Session) -> Callable[[registry.Topic, dict[str, str], str,
                                                         messages.Message], None]:
    if isinstance(target, Bus):
        def via_bus(topic: registry.Topic, fields: dict[str, str], key: str,
                    msg: messages.Message) -> None:
            target.publish(topic.name, msg, keep_header=True, block=True, **fields)
        return via_bus
    if isinstance(target, zenoh.Session):
        def via_session(topic: registry.Topic, fields: dict[str, str], key: str,
                        msg: messages.Message) -> None:
            target.put(key, messages.encode(msg), encoding=_ENCODING,
                       congestion_control=zenoh.CongestionControl.BLOCK)
        return via_session
    raise TypeError(f"replay publishes through a Bus or a zenoh.Session, not "
                    f"{type(target).__name__}")


def replay(paths: Sequence[str | Path], bus_or_session: Bus | zenoh.Session, rate: float = 1.0,
           topics: Iterable[str] | None = None, loop: bool = False,
           start_offset_s: float = 0.0, stop_event: threading.Event | None = None
           ) -> dict[str, Any]:
    """Publish the messages of the recordings at paths, merged in time order, with their
    recorded gaps divided by rate (0 or inf: no waiting), marked replay=True.

    topics: registry topic names or key expressions to replay (None: everything).
    start_offset_s: skip the first seconds of the (merged) recording. loop: start over at the
    end, until stop_event is set. Returns counters: published (and per topic), corrupt
    (undecodable payloads, skipped), filtered, unknown_key (keys not in the registry),
    before_start, read_errors (files that ended early), passes, duration_s. Files that are not
    recordings raise LogError before anything is published."""
    files = [Path(p) for p in paths]
    if not files:
        raise ValueError("replay needs at least one recording")
    if not isinstance(rate, int | float) or math.isnan(rate) or rate < 0:
        raise ValueError(f"rate must be >= 0 (0 or inf: as fast as possible), not {rate!r}")
    if not (isinstance(start_offset_s, int | float) and math.isfinite(start_offset_s)
            and start_offset_s >= 0):
        raise ValueError(f"start_offset_s must be a finite number >= 0, not {start_offset_s!r}")
    select = _selector(topics)
    publish = _publisher(bus_or_session)
    indexed = [info(p)["valid_summary"] for p in files]
    stop = stop_event or threading.Event()
    timed = 0 < rate < math.inf
    offset_ns = int(start_offset_s * 1e9)
    counters: dict[str, int] = {"published": 0, "corrupt": 0, "filtered": 0, "unknown_key": 0,
                                "before_start": 0, "read_errors": 0, "passes": 0}
    reported: set[str] = set()
    began = time.monotonic()
    while not stop.is_set():
        counters["passes"] += 1
        published_before = counters["published"]
        streams = [_file_items(p, i, ix, counters) for i, (p, ix) in enumerate(zip(files, indexed,
                                                                                   strict=True))]
        log_start: int | None = None
        anchor: tuple[int, float] | None = None
        try:
            for log_time, _i, _n, key, data in heapq.merge(*streams):
                if stop.is_set():
                    break
                if log_start is None:
                    log_start = log_time
                if log_time - log_start < offset_ns:
                    counters["before_start"] += 1
                    continue
                sel = select(key)
                if sel is None:
                    counters["unknown_key"] += 1
                    continue
                if sel is False:
                    counters["filtered"] += 1
                    continue
                assert isinstance(sel, tuple)
                topic, fields = sel
                assert topic.type is not None
                try:
                    msg = messages.decode(data, topic.type)
                except SchemaError as e:
                    counters["corrupt"] += 1
                    if key not in reported:  # once per key; the total is in the counters
                        reported.add(key)
                        _log.warning("skipped a corrupt message on %s: %s", key, e)
                    continue
                msg = msgspec.structs.replace(msg, replay=True)
                if timed:
                    if anchor is None:
                        anchor = (log_time, time.monotonic())
                    delay = anchor[1] + (log_time - anchor[0]) / 1e9 / rate - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        break
                publish(topic, fields, key, msg)
                counters["published"] += 1
                per = f"published.{topic.name}"
                counters[per] = counters.get(per, 0) + 1
        finally:
            for s in streams:
                s.close()
        if not loop or counters["published"] == published_before:
            break  # an empty selection must not spin
    counters_out: dict[str, Any] = dict(counters)
    counters_out["duration_s"] = time.monotonic() - began
    return counters_out


# ---------------------------------------------------------------------------------------------
# Command line


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The replay options, on parser if given (for `rampguide replay`)."""
    p = parser or argparse.ArgumentParser(prog="rampguide replay",
                                          description="publish recordings back onto the bus")
    p.add_argument("files", nargs="+", type=Path, help="MCAP recordings, merged in time order")
    p.add_argument("--rate", type=_float, default=1.0,
                   help="speed factor: 2 = twice as fast, 0 or inf = as fast as possible")
    p.add_argument("--topics", action="append", default=None, metavar="NAMES",
                   help="comma-separated topic names or key expressions to replay "
                        "(repeatable; default: all)")
    p.add_argument("--loop", action="store_true", help="start over at the end, until stopped")
    p.add_argument("--start", type=_float, default=0.0, metavar="SECONDS",
                   help="skip the first seconds of the recording")
    p.add_argument("--site", default=None,
                   help="site of this replay instance's own liveliness and heartbeat "
                        "(default: the site of the first recorded key)")
    p.add_argument("--instance", default="1", help="instance name (default 1)")
    p.add_argument("--settle", type=_float, default=1.0, metavar="SECONDS",
                   help="wait this long after joining the bus before publishing, so that "
                        "subscribers are known (default 1)")
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_zenoh_args(p)
    return p


def _recorded_site(files: Sequence[Path]) -> str:
    """The site of the first recorded key; a ValueError saying why there is none (a file cut
    short before its first message is named as such)."""
    cut = []
    for f in files:
        d = info(f)
        for ch in d["channels"]:
            hit = registry.match(ch["key"])
            if hit is not None and "site" in hit[1]:
                return hit[1]["site"]
        if not d["valid_summary"] and not d["messages"]:
            cut.append(f"{f}: no message could be read: {d['problem'] or 'it ends at byte '}"
                       f"{'' if d['problem'] else d['read_up_to']}")
    if cut:
        raise ValueError("; ".join(cut) + " (rampguide log info FILE says what a recording "
                         "holds)")
    raise ValueError("no recorded key names a site: give --site")


def run(args: argparse.Namespace) -> int:
    """Run parsed replay arguments: 0 when done or stopped (SIGINT, SIGTERM), 2 on bad input."""
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    wanted = None
    if args.topics:
        wanted = [t.strip() for group in args.topics for t in group.split(",") if t.strip()]
    stop = threading.Event()
    try:
        site = args.site or _recorded_site(args.files)
        _selector(wanted)  # a bad filter is reported before the bus is joined
        bus = Bus.open(zenoh_config(args), "replay", args.instance, site)
    except (LogError, ValueError) as e:
        _log.error("%s", e)
        return 2
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT,
                                                                     signal.SIGTERM)}
    try:
        if args.settle > 0:
            stop.wait(args.settle)
        _log.info("replaying %d file(s) at rate %g%s", len(args.files), args.rate,
                  " in a loop" if args.loop else "")
        result = replay(args.files, bus, rate=args.rate, topics=wanted, loop=args.loop,
                        start_offset_s=args.start, stop_event=stop)
        _log.info("replay %s: %s", "stopped" if stop.is_set() else "done",
                  ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                            for k, v in sorted(result.items())))
        return 0
    except (LogError, ValueError) as e:
        _log.error("%s", e)
        return 2
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        bus.close()


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
