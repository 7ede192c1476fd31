"""Mode `plan`: assign ramp vehicles to predicted mainline gaps and advise minimum-acceleration
trajectories into them. Pure: no SUMO, no clock, no I/O (docs/GUIDANCE.md, *Mode plan*).

Each cycle:
 1. every outer-lane mainline vehicle is predicted at constant speed, with a position
    uncertainty that grows with the prediction time (its estimate's standard deviations and an
    acceleration spread, `accel_sd_mps2`);
 2. the gaps between consecutive outer-lane vehicles (and the open road ahead of the first)
    are cut into slots, one per ramp vehicle, front to back; whether a slot fits a vehicle at
    the drivers' spacing is decided per vehicle;
 3. each ramp vehicle in the planning window gets, for each slot and merge point in R3, the
    earliest time it can be there (its natural acceleration under the segments' speed limits)
    and the time it should be there to sit in the slot; a slot counts only where the driver's own
    gap acceptance (SUMO's LC2013 at the calibrated lcAssertive, as `driver_*`) takes it at that
    speed; the plan's cost is the integral of a^2 of the minimum-acceleration trajectory to the
    merge point at the gap's speed, plus `delay_weight` per second of delay, plus a penalty for a
    slot entered short of the comfortable spacing;
 4. the slots are assigned to the ramp vehicles in ramp order by a dynamic programme (no
    overtaking on the ramp, each gap filled from its front), minimising the summed cost;
    an unequipped vehicle takes the slot it reaches driving on its own;
 5. each equipped vehicle is advised the speed its planned trajectory reaches one cycle on.
    Where no slot is reachable (the merge lane ends first), it is advised a comfortable stop
    short of the end of R3 instead of the driver's late braking.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

INF = math.inf
# A plan that slows a vehicle below this (or at all, if it is slower already: a queue) is out of
# reach: drivers do not crawl up a ramp for a gap half a minute away, and predictions that far
# ahead are not worth it.
MIN_PLAN_SPEED_MPS = 5.0
# With no slot left before R3 ends, a vehicle is advised to stop this short of its end.
STOP_SHORT_OF_END_M = 2.0


@dataclasses.dataclass(frozen=True, slots=True)
class PlanParams:
    """Parameters of mode plan (config keys `guidance.plan.*`)."""

    window_m: float            # ramp vehicles this close to the gore (or in R3) are planned, m
    merge_station_m: float     # first planned merge point, m into R3
    merge_step_m: float        # further merge points every this far, m
    merge_points: int          # how many merge points are tried
    end_margin_m: float        # no merge planned in the last this many metres of R3, m
    delay_weight: float        # cost of one second of delay, in the units of int a^2 (m^2/s^3)
    tight_weight: float        # cost of entering a slot at its acceptance edge rather than its
                               # comfortable window, in the same units
    comfort_gap_s: float       # the spacing a merging car leaves ahead and wants behind it, s
    switch_cost: float         # a slot chosen last cycle is cheaper by this much (hysteresis)
    max_delay_s: float         # slots reached later than this after the natural arrival: none
    accel_sd_mps2: float       # spread of mainline accelerations over the prediction, m/s^2
    sigma_k: float             # slots must fit with this many standard deviations to spare
    b_comf_mps2: float         # never advise braking harder than this, m/s^2
    driver_accel_mps2: float   # the drivers' natural acceleration (SUMO vType accel), m/s^2
    driver_decel_mps2: float   # the drivers' deceleration (SUMO vType decel), m/s^2
    driver_tau_s: float        # the drivers' headway (SUMO vType tau), s
    driver_min_gap_m: float    # the drivers' standstill gap (SUMO vType minGap), m
    driver_assertive: float    # the ramp drivers' lcAssertive: required gaps are divided by it

    @staticmethod
    def from_config(params: Mapping[str, Any]) -> PlanParams:
        g = "guidance.plan."
        return PlanParams(
            window_m=params[g + "window_m"], merge_station_m=params[g + "merge_station_m"],
            merge_step_m=params[g + "merge_step_m"], merge_points=params[g + "merge_points"],
            end_margin_m=params[g + "end_margin_m"], delay_weight=params[g + "delay_weight"],
            tight_weight=params[g + "tight_weight"], comfort_gap_s=params[g + "comfort_gap_s"],
            switch_cost=params[g + "switch_cost"], max_delay_s=params[g + "max_delay_s"],
            accel_sd_mps2=params[g + "accel_sd_mps2"],
            sigma_k=params[g + "sigma_k"], b_comf_mps2=params["guidance.idm.b_comf_mps2"],
            driver_accel_mps2=params[g + "driver.accel_mps2"],
            driver_decel_mps2=params[g + "driver.decel_mps2"],
            driver_tau_s=params[g + "driver.tau_s"],
            driver_min_gap_m=params[g + "driver.min_gap_m"],
            driver_assertive=params[g + "driver.assertive"])


@dataclasses.dataclass(frozen=True, slots=True)
class Limits:
    """Speed limits by station: R1 before -r2_length, R2 up to the gore, R3 and the mainline
    after it (m/s)."""

    r2_start_m: float
    r1_mps: float
    r2_mps: float
    r3_mps: float

    def at(self, station: float) -> float:
        if station < self.r2_start_m:
            return self.r1_mps
        if station < 0.0:
            return self.r2_mps
        return self.r3_mps


@dataclasses.dataclass(frozen=True, slots=True)
class Mover:
    """A mainline vehicle predicted at constant speed: front bumper at station0 + speed * t."""

    vehicle_id: str
    station_m: float
    speed_mps: float
    length_m: float
    pos_sd_m: float
    speed_sd_mps: float

    def sd_at(self, t: float, accel_sd: float) -> float:
        return math.sqrt(self.pos_sd_m ** 2 + (self.speed_sd_mps * t) ** 2
                         + (0.5 * accel_sd * t * t) ** 2)


@dataclasses.dataclass(frozen=True, slots=True)
class Slot:
    """Room for one ramp vehicle in a mainline gap: `order` sorts slots front to back; `rank`
    is the number of ramp vehicles planned into the same gap ahead of this slot."""

    key: str
    order: int
    gap: int
    rank: int
    front: Mover | None
    back: Mover | None


@dataclasses.dataclass(frozen=True, slots=True)
class Ego:
    vehicle_id: str
    station_m: float
    speed_mps: float
    length_m: float
    equipped: bool
    in_r3: bool


@dataclasses.dataclass(frozen=True, slots=True)
class Plan:
    """A planned trajectory: from (station, speed) now to (merge_m, speed_end) after t_end_s,
    a cubic in time (linear acceleration a0 + jerk * t) for t_end_s - arc_s, then the drivers'
    acceleration for arc_s."""

    slot_key: str | None
    front_id: str | None
    back_id: str | None
    cost: float
    t_end_s: float
    merge_m: float
    speed_end_mps: float
    a0_mps2: float
    jerk_mps3: float
    delay_s: float
    arc_s: float = 0.0      # the last arc_s seconds at the drivers' acceleration


# ---------------------------------------------------------------------------------------------
# Kinematics


def min_accel_cubic(d_m: float, v0: float, v1: float, t: float) -> tuple[float, float]:
    """The trajectory of least integral of a^2 that covers d_m in t seconds from speed v0 to v1:
    acceleration a0 + j * tau over [0, t]. Returns (a0, j)."""
    a0 = 6.0 * (d_m - v0 * t) / (t * t) - 2.0 * (v1 - v0) / t
    j = (6.0 * (v1 - v0) * t - 12.0 * (d_m - v0 * t)) / t ** 3
    return a0, j


def cubic_cost(a0: float, j: float, t: float) -> float:
    """Integral of (a0 + j tau)^2 over [0, t]."""
    return a0 * a0 * t + a0 * j * t * t + j * j * t ** 3 / 3.0


def bounded_profile(d_m: float, v0: float, v1: float, t: float,
                    a_max: float) -> tuple[float, float, float, float]:
    """The least-integral-of-a^2 trajectory over d_m in t seconds from v0 to v1 with the
    acceleration at most a_max: the cubic alone where it stays within a_max, else a cubic that
    ends in an arc at a_max for the last s seconds (the bound's optimal arc), its end
    acceleration a_max. Returns (a0, jerk, s, cost)."""
    a0, j = min_accel_cubic(d_m, v0, v1, t)
    if a0 + j * t <= a_max or a0 > a_max:
        return a0, j, 0.0, cubic_cost(a0, j, t)
    lo, hi = 0.0, min(t - 0.1, v1 / a_max)
    if hi <= 0:
        return a0, j, 0.0, cubic_cost(a0, j, t)

    def cubic_to_arc(s: float) -> tuple[float, float, float]:
        v_p = v1 - a_max * s
        d_p = d_m - (v1 + v_p) * 0.5 * s
        c0, cj = min_accel_cubic(d_p, v0, v_p, t - s)
        return c0, cj, c0 + cj * (t - s) - a_max

    c0, cj, f_hi = cubic_to_arc(hi)
    if f_hi > 0:  # even the longest arc does not bring the cubic's end down to a_max
        return c0, cj, hi, cubic_cost(c0, cj, t - hi) + a_max * a_max * hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if cubic_to_arc(mid)[2] > 0:
            lo = mid
        else:
            hi = mid
    c0, cj, _ = cubic_to_arc(hi)
    return c0, cj, hi, cubic_cost(c0, cj, t - hi) + a_max * a_max * hi


def cubic_speed(v0: float, a0: float, j: float, tau: float) -> float:
    return v0 + a0 * tau + 0.5 * j * tau * tau


def cubic_min_speed(v0: float, a0: float, j: float, t: float) -> float:
    """The lowest speed along the cubic over [0, t]."""
    lo = min(v0, cubic_speed(v0, a0, j, t))
    if j != 0.0:
        tau = -a0 / j
        if 0.0 < tau < t:
            lo = min(lo, cubic_speed(v0, a0, j, tau))
    return lo


def natural_arrival(station_m: float, speed_mps: float, target_m: float, limits: Limits,
                    accel_mps2: float, speed_factor: float,
                    dt: float = 0.2) -> tuple[float, float]:
    """When a driver left alone reaches target_m, and at what speed: IDM's free-road
    acceleration towards each segment's limit (times its own speed factor), slowing for a
    lower limit ahead only once in it. (time s, speed m/s); (0, speed) if already past."""
    x, v, t = station_m, speed_mps, 0.0
    if x >= target_m:
        return 0.0, v
    while x < target_m and t < 600.0:
        lim = limits.at(x) * speed_factor
        a = accel_mps2 * (1.0 - (max(v, 0.0) / lim) ** 4) if lim > 0 else 0.0
        a = max(a, -accel_mps2)
        v_new = max(v + a * dt, 0.0)
        step = 0.5 * (v + v_new) * dt
        if x + step >= target_m and step > 0:
            frac = (target_m - x) / step
            return t + frac * dt, v + (v_new - v) * frac
        x += step
        v = v_new
        t += dt
    return t, v


def secure_gap_m(v_follow: float, v_lead: float, p: PlanParams) -> float:
    """The gap the drivers' IDM asks for behind a leader (SUMO's IDM secure gap):
    v tau + v (v - v_lead) / (2 sqrt(a b)), at least 0."""
    return max(0.0, v_follow * p.driver_tau_s + v_follow * (v_follow - v_lead)
               / (2.0 * math.sqrt(p.driver_accel_mps2 * p.driver_decel_mps2)))


def accepted_gaps_m(v_ego: float, front: Mover | None, back: Mover | None,
                    p: PlanParams) -> tuple[float, float]:
    """The net gaps (bumper to bumper) ahead and behind that a ramp driver at v_ego accepts for
    a lane change: the standstill gap plus the secure gap divided by lcAssertive."""
    lead = (p.driver_min_gap_m + secure_gap_m(v_ego, front.speed_mps, p) / p.driver_assertive
            if front is not None else 0.0)
    lag = (p.driver_min_gap_m + secure_gap_m(back.speed_mps, v_ego, p) / p.driver_assertive
           if back is not None else 0.0)
    return lead, lag


# ---------------------------------------------------------------------------------------------
# Slots


def slots_of(lane: Sequence[Mover], max_per_gap: int, open_behind: bool = True) -> list[Slot]:
    """Slots front to back: each gap between consecutive outer-lane vehicles (lane sorted
    front first), the open road ahead of the first and, with open_behind, behind the last;
    `max_per_gap` slots per gap (whether a slot of rank r fits is decided per vehicle)."""
    out = []
    n = len(lane)
    order = 0
    for g in range(n + 1 if open_behind else n):
        front = lane[g - 1] if g >= 1 else None
        back = lane[g] if g < n else None
        for r in range(max_per_gap):
            key = f"{front.vehicle_id if front else '-'}/{r}"
            out.append(Slot(key, order, g, r, front, back))
            order += 1
    return out


def _windows(slot: Slot, x_m: float, v_end: float, ego_len: float,
             p: PlanParams) -> tuple[tuple[float, float], tuple[float, float]]:
    """The times at which the ego, at station x_m and speed v_end, sits inside the slot: with
    the comfortable spacing, and with only the drivers' accepted gaps."""
    lead_acc, lag_acc = accepted_gaps_m(v_end, slot.front, slot.back, p)
    lead_comf = max(lead_acc, p.driver_min_gap_m + p.comfort_gap_s * v_end)
    lag_comf = max(lag_acc, p.driver_min_gap_m + p.comfort_gap_s * (
        slot.back.speed_mps if slot.back else v_end))
    return (_window_times(slot, x_m, v_end, ego_len, p, lead_comf, lag_comf),
            _window_times(slot, x_m, v_end, ego_len, p, lead_acc, lag_acc))


def _window_times(slot: Slot, x_m: float, v_end: float, ego_len: float, p: PlanParams,
                  lead: float, lag: float) -> tuple[float, float]:
    """The times at which the ego, at station x_m and speed v_end, has net gaps of at least
    lead ahead (behind the ramp vehicles planned ahead of it in the gap) and lag behind.
    (-inf, inf) bounds where the slot has no vehicle on that side; an empty interval if it
    never fits."""
    pitch = ego_len + p.driver_min_gap_m + p.comfort_gap_s * v_end  # room per ramp vehicle
    lead += slot.rank * pitch
    t_lo, t_hi = -INF, INF
    # front: x_m <= front.station + v_f t - L_f - lead  (with sigma margin at the solution)
    if slot.front is not None:
        f = slot.front
        t_lo = _solve_after(x_m + f.length_m + lead - f.station_m, f, p)
    if slot.back is not None:
        b = slot.back
        t_hi = _solve_before(x_m - ego_len - lag - b.station_m, b, p)
    return t_lo, t_hi


def _solve_after(dist: float, m: Mover, p: PlanParams) -> float:
    """Earliest t >= 0 with m.speed t - k sd(t) >= dist: the vehicle is that far on, with the
    margin (found by fixed-point on the margin; a stopped vehicle never gets there)."""
    if dist <= 0 and p.sigma_k * m.sd_at(0.0, p.accel_sd_mps2) <= -dist:
        return -INF if dist < 0 else 0.0
    v = max(m.speed_mps, 0.1)
    t = max(dist / v, 0.0)
    for _ in range(4):
        t = max((dist + p.sigma_k * m.sd_at(t, p.accel_sd_mps2)) / v, 0.0)
    return t


def _solve_before(dist: float, m: Mover, p: PlanParams) -> float:
    """Latest t with m.speed t + k sd(t) <= dist: the vehicle behind is still that far back."""
    v = max(m.speed_mps, 0.1)
    if dist - p.sigma_k * m.sd_at(0.0, p.accel_sd_mps2) < 0:
        return -INF
    t = dist / v
    for _ in range(4):
        t = max((dist - p.sigma_k * m.sd_at(t, p.accel_sd_mps2)) / v, 0.0)
    return t


# ---------------------------------------------------------------------------------------------
# One vehicle, one slot


def plan_for(ego: Ego, slot: Slot, limits: Limits, r3_length_m: float, p: PlanParams,
             speed_factor: float, natural: dict[float, tuple[float, float]]) -> Plan | None:
    """The cheapest feasible plan of `ego` into `slot` over the merge points, or None."""
    best: Plan | None = None
    for k in range(p.merge_points):
        x_m = p.merge_station_m + k * p.merge_step_m
        if ego.in_r3:
            x_m = max(x_m, ego.station_m + max(ego.speed_mps, 3.0) * 1.5)
        if x_m > r3_length_m - p.end_margin_m:
            break
        if x_m not in natural:
            natural[x_m] = natural_arrival(ego.station_m, ego.speed_mps, x_m, limits,
                                           p.driver_accel_mps2, speed_factor)
        t_min, v_nat = natural[x_m]
        v_gap = (slot.front.speed_mps if slot.front is not None else
                 slot.back.speed_mps if slot.back is not None else limits.r3_mps)
        v_end = min(v_gap, v_nat, limits.r3_mps * speed_factor)
        v_end = max(v_end, 0.0)
        (c_lo, c_hi), (a_lo, a_hi) = _windows(slot, x_m, v_end, ego.length_m, p)
        if a_lo > a_hi or a_hi < t_min:
            continue  # the driver would not take it, or it is gone before the ego gets there
        if c_lo <= c_hi and c_hi >= t_min:
            # Aim a second into the comfortable window (or its middle, if shorter).
            aim = c_lo + min(1.0, 0.5 * (c_hi - c_lo)) if math.isfinite(c_lo) else t_min
            t_end = max(t_min, aim)
            tight = 0.0
        else:
            t_end = max(t_min, a_lo)
            tight = 1.0
        if t_end > 120.0:
            continue
        if t_end < 0.3:
            t_end = 0.3
        a0, j, arc_s, cost = bounded_profile(x_m - ego.station_m, ego.speed_mps, v_end, t_end,
                                             p.driver_accel_mps2)
        a_end = a0 + j * (t_end - arc_s)
        if cubic_min_speed(ego.speed_mps, a0, j, t_end - arc_s) < min(
                MIN_PLAN_SPEED_MPS, ego.speed_mps) - 1e-6:
            continue  # a crawl is no plan: the slot is out of reach
        # Beyond comfortable braking or the drivers' acceleration a plan is kept at a penalty
        # (the vehicle is re-planned each cycle).
        penalty = 0.0
        worst_brake = -min(a0, a_end)
        if worst_brake > p.b_comf_mps2:
            penalty += 50.0 * (worst_brake - p.b_comf_mps2) ** 2
        worst_acc = max(a0, a_end)
        if worst_acc > p.driver_accel_mps2 + 1e-6:
            penalty += 50.0 * (worst_acc - p.driver_accel_mps2) ** 2
        delay = t_end - t_min
        total = (cost + p.delay_weight * delay + p.tight_weight * tight + penalty
                 + 0.01 * (x_m - p.merge_station_m))
        cand = Plan(slot.key, None if slot.front is None else slot.front.vehicle_id,
                    None if slot.back is None else slot.back.vehicle_id, total, t_end, x_m,
                    v_end, a0, j, delay, arc_s=arc_s)
        if best is None or cand.cost < best.cost:
            best = cand
    return best


def plan_speed(pl: Plan, v0: float, cycle_s: float, a_max: float) -> float:
    """The planned speed one cycle on."""
    t_cubic = pl.t_end_s - pl.arc_s
    if cycle_s <= t_cubic:
        return cubic_speed(v0, pl.a0_mps2, pl.jerk_mps3, cycle_s)
    if cycle_s <= pl.t_end_s:
        return cubic_speed(v0, pl.a0_mps2, pl.jerk_mps3, t_cubic) + a_max * (cycle_s - t_cubic)
    return pl.speed_end_mps


def stop_speed(ego: Ego, stop_m: float, cycle_s: float, b_comf: float,
               accel_mps2: float) -> float:
    """The speed one cycle on of a constant deceleration that stops at stop_m; while the stop
    is far enough not to need a quarter of b_comf, the drivers' own acceleration (the advice
    holds no one back: the queue ahead is the driver's to follow)."""
    room = stop_m - ego.station_m
    if room <= 0.5:
        return 0.0
    need = ego.speed_mps ** 2 / (2.0 * room)
    if need < 0.25 * b_comf:
        return ego.speed_mps + accel_mps2 * cycle_s
    return max(0.0, ego.speed_mps - need * cycle_s)


# ---------------------------------------------------------------------------------------------
# The assignment


def assign(egos: Sequence[Ego], slots: Sequence[Slot], cost: Sequence[Sequence[Plan | None]],
           ) -> list[int | None]:
    """Slots for the ramp vehicles (front first) minimising the summed cost: slot orders
    strictly increasing along the ramp, and a slot of rank r > 0 only right behind the slot of
    rank r - 1 of the same gap taken by the vehicle in front. cost[i][s] is None where vehicle i
    cannot take slot s. Returns each vehicle's slot index (None: no feasible sequence for it)."""
    n, m = len(egos), len(slots)
    if n == 0:
        return []
    # best[i][s]: least cost of vehicles 0..i with vehicle i in slot s; back[i][s] its argmin.
    best = [[INF] * m for _ in range(n)]
    back: list[list[int]] = [[-1] * m for _ in range(n)]
    for s in range(m):
        c = cost[0][s]
        if c is not None and slots[s].rank == 0:
            best[0][s] = c.cost
    for i in range(1, n):
        # prefix minimum over slots of rank 0 feasibility: vehicle i in slot s needs vehicle
        # i-1 in a slot of a gap ahead (any rank), or in the same gap at rank - 1.
        run_best, run_arg = INF, -1
        gap_end: dict[int, tuple[float, int]] = {}  # best over slots of gaps before gap g
        s_ptr = 0
        for s in range(m):
            sl = slots[s]
            while s_ptr < m and slots[s_ptr].gap < sl.gap:
                if best[i - 1][s_ptr] < run_best:
                    run_best, run_arg = best[i - 1][s_ptr], s_ptr
                s_ptr += 1
            gap_end[sl.gap] = (run_best, run_arg)
            c = cost[i][s]
            if c is None:
                continue
            if sl.rank == 0:
                prev, arg = gap_end[sl.gap]
            else:
                prev, arg = best[i - 1][s - 1], s - 1
            if prev < INF and prev + c.cost < best[i][s]:
                best[i][s] = prev + c.cost
                back[i][s] = arg
    # The last vehicle with a finite path; vehicles behind it (no feasible sequence) get None.
    out: list[int | None] = [None] * n
    last = n - 1
    while last >= 0 and min(best[last]) == INF:
        last -= 1
    if last < 0:
        return out
    s = min(range(m), key=lambda k: best[last][k])
    for i in range(last, -1, -1):
        out[i] = s
        s = back[i][s]
    return out
