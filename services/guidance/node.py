"""The guidance service's logic, with time passed in: trajectories in, one Guidance per cycle out.

Pure like core.py (no Zenoh, no clock), so the live service, replay and tests run the same code.

Cycles are numbered by the time the trajectories refer to: cycle k covers message times
[k * cycle, (k + 1) * cycle). A cycle's advice is computed from the first trajectories of that
cycle. Two instances fed the same messages therefore compute the same cycles with the same
numbers, which is what lets a standby take over at a cycle boundary without a gap or a double.
Message times pass a TimeGate (rampguide/timegate.py, config keys input.*): one message from the
future is dropped and counted, never adopted, and a twin that starts a new run is followed.
"""

from __future__ import annotations

import dataclasses

from rampguide.config import Config
from rampguide.timegate import FUTURE, TimeGate
from schemas.messages import AdviceMsg, Guidance, Trajectories
from services.guidance.core import (
    Geometry,
    GuidanceInputError,
    GuidanceParams,
    Part,
    VehicleState,
    advise,
)


@dataclasses.dataclass
class NodeCounters:
    cycles: int = 0
    out_of_order: int = 0
    future: int = 0
    resyncs: int = 0
    rejected_inputs: int = 0
    stale_cycles: int = 0


class GuidanceNode:
    def __init__(self, cfg: Config) -> None:
        site = cfg.site
        self.site_name = site.name
        self.geo = Geometry.of_site(site)
        self.params = GuidanceParams.from_config(cfg.params, site.mainline_speed_limit_mps)
        self.cycle_ns = int(round(self.params.cycle_s * 1e9))
        # Advice stays valid for two cycles: one missed cycle is tolerated, two are not.
        self.valid_for_ns = 2 * self.cycle_ns
        self.memory: dict[str, str | None] = {}
        self.last_cycle: int | None = None
        self.last_input_ns: int | None = None
        self.last_advice: list[AdviceMsg] = []
        self.counters = NodeCounters()
        self.gate = TimeGate.from_config(cfg.params)
        # The last input dropped for its time (source, t_ns), for the health report.
        self.last_dropped: tuple[str, int] | None = None

    def cycle_of(self, t_ns: int) -> int:
        return t_ns // self.cycle_ns

    def on_trajectories(self, msg: Trajectories, now_ns: int | None = None,
                        mono_ns: int | None = None) -> Guidance | None:
        """The Guidance of a new cycle when `msg` opens one, else None. Messages older than the
        newest seen are counted and ignored (a replayed or delayed duplicate must not rewind);
        so are messages beyond the gate's bound (now_ns: the wall clock, for input.clock
        wall; mono_ns: a monotonic clock, so that a stream back after a pause is followed).
        After a re-synchronisation (counters.resyncs rises) cycles start afresh: a caller that
        guards its own cycle numbers resets them."""
        resyncs = self.gate.resyncs
        verdict = self.gate.judge(msg.t_ns, source=msg.source, seq=msg.seq, now_ns=now_ns,
                                  mono_ns=mono_ns)
        if verdict is not None:
            if verdict == FUTURE:
                self.counters.future += 1
            else:
                self.counters.out_of_order += 1
            self.last_dropped = (msg.source, msg.t_ns)
            return None
        if self.gate.resyncs != resyncs:  # a new run of the stream: its cycles start afresh
            self.counters.resyncs += 1
            self.last_cycle = None
            self.memory = {}
        self.last_dropped = None
        self.last_input_ns = self.gate.last_ns
        cycle = self.cycle_of(msg.t_ns)
        if self.last_cycle is not None and cycle <= self.last_cycle:
            return None
        self.last_cycle = cycle
        snapshot = [VehicleState(t.vehicle_id, Part(t.part), t.distance_m, t.speed_mps,
                                 t.accel_mps2, t.lane, t.equipped, t.length_m, t.pos_std_m,
                                 t.speed_std_mps)
                    for t in msg.trajectories]
        try:
            g = advise(snapshot, self.geo, self.params, self.memory)
        except GuidanceInputError as err:
            self.counters.rejected_inputs += 1
            return self._stale(cycle, msg.t_ns, f"input rejected: {err}")
        self.memory = g.memory
        self.counters.cycles += 1
        valid_until = msg.t_ns + self.valid_for_ns
        self.last_advice = [
            AdviceMsg(vehicle_id=a.vehicle_id, accel_mps2=a.accel_mps2, speed_mps=a.speed_mps,
                      leader_id=a.leader_id, gap_m=a.gap_m, state=a.state.value,
                      reason=a.reason, valid_until_ns=valid_until)
            for a in g.advice]
        return Guidance(t_ns=msg.t_ns, site=self.site_name, cycle=cycle,
                        target_id=g.target_id, advice=list(self.last_advice),
                        inputs_stale=False)

    def stale(self, now_ns: int) -> Guidance | None:
        """When no trajectories have opened a cycle for more than two cycles, a Guidance that
        withdraws the last advice (valid=False), once per silent cycle."""
        if self.last_input_ns is None:
            return None
        if now_ns - self.last_input_ns <= self.valid_for_ns:
            return None
        cycle = self.cycle_of(now_ns)
        if self.last_cycle is not None and cycle <= self.last_cycle:
            return None
        self.last_cycle = cycle
        return self._stale(cycle, now_ns, "inputs stale")

    def _stale(self, cycle: int, t_ns: int, why: str) -> Guidance:
        self.counters.stale_cycles += 1
        withdrawn = [AdviceMsg(vehicle_id=a.vehicle_id, accel_mps2=0.0, speed_mps=a.speed_mps,
                               leader_id=None, gap_m=None, state="withdrawn", reason=why,
                               valid_until_ns=t_ns, valid=False)
                     for a in self.last_advice]
        self.last_advice = []
        return Guidance(t_ns=t_ns, site=self.site_name, cycle=cycle, target_id=None,
                        advice=withdrawn, inputs_stale=True)
