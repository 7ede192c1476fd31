"""RSU gateway logic: one Guidance in, one instruction per advised vehicle out.

Pure (no Zenoh, no clock). A vehicle that was instructed in the previous cycle and is not advised
validly in this one gets an explicit withdrawal, so a driver is never left with advice that
nobody stands behind any more. Which OBU a vehicle carries is the caller's (obu_of; by default
the vehicle's own id, as the twin's equipped vehicles carry theirs); binding perceived tracks to
the OBUs heard over the radio is services/rsu_gateway/binding.py.

Cycles are taken in order, newest first; with a cycle length and a TimeGate
(rampguide/timegate.py) a cycle that is not that of its time, or whose time is beyond the gate's
bound, is dropped and counted: one forged or corrupt guidance message cannot move the cycle
past everything real.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from rampguide.timegate import FUTURE, TimeGate
from schemas.messages import Guidance, ObuInstruction


@dataclasses.dataclass
class GatewayCounters:
    cycles: int = 0
    instructions: int = 0
    withdrawals: int = 0
    out_of_order: int = 0
    implausible: int = 0   # cycle not that of its time
    future: int = 0        # time beyond the gate's bound
    resyncs: int = 0


class Gateway:
    def __init__(self, obu_of: Callable[[str], str] | None = None, *,
                 cycle_ns: int | None = None, gate: TimeGate | None = None) -> None:
        self.instructed: set[str] = set()
        self.last_cycle: int | None = None
        self.counters = GatewayCounters()
        self._obu_of = obu_of
        self.cycle_ns = cycle_ns
        self.gate = gate
        self.last_dropped: str = ""  # why the last guidance was dropped ('' if it was not)

    def obu_of(self, vehicle_id: str) -> str:
        return vehicle_id if self._obu_of is None else self._obu_of(vehicle_id)

    def on_guidance(self, g: Guidance, now_ns: int | None = None,
                    mono_ns: int | None = None) -> list[ObuInstruction]:
        """The instructions of one guidance cycle (none for a cycle out of order or dropped;
        now_ns: the wall clock, for a gate that keeps it; mono_ns: a monotonic clock, so that
        guidance back after a pause is followed)."""
        self.last_dropped = ""
        if self.cycle_ns and g.t_ns // self.cycle_ns != g.cycle:
            self.counters.implausible += 1
            self.last_dropped = f"cycle {g.cycle} is not that of its time t_ns {g.t_ns}"
            return []
        if self.gate is not None:
            resyncs = self.gate.resyncs
            verdict = self.gate.judge(g.t_ns, source=g.source, seq=g.seq, now_ns=now_ns,
                                      mono_ns=mono_ns)
            if verdict == FUTURE:
                self.counters.future += 1
                self.last_dropped = f"t_ns {g.t_ns} is beyond the input bound"
                return []
            if verdict is None and self.gate.resyncs != resyncs:
                self.counters.resyncs += 1
                self.last_cycle = None
        if self.last_cycle is not None and g.cycle <= self.last_cycle:
            self.counters.out_of_order += 1
            return []
        self.last_cycle = g.cycle
        self.counters.cycles += 1
        out: list[ObuInstruction] = []
        now_advised: set[str] = set()
        for a in g.advice:
            if not a.valid or g.inputs_stale:
                continue
            now_advised.add(a.vehicle_id)
            out.append(ObuInstruction(t_ns=g.t_ns, vehicle_id=a.vehicle_id,
                                      obu_id=self.obu_of(a.vehicle_id), speed_mps=a.speed_mps,
                                      accel_mps2=a.accel_mps2, reason=a.reason,
                                      valid_until_ns=a.valid_until_ns))
        for vid in sorted(self.instructed - now_advised):
            out.append(ObuInstruction(t_ns=g.t_ns, vehicle_id=vid, obu_id=self.obu_of(vid),
                                      speed_mps=0.0, accel_mps2=0.0,
                                      reason="no longer guided",
                                      valid_until_ns=g.t_ns, withdraw=True))
            self.counters.withdrawals += 1
        self.counters.instructions += len(now_advised)
        self.instructed = now_advised
        return out
