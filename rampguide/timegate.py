"""Which message times a service may order by: a bound on how far a stream may jump forward.

A service that orders its input by message time (guidance by the trajectories' t_ns, the RSU
gateway by the guidance cycles) keeps the newest time it has accepted and ignores anything
older, so that a delayed or replayed duplicate cannot rewind it. That guard alone can be
poisoned: one message from the future (a wrong clock, a corrupt producer, an attacker) is
accepted, and everything real is "older" until the real stream catches up, perhaps in years.

`TimeGate` accepts a message only where its time is at most `max_step_ns` past the newest
accepted time plus the local time that has passed since that one was accepted (`mono_ns`, a
monotonic clock: a stream that paused for a minute may come back a minute on; simulation and
replay, whose times need not be the wall clock's, step within the bound) and, with a wall clock
(`now_ns` given), at most `ahead_ns` past now. A forward jump beyond the bound is never
adopted. What it rejects is
judged again as a *run*: `resync_after` consecutive rejected messages that agree with each other
(each at most `max_step_ns` after the one before, from one source with rising seq) re-synchronise
the gate to them where the producer has restarted (its seq started again) or the stream went
back in time (a new simulation run): a restarted producer is followed, a single forged message
is not.

Pure: time is passed in; the same gate runs in the live service, replay and tests.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

__all__ = ["FUTURE", "OLD", "TimeGate"]

OLD = "old"        # behind the newest accepted time (a duplicate, a delayed message)
FUTURE = "future"  # beyond the bound: too far past the newest accepted time, or the wall clock


@dataclasses.dataclass
class _Run:
    source: str
    first_seq: int
    last_seq: int
    last_ns: int
    n: int


class TimeGate:
    def __init__(self, max_step_ns: int, *, ahead_ns: int | None = None,
                 resync_after: int = 3) -> None:
        if max_step_ns <= 0 or (ahead_ns is not None and ahead_ns < 0) or resync_after < 1:
            raise ValueError("TimeGate: max_step_ns > 0, ahead_ns >= 0 and resync_after >= 1")
        self.max_step_ns = max_step_ns
        self.ahead_ns = ahead_ns
        self.resync_after = resync_after
        self.last_ns: int | None = None
        self._last_mono: int | None = None  # local monotonic time of the last acceptance
        self._last_seq: dict[str, int] = {}
        self._run: _Run | None = None
        self.resyncs = 0

    def judge(self, t_ns: int, *, source: str = "", seq: int = 0,
              now_ns: int | None = None, mono_ns: int | None = None) -> str | None:
        """None when t_ns may be used (and it becomes the newest time when it is newer);
        OLD or FUTURE when it may not. `now_ns`: the wall clock, where the stream keeps it;
        `mono_ns`: a local monotonic clock (the bound grows with the time since the last
        acceptance; None: it does not)."""
        if self.ahead_ns is not None and now_ns is not None and t_ns > now_ns + self.ahead_ns:
            self._run = None  # beyond the wall clock: never part of a run to follow
            return FUTURE
        last = self.last_ns
        step = self.max_step_ns
        if mono_ns is not None and self._last_mono is not None:
            step += max(0, mono_ns - self._last_mono)
        if last is None or last <= t_ns <= last + step:
            self._accept(t_ns, source, seq, mono_ns)
            return None
        verdict = OLD if t_ns < last else FUTURE
        run = self._extend_run(t_ns, source, seq)
        restarted = source not in self._last_seq or run.first_seq <= self._last_seq[source]
        if run.n >= self.resync_after and (verdict == OLD or restarted):
            self.resyncs += 1
            self.last_ns = None
            self._accept(t_ns, source, seq, mono_ns)
            return None
        return verdict

    def _accept(self, t_ns: int, source: str, seq: int, mono_ns: int | None) -> None:
        if self.last_ns is None or t_ns > self.last_ns:
            self.last_ns = t_ns
            self._last_mono = mono_ns
        if source:
            self._last_seq[source] = seq
        self._run = None

    def _extend_run(self, t_ns: int, source: str, seq: int) -> _Run:
        """Add a rejected message to the run it continues, or start a new run with it."""
        run = self._run
        if (run is not None and run.source == source and seq > run.last_seq
                and run.last_ns <= t_ns <= run.last_ns + self.max_step_ns):
            run.last_seq, run.last_ns, run.n = seq, t_ns, run.n + 1
        else:
            self._run = run = _Run(source, seq, seq, t_ns, 1)
        return run

    @staticmethod
    def from_config(params: Mapping[str, Any]) -> TimeGate:
        """The gate of config keys input.* (rampguide/config.py)."""
        return TimeGate(int(params["input.max_step_s"] * 1e9),
                        ahead_ns=(int(params["input.ahead_s"] * 1e9)
                                  if params["input.clock"] == "wall" else None),
                        resync_after=params["input.resync_after"])
