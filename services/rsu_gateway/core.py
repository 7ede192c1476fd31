"""RSU gateway logic: one Guidance in, one instruction per advised vehicle out.

Pure (no Zenoh, no clock). A vehicle that was instructed in the previous cycle and is not advised
validly in this one gets an explicit withdrawal, so a driver is never left with advice that
nobody stands behind any more. Which OBU a vehicle carries is the caller's (obu_of; by default
the vehicle's own id, as the twin's equipped vehicles carry theirs); binding perceived tracks to
the OBUs heard over the radio is services/rsu_gateway/binding.py.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from schemas.messages import Guidance, ObuInstruction


@dataclasses.dataclass
class GatewayCounters:
    cycles: int = 0
    instructions: int = 0
    withdrawals: int = 0
    out_of_order: int = 0


class Gateway:
    def __init__(self, obu_of: Callable[[str], str] | None = None) -> None:
        self.instructed: set[str] = set()
        self.last_cycle: int | None = None
        self.counters = GatewayCounters()
        self._obu_of = obu_of

    def obu_of(self, vehicle_id: str) -> str:
        return vehicle_id if self._obu_of is None else self._obu_of(vehicle_id)

    def on_guidance(self, g: Guidance) -> list[ObuInstruction]:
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
