"""Multi-camera fusion, pure: camera tracks in, one trajectory per vehicle of the site out.

No Zenoh, no clock: time comes from the messages (t_ns), so the live service, replay and tests
run the same code and get the same ids.

Why the pieces are as they are:

* Association is by camera track, not by frame. A camera's tracker already follows a vehicle
  through its own field of view, far better than positions alone could (queues on the ramp put
  cars a few metres apart), so a (camera, track_id) that has a global vehicle keeps it. Only a
  *new* camera track needs a decision: it is either a vehicle another camera already follows
  (the handover in the overlap of two fields of view, or a camera's own tracker losing and
  re-finding a car) or a vehicle entering the site.
* That decision gates on the vehicle's predicted station at the new track's time, on the same
  path: the same mainline lane, or the ramp, whose three parts R1, R2, R3 are treated as one path
  because stations run on across them, so a vehicle that crosses from R2 to R3 inside the
  overlap is still found. The new tracks of one frame are assigned to vehicles by the Hungarian
  algorithm (scipy's linear_sum_assignment) on the station distance inside the gate.
* A camera track that jumps away from its vehicle's prediction by more than jump_m (an identity
  switch in the camera's tracker, or a broken box) loses its association and is treated as a
  new track, so one bad camera track cannot drag a vehicle tens of metres.
* Each vehicle's trajectory is the streaming robust smoother of services/denoise/streaming.py
  (constant acceleration, innovation gating against outliers, re-initialisation on a real jump;
  the estimator the denoising evaluation scores). Observations of one vehicle by several
  cameras at the same time are averaged (with the smaller variance of the mean) and enter the
  smoother once a later time arrives; until then the published state applies them to the
  filter's prediction without committing them, so the order the cameras' messages arrive in
  does not matter. An observation older than the vehicle's newest is counted late and dropped.
* A vehicle is published once it has been observed at two different times (one frame gives a
  position but no speed, and a guessed speed of 0 on the mainline would make guidance see a
  stopped car) and, with min_travel_m, once its estimate has moved that far from where it was
  first seen: a camera's false positive on a road marking or a sign far away stands still from
  its first frame on, while a vehicle enters a camera's view moving (a car stopped in a queue
  was seen moving before; one hidden behind a lorry and found again is the same vehicle). It is
  dropped lost_after_s after its last observation; camera track associations
  expire with it, so memory is bounded by the traffic on the site (and each smoother holds at
  most about a second of samples).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from schemas.messages import CameraTracks, Track, Trajectories, Trajectory
from services.denoise.core import DenoiseInputError
from services.denoise.streaming import StreamSmoother
from services.guidance.core import Geometry, Part, VehicleState

__all__ = ["Fusion", "FusionCounters"]

_RAMP = "ramp"
_SPEED0_STD_MPS = 20.0  # prior of a new vehicle: a stopped car and one at the limit alike
_ACCEL0_STD_MPS2 = 1.5
_JUMP_SIGMAS = 5.0  # a jump must also be this many predicted standard deviations


@dataclasses.dataclass
class FusionCounters:
    tracks_in: int = 0      # tracks accepted from cameras
    new_vehicles: int = 0   # global vehicles created
    handovers: int = 0      # new camera tracks matched to a vehicle another camera follows
    reacquired: int = 0     # new camera tracks matched to a vehicle the same camera lost
    expired: int = 0        # vehicles dropped after lost_after_s without an observation
    rejected: int = 0       # non-finite tracks, unknown parts, messages going back in time
    late: int = 0           # observations older than the vehicle's newest (reordered cameras)
    jumps: int = 0          # camera tracks that jumped beyond jump_m from their vehicle
    outliers: int = 0       # observations the smoother's gate rejected
    reinits: int = 0        # smoothers restarted after a real jump
    never_moved: int = 0    # vehicles expired without having moved min_travel_m (never shown)


@dataclasses.dataclass
class _Vehicle:
    gid: str
    path: tuple[str, int]
    part: Part
    lane: int
    sm: StreamSmoother
    t_ns: int                # newest observation time (pending, not yet in the smoother)
    obs: list[float]         # stations observed at t_ns (several cameras)
    updates: int = 0         # distinct observation times
    camera: str = ""         # camera of the newest observation
    first_station: float = 0.0
    moved: bool = False      # its estimate has been min_travel_m from first_station


def _path(part: Part, lane: int) -> tuple[str, int]:
    return (_RAMP, 0) if part is not Part.MAINLINE else (Part.MAINLINE.value, lane)


class Fusion:
    """gate_m: how far a new camera track may be from a known vehicle's predicted station to be
    that vehicle. jump_m: how far a known camera track may jump from its vehicle's prediction
    before it is taken for another vehicle. meas_std_m: one camera's position error along the
    road. jerk_psd: how fast drivers change acceleration (white-jerk spectral density,
    m^2/s^5); 0.3 trades a speed error of about 0.2 m/s at constant speed against a lag of
    about 0.4 m/s (rms) through a 2 m/s^2 acceleration, with 0.3 m camera noise at 10 Hz.
    lag_s: the smoother's lag for the trajectory it emits (see streaming.StreamSmoother)."""

    def __init__(self, geo: Geometry, gate_m: float = 4.0, lost_after_s: float = 2.0, *,
                 meas_std_m: float = 0.5, jerk_psd: float = 0.3, length_m: float = 5.0,
                 min_updates: int = 2, jump_m: float = 10.0, lag_s: float = 0.5,
                 min_travel_m: float = 0.0) -> None:
        for name, value in (("gate_m", gate_m), ("lost_after_s", lost_after_s),
                            ("meas_std_m", meas_std_m), ("jerk_psd", jerk_psd),
                            ("length_m", length_m), ("jump_m", jump_m), ("lag_s", lag_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, not {value!r}")
        if not (math.isfinite(min_travel_m) and min_travel_m >= 0):
            raise ValueError(f"min_travel_m must be a number >= 0, not {min_travel_m!r}")
        self.min_travel_m = min_travel_m
        self.geo = geo
        self.gate_m = gate_m
        self.jump_m = jump_m
        self.lost_after_ns = int(round(lost_after_s * 1e9))
        self.meas_std_m = meas_std_m
        self.q = jerk_psd
        self.lag_s = lag_s
        self.length_m = length_m
        self.min_updates = max(1, min_updates)
        self.counters = FusionCounters()
        self.vehicles: dict[str, _Vehicle] = {}
        self.assoc: dict[tuple[str, int], tuple[str, int]] = {}  # -> (gid, last seen t_ns)
        self.camera_t_ns: dict[str, int] = {}
        self._next = 1
        self._offsets = {p: geo.station(VehicleState("", p, 0.0, 0.0)) for p in Part}

    @classmethod
    def from_params(cls, geo: Geometry, p: Mapping[str, Any],
                    lost_after_s: float | None = None) -> Fusion:
        """The fusion stage the parameter file's denoise.* keys describe (the live service and
        the camera-fed simulation alike)."""
        return cls(geo, p["denoise.gate_m"],
                   p["denoise.lost_after_s"] if lost_after_s is None else lost_after_s,
                   meas_std_m=p["denoise.meas_std_m"], jerk_psd=p["denoise.q"],
                   jump_m=p["denoise.jump_m"], lag_s=p["denoise.lag_s"],
                   min_travel_m=p["denoise.min_travel_m"])

    # -- smoother --------------------------------------------------------------------------

    def _smoother(self) -> StreamSmoother:
        # Before the first observation nothing is known; the speed prior is wide enough for a
        # stopped car and one at the speed limit alike.
        return StreamSmoother(self.lag_s, self.lag_s, q=self.q, meas_std_m=self.meas_std_m,
                              init_speed_std_mps=_SPEED0_STD_MPS,
                              init_accel_std_mps2=_ACCEL0_STD_MPS2)

    def _commit(self, v: _Vehicle) -> None:
        """Feed the pending observations of v.t_ns (their mean) to the smoother."""
        if not v.obs:
            return
        c = v.sm.counters
        before = c.rejected, c.reinits
        v.sm.update(v.t_ns / 1e9, sum(v.obs) / len(v.obs),
                    meas_std_m=self.meas_std_m / math.sqrt(len(v.obs)))
        self.counters.outliers += c.rejected - before[0]
        self.counters.reinits += c.reinits - before[1]
        v.obs = []

    def _state_at(self, v: _Vehicle, t_ns: int) -> tuple[tuple, tuple]:
        """(mean, std) of (station, speed, acceleration) at t_ns >= v.t_ns, pending included."""
        if not v.obs:
            est = v.sm.peek(t_ns / 1e9)
        else:
            z = sum(v.obs) / len(v.obs)
            std = self.meas_std_m / math.sqrt(len(v.obs))
            if not v.sm.nodes:  # first observation: a position, no speed yet
                dt = (t_ns - v.t_ns) / 1e9
                return (z, 0.0, 0.0), (math.hypot(std, _SPEED0_STD_MPS * dt),
                                       _SPEED0_STD_MPS, _ACCEL0_STD_MPS2)
            est = v.sm.peek(t_ns / 1e9, (v.t_ns / 1e9, z, std))
        assert est is not None  # a vehicle is created with an observation
        return est

    def _observe(self, v: _Vehicle, station: float, part: Part, lane: int, t_ns: int,
                 camera: str) -> None:
        if t_ns < v.t_ns:
            self.counters.late += 1
            return
        if t_ns > v.t_ns:
            try:
                self._commit(v)
            except DenoiseInputError:
                self.counters.rejected += 1
                v.obs = []
            v.t_ns = t_ns
            v.updates += 1
        v.obs.append(station)
        v.part, v.lane, v.path, v.camera = part, lane, _path(part, lane), camera

    def _new_vehicle(self, station: float, part: Part, lane: int, t_ns: int,
                     camera: str) -> _Vehicle:
        gid = f"f{self._next}"
        self._next += 1
        v = _Vehicle(gid, _path(part, lane), part, lane, self._smoother(), t_ns, [station],
                     updates=1, camera=camera, first_station=station,
                     moved=self.min_travel_m == 0.0)
        self.vehicles[gid] = v
        self.counters.new_vehicles += 1
        return v

    # -- input -----------------------------------------------------------------------------

    def _parse(self, tr: Track) -> tuple[float, Part, int] | None:
        try:
            part = Part(tr.part)
        except ValueError:
            return None
        if not (isinstance(tr.distance_m, int | float) and math.isfinite(tr.distance_m)):
            return None
        if not isinstance(tr.lane, int) or tr.lane < 0:
            return None
        lane = tr.lane if part is Part.MAINLINE else 0
        return tr.distance_m + self._offsets[part], part, lane

    def on_tracks(self, msg: CameraTracks) -> None:
        cam = msg.camera_id
        t = msg.t_ns
        last = self.camera_t_ns.get(cam)
        if last is not None and t <= last:
            # A camera's frames come in order; an older or repeated one would be counted twice.
            self.counters.rejected += 1
            return
        self.camera_t_ns[cam] = t
        self._expire(t)
        fresh: list[tuple[int, float, Part, int]] = []
        updated: set[str] = set()
        seen_ids: set[int] = set()
        for tr in msg.tracks:
            parsed = self._parse(tr)
            if parsed is None or tr.track_id in seen_ids:
                self.counters.rejected += 1
                continue
            seen_ids.add(tr.track_id)
            self.counters.tracks_in += 1
            station, part, lane = parsed
            known = self.assoc.get((cam, tr.track_id))
            if known is not None and known[0] in self.vehicles:
                # a lane change or the merge itself keeps the vehicle: only the distance along
                # the road can say that the camera's track now follows another car
                v = self.vehicles[known[0]]
                mean, sd = self._state_at(v, max(t, v.t_ns))
                if abs(mean[0] - station) > max(self.jump_m, _JUMP_SIGMAS * sd[0]):
                    self.counters.jumps += 1
                    del self.assoc[(cam, tr.track_id)]
                    known = None
            if known is not None and known[0] in self.vehicles:
                self.assoc[(cam, tr.track_id)] = (known[0], t)
                self._observe(self.vehicles[known[0]], station, part, lane, t, cam)
                updated.add(known[0])
            else:
                fresh.append((tr.track_id, station, part, lane))
        if fresh:
            self._associate(cam, t, fresh, updated)

    def _predicted_station(self, v: _Vehicle, t_ns: int) -> float:
        return float(self._state_at(v, max(t_ns, v.t_ns))[0][0])

    def _associate(self, cam: str, t: int, fresh: list[tuple[int, float, Part, int]],
                   updated: set[str]) -> None:
        # Candidates: every live vehicle this camera has not just observed through another
        # track (one camera does not see one car twice in a frame).
        gids = [gid for gid in self.vehicles if gid not in updated]
        predicted = [self._predicted_station(self.vehicles[g], t) for g in gids]
        big = 1e9
        cost = np.full((len(fresh), len(gids)), big)
        for i, (_tid, station, part, lane) in enumerate(fresh):
            path = _path(part, lane)
            for j, gid in enumerate(gids):
                if self.vehicles[gid].path != path:
                    continue
                d = abs(predicted[j] - station)
                if d <= self.gate_m:
                    cost[i, j] = d
        taken: set[int] = set()
        if gids:
            rows, cols = linear_sum_assignment(cost)
            for i, j in zip(rows, cols, strict=True):
                if cost[i, j] >= big:
                    continue
                taken.add(int(i))
                tid, station, part, lane = fresh[i]
                v = self.vehicles[gids[j]]
                if v.camera == cam:
                    self.counters.reacquired += 1
                else:
                    self.counters.handovers += 1
                self.assoc[(cam, tid)] = (v.gid, t)
                self._observe(v, station, part, lane, t, cam)
        for i, (tid, station, part, lane) in enumerate(fresh):
            if i in taken:
                continue
            v = self._new_vehicle(station, part, lane, t, cam)
            self.assoc[(cam, tid)] = (v.gid, t)

    def _expire(self, t_ns: int) -> None:
        gone = [gid for gid, v in self.vehicles.items() if t_ns - v.t_ns > self.lost_after_ns]
        for gid in gone:
            self.counters.never_moved += not self.vehicles[gid].moved
            del self.vehicles[gid]
        self.counters.expired += len(gone)
        self.assoc = {k: (gid, seen) for k, (gid, seen) in self.assoc.items()
                      if gid in self.vehicles and t_ns - seen <= self.lost_after_ns}

    # -- output ----------------------------------------------------------------------------

    def _road(self, v: _Vehicle, station: float) -> tuple[Part, float]:
        """Back to road coordinates. On the ramp the station says which part a vehicle is on
        (a prediction may carry it from R2 into R3), and the distance stays inside the part:
        guidance rejects a ramp vehicle beyond its part's ends."""
        if v.path[0] != _RAMP:
            return Part.MAINLINE, station - self._offsets[Part.MAINLINE]
        if station >= 0.0:
            part = Part.R3
        elif station >= self._offsets[Part.R2]:
            part = Part.R2
        else:
            part = Part.R1
        dist = station - self._offsets[part]
        return part, min(max(dist, 0.0), self.geo.part_length(part))

    def trajectories(self, t_ns: int, site: str = "site",
                     equipped: frozenset[str] | set[str] = frozenset()) -> Trajectories:
        """Every live vehicle predicted to t_ns (never back before its newest observation);
        the vehicles in `equipped` (bound to an OBU by the RSU gateway) are marked so."""
        self._expire(t_ns)
        out = []
        for gid, v in self.vehicles.items():
            if v.updates < self.min_updates:
                continue
            x, sd = self._state_at(v, max(t_ns, v.t_ns))
            if not v.moved:
                if abs(float(x[0]) - v.first_station) < self.min_travel_m:
                    continue
                v.moved = True
            part, dist = self._road(v, float(x[0]))
            out.append(Trajectory(
                vehicle_id=gid, part=part.value, distance_m=dist, lane=v.lane,
                speed_mps=max(float(x[1]), 0.0), accel_mps2=float(x[2]),
                length_m=self.length_m, equipped=gid in equipped,
                pos_std_m=float(sd[0]), speed_std_mps=float(sd[1])))
        return Trajectories(t_ns=t_ns, site=site, trajectories=out)
