"""The recorder service: every recorded topic of one site, into rotating MCAP files.

    rampguide record --site a12 --out /var/lib/rampguide/recordings

The service is a thin shell around core.LogWriter. What it adds:

* It subscribes to each topic the registry marks `recorded`, one subscriber per topic on the
  site's wildcard, rather than to the whole site: a topic left out of recording (say, raw camera
  pixels) is then never routed to this process at all. The subscription is raw, on the Zenoh
  session of the service's Bus (Bus.subscribe hands over decoded messages only, and a log must
  keep the bytes as they were on the bus).
* Validation: by default only messages that decode as their topic's type are recorded; the rest
  are counted as `undecodable` / `rejected` and reported in the log (throttled). The live
  services drop such messages too (the Bus validates on receipt), so the recording holds
  exactly what the services could act on, and replay never meets them. `--keep-invalid`
  records them anyway, for debugging a broken producer; they are still counted.
* The Zenoh callback only queues (key, bytes, receive time); one writer thread does all file
  work (compression, fsync), so a slow disk never stalls Zenoh's delivery threads. If the queue
  overflows, the samples are counted as `queue_overflow`, not silently lost.
* The writer thread ticks the log writer every 0.1 s, which bounds what a crash loses to about
  a second (core.py).
* The Bus gives the liveliness token and the heartbeat; the heartbeat's counters include the
  recorder's (`recorder.written`, `recorder.seq_missing`, ...), so a supervisor sees whether
  the recorder works, and `healthy` is False for a while after a write error.
* SIGINT and SIGTERM stop it cleanly: the queue is drained, the open file is finished (summary
  and footer), subscriptions end, and the final counters are logged. The drain is bounded
  (`--drain-s`, default DRAIN_S): on a loaded machine a backlog can take longer to write than
  a supervisor's grace period, and a SIGKILL mid-drain would leave the file unfinished, so what
  is still queued at the limit is counted as `dropped_at_stop` and the file is finished.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from rampguide.bus import Bus, add_zenoh_args, zenoh_config
from schemas import topics
from services.recorder.core import LogWriter, Outcome

__all__ = ["Recorder", "RecorderBus", "build_parser", "main", "run"]

_log = logging.getLogger("rampguide.recorder")

TICK_S = 0.1
QUEUE_SIZE = 100_000
# After a write error the heartbeat says unhealthy for this long.
UNHEALTHY_AFTER_ERROR_S = 10.0
LOG_INTERVAL_S = 5.0
STATUS_INTERVAL_S = 60.0
# At stop, queued samples are written for at most this long; the rest are counted as dropped.
# Well inside the deploy files' grace_s (5 s), leaving time to finish the file.
DRAIN_S = 2.0


class RecorderBus(Bus):
    """A Bus whose heartbeat also carries the recorder's counters (as 'recorder.<counter>').

    Bus publishes its own counters in every heartbeat and has no hook for a service's; a
    subclass that extends `counters` is the least intrusive way to add them."""

    extra_counters: Callable[[], dict[str, int]] | None = None

    @property
    def counters(self) -> dict[str, int]:
        out = super().counters
        extra = self.extra_counters
        if extra is not None:
            out.update({f"recorder.{k}": v for k, v in extra().items()})
        return out


class Recorder:
    """Feeds the recorded topics of bus.site into writer until stop(). The writer is owned by
    the recorder's thread from start() on, and closed by stop()."""

    def __init__(self, bus: Bus, writer: LogWriter, *, queue_size: int = QUEUE_SIZE,
                 tick_s: float = TICK_S, drain_s: float = DRAIN_S,
                 clock: Callable[[], int] = time.time_ns) -> None:
        if not (math.isfinite(drain_s) and drain_s >= 0):
            raise ValueError(f"drain_s must be a number >= 0, not {drain_s!r}")
        self.bus = bus
        self.writer = writer
        self._clock = clock
        self._tick_s = tick_s
        self._drain_s = drain_s
        self._queue: queue.Queue[tuple[str, bytes, int]] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()  # the writer, also read by the heartbeat thread
        # Counted on Zenoh's threads, which must never wait for the writer (it may be fsyncing).
        self._extra_lock = threading.Lock()
        self._extra: dict[str, int] = {}
        self._subscribers: list[zenoh.Subscriber[Any]] = []
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._reported: dict[tuple[str, str], tuple[float, int]] = {}
        self._last_error = -math.inf
        self.error: BaseException | None = None  # the last unexpected error, for tests/debug

    # -- counters ----------------------------------------------------------------------------

    def counters(self) -> dict[str, int]:
        with self._lock:
            out = self.writer.counters
        with self._extra_lock:
            for k, v in self._extra.items():
                out[k] = out.get(k, 0) + v
        return out

    def _count(self, counter: str, n: int = 1) -> None:
        with self._extra_lock:
            self._extra[counter] = self._extra.get(counter, 0) + n

    def _report(self, kind: str, key: str, text: str) -> None:
        """Log a problem at most once per key and kind every LOG_INTERVAL_S."""
        now = time.monotonic()
        last, suppressed = self._reported.get((kind, key), (-math.inf, 0))
        if now - last < LOG_INTERVAL_S:
            self._reported[(kind, key)] = (last, suppressed + 1)
            return
        if len(self._reported) > 1024:
            self._reported.clear()
        self._reported[(kind, key)] = (now, 0)
        more = f" ({suppressed} more since the last report)" if suppressed else ""
        _log.warning("%s on %s: %s%s", kind, key, text, more)

    # -- lifetime ----------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("the recorder was already started")
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        for name, topic in topics.TOPICS.items():
            if topic.recorded and topic.type is not None:
                self._subscribers.append(self.bus.session.declare_subscriber(
                    topics.wildcard(name, site=self.bus.site), self._on_sample))

    def stop(self, timeout_s: float = 10.0) -> None:
        """Write what is queued (for at most drain_s), finish the open file, then end the
        subscriptions.

        The file comes first: at shutdown every peer leaves at once and undeclaring can wait on
        them for seconds, longer than a supervisor's grace period; a file finished first is
        safe whatever happens after. Samples that arrive once stopping has begun, and those
        still queued when drain_s is up, are not written: they are counted as
        `dropped_at_stop`. timeout_s bounds the wait for the writer thread beyond drain_s (a
        write or fsync in progress)."""
        subs, self._subscribers = self._subscribers, []
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(self._drain_s + timeout_s)
            if self._thread.is_alive():
                _log.error("the writer thread did not finish within %.0f s",
                           self._drain_s + timeout_s)
                return
        left = 0
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
            left += 1
        if left:
            self._count("dropped_at_stop", left)
            _log.warning("stopping: %d queued samples not written (the drain is limited to "
                         "%g s)", left, self._drain_s)
        with self._lock:
            try:
                self.writer.close()
            except OSError as e:
                _log.error("could not finish %s: %s", self.writer.current_path, e)
        for sub in subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass  # the session is already closed

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # A Zenoh thread: queue and return, never raise.
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            if self._stopping.is_set():
                self._count("dropped_at_stop")
                return
            self._queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes(),
                                    self._clock()))
        except queue.Full:
            self._count("queue_overflow")
        except Exception:
            self._count("callback_errors")

    def _run(self) -> None:
        last_tick = self._clock()
        tick_ns = int(self._tick_s * 1e9)
        drain: int | None = None  # once stopping: how many queued samples are still written
        deadline = math.inf  # once stopping: when the drain gives up (time.monotonic)
        while True:
            if drain is None and self._stopping.is_set():
                drain = self._queue.qsize()
                deadline = time.monotonic() + self._drain_s
            if drain is not None:
                if drain <= 0 or time.monotonic() >= deadline:
                    return  # stop() counts what is left in the queue
                drain -= 1
            try:
                item: tuple[str, bytes, int] | None = self._queue.get(timeout=self._tick_s)
            except queue.Empty:
                item = None
                if self._stopping.is_set():
                    return
            try:
                if item is not None:
                    self._write(*item)
                now = self._clock()
                if item is None or now - last_tick >= tick_ns:
                    last_tick = now
                    with self._lock:
                        self.writer.tick(now)
            except OSError as e:
                self._write_failed(e)
            except Exception as e:  # a bug: keep recording, but say so loudly
                self._count("internal_errors")
                self.error = e
                _log.exception("recorder failed on a sample")

    def _write(self, key: str, payload: bytes, recv_ns: int) -> None:
        with self._lock:
            outcome: Outcome = self.writer.write(key, payload, recv_ns)
        if outcome in ("undecodable", "rejected"):
            what = "not a message" if outcome == "undecodable" else "not a valid message"
            kept = "recorded anyway" if not self.writer.validate else "not recorded"
            self._report(outcome, key, f"{what} of its topic's type, {kept}")
        elif outcome == "unregistered":
            self._report(outcome, key, "a key outside the topic registry, not recorded")
        if not self.bus.healthy and time.monotonic() - self._last_error > UNHEALTHY_AFTER_ERROR_S:
            self.bus.healthy = True

    def _write_failed(self, e: OSError) -> None:
        self._last_error = time.monotonic()
        self.bus.healthy = False
        self._report("write error", str(self.writer.out_dir), str(e))


# ---------------------------------------------------------------------------------------------
# Command line


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a number >= 0")
    return v


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The recorder's options, on parser if given (for `rampguide record`)."""
    p = parser or argparse.ArgumentParser(prog="rampguide record",
                                          description="record the bus of one site into MCAP")
    p.add_argument("--site", required=True, help="the site whose recorded topics are stored")
    p.add_argument("--out", type=Path, default=Path("out") / "recordings", metavar="DIR",
                   help="directory for the files (default out/recordings)")
    p.add_argument("--prefix", default=None,
                   help="file name prefix (default: the site): PREFIX-<UTC time>-<index>.mcap")
    p.add_argument("--rotate-mb", type=_non_negative, default=256.0,
                   help="start a new file at this size in MiB (0: never; default 256)")
    p.add_argument("--rotate-s", type=_non_negative, default=900.0,
                   help="start a new file after this many seconds (0: never; default 900)")
    p.add_argument("--keep-invalid", action="store_true",
                   help="also record messages that fail validation (counted all the same)")
    p.add_argument("--no-fsync", action="store_true",
                   help="do not fsync after each flush (a machine crash may then lose more)")
    p.add_argument("--drain-s", type=_non_negative, default=DRAIN_S,
                   help="at stop, write queued samples for at most this many seconds, then "
                        "count the rest as dropped_at_stop and finish the file; keep it under "
                        f"the supervisor's grace (default {DRAIN_S:g})")
    p.add_argument("--instance", default="1", help="instance name (default 1)")
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    add_zenoh_args(p)
    return p


def run(args: argparse.Namespace) -> int:
    """Record until SIGINT or SIGTERM; 0 after a clean stop, 2 on bad options, 1 if the bus
    cannot be joined."""
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT,
                                                                     signal.SIGTERM)}
    try:
        try:
            topics.site_wildcard(args.site)
            writer = LogWriter(
                args.out, prefix=args.prefix or args.site,
                rotate_bytes=int(args.rotate_mb * 2**20) or None,
                rotate_s=args.rotate_s or None, validate=not args.keep_invalid,
                fsync=not args.no_fsync,
                metadata={"site": args.site, "recorder": f"recorder/{args.instance}"})
            config = zenoh_config(args)
        except (ValueError, OSError) as e:
            _log.error("%s", e)
            return 2
        try:
            bus = RecorderBus.open(config, "recorder", args.instance, args.site,
                                   announce=False)
        except (ValueError, zenoh.ZError) as e:
            _log.error("cannot join the bus: %s", e)
            return 1
        recorder = Recorder(bus, writer, drain_s=args.drain_s)
        bus.extra_counters = recorder.counters
        try:
            recorder.start()
            bus.announce()  # alive once subscribed: a peer seeing the token is being recorded
            _log.info("recording site %s into %s (rotate at %g MiB / %g s)", args.site,
                      args.out, args.rotate_mb, args.rotate_s)
            while not stop.wait(STATUS_INTERVAL_S):
                _log.info("status: %s", _summary(recorder.counters()))
        finally:
            recorder.stop()
            bus.close()
        _log.info("stopped; %s; files: %s", _summary(recorder.counters()),
                  ", ".join(str(f) for f in writer.files) or "none")
        return 0
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _summary(c: dict[str, int]) -> str:
    keys = ("received", "written", "unregistered", "unrecorded", "undecodable", "rejected",
            "seq_gaps", "seq_missing", "seq_backwards", "queue_overflow", "dropped_at_stop",
            "write_errors", "files")
    return ", ".join(f"{k}={c.get(k, 0)}" for k in keys)


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
