"""Twin cameras: the SUMO arm seen through several overlapping roadside cameras on the bus.

Stands in for the perception processes (one per camera) until real detectors exist, so that the
fusion stage (services/denoise) can be built and tested against ground truth. Each camera sees
only its stretch of road and numbers its tracks itself, the way a real tracker does: a camera
never knows SUMO's vehicle ids, so the fusion has to find out on its own that the car leaving
one field of view is the one entering the next.

`python -m sim.cameras --cameras 3` runs one arm like sim/twin.py (same network, demand and
drivers; no advice is applied, since fused ids are not yet bound to OBUs) and publishes every
camera's tracks every simulation step on `cam.tracks`. `--report` writes the ground truth of
every step, so a test can compare what the fusion publishes with where the vehicles really were.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rampguide import bus as busmod
from rampguide import config, service
from schemas.messages import CameraTracks, SimClock, Track
from services.guidance.core import Geometry, Part, VehicleState

__all__ = ["CameraSource", "CameraView", "default_views", "main", "publish_cameras"]

log = logging.getLogger("rampguide.cameras")

# The site is covered from 200 m of mainline upstream of the ramp's start (traffic that will
# interact with ramp vehicles) to 100 m past the end of R3 (vehicles that have just merged).
UPSTREAM_MARGIN_M = 200.0
DOWNSTREAM_MARGIN_M = 100.0
OVERLAP_M = 40.0

IMAGE_W_PX = 1920
IMAGE_H_PX = 1080
LANE_WIDTH_M = 3.5


@dataclasses.dataclass(frozen=True)
class CameraView:
    """The stretch of road one camera covers, in stations (m, 0 at the gore), both ends seen."""

    camera_id: str
    station_from_m: float
    station_to_m: float

    def sees(self, station_m: float) -> bool:
        return self.station_from_m <= station_m <= self.station_to_m


def coverage(geo: Geometry) -> tuple[float, float]:
    """The stations the cameras of default_views cover together, clipped to the modelled road."""
    lo = max(-(geo.r1_length_m + geo.r2_length_m) - UPSTREAM_MARGIN_M, -geo.upstream_length_m)
    return lo, geo.r3_length_m + DOWNSTREAM_MARGIN_M


def default_views(geo: Geometry, n: int, overlap_m: float = OVERLAP_M) -> list[CameraView]:
    """n cameras of equal reach in a row; neighbours overlap so that every vehicle is seen by two
    cameras for a while when it crosses from one field of view into the next (the handover)."""
    if n < 1:
        raise ValueError(f"need at least one camera, not {n}")
    lo, hi = coverage(geo)
    width = (hi - lo + (n - 1) * overlap_m) / n
    if n > 1 and width <= overlap_m:
        raise ValueError(f"{n} cameras over {hi - lo:.0f} m cannot overlap by {overlap_m} m")
    views = []
    for i in range(n):
        start = lo + i * (width - overlap_m)
        end = hi if i == n - 1 else start + width
        views.append(CameraView(f"cam{i + 1}", start, end))
    return views


class CameraSource:
    """One camera's tracker. geo is keyword-only because the view alone does not say where the
    road parts are; the station of a vehicle depends on the site."""

    def __init__(self, view: CameraView, rng: np.random.Generator | None = None,
                 pos_noise_m: float = 0.0, *, geo: Geometry) -> None:
        if not pos_noise_m >= 0.0:
            raise ValueError(f"pos_noise_m must be >= 0, not {pos_noise_m!r}")
        self.view = view
        self.geo = geo
        self.pos_noise_m = pos_noise_m
        self.rng = rng if rng is not None else np.random.default_rng()
        self._ids: dict[str, int] = {}  # SUMO id -> this camera's track id, while visible
        self._next_id = 1
        self._offsets = {p: geo.station(VehicleState("", p, 0.0, 0.0)) for p in Part}

    def _road(self, v: VehicleState, station: float) -> tuple[float, float]:
        """distance_m for a (noisy) station, kept inside the vehicle's part: a camera's
        calibration maps every pixel to a place on a known lane, never off the ramp's end."""
        dist = station - self._offsets[v.part]
        length = self.geo.part_length(v.part)
        if v.part is not Part.MAINLINE:
            dist = min(max(dist, 0.0), length)
        return dist, dist + self._offsets[v.part]

    def tracks(self, snapshot: Sequence[VehicleState], frame_index: int) -> list[Track]:
        view = self.view
        span = view.station_to_m - view.station_from_m
        px_per_m = IMAGE_W_PX / span if span > 0 else 1.0
        seen: dict[str, int] = {}
        out = []
        for v in snapshot:
            true_station = self.geo.station(v)
            if not view.sees(true_station):
                continue
            tid = self._ids.get(v.vehicle_id)
            if tid is None:
                tid, self._next_id = self._next_id, self._next_id + 1
            seen[v.vehicle_id] = tid
            noisy = true_station
            if self.pos_noise_m > 0:
                noisy += float(self.rng.normal(0.0, self.pos_noise_m))
            dist, station = self._road(v, noisy)
            # Lateral position: mainline lanes inward from the outer one, the ramp outside it.
            y_m = LANE_WIDTH_M if v.part is not Part.MAINLINE else -LANE_WIDTH_M * v.lane
            u = (station - view.station_from_m) * px_per_m
            half_w = max(v.length_m * px_per_m / 2.0, 1.0)
            row = IMAGE_H_PX / 2.0 - y_m * 40.0
            out.append(Track(track_id=tid, x1_px=u - half_w, y1_px=row - 30.0,
                             x2_px=u + half_w, y2_px=row + 30.0, class_name="car", score=0.9,
                             part=v.part.value, distance_m=dist, lane=v.lane, x_m=station,
                             y_m=y_m))
        # A vehicle out of sight loses its id: if it is seen again it is a new track.
        self._ids = seen
        return out


def publish_cameras(bus: busmod.Bus, sources: Sequence[CameraSource],
                    snapshot: Sequence[VehicleState], frame_index: int,
                    t_ns: int) -> list[CameraTracks]:
    """One CameraTracks per camera, all stamped with the same capture time (the cameras are
    synchronised to the simulation step)."""
    sent = []
    for src in sources:
        msg = CameraTracks(t_ns=t_ns, camera_id=src.view.camera_id, frame_index=frame_index,
                           tracks=src.tracks(snapshot, frame_index))
        sent.append(bus.publish("cam.tracks", msg, camera=src.view.camera_id))
    return sent


def run_cameras(cfg: config.Config, seed: int, bus: busmod.Bus, n_cameras: int, *,
                pos_noise_m: float = 0.0, real_time_factor: float = 0.0,
                max_steps: int | None = None,
                stop: threading.Event | None = None) -> dict[str, Any]:
    """Run one arm, publishing camera tracks every step. Returns the ground truth: per step,
    [vehicle_id, part, distance_m, lane, station_m, speed_mps] of every vehicle in coverage."""
    from sim.arm import geometry
    from sim.runner import open_arm

    stop = stop or threading.Event()
    geo = geometry(cfg)
    views = default_views(geo, n_cameras)
    sources = [CameraSource(v, np.random.default_rng([seed, 7, i]), pos_noise_m, geo=geo)
               for i, v in enumerate(views)]
    lo, hi = coverage(geo)
    cycle_ns = int(round(cfg.params["guidance.cycle_s"] * 1e9))
    base_ns = time.time_ns() // cycle_ns * cycle_ns
    steps: list[dict[str, Any]] = []
    published = 0
    with open_arm(cfg, seed) as sim:
        wall0 = time.monotonic()
        while not sim.done() and not stop.is_set() and (max_steps is None
                                                        or sim.k < max_steps):
            sim.step()
            now_ns = base_ns + round(sim.t * 1e9)
            snapshot = sim.snapshot()
            if sim.cycle_due():
                bus.publish("sim.clock", SimClock(t_ns=now_ns, sim_time_s=sim.t,
                                                  real_time_factor=real_time_factor))
            publish_cameras(bus, sources, snapshot, sim.k, now_ns)
            published += len(sources)
            truth = []
            for v in snapshot:
                s = geo.station(v)
                if lo <= s <= hi:
                    truth.append([v.vehicle_id, v.part.value, round(v.distance_m, 3),
                                  v.lane, round(s, 3), round(v.speed_mps, 3)])
            steps.append({"k": sim.k, "t_s": sim.t, "t_ns": now_ns, "vehicles": truth})
            if real_time_factor > 0:
                ahead = sim.t / real_time_factor - (time.monotonic() - wall0)
                if ahead > 0:
                    time.sleep(ahead)
    return {
        "seed": seed,
        "base_ns": base_ns,
        "step_s": cfg.params["sim.step_s"],
        "coverage_m": [lo, hi],
        "cameras": [dataclasses.asdict(v) for v in views],
        "pos_noise_m": pos_noise_m,
        "messages": published,
        "stopped_early": stop.is_set(),
        "steps": steps,
    }


def main(argv: list[str] | None = None) -> int:
    ap = service.parser("rampguide cameras", __doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cameras", type=int, default=3, help="number of cameras (default 3)")
    ap.add_argument("--pos-noise-m", type=float, default=0.0,
                    help="standard deviation of each camera's position error along the road")
    ap.add_argument("--real-time-factor", type=float, default=0.0,
                    help="simulated seconds per wall second (0: flat out)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    ap.add_argument("--report", type=Path, default=None,
                    help="write the ground truth of every step (JSON)")
    service.add_wait_for(ap, "denoise")
    args = service.parse(ap, argv)
    started = service.start(args, log)
    if started is None:
        return 2
    cfg, stop = started
    if args.cameras < 1 or args.pos_noise_m < 0:
        log.error("--cameras must be >= 1 and --pos-noise-m >= 0")
        return 2
    bus = service.open_bus(args, "cameras", cfg)
    try:
        service.wait_for(bus, args.wait_for, args.wait_for_s, stop, log)
        log.info("%d twin cameras, seed %d, site %s", args.cameras, args.seed, cfg.site.name)
        res = run_cameras(cfg, args.seed, bus, args.cameras, pos_noise_m=args.pos_noise_m,
                          real_time_factor=args.real_time_factor, max_steps=args.max_steps,
                          stop=stop)
    finally:
        bus.close()
    log.info("cameras done: %d steps, %d messages", len(res["steps"]), res["messages"])
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
