"""Which OBU rides in which perceived vehicle: binding the radio's OBUs to the tracks of the
`trajectories` topic. Pure: no sockets, no clock, no logging; time comes in as arguments.

Guidance advises vehicles by the roadside's id (a fused track, `f17`); the radio reaches OBUs
by theirs (`obu-0042`). Nothing on the road links the two except where each one says the vehicle
is. Three ways to bind, in this order of precedence:

* **explicit** (an operator command, `rampguide obu bind OBU VEHICLE`): pinned until unbound,
  until the OBU leaves or the track disappears; it displaces whatever binding either side had.
* **identity** (mode "identity"): OBU X rides in vehicle X. This is the digital twin, whose
  equipped SUMO vehicles carry their OBU under their own id; no position is compared.
* **by position** (mode "track"): each OBU reports where it is (road part and distance along it,
  or site x/y that the site's road map, services/perception/roadmap.py, turns into road
  coordinates) and its speed in its registration and heartbeats (1 Hz). The report is carried
  forward to the trajectories' time at the reported speed and compared with every track in road
  coordinates (stations, 0 at the gore, as the guidance core has them; R3 and the mainline
  beside it count as one corridor, because a merging vehicle changes from one to the other and
  the two ends may see the change at different times). A pair is possible only inside a gate
  (distance and speed); possible pairs are assigned one to one by the Hungarian algorithm
  (scipy's linear_sum_assignment), so two OBUs never share a vehicle and one OBU never has two,
  whatever the order of the OBUs.

Hysteresis, because one wrong binding is worse than a late one (a driver would follow advice
computed for the car in front):

* a new binding needs confirm_reports consecutive *reports* (heartbeats, not trajectory
  messages: 10 Hz trajectories compared with one 1 Hz heartbeat are one piece of evidence, not
  ten) in which the assignment gives the OBU the same track, unambiguously: the best assignment
  without that pair must cost at least margin_m more (leaving an OBU unbound costs gate_m, as
  much as a pair at the edge of the gate), so two cars side by side in a multi-lane mainline
  stay unbound rather than guessed, and a pair near the edge of the gate counts for nothing;
* a bound pair's cost is lowered by keep_bonus_m in the assignment, and it is released only
  after release_reports consecutive reports that assign the OBU elsewhere or nowhere;
* when a track disappears, its OBU is unbound at once (the fusion stage already keeps a vehicle
  through short gaps, lost_after_s) and, for rebind_window_s, may be bound to a *new* track
  after a single unambiguous report: that is a track that changed id (the fusion lost and
  re-found the car), not a new car;
* `rampguide obu unbind OBU` also vetoes that pair until the track is gone, so an automatic
  binding the operator removed does not come back by itself.

An OBU is unbound when it leaves (the radio expires it) and when its track is gone; the gateway
then withdraws the advice that OBU shows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from schemas.messages import Trajectory
from services.guidance.core import Geometry, Part, VehicleState
from services.perception.roadmap import RoadMap
from services.rsu_gateway.protocol import ObuStatus

__all__ = ["LANE_MAX_OFFSET_M", "MODES", "Binder", "BindingConfig", "BindingCounters",
           "BindingEvent", "ObuReport", "RoadPosition"]

MODES = ("identity", "track")
# An OBU's x/y is on a lane within this of the lane's centre line (GNSS error; the camera
# pipeline's rule, half the lane's width plus a margin, would lose OBUs at the road's edge).
LANE_MAX_OFFSET_M = 3.5
_RAMP = "ramp"
_MAINLINE = "mainline"
_BIG = 1e12


@dataclasses.dataclass(frozen=True)
class BindingConfig:
    """mode: "track" (by position) or "identity" (OBU id = vehicle id, for the twin).
    gate_m: how far an OBU's position, carried forward to the trajectories' time, may be from a
        track to be that track (GNSS error plus the fusion's, plus a heartbeat's extrapolation).
    speed_gate_mps: how far its reported speed may be from the track's.
    margin_m: how much better than every alternative a pair must fit to count as evidence.
    confirm_reports: consecutive unambiguous reports that make a new binding.
    release_reports: consecutive reports against a binding that end it.
    keep_bonus_m: hysteresis: a bound pair's cost in the assignment is lowered by this.
    max_report_age_s: a position report older than this is not compared (the OBU went silent).
    rebind_window_s: for this long after its track vanished, an OBU rebinds to a new track after
        one report.
    speed_weight_s: one m/s of speed difference costs as much as this many seconds of travel, m.
    lane_penalty_m: extra cost when the two ends disagree on the lane or on R3 vs mainline.
    """

    mode: str = "track"
    gate_m: float = 8.0
    speed_gate_mps: float = 4.0
    margin_m: float = 2.0
    confirm_reports: int = 2
    release_reports: int = 3
    keep_bonus_m: float = 3.0
    max_report_age_s: float = 3.0
    rebind_window_s: float = 3.0
    speed_weight_s: float = 0.5
    lane_penalty_m: float = 3.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"binding mode {self.mode!r} is not one of {', '.join(MODES)}")
        for name in ("gate_m", "speed_gate_mps", "max_report_age_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        for name in ("margin_m", "keep_bonus_m", "rebind_window_s", "speed_weight_s",
                     "lane_penalty_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0")
        if self.confirm_reports < 1 or self.release_reports < 1:
            raise ValueError("confirm_reports and release_reports must be at least 1")


# ---------------------------------------------------------------------------------------------
# Road positions


@dataclasses.dataclass(frozen=True, slots=True)
class RoadPosition:
    """A position on the site's road: corridor "ramp" (R1, R2, R3: stations run on across them)
    or "mainline", station in m (0 at the gore), the part, and the lane when known."""

    path: str
    station_m: float
    part: Part
    lane: int | None


def _road(geo: Geometry, part: Part, distance_m: float, lane: int | None) -> RoadPosition:
    station = geo.station(VehicleState("", part, distance_m, 0.0))
    path = _MAINLINE if part is Part.MAINLINE else _RAMP
    return RoadPosition(path, station, part, lane if part is Part.MAINLINE else None)


# ---------------------------------------------------------------------------------------------
# Reports and events


@dataclasses.dataclass(frozen=True, slots=True)
class ObuReport:
    """What one OBU last said of itself (its registration or heartbeat) and when it said it:
    t_ns is the datagram's authenticated send time (an OBU takes its clock from GNSS, so this
    is when the position was true; the RSU's receive time would add the radio's latency and,
    in the twin, the step of the simulated clock)."""

    obu_id: str
    t_ns: int
    status: ObuStatus


@dataclasses.dataclass(frozen=True, slots=True)
class BindingEvent:
    """A binding made or ended. reason: bound by "operator", "identity", "confirmed" (by
    position) or "rebound" (its track changed id); unbound by "operator", "obu_left",
    "track_gone", "moved_away" (the positions stopped agreeing) or "displaced" (an explicit
    binding took the OBU or the vehicle)."""

    kind: Literal["bound", "unbound"]
    obu_id: str
    vehicle_id: str
    reason: str
    t_ns: int


@dataclasses.dataclass
class BindingCounters:
    updates: int = 0          # trajectories messages evaluated
    reports: int = 0          # new OBU position reports compared
    unlocatable: int = 0      # reports with no usable position (no part, x/y off the road)
    ambiguous: int = 0        # reports whose best track was not clearly the best
    bound: dict[str, int] = dataclasses.field(default_factory=dict)
    unbound: dict[str, int] = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        out = {"binding.updates": self.updates, "binding.reports": self.reports,
               "binding.unlocatable": self.unlocatable, "binding.ambiguous": self.ambiguous}
        out.update({f"binding.bound.{k}": v for k, v in self.bound.items()})
        out.update({f"binding.unbound.{k}": v for k, v in self.unbound.items()})
        return out


@dataclasses.dataclass
class _Auto:
    """An automatic binding's state: the candidate track and how often it won in a row, and
    how often in a row a bound pair lost."""

    candidate: str | None = None
    wins: int = 0
    doubts: int = 0
    last_report_ns: int = -1
    orphaned_ns: int | None = None  # when its track vanished
    known_then: frozenset[str] = frozenset()  # the tracks there were before it vanished


# ---------------------------------------------------------------------------------------------
# The binder


class Binder:
    """The binding of OBUs to vehicles. Feed it every trajectories message (update) with the
    radio's current OBU reports, tell it when OBUs leave between messages (sync_obus), and
    pass operator commands (bind, unbind); obu_of is the binding vehicle_id -> obu_id that the
    radio's send() takes. Every change is returned as BindingEvents. lane_map places OBUs that
    report x/y: the site's RoadMap, with max_offset_m=LANE_MAX_OFFSET_M as the gateway builds it
    (services/rsu_gateway/sitemap.py)."""

    def __init__(self, config: BindingConfig, geo: Geometry,
                 lane_map: RoadMap | None = None) -> None:
        self.config = config
        self.geo = geo
        self.lane_map = lane_map
        self.counters = BindingCounters()
        self._vehicle_of: dict[str, str] = {}  # obu -> vehicle
        self._obu_of: dict[str, str] = {}      # vehicle -> obu
        self._pinned: set[str] = set()         # OBUs bound by the operator
        self._vetoes: set[tuple[str, str]] = set()  # (obu, vehicle) the operator unbound
        self._auto: dict[str, _Auto] = {}
        self._present_obus: set[str] = set()
        self._tracks: dict[str, Trajectory] = {}
        self._gate_ns = int(config.max_report_age_s * 1e9)
        self._rebind_ns = int(config.rebind_window_s * 1e9)

    # -- queries ---------------------------------------------------------------------------

    @property
    def obu_of(self) -> Mapping[str, str]:
        """vehicle_id -> obu_id (read-only view; changes with every call that returns events)."""
        return self._obu_of

    @property
    def vehicle_of(self) -> Mapping[str, str]:
        return self._vehicle_of

    def pinned(self, obu_id: str) -> bool:
        return obu_id in self._pinned

    @property
    def tracks(self) -> Mapping[str, Trajectory]:
        """The tracks of the last trajectories message, by vehicle id."""
        return self._tracks

    # -- changes ---------------------------------------------------------------------------

    def _bind(self, obu_id: str, vehicle_id: str, reason: str, t_ns: int,
              events: list[BindingEvent]) -> None:
        self._vehicle_of[obu_id] = vehicle_id
        self._obu_of[vehicle_id] = obu_id
        a = self._auto.get(obu_id)
        if a is not None:
            a.candidate, a.wins, a.doubts, a.orphaned_ns = None, 0, 0, None
        self.counters.bound[reason] = self.counters.bound.get(reason, 0) + 1
        events.append(BindingEvent("bound", obu_id, vehicle_id, reason, t_ns))

    def _unbind(self, obu_id: str, reason: str, t_ns: int, events: list[BindingEvent]) -> None:
        vehicle_id = self._vehicle_of.pop(obu_id, None)
        if vehicle_id is None:
            return
        if self._obu_of.get(vehicle_id) == obu_id:
            del self._obu_of[vehicle_id]
        self._pinned.discard(obu_id)
        self.counters.unbound[reason] = self.counters.unbound.get(reason, 0) + 1
        events.append(BindingEvent("unbound", obu_id, vehicle_id, reason, t_ns))

    def sync_obus(self, present: Iterable[str], t_ns: int) -> list[BindingEvent]:
        """The OBUs the radio has in range now: those that left are unbound; in identity mode
        new ones are bound to the vehicle of their own id."""
        events: list[BindingEvent] = []
        now = set(present)
        for obu_id in sorted(set(self._vehicle_of) - now):
            self._unbind(obu_id, "obu_left", t_ns, events)
        for obu_id in set(self._auto) - now:
            del self._auto[obu_id]
        self._vetoes = {(o, v) for o, v in self._vetoes if o in now}
        self._present_obus = now
        if self.config.mode == "identity":
            for obu_id in sorted(now - set(self._vehicle_of)):
                # not if an explicit binding took that vehicle or the operator unbound it
                if obu_id not in self._obu_of and (obu_id, obu_id) not in self._vetoes:
                    self._bind(obu_id, obu_id, "identity", t_ns, events)
        return events

    def bind(self, obu_id: str, vehicle_id: str, t_ns: int
             ) -> tuple[bool, str, list[BindingEvent]]:
        """The operator's binding: (accepted, what happened, events). The OBU must be in
        range and the vehicle a track of the last trajectories message."""
        events: list[BindingEvent] = []
        if obu_id not in self._present_obus:
            return False, f"OBU {obu_id} is not in range", events
        if vehicle_id not in self._tracks:
            return False, f"no vehicle {vehicle_id} in the latest trajectories", events
        if self._vehicle_of.get(obu_id) == vehicle_id:
            self._pinned.add(obu_id)
            return True, f"{obu_id} stays bound to {vehicle_id} (now pinned)", events
        other = self._obu_of.get(vehicle_id)
        if other is not None:
            self._unbind(other, "displaced", t_ns, events)
        if obu_id in self._vehicle_of:
            self._unbind(obu_id, "displaced", t_ns, events)
        self._vetoes.discard((obu_id, vehicle_id))
        self._bind(obu_id, vehicle_id, "operator", t_ns, events)
        self._pinned.add(obu_id)
        return True, f"bound {obu_id} to {vehicle_id}", events

    def unbind(self, obu_id: str, t_ns: int) -> tuple[bool, str, list[BindingEvent]]:
        """The operator's unbinding: the pair is also vetoed for automatic binding until the
        track is gone (in identity mode the OBU stays unbound until it leaves)."""
        events: list[BindingEvent] = []
        vehicle_id = self._vehicle_of.get(obu_id)
        if vehicle_id is None:
            return False, f"OBU {obu_id} is not bound", events
        self._unbind(obu_id, "operator", t_ns, events)
        self._vetoes.add((obu_id, vehicle_id))
        return True, f"unbound {obu_id} from {vehicle_id}", events

    # -- evaluation ------------------------------------------------------------------------

    def _report_position(self, report: ObuReport) -> RoadPosition | None:
        s = report.status
        if s.part is not None and s.distance_m is not None:
            return _road(self.geo, Part(s.part), s.distance_m, None)
        if s.x_m is not None and s.y_m is not None and self.lane_map is not None:
            hit = self.lane_map.locate_one(s.x_m, s.y_m)
            if hit is not None:
                return _road(self.geo, hit.part, hit.distance_m, hit.lane)
        return None

    def _costs(self, obus: Sequence[tuple[str, RoadPosition, float | None, bool]],
               tracks: Sequence[Trajectory]) -> np.ndarray:
        """The mismatch of every OBU with every track in metres (inf outside the gates):
        distance along the road, plus speed_weight_s per m/s of speed difference, plus
        lane_penalty_m where the two disagree on the lane or on R3 against the mainline."""
        cfg = self.config
        pos = [_road(self.geo, Part(t.part), t.distance_m, t.lane) for t in tracks]
        s_o = np.array([o[1].station_m for o in obus])[:, None]
        s_t = np.array([q.station_m for q in pos])[None, :]
        ramp_o = np.array([o[1].path == _RAMP for o in obus])[:, None]
        ramp_t = np.array([q.path == _RAMP for q in pos])[None, :]
        lane_o = np.array([-1 if o[1].lane is None else o[1].lane for o in obus])[:, None]
        lane_t = np.array([-1 if q.lane is None else q.lane for q in pos])[None, :]
        v_o = np.array([np.nan if o[2] is None else o[2] for o in obus])[:, None]
        v_t = np.array([t.speed_mps for t in tracks])[None, :]

        d = np.abs(s_o - s_t)
        same = ramp_o == ramp_t
        # R3 and the mainline beside it: the one place a vehicle moves between corridors
        lo, hi = -cfg.gate_m, self.geo.r3_length_m + cfg.gate_m
        merging = ((s_o >= lo) & (s_o <= hi)) & ((s_t >= lo) & (s_t <= hi))
        other_lane = same & (lane_o >= 0) & (lane_t >= 0) & (lane_o != lane_t)
        dv = np.abs(v_o - v_t)
        dv = np.where(np.isnan(dv), 0.0, dv)  # an OBU that does not know its speed
        cost = d + cfg.speed_weight_s * dv + cfg.lane_penalty_m * ((~same) | other_lane)
        ok = (same | merging) & (d <= cfg.gate_m) & (dv <= cfg.speed_gate_mps)
        if self._vetoes:
            for i, (obu_id, *_rest) in enumerate(obus):
                for j, t in enumerate(tracks):
                    if (obu_id, t.vehicle_id) in self._vetoes:
                        ok[i, j] = False
        return np.where(ok, cost, np.inf)

    def _solve(self, cost: np.ndarray) -> tuple[dict[int, int], float]:
        """The one-to-one assignment of least total cost, where leaving an OBU unbound costs
        gate_m (as much as a pair at the edge of the gate): (row -> column, total)."""
        n, m = cost.shape
        full = np.full((n, m + n), _BIG)
        full[:, :m] = np.where(np.isfinite(cost), cost, _BIG)
        full[np.arange(n), m + np.arange(n)] = self.config.gate_m
        rows, cols = linear_sum_assignment(full)
        total = float(full[rows, cols].sum())
        return {int(i): int(j) for i, j in zip(rows, cols, strict=True) if j < m}, total

    def update(self, t_ns: int, trajectories: Sequence[Trajectory],
               reports: Mapping[str, ObuReport]) -> list[BindingEvent]:
        """One trajectories message (t_ns: its time) and the OBUs in range with their last
        reports."""
        cfg = self.config
        self.counters.updates += 1
        previous = self._tracks
        self._tracks = {t.vehicle_id: t for t in trajectories}
        events = self.sync_obus(reports.keys(), t_ns)
        # vehicles that are gone take their bindings with them (in identity mode only the
        # explicit ones: there the id is the binding)
        for obu_id, vehicle_id in sorted(self._vehicle_of.items()):
            if vehicle_id not in self._tracks and (cfg.mode == "track"
                                                   or obu_id in self._pinned):
                self._unbind(obu_id, "track_gone", t_ns, events)
                state = self._auto.setdefault(obu_id, _Auto())
                state.orphaned_ns, state.known_then = t_ns, frozenset(previous)
        self._vetoes = {(o, v) for o, v in self._vetoes if v in self._tracks}
        if cfg.mode != "track":
            return events

        # who is compared: OBUs not pinned with a usable, recent report; tracks not pinned
        obus: list[tuple[str, RoadPosition, float | None, bool]] = []
        for obu_id, rep in sorted(reports.items()):
            if obu_id in self._pinned:
                continue
            state = self._auto.setdefault(obu_id, _Auto())
            new = rep.t_ns != state.last_report_ns
            if abs(t_ns - rep.t_ns) > self._gate_ns:
                continue
            pos = self._report_position(rep)
            if new:
                state.last_report_ns = rep.t_ns
            if pos is None:
                self.counters.unlocatable += new
                continue
            speed = rep.status.speed_mps
            if speed is not None:
                # carried forward (or back) to the trajectories' time along its corridor
                pos = dataclasses.replace(pos, station_m=pos.station_m
                                          + speed * (t_ns - rep.t_ns) / 1e9)
            obus.append((obu_id, pos, speed, new))
        if not any(o[3] for o in obus):
            return events  # nothing new to judge by
        pinned_vehicles = {self._vehicle_of[o] for o in self._pinned if o in self._vehicle_of}
        tracks = [t for t in trajectories if t.vehicle_id not in pinned_vehicles]
        n, m = len(obus), len(tracks)
        raw = self._costs(obus, tracks) if m else np.full((n, 0), np.inf)
        cost = raw.copy()
        for i, (obu_id, *_rest) in enumerate(obus):
            bound = self._vehicle_of.get(obu_id)
            for j, t in enumerate(tracks):
                if t.vehicle_id == bound and np.isfinite(raw[i, j]):
                    cost[i, j] = max(0.0, raw[i, j] - cfg.keep_bonus_m)
        # Solved per group of OBUs and tracks linked by possible pairs: on a long site those
        # groups are a few vehicles each, so the assignment stays cheap however many OBUs.
        rows, cols = np.nonzero(np.isfinite(cost))
        graph = coo_matrix((np.ones(len(rows)), (rows, n + cols)), shape=(n + m, n + m))
        _count, label = connected_components(graph, directed=False)
        winner_of: dict[int, int] = {}
        ambiguous: set[int] = set()
        for group in sorted({int(label[i]) for i in range(n) if obus[i][3]}):
            rows_g = np.flatnonzero(label[:n] == group)
            cols_g = np.flatnonzero(label[n:] == group)
            sub = cost[np.ix_(rows_g, cols_g)]
            assign, total = self._solve(sub)
            for a_row, a_col in assign.items():
                i, j = int(rows_g[a_row]), int(cols_g[a_col])
                winner_of[i] = j
                if not obus[i][3] or tracks[j].vehicle_id in self._obu_of:
                    continue
                # how much worse the best assignment without this pair is: little means the
                # positions cannot tell this pair from another
                alt = sub.copy()
                alt[a_row, a_col] = np.inf
                if self._solve(alt)[1] - total < cfg.margin_m:
                    ambiguous.add(i)

        for i, (obu_id, _pos, _speed, new) in enumerate(obus):
            if not new:
                continue  # the same heartbeat again is not new evidence
            self.counters.reports += 1
            state = self._auto[obu_id]
            j = winner_of.get(i)
            winner = tracks[j].vehicle_id if j is not None else None
            bound = self._vehicle_of.get(obu_id)
            if bound is not None:
                if winner == bound:
                    state.doubts = 0
                else:
                    state.doubts += 1
                    if state.doubts >= cfg.release_reports:
                        self._unbind(obu_id, "moved_away", t_ns, events)
                        state.doubts = 0
                continue
            if winner is None or winner in self._obu_of:
                state.candidate, state.wins = None, 0
                continue
            if i in ambiguous:
                self.counters.ambiguous += 1
                state.candidate, state.wins = None, 0
                continue
            if state.candidate == winner:
                state.wins += 1
            else:
                state.candidate, state.wins = winner, 1
            rebind = (state.orphaned_ns is not None
                      and t_ns - state.orphaned_ns <= self._rebind_ns
                      and winner not in state.known_then)
            if rebind or state.wins >= cfg.confirm_reports:
                self._bind(obu_id, winner, "rebound" if rebind else "confirmed", t_ns, events)
        return events
