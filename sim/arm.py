"""One running SUMO arm, one step at a time: the measurement loop shared by the in-process
evaluation (sim/runner.py) and the digital twin on the bus (sim/twin.py).

The owner steps it, reads the roadside snapshot, and applies advice; it keeps every measurement
(fuel, hard braking, time-to-collision, time stopped, ramp queue, collisions, teleports) and
summarises the measured vehicle set at the end (sim/runner.py: _summarise).
"""

from __future__ import annotations

from typing import Any

from rampguide.config import Config
from services.guidance.core import Geometry, Part, VehicleState
from sim.network import EDGE_MAIN_DOWN, EDGE_MAIN_UP, EDGE_MERGE, EDGE_R1, EDGE_R2

# laneChangeMode bits: strategic 01, cooperative 01/00, speed gain 01, keep right 01,
# respect others 10, sublane 01. SUMO's default is 1621; without cooperative changes 1617.
LCM_COOPERATIVE = 1621
LCM_NON_COOPERATIVE = 1617

# A vehicle on the road that has moved at this speed or faster and is slower at a step has
# come to a halt (a stop): that step's length counts as time stopped. Neither the insertion wait
# (off the road) nor the crawl of a car inserted close behind its leader, before it first
# reaches this speed, counts: both are the insertion's (insertion delay, ramp queue).
STOP_SPEED_MPS = 0.5


def geometry(cfg: Config) -> Geometry:
    return Geometry.of_site(cfg.site)


class ArmSim:
    """State of one arm after traci.start(); `records` maps vehicle ids to VehicleRecord."""

    def __init__(self, traci: Any, tc: Any, cfg: Config, trips: list[Any],
                 record_type: type, trace: dict[str, list[tuple[Any, ...]]] | None = None):
        p = cfg.params
        self.traci, self.tc, self.cfg = traci, tc, cfg
        self.step_s = p["sim.step_s"]
        self.t_w0 = p["sim.warmup_s"]
        self.t_w1 = self.t_w0 + p["sim.window_s"]
        self.t_max = self.t_w1 + p["sim.drain_max_s"]
        self.geo = geometry(cfg)
        self.lcm = LCM_COOPERATIVE if p["sim.cooperative"] else LCM_NON_COOPERATIVE
        self.hard = -p["sim.hard_brake_mps2"]
        self.records = {tr.vehicle_id: record_type(tr.vehicle_id, tr.ramp, tr.equipped,
                                                   tr.depart_s) for tr in trips}
        self.in_set = {vid for vid, r in self.records.items()
                       if self.t_w0 <= r.scheduled_s < self.t_w1}
        self.pending = set(self.in_set)
        self.sub_vars = [tc.VAR_ROAD_ID, tc.VAR_LANEPOSITION, tc.VAR_LANE_INDEX, tc.VAR_SPEED,
                         tc.VAR_ACCELERATION, tc.VAR_FUELCONSUMPTION, tc.VAR_LENGTH]
        self.cycle_steps = max(1, round(p["guidance.cycle_s"] / self.step_s))
        self.collisions: set[tuple[str, str]] = set()
        self.teleports = 0
        self.queue_samples: list[int] = []
        self.advice_count = 0
        self.vehicle_steps = 0
        self.k = 0
        self.t = 0.0
        self._ramp_sched = sorted(r.scheduled_s for r in self.records.values() if r.ramp)
        self._ramp_sched_idx = 0
        self._ramp_departed = 0
        self.results: dict[str, dict[int, Any]] = {}
        self.trace = trace

    def cycle_due(self) -> bool:
        return self.k % self.cycle_steps == 0

    def done(self) -> bool:
        return (self.t >= self.t_w1 and not self.pending) or self.t >= self.t_max

    def step(self) -> None:
        traci, tc = self.traci, self.tc
        step = self.step_s
        traci.simulationStep()
        self.k += 1
        self.t = t = self.k * step
        records = self.records
        for vid in traci.simulation.getDepartedIDList():
            rec = records[vid]
            rec.depart_s = t - step
            traci.vehicle.subscribe(vid, self.sub_vars)
            traci.vehicle.subscribeLeader(vid, 200.0)
            if not rec.ramp:
                traci.vehicle.setLaneChangeMode(vid, self.lcm)
            else:
                self._ramp_departed += 1
        for vid in traci.simulation.getArrivedIDList():
            records[vid].arrive_s = t
            self.pending.discard(vid)
        self.teleports += traci.simulation.getStartingTeleportNumber()
        if traci.simulation.getCollidingVehiclesNumber():
            for c in traci.simulation.getCollisions():
                self.collisions.add((c.collider, c.victim))
        self.results = results = traci.vehicle.getAllSubscriptionResults()
        self.vehicle_steps += len(results)
        stopped_on_ramp = 0
        ramp_roads = (EDGE_R1, EDGE_R2)
        for vid, r in results.items():
            if vid not in self.in_set:
                continue
            rec = records[vid]
            fuel_rate = r[tc.VAR_FUELCONSUMPTION]
            if fuel_rate > 0:  # INVALID (< 0) while a vehicle teleports
                rec.fuel_mg += fuel_rate * step
            if r[tc.VAR_ACCELERATION] < self.hard:
                if not rec.braking:
                    rec.hard_brakes += 1
                rec.braking = True
            else:
                rec.braking = False
            lead = r.get(tc.VAR_LEADER)
            v = r[tc.VAR_SPEED]
            if v < STOP_SPEED_MPS:
                if rec.moved and v >= 0.0:  # INVALID (< 0) while a vehicle teleports
                    rec.stopped_s += step
            elif not rec.moved:
                rec.moved = True
            if lead and lead[0]:
                lr = results.get(lead[0])
                if lr is not None:
                    closing = v - lr[tc.VAR_SPEED]
                    if closing > 0.1:
                        ttc = max(lead[1], 0.0) / closing
                        if ttc < rec.min_ttc_s:
                            rec.min_ttc_s = ttc
            road = r[tc.VAR_ROAD_ID]
            if rec.ramp and v < 1.0 and (road in ramp_roads or (
                    road == EDGE_MERGE and r[tc.VAR_LANE_INDEX] == 0)):
                stopped_on_ramp += 1
            if self.trace is not None:
                self.trace.setdefault(vid, []).append(
                    (t, road, r[tc.VAR_LANEPOSITION], v, r[tc.VAR_LANE_INDEX]))
        while (self._ramp_sched_idx < len(self._ramp_sched)
               and self._ramp_sched[self._ramp_sched_idx] <= t):
            self._ramp_sched_idx += 1
        if self.t_w0 <= t < self.t_w1:
            self.queue_samples.append(stopped_on_ramp + self._ramp_sched_idx
                                      - self._ramp_departed)

    def snapshot(self) -> list[VehicleState]:
        """What the roadside sees now, in road coordinates (every vehicle on the site)."""
        tc = self.tc
        geo = self.geo
        upstream = geo.upstream_length_m
        out: list[VehicleState] = []
        for vid, r in self.results.items():
            road = r[tc.VAR_ROAD_ID]
            pos = r[tc.VAR_LANEPOSITION]
            lane = r[tc.VAR_LANE_INDEX]
            if road == EDGE_MAIN_UP:
                part, dist, ln = Part.MAINLINE, pos, lane
            elif road == EDGE_MERGE:
                if lane == 0:
                    part, dist, ln = Part.R3, pos, 0
                else:
                    part, dist, ln = Part.MAINLINE, upstream + pos, lane - 1
            elif road == EDGE_MAIN_DOWN:
                part, dist, ln = Part.MAINLINE, upstream + geo.r3_length_m + pos, lane
            elif road == EDGE_R1:
                part, dist, ln = Part.R1, pos, 0
            elif road == EDGE_R2:
                part, dist, ln = Part.R2, pos, 0
            else:
                continue
            out.append(VehicleState(vid, part, dist, max(r[tc.VAR_SPEED], 0.0),
                                    r[tc.VAR_ACCELERATION], ln, self.records[vid].equipped,
                                    r[tc.VAR_LENGTH]))
        return out

    def apply(self, vehicle_id: str, speed_mps: float, duration_s: float) -> bool:
        """The driver of `vehicle_id` follows the recommended speed for `duration_s` (False if
        that vehicle is no longer on the road)."""
        if vehicle_id not in self.results:
            return False
        self.traci.vehicle.slowDown(vehicle_id, speed_mps, duration_s)
        self.records[vehicle_id].advised = True
        self.advice_count += 1
        return True
