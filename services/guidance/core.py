"""Dynamic speed guidance for on-ramp merging (Ji et al., section 2.3): the pure core.

No SUMO, no clock, no I/O: a snapshot of vehicle states in road coordinates goes in, advice comes
out. The same function runs in the SUMO evaluation, the live guidance service and replay.

Road coordinates (see docs/GUIDANCE.md): every vehicle has a station in metres along the
direction of travel, with station 0 at the gore, where the ramp meets the mainline and R3 begins.
Ramp vehicles on R1/R2 have negative stations; R3 runs from 0 to the R3 length beside the outer
mainline lane (lane 0). Mainline vehicles upstream of the gore have negative stations too.

Each cycle performs the paper's four tasks:
 1. segment assignment: ramp vehicles into R1, R2, R3;
 2. R3 lane-change eligibility: the available gap and speed difference to the outer lane;
 3. target selection: the leading ineligible R3 vehicle, else the leading R2 vehicle;
 4. mapping the target onto the outer lane as a virtual vehicle, finding its leader there and
    computing the IDM acceleration (equations 5-6) and the recommended speed.
Modes `all` and `gap` extend task 3 and 4 (docs/GUIDANCE.md); `paper` is the paper's algorithm.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Any

from services.guidance import plan as planning
from services.guidance.plan import PlanParams


class Part(StrEnum):
    MAINLINE = "mainline"
    R1 = "r1"
    R2 = "r2"
    R3 = "r3"


RAMP_PARTS = (Part.R1, Part.R2, Part.R3)


class GuidanceInputError(ValueError):
    """A snapshot, site or parameter set the core cannot use."""


@dataclasses.dataclass(frozen=True, slots=True)
class VehicleState:
    """One vehicle as the roadside sees it.

    distance_m is measured along the vehicle's road part from that part's start (the mainline from
    where traffic enters the site); lane counts mainline lanes from the outer one (0); it is
    ignored on the ramp parts. pos_sd_m and speed_sd_mps are the standard deviations of the
    estimate (the denoiser's); 0 means the state is known exactly, as in the noise-free
    simulation."""

    vehicle_id: str
    part: Part
    distance_m: float
    speed_mps: float
    accel_mps2: float = 0.0
    lane: int = 0
    equipped: bool = False
    length_m: float = 5.0
    pos_sd_m: float = 0.0      # the estimator's standard deviations (0: known exactly)
    speed_sd_mps: float = 0.0


@dataclasses.dataclass(frozen=True, slots=True)
class Geometry:
    """The parts of a site the core needs (lengths in m, speeds in m/s)."""

    upstream_length_m: float
    r1_length_m: float
    r2_length_m: float
    r3_length_m: float
    mainline_speed_limit_mps: float
    r1_speed_limit_mps: float = math.inf  # inf: not known (mode plan then takes the mainline's)
    r2_speed_limit_mps: float = math.inf

    @staticmethod
    def of_site(site: Any) -> Geometry:
        """The geometry of a site (rampguide.config.Site)."""
        return Geometry(site.upstream_length_m, site.r1_length_m, site.r2_length_m,
                        site.r3_length_m, site.mainline_speed_limit_mps,
                        site.r1_speed_limit_mps, site.r2_speed_limit_mps)

    def station(self, v: VehicleState) -> float:
        if v.part is Part.MAINLINE:
            return v.distance_m - self.upstream_length_m
        if v.part is Part.R1:
            return v.distance_m - self.r1_length_m - self.r2_length_m
        if v.part is Part.R2:
            return v.distance_m - self.r2_length_m
        return v.distance_m

    def part_length(self, part: Part) -> float:
        return {Part.R1: self.r1_length_m, Part.R2: self.r2_length_m,
                Part.R3: self.r3_length_m}.get(part, math.inf)


@dataclasses.dataclass(frozen=True, slots=True)
class IdmParams:
    a_max_mps2: float
    b_comf_mps2: float
    s_min_m: float
    t_headway_s: float
    delta: float
    v_max_mps: float


@dataclasses.dataclass(frozen=True, slots=True)
class GuidanceParams:
    mode: str
    cycle_s: float
    idm: IdmParams
    mapping_window_m: float
    virtual_position: str
    leader_range_m: float
    min_lead_gap_s: float
    min_lag_gap_s: float
    max_speed_diff_mps: float
    gap_horizon_s: float
    gap_candidates: int
    advise_in_r3: str = "mode"  # mode | always | never
    gap_sigma_k: float = 0.0    # mode gap: gap-length margins of k standard deviations
    plan: PlanParams | None = None  # mode plan's parameters

    @staticmethod
    def from_config(params: Mapping[str, Any], mainline_speed_limit_mps: float) -> GuidanceParams:
        v_max = params["guidance.idm.v_max_kmh"] / 3.6 or mainline_speed_limit_mps
        return GuidanceParams(
            mode=params["guidance.mode"],
            cycle_s=params["guidance.cycle_s"],
            idm=IdmParams(
                a_max_mps2=params["guidance.idm.a_max_mps2"],
                b_comf_mps2=params["guidance.idm.b_comf_mps2"],
                s_min_m=params["guidance.idm.s_min_m"],
                t_headway_s=params["guidance.idm.t_headway_s"],
                delta=params["guidance.idm.delta"],
                v_max_mps=v_max,
            ),
            mapping_window_m=params["guidance.mapping_window_m"],
            virtual_position=params["guidance.virtual_position"],
            leader_range_m=params["guidance.leader_range_m"],
            min_lead_gap_s=params["guidance.eligible.min_lead_gap_s"],
            min_lag_gap_s=params["guidance.eligible.min_lag_gap_s"],
            max_speed_diff_mps=params["guidance.eligible.max_speed_diff_mps"],
            gap_horizon_s=params["guidance.gap.horizon_s"],
            gap_candidates=params["guidance.gap.candidates"],
            advise_in_r3=params["guidance.advise_in_r3"],
            gap_sigma_k=params["guidance.gap.sigma_k"],
            plan=PlanParams.from_config(params),
        )


class State(StrEnum):
    FOLLOW = "follow"  # following the virtual vehicle's mainline leader
    FREE = "free"      # no leader in range: free-road term of IDM only
    SLOT = "slot"      # mode gap: tracking the centre of a chosen mainline gap
    PLAN = "plan"      # mode plan: on a planned trajectory into an assigned gap
    STOP = "stop"      # mode plan: no gap reachable before R3 ends: a comfortable stop


@dataclasses.dataclass(frozen=True, slots=True)
class Advice:
    vehicle_id: str
    accel_mps2: float
    speed_mps: float
    leader_id: str | None
    gap_m: float | None
    virtual_station_m: float
    state: State
    reason: str


@dataclasses.dataclass(frozen=True, slots=True)
class Guidance:
    advice: tuple[Advice, ...]
    target_id: str | None
    segments: dict[str, tuple[str, ...]]
    eligible_r3: tuple[str, ...]
    memory: dict[str, str | None] = dataclasses.field(default_factory=dict)


def idm_accel(p: IdmParams, v: float, gap_m: float | None, leader_speed_mps: float | None) -> float:
    """Equations 5-6: a = a_m [1 - (v/v_max)^delta - (s*/s)^2],
    s* = s_min + T_s v + v dv / (2 sqrt(a_m b_n)), dv = v - v_leader. No leader: free road."""
    free = 1.0 - (max(v, 0.0) / p.v_max_mps) ** p.delta
    if gap_m is None or leader_speed_mps is None:
        return p.a_max_mps2 * free
    dv = v - leader_speed_mps
    s_star = p.s_min_m + max(0.0, p.t_headway_s * v + v * dv / (2.0 * math.sqrt(
        p.a_max_mps2 * p.b_comf_mps2)))
    s = max(gap_m, 0.1)
    return p.a_max_mps2 * (free - (s_star / s) ** 2)


@dataclasses.dataclass(frozen=True, slots=True)
class _Placed:
    v: VehicleState
    station: float


def _id(x: _Placed | None) -> str | None:
    """The vehicle id of a placed vehicle; None for open road (a gap without that end)."""
    return None if x is None else x.v.vehicle_id


def _check(snapshot: Sequence[VehicleState], geo: Geometry) -> None:
    seen: set[str] = set()
    for v in snapshot:
        if not isinstance(v, VehicleState):
            raise GuidanceInputError(f"snapshot entry {v!r} is not a VehicleState")
        if v.vehicle_id in seen:
            raise GuidanceInputError(f"vehicle '{v.vehicle_id}' appears twice in the snapshot")
        seen.add(v.vehicle_id)
        for name in ("distance_m", "speed_mps", "accel_mps2", "length_m", "pos_sd_m",
                     "speed_sd_mps"):
            if not math.isfinite(getattr(v, name)):
                raise GuidanceInputError(f"vehicle '{v.vehicle_id}': {name} is not finite")
        if v.pos_sd_m < 0 or v.speed_sd_mps < 0:
            raise GuidanceInputError(
                f"vehicle '{v.vehicle_id}': a standard deviation is negative")
        if v.speed_mps < 0:
            raise GuidanceInputError(
                f"vehicle '{v.vehicle_id}': speed_mps {v.speed_mps} is negative")
        if v.length_m <= 0:
            raise GuidanceInputError(f"vehicle '{v.vehicle_id}': length_m must be positive")
        if not isinstance(v.part, Part):
            raise GuidanceInputError(f"vehicle '{v.vehicle_id}': unknown road part {v.part!r}")
        limit = geo.part_length(v.part)
        if v.part is not Part.MAINLINE and not (-1.0 <= v.distance_m <= limit + 1.0):
            raise GuidanceInputError(
                f"vehicle '{v.vehicle_id}': distance_m {v.distance_m} is outside {v.part.value} "
                f"(0 to {limit} m)")


def _virtual_station(t: _Placed, p: GuidanceParams, lane_speed_mps: float) -> float:
    """Where the target stands as a virtual vehicle on the outer mainline lane."""
    if p.virtual_position == "time" and t.station < 0 and t.v.speed_mps > 0.5:
        return t.station / t.v.speed_mps * lane_speed_mps
    return t.station


def _lead_and_lag(outer: Sequence[_Placed], x: float) -> tuple[_Placed | None, _Placed | None]:
    """Nearest outer-lane vehicle ahead of station x, and nearest at or behind it."""
    lead = lag = None
    for m in outer:  # sorted by station, front first
        if m.station > x:
            lead = m
        else:
            lag = m
            break
    return lead, lag


def _eligible(r: _Placed, outer: Sequence[_Placed], p: GuidanceParams) -> bool:
    """Task 2: an R3 vehicle may change lanes now: enough gap ahead and behind on the outer lane
    and a small speed difference to it."""
    lead, lag = _lead_and_lag(outer, r.station)
    v = r.v.speed_mps
    lane_speed = v
    if lead is not None:
        gap = lead.station - lead.v.length_m - r.station
        if gap < max(p.idm.s_min_m, p.min_lead_gap_s * v):
            return False
        lane_speed = lead.v.speed_mps
    if lag is not None:
        gap = r.station - r.v.length_m - lag.station
        if gap < max(p.idm.s_min_m, p.min_lag_gap_s * lag.v.speed_mps):
            return False
        if lead is None:
            lane_speed = lag.v.speed_mps
    return abs(v - lane_speed) <= p.max_speed_diff_mps


def _advise_following(t: _Placed, x_virtual: float, leader: _Placed | None,
                      p: GuidanceParams, reason: str) -> Advice:
    v = t.v.speed_mps
    if leader is not None and leader.station - x_virtual > p.leader_range_m:
        leader = None
    if leader is None:
        a = idm_accel(p.idm, v, None, None)
        gap = None
        state = State.FREE
        reason += "; no mainline leader in range: free road"
    else:
        gap = leader.station - leader.v.length_m - x_virtual
        a = idm_accel(p.idm, v, gap, leader.v.speed_mps)
        state = State.FOLLOW
    a = max(a, -9.0)
    speed = min(max(v + a * p.cycle_s, 0.0), p.idm.v_max_mps)
    return Advice(t.v.vehicle_id, a, speed, None if leader is None else leader.v.vehicle_id,
                  gap, x_virtual, state, reason)


@dataclasses.dataclass(frozen=True, slots=True)
class _Slot:
    front: _Placed | None
    back: _Placed | None
    centre_m: float  # where the ego's front should be, station
    speed_mps: float
    offset_m: float  # predicted ego - centre at the merge on a natural acceleration profile


def _slots(x_virtual: float, ego: VehicleState, lane: Sequence[_Placed],
           p: GuidanceParams, keep: str | None = "") -> list[_Slot]:
    """Mode gap: the gaps of the outer lane (front first) that are long enough for the ego.

    With estimates that carry standard deviations and gap_sigma_k = k > 0, a gap must have k
    standard deviations of its length to spare to be taken up, while the gap behind `keep`
    (the front vehicle of the gap chosen last cycle; "" for none) is kept until it is k of them
    short: estimation noise alone neither makes a marginal gap look usable nor a chosen one
    look lost. With exact states (all standard deviations 0) k changes nothing."""
    out = []
    n = len(lane)
    v = ego.speed_mps
    v_free = p.idm.v_max_mps
    # lane[idx] is the first vehicle at or behind the ego; only a few gaps either side count.
    idx = next((i for i, x in enumerate(lane) if x.station <= x_virtual), n)
    for k in range(max(0, idx - p.gap_candidates), min(n, idx + p.gap_candidates) + 1):
        front = lane[k - 1] if k >= 1 else None
        back = lane[k] if k < n else None
        ends = [x for x in (front, back) if x is not None]
        v_gap = sum(x.v.speed_mps for x in ends) / len(ends) if ends else v_free
        s_lead = p.idm.s_min_m + p.min_lead_gap_s * v_gap
        s_lag = p.idm.s_min_m + p.min_lag_gap_s * v_gap
        hi = front.station - front.v.length_m - s_lead if front is not None else math.inf
        lo = back.station + ego.length_m + s_lag if back is not None else -math.inf
        margin = p.gap_sigma_k * math.sqrt(sum(x.v.pos_sd_m ** 2 for x in ends))
        if _id(front) == keep:
            margin = -margin
        if hi - lo < margin:
            continue
        if math.isinf(hi) and math.isinf(lo):
            centre = x_virtual
        elif math.isinf(hi):
            centre = max(lo + s_lead, x_virtual)
        elif math.isinf(lo):
            centre = min(hi - s_lag, x_virtual)
        else:
            centre = 0.5 * (lo + hi)
        # On its own the ego would accelerate at a_m to the gap's speed: it loses (or gains)
        # (v_gap - v)^2 / (2 a_m) on the gap by the time it has matched speed.
        dv = v_gap - v
        drift = -dv * abs(dv) / (2.0 * p.idm.a_max_mps2)
        out.append(_Slot(front, back, centre, v_gap, x_virtual + drift - centre))
    return out


def _slot_cost(slot: _Slot) -> float:
    """Metres of correction away from the natural profile needed to reach the slot. A slot the
    ego would pass (offset > 0) costs that much slowing; one it would fall behind (offset < 0)
    costs twice as much, since the natural profile already accelerates at a_m and catching up
    needs more than that (measured: twice beats once at 400 veh/h, docs/GUIDANCE.md)."""
    return slot.offset_m if slot.offset_m >= 0 else -2.0 * slot.offset_m


def _time_to_align_s(station: float, v: float, geo_r3_m: float) -> float:
    """Time until the ego reaches the alignment point, a quarter into R3 (at least 1 s)."""
    return max(1.0, (0.25 * geo_r3_m - station) / max(v, 1.0))


def _slot_accel(x_virtual: float, station: float, v: float, slot: _Slot, p: GuidanceParams,
                r3_length_m: float) -> float:
    """Reach the slot: accelerate as a free driver towards the gap's speed (the natural
    profile) plus the constant correction that cancels the predicted offset by the time the
    ego is a quarter into R3; within [-b_n, free-road IDM]."""
    v_target = min(slot.speed_mps, p.idm.v_max_mps)
    if v < v_target:
        a_nat = p.idm.a_max_mps2 * (1.0 - (v / v_target) ** p.idm.delta)
    else:
        a_nat = -min(p.idm.b_comf_mps2, v - v_target)
    horizon = _time_to_align_s(station, v, r3_length_m)
    a = a_nat - 2.0 * slot.offset_m / horizon ** 2
    free = p.idm.a_max_mps2 * (1.0 - (max(v, 0.0) / p.idm.v_max_mps) ** p.idm.delta)
    return min(max(a, -p.idm.b_comf_mps2), free)


def advise(snapshot: Sequence[VehicleState], geo: Geometry, p: GuidanceParams,
           memory: Mapping[str, str | None] | None = None) -> Guidance:
    """One guidance cycle over a snapshot of the merge area.

    `memory` is the `memory` of the previous cycle's Guidance (mode gap keeps each vehicle's
    chosen gap unless a clearly better one appears); the other modes ignore it."""
    memory = memory or {}
    chosen: dict[str, str | None] = {}
    if p.mode not in ("paper", "all", "gap", "plan"):
        raise GuidanceInputError(f"unknown guidance mode '{p.mode}'")
    _check(snapshot, geo)
    placed = [_Placed(v, geo.station(v)) for v in snapshot]
    # Task 1: segment assignment (front first).
    seg = {part: sorted((x for x in placed if x.v.part is part), key=lambda x: -x.station)
           for part in RAMP_PARTS}
    # The outer lane near the merge area: from well behind the R1 entry to the leader range
    # beyond the end of R3.
    near_lo = -(geo.r1_length_m + geo.r2_length_m) - p.leader_range_m
    near_hi = geo.r3_length_m + p.leader_range_m
    # Mode plan looks further upstream (_PLAN_REACH_M); the other modes use the near part.
    reach_lo = near_lo - _PLAN_REACH_M if p.mode == "plan" else near_lo
    lane0 = sorted((x for x in placed if x.v.part is Part.MAINLINE and x.v.lane == 0
                    and reach_lo <= x.station <= near_hi), key=lambda x: -x.station)
    outer = [x for x in lane0 if x.station >= near_lo]
    # Task 2: lane-change eligibility of R3 vehicles.
    eligible = {x.v.vehicle_id for x in seg[Part.R3] if _eligible(x, outer, p)}
    segments = {part.value: tuple(x.v.vehicle_id for x in seg[part]) for part in RAMP_PARTS}
    eligible_r3 = tuple(x.v.vehicle_id for x in seg[Part.R3] if x.v.vehicle_id in eligible)
    if p.mode == "plan":
        advice, chosen, target_id = _advise_plan(seg, lane0, geo, p, memory)
        return Guidance(advice=tuple(advice), target_id=target_id, segments=segments,
                        eligible_r3=eligible_r3, memory=chosen)
    window = min(p.mapping_window_m, geo.r2_length_m)
    in_window = [x for x in seg[Part.R2] if x.station >= -window]
    ineligible_r3 = [x for x in seg[Part.R3] if x.v.vehicle_id not in eligible]
    # Task 3: the on-ramp target: leading ineligible R3 vehicle, else leading R2 vehicle.
    # Only equipped vehicles can receive advice, so the target is chosen among them.
    r3_advised = (p.advise_in_r3 == "always"
                  or (p.advise_in_r3 == "mode" and p.mode in ("paper", "all")))
    r3_candidates = ineligible_r3 if r3_advised else []
    candidates = [x for x in r3_candidates + in_window if x.v.equipped]
    target = candidates[0] if candidates else None
    guided = candidates if p.mode in ("all", "gap") else candidates[:1]
    lane_speed = (sum(m.v.speed_mps for m in outer) / len(outer)) if outer else p.idm.v_max_mps
    advice: list[Advice] = []
    claimed: list[_Placed] = []  # mode gap: slots taken by ramp vehicles ahead
    for g in guided:
        # Task 4: the virtual vehicle and its leader.
        x_v = _virtual_station(g, p, lane_speed)
        where = "R3, not yet eligible to change" if g.v.part is Part.R3 else "R2"
        if p.mode == "paper":
            lead, _ = _lead_and_lag(outer, x_v)
            reason = f"target in {where}: follow nearest mainline leader"
        elif p.mode == "all":
            # Ramp vehicles ahead are mapped too, so a platoon on the ramp spreads into gaps.
            ahead = [x for x in outer if x.station > x_v] + [
                _Placed(r.v, _virtual_station(r, p, lane_speed))
                for r in ineligible_r3 + in_window
                if r is not g and _virtual_station(r, p, lane_speed) > x_v]
            lead = min(ahead, key=lambda x: x.station) if ahead else None
            reason = f"{where}: follow nearest vehicle ahead on the merged order"
        else:
            lane = sorted(outer + claimed, key=lambda x: -x.station)
            prev = memory.get(g.v.vehicle_id, "")
            slots = _slots(x_v, g.v, lane, p, keep=prev)
            # Ramp order is fixed: no slot ahead of a gap already claimed by a ramp vehicle
            # in front of this one.
            if claimed:
                last = min(c.station for c in claimed)
                slots = [sl for sl in slots if sl.centre_m < last]
            if not slots:
                lead, _ = _lead_and_lag(outer, x_v)
                advice.append(_advise_following(g, x_v, lead, p,
                                                f"{where}: no gap long enough: follow nearest"))
                chosen[g.v.vehicle_id] = None
                continue
            fit = _natural_fit(g, lane, geo, p)
            if fit is not None:
                # Its driver's own way already takes a comfortable gap: no correction (the
                # slot's profile at a_m would hold it back for nothing).
                speed, x_fit = fit
                chosen[g.v.vehicle_id] = None
                claimed.append(_Placed(g.v, x_v))
                advice.append(Advice(g.v.vehicle_id, (speed - g.v.speed_mps) / p.cycle_s,
                                     speed, None, None, x_v, State.FREE,
                                     f"{where}: on its own it merges into a comfortable gap "
                                     f"at {x_fit:.0f} m into R3: no correction"))
                continue
            best = min(slots, key=_slot_cost)
            kept = [sl for sl in slots if _id(sl.front) == prev]
            if kept and _slot_cost(kept[0]) < _slot_cost(best) + 15.0:
                best = kept[0]
            front_id = _id(best.front)
            chosen[g.v.vehicle_id] = front_id
            a = _slot_accel(x_v, g.station, g.v.speed_mps, best, p, geo.r3_length_m)
            speed = min(max(g.v.speed_mps + a * p.cycle_s, 0.0), p.idm.v_max_mps)
            claimed.append(_Placed(g.v, best.centre_m))
            advice.append(Advice(g.v.vehicle_id, a, speed, front_id,
                                 None if best.front is None else
                                 best.front.station - best.front.v.length_m - x_v,
                                 x_v, State.SLOT,
                                 f"{where}: gap behind {front_id or 'open road'}, "
                                 f"{best.centre_m - x_v:+.0f} m to its centre"))
            continue
        advice.append(_advise_following(g, x_v, lead, p, reason))
    return Guidance(
        advice=tuple(advice),
        target_id=None if target is None else target.v.vehicle_id,
        segments=segments,
        eligible_r3=eligible_r3,
        memory=chosen,
    )


# Mode plan looks this much further upstream on the mainline than the other modes: a vehicle at
# the ramp's entry merges some 20 s later, when today's upstream traffic has come by.
_PLAN_REACH_M = 700.0
_PLAN_SLOTS_PER_GAP = 6  # at most this many ramp vehicles planned into one gap
_UPSTREAM_EDGE = "(upstream edge)"  # the vehicle standing for traffic not yet seen


def _limits(geo: Geometry) -> planning.Limits:
    """The speed limits by station (a part whose limit is not known takes the mainline's)."""
    v_main = geo.mainline_speed_limit_mps
    return planning.Limits(
        -geo.r2_length_m,
        geo.r1_speed_limit_mps if math.isfinite(geo.r1_speed_limit_mps) else v_main,
        geo.r2_speed_limit_mps if math.isfinite(geo.r2_speed_limit_mps) else v_main,
        v_main)


def _speed_factor(x: _Placed, limits: planning.Limits) -> float:
    """The driver's speed over the limit where it drives now (1.0 to 1.1): its own desired
    speed, as SUMO's speed factor."""
    lim = limits.at(x.station)
    return min(1.1, max(1.0, x.v.speed_mps / lim)) if lim > 0 else 1.0


def _natural_fit(g: _Placed, lane: Sequence[_Placed], geo: Geometry, p: GuidanceParams,
                 ) -> tuple[float, float] | None:
    """Mode gap: where the ego, left to its driver (the drivers' acceleration under the
    segments' limits, plan.natural_arrival), reaches a merge point of mode plan's with the
    comfortable spacing ahead and behind it to the outer lane's vehicles (and the ramp
    vehicles placed ahead of it), each predicted at constant speed: (the speed one cycle on of
    the driver's own acceleration, up to the limit ahead and down to it no faster than b_n,
    that merge point's station). None where it would not, or
    without mode plan's parameters."""
    pp = p.plan
    if pp is None:
        return None
    limits = _limits(geo)
    factor = _speed_factor(g, limits)
    for k in range(pp.merge_points):
        x_m = pp.merge_station_m + k * pp.merge_step_m
        if x_m > geo.r3_length_m - pp.end_margin_m:
            break
        t, v_end = planning.natural_arrival(g.station, g.v.speed_mps, x_m, limits,
                                            pp.driver_accel_mps2, factor)
        front = back = None
        for m in lane:
            at = m.station + m.v.speed_mps * t
            if at > x_m:
                if front is None or at < front.station_m:
                    front = planning.Mover(m.v.vehicle_id, at, m.v.speed_mps, m.v.length_m,
                                           0.0, 0.0)
            elif back is None or at > back.station_m:
                back = planning.Mover(m.v.vehicle_id, at, m.v.speed_mps, m.v.length_m,
                                      0.0, 0.0)
        lead, lag = planning.accepted_gaps_m(v_end, front, back, pp)
        lead = max(lead, pp.driver_min_gap_m + pp.comfort_gap_s * v_end)
        if back is not None:
            lag = max(lag, pp.driver_min_gap_m + pp.comfort_gap_s * back.speed_mps)
        if ((front is None or front.station_m - front.length_m - x_m >= lead)
                and (back is None or x_m - g.v.length_m - back.station_m >= lag)):
            v = g.v.speed_mps
            ahead = limits.at(g.station + v * p.cycle_s) * factor
            speed = min(v + pp.driver_accel_mps2 * p.cycle_s, ahead)
            return max(speed, v - pp.b_comf_mps2 * p.cycle_s, 0.0), x_m
    return None


def _advise_plan(seg: Mapping[Part, Sequence[_Placed]], lane0: Sequence[_Placed], geo: Geometry,
                 p: GuidanceParams, memory: Mapping[str, str | None],
                 ) -> tuple[list[Advice], dict[str, str | None], str | None]:
    """Mode plan (services/guidance/plan.py): the ramp vehicles in the planning window, front
    first, assigned to predicted mainline slots; each equipped one advised along its plan."""
    pp = p.plan
    if pp is None:
        raise GuidanceInputError("mode plan needs its parameters (guidance.plan.*)")
    v_main = geo.mainline_speed_limit_mps
    limits = _limits(geo)
    window = min(pp.window_m, geo.r1_length_m + geo.r2_length_m)
    ramp = sorted((x for part in RAMP_PARTS for x in seg[part]
                   if x.station >= -window), key=lambda x: -x.station)
    movers = [planning.Mover(m.v.vehicle_id, m.station, m.v.speed_mps, m.v.length_m,
                             m.v.pos_sd_m, m.v.speed_sd_mps) for m in lane0]
    # Traffic may enter behind the last vehicle seen: the site's upstream end is a vehicle
    # coming at the lane's speed, so the open road behind the last one is no promise.
    lane_speed = (sum(m.speed_mps for m in movers) / len(movers)) if movers else v_main
    edge = -geo.upstream_length_m
    if not movers or movers[-1].station_m > edge + 1.0:
        movers.append(planning.Mover(_UPSTREAM_EDGE, edge, lane_speed, 0.1, 0.0, 0.0))
    slots = planning.slots_of(movers, max(1, min(len(ramp), _PLAN_SLOTS_PER_GAP)),
                              open_behind=False)
    egos, costs = [], []
    for x in ramp:
        factor = _speed_factor(x, limits)
        ego = planning.Ego(x.v.vehicle_id, x.station, x.v.speed_mps, x.v.length_m,
                           x.v.equipped, x.v.part is Part.R3)
        natural: dict[float, tuple[float, float]] = {}
        t_nat, _ = planning.natural_arrival(x.station, x.v.speed_mps, pp.merge_station_m,
                                            limits, pp.driver_accel_mps2, factor)
        prev = memory.get(x.v.vehicle_id)
        row: list[planning.Plan | None] = []
        for sl in slots:
            if not _slot_in_reach(sl, max(pp.merge_station_m, x.station), t_nat, pp.max_delay_s):
                row.append(None)
                continue
            pl = planning.plan_for(ego, sl, limits, geo.r3_length_m, pp, factor, natural)
            if pl is not None and not ego.equipped:
                # Left to its driver: it takes a slot it reaches on its own, nothing else.
                pl = dataclasses.replace(pl, cost=0.0) if pl.delay_s <= 0.5 else None
            if pl is not None and prev is not None and sl.key == prev:
                pl = dataclasses.replace(pl, cost=pl.cost - pp.switch_cost)
            row.append(pl)
        egos.append(ego)
        costs.append(row)
    # Vehicles with no slot at all (the merge lane ends before any) stop; the rest are assigned.
    plannable = [i for i, row in enumerate(costs) if any(c is not None for c in row)]
    picks = planning.assign([egos[i] for i in plannable], slots, [costs[i] for i in plannable])
    pick_of = {i: s for i, s in zip(plannable, picks, strict=True)}
    advice: list[Advice] = []
    chosen: dict[str, str | None] = {}
    target_id = None
    for i, (x, ego) in enumerate(zip(ramp, egos, strict=True)):
        s = pick_of.get(i)
        pl = costs[i][s] if s is not None else None
        if not ego.equipped:
            continue
        if target_id is None:
            target_id = ego.vehicle_id
        if pl is None:
            stop_m = geo.r3_length_m - planning.STOP_SHORT_OF_END_M
            speed = _comfortable(planning.stop_speed(ego, stop_m, p.cycle_s,
                                                     pp.b_comf_mps2, pp.driver_accel_mps2),
                                 ego.speed_mps, p.cycle_s, pp)
            chosen[ego.vehicle_id] = None
            advice.append(Advice(ego.vehicle_id, (speed - ego.speed_mps) / p.cycle_s, speed,
                                 None, None, x.station, State.STOP,
                                 "no gap reachable before R3 ends: stop comfortably at "
                                 f"{stop_m:.0f} m"))
            continue
        chosen[ego.vehicle_id] = pl.slot_key
        speed = planning.plan_speed(pl, ego.speed_mps, p.cycle_s, pp.driver_accel_mps2)
        speed = _comfortable(min(speed, p.idm.v_max_mps), ego.speed_mps, p.cycle_s, pp)
        gap = None
        if pl.front_id is not None:
            f = next(m for m in movers if m.vehicle_id == pl.front_id)
            gap = f.station_m - f.length_m - x.station
        advice.append(Advice(
            ego.vehicle_id, (speed - ego.speed_mps) / p.cycle_s, speed, pl.front_id, gap,
            x.station, State.PLAN,
            f"gap behind {pl.front_id or 'open road'} "
            f"(ahead of {pl.back_id or 'open road'}): "
            f"at {pl.merge_m:.0f} m into R3 in {pl.t_end_s:.1f} s at "
            f"{pl.speed_end_mps * 3.6:.0f} km/h, {pl.delay_s:.1f} s later than on its own"))
    return advice, chosen, target_id


def _comfortable(speed: float, v0: float, cycle_s: float, pp: PlanParams) -> float:
    """An advised speed within one cycle of comfortable braking and of the drivers'
    acceleration from the present speed (never a harder brake than comfortable)."""
    return max(min(speed, v0 + pp.driver_accel_mps2 * cycle_s),
               v0 - pp.b_comf_mps2 * cycle_s, 0.0)


def _slot_in_reach(slot: planning.Slot, merge_m: float, t_nat_s: float,
                   max_delay_s: float) -> bool:
    """Coarse prune before planning: the slot's back has not passed the first merge point
    before the vehicle can get there, and its front comes by within max_delay_s after."""
    if slot.back is not None and slot.back.speed_mps > 0.1:
        if (merge_m - slot.back.station_m) / slot.back.speed_mps < t_nat_s - 3.0:
            return False
    if slot.front is not None and slot.front.speed_mps > 0.1:
        if (merge_m - slot.front.station_m) / slot.front.speed_mps > t_nat_s + max_delay_s:
            return False
    return True
