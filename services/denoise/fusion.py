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
  overlap is still found. Several new tracks of one frame are assigned by greedy nearest
  neighbour over all pairs sorted by distance (not the optimal Hungarian assignment: inside a
  4 m gate on one lane two candidates rarely compete, and the greedy result is then the same).
* Each vehicle has a constant-acceleration Kalman filter on its station (state station, speed,
  acceleration; white jerk). Observations of one vehicle by two cameras at the same time are
  averaged: the filter is re-run from the state before that time with the mean and the smaller
  variance of the mean, so the order the cameras' messages arrive in does not matter.
* A vehicle is published once it has been observed at two different times (one frame gives a
  position but no speed, and a guessed speed of 0 on the mainline would make guidance see a
  stopped car) and dropped lost_after_s after its last observation; camera track associations
  expire with it, so memory is bounded by the traffic on the site.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from schemas.messages import CameraTracks, Track, Trajectories, Trajectory
from services.guidance.core import Geometry, Part, VehicleState

__all__ = ["Fusion", "FusionCounters"]

_RAMP = "ramp"


@dataclasses.dataclass
class FusionCounters:
    tracks_in: int = 0      # tracks accepted from cameras
    new_vehicles: int = 0   # global vehicles created
    handovers: int = 0      # new camera tracks matched to a vehicle another camera follows
    reacquired: int = 0     # new camera tracks matched to a vehicle the same camera lost
    expired: int = 0        # vehicles dropped after lost_after_s without an observation
    rejected: int = 0       # non-finite tracks, unknown parts, messages going back in time
    late: int = 0           # observations older than the vehicle's newest (reordered cameras)


@dataclasses.dataclass
class _Vehicle:
    gid: str
    path: tuple[str, int]
    part: Part
    lane: int
    x: np.ndarray            # station, speed, acceleration at t_ns
    p: np.ndarray
    t_ns: int
    prior_x: np.ndarray      # state before the observations of t_ns
    prior_p: np.ndarray
    prior_t_ns: int
    obs: list[float]         # stations observed at t_ns (several cameras)
    updates: int = 0         # distinct observation times
    camera: str = ""         # camera of the newest observation


def _path(part: Part, lane: int) -> tuple[str, int]:
    return (_RAMP, 0) if part is not Part.MAINLINE else (Part.MAINLINE.value, lane)


class Fusion:
    """gate_m: how far a new camera track may be from a known vehicle's predicted station to be
    that vehicle. meas_std_m: one camera's position error along the road. jerk_psd: how fast
    drivers change acceleration (white-jerk spectral density, m^2/s^5); 0.3 trades a speed
    error of about 0.2 m/s at constant speed against a lag of about 0.4 m/s (rms) through a
    2 m/s^2 acceleration, with 0.3 m camera noise at 10 Hz."""

    def __init__(self, geo: Geometry, gate_m: float = 4.0, lost_after_s: float = 2.0, *,
                 meas_std_m: float = 0.5, jerk_psd: float = 0.3, length_m: float = 5.0,
                 min_updates: int = 2) -> None:
        for name, value in (("gate_m", gate_m), ("lost_after_s", lost_after_s),
                            ("meas_std_m", meas_std_m), ("jerk_psd", jerk_psd),
                            ("length_m", length_m)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, not {value!r}")
        self.geo = geo
        self.gate_m = gate_m
        self.lost_after_ns = int(round(lost_after_s * 1e9))
        self.r = meas_std_m ** 2
        self.q = jerk_psd
        self.length_m = length_m
        self.min_updates = max(1, min_updates)
        self.counters = FusionCounters()
        self.vehicles: dict[str, _Vehicle] = {}
        self.assoc: dict[tuple[str, int], tuple[str, int]] = {}  # -> (gid, last seen t_ns)
        self.camera_t_ns: dict[str, int] = {}
        self._next = 1
        self._offsets = {p: geo.station(VehicleState("", p, 0.0, 0.0)) for p in Part}
        # Before the first observation nothing is known; the speed prior is wide enough for a
        # stopped car and one at the speed limit alike.
        self._p0 = np.diag([1e6, 20.0 ** 2, 1.5 ** 2])

    # -- filter ----------------------------------------------------------------------------

    def _predict(self, x: np.ndarray, p: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if dt <= 0:
            return x, p
        f = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        d2, d3 = dt * dt, dt * dt * dt
        q = self.q * np.array([[d3 * d2 / 20, d2 * d2 / 8, d3 / 6],
                               [d2 * d2 / 8, d3 / 3, d2 / 2],
                               [d3 / 6, d2 / 2, dt]])
        return f @ x, f @ p @ f.T + q

    def _state_at(self, v: _Vehicle, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        return self._predict(v.x, v.p, (t_ns - v.t_ns) / 1e9)

    def _refit(self, v: _Vehicle) -> None:
        x, p = self._predict(v.prior_x, v.prior_p, (v.t_ns - v.prior_t_ns) / 1e9)
        z = sum(v.obs) / len(v.obs)
        r = self.r / len(v.obs)
        s = p[0, 0] + r
        k = p[:, 0] / s
        v.x = x + k * (z - x[0])
        v.p = p - np.outer(k, p[0, :])

    def _observe(self, v: _Vehicle, station: float, part: Part, lane: int, t_ns: int,
                 camera: str) -> None:
        if t_ns < v.t_ns:
            self.counters.late += 1
            return
        if t_ns > v.t_ns:
            v.prior_x, v.prior_p, v.prior_t_ns = v.x, v.p, v.t_ns
            v.t_ns = t_ns
            v.obs = []
            v.updates += 1
        v.obs.append(station)
        v.part, v.lane, v.path, v.camera = part, lane, _path(part, lane), camera
        self._refit(v)

    def _new_vehicle(self, station: float, part: Part, lane: int, t_ns: int,
                     camera: str) -> _Vehicle:
        gid = f"f{self._next}"
        self._next += 1
        x0 = np.array([station, 0.0, 0.0])
        v = _Vehicle(gid, _path(part, lane), part, lane, x0, self._p0, t_ns, x0, self._p0,
                     t_ns, [], updates=1, camera=camera)
        self.vehicles[gid] = v
        self.counters.new_vehicles += 1
        v.obs.append(station)
        self._refit(v)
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
                self.assoc[(cam, tr.track_id)] = (known[0], t)
                self._observe(self.vehicles[known[0]], station, part, lane, t, cam)
                updated.add(known[0])
            else:
                fresh.append((tr.track_id, station, part, lane))
        if fresh:
            self._associate(cam, t, fresh, updated)

    def _associate(self, cam: str, t: int, fresh: list[tuple[int, float, Part, int]],
                   updated: set[str]) -> None:
        # Candidates: every live vehicle this camera has not just observed through another
        # track (one camera does not see one car twice in a frame).
        pairs = []
        predicted = {gid: self._state_at(v, t)[0][0] for gid, v in self.vehicles.items()
                     if gid not in updated}
        for i, (_tid, station, part, lane) in enumerate(fresh):
            path = _path(part, lane)
            for gid, s_pred in predicted.items():
                if self.vehicles[gid].path != path:
                    continue
                d = abs(s_pred - station)
                if d <= self.gate_m:
                    pairs.append((d, i, gid))
        pairs.sort()
        taken_tracks: set[int] = set()
        taken_vehicles: set[str] = set()
        for _d, i, gid in pairs:
            if i in taken_tracks or gid in taken_vehicles:
                continue
            taken_tracks.add(i)
            taken_vehicles.add(gid)
            tid, station, part, lane = fresh[i]
            v = self.vehicles[gid]
            if v.camera == cam:
                self.counters.reacquired += 1
            else:
                self.counters.handovers += 1
            self.assoc[(cam, tid)] = (gid, t)
            self._observe(v, station, part, lane, t, cam)
        for i, (tid, station, part, lane) in enumerate(fresh):
            if i in taken_tracks:
                continue
            v = self._new_vehicle(station, part, lane, t, cam)
            self.assoc[(cam, tid)] = (v.gid, t)

    def _expire(self, t_ns: int) -> None:
        gone = [gid for gid, v in self.vehicles.items() if t_ns - v.t_ns > self.lost_after_ns]
        for gid in gone:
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

    def trajectories(self, t_ns: int, site: str = "site") -> Trajectories:
        """Every live vehicle predicted to t_ns (never back before its newest observation)."""
        self._expire(t_ns)
        out = []
        for gid, v in self.vehicles.items():
            if v.updates < self.min_updates:
                continue
            x, p = self._state_at(v, max(t_ns, v.t_ns))
            part, dist = self._road(v, float(x[0]))
            out.append(Trajectory(
                vehicle_id=gid, part=part.value, distance_m=dist, lane=v.lane,
                speed_mps=max(float(x[1]), 0.0), accel_mps2=float(x[2]),
                length_m=self.length_m, equipped=False,
                pos_std_m=math.sqrt(max(float(p[0, 0]), 0.0)),
                speed_std_mps=math.sqrt(max(float(p[1, 1]), 0.0))))
        return Trajectories(t_ns=t_ns, site=site, trajectories=out)
