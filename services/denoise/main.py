"""Denoise service: every camera's tracks in, one fused `trajectories` stream out, on the bus.

The fusion itself is services/denoise/fusion.py; this shell only feeds it and publishes.

Time. A published snapshot refers to the newest camera frame received (its t_ns), not to the wall
clock: the cameras may be a simulation running at any speed, and a snapshot stamped with a time
its content does not refer to would make guidance extrapolate wrongly. For the same reason
nothing is published while no new frame has arrived: the stream then falls silent and guidance
withdraws its advice as it does for any silent input, instead of being fed repeated states.
"""

from __future__ import annotations

import logging
import threading
import time

from rampguide import bus as busmod
from rampguide import config, service
from schemas.messages import CameraTracks
from services.denoise.fusion import Fusion
from services.guidance.core import Geometry

log = logging.getLogger("rampguide.denoise")
SERVICE = "denoise"


class DenoiseService:
    def __init__(self, cfg: config.Config, bus: busmod.Bus, *, gate_m: float = 4.0,
                 lost_after_s: float = 2.0, meas_std_m: float = 0.5) -> None:
        self.bus = bus
        self.site = cfg.site.name
        s = cfg.site
        geo = Geometry(s.upstream_length_m, s.r1_length_m, s.r2_length_m, s.r3_length_m,
                       s.mainline_speed_limit_mps)
        self.fusion = Fusion(geo, gate_m, lost_after_s, meas_std_m=meas_std_m)
        self.lock = threading.Lock()
        self.newest_ns = 0
        self.published_ns = 0
        self.last_input_mono: float | None = None
        self.sub = bus.subscribe("cam.tracks", self.on_tracks, camera=None)

    def on_tracks(self, msg: CameraTracks, _key: str) -> None:
        with self.lock:
            self.fusion.on_tracks(msg)
            self.newest_ns = max(self.newest_ns, msg.t_ns)
            self.last_input_mono = time.monotonic()

    def tick(self) -> bool:
        """Publish the fused state at the newest frame time, if there is a new frame."""
        with self.lock:
            if self.newest_ns <= self.published_ns:
                return False
            t_ns = self.published_ns = self.newest_ns
            out = self.fusion.trajectories(t_ns, self.site)
        # Outside the lock: a blocking publish must not hold up the camera callbacks.
        self.bus.publish("trajectories", out)
        return True

    def close(self) -> None:
        self.sub.close()


def main(argv: list[str] | None = None) -> int:
    ap = service.parser("rampguide denoise", __doc__.splitlines()[0])
    ap.add_argument("--rate-hz", type=float, default=10.0,
                    help="trajectories published per wall-clock second at most (default 10)")
    ap.add_argument("--gate-m", type=float, default=4.0,
                    help="a new camera track within this distance of a known vehicle's "
                         "predicted station is that vehicle (m)")
    ap.add_argument("--lost-after-s", type=float, default=2.0,
                    help="a vehicle no camera has seen for this long is dropped (s)")
    ap.add_argument("--meas-std-m", type=float, default=0.5,
                    help="one camera's position error along the road (m)")
    args = service.parse(ap, argv)
    started = service.start(args, log)
    if started is None:
        return 2
    cfg, stop = started
    if not args.rate_hz > 0:
        log.error("--rate-hz must be positive, not %s", args.rate_hz)
        return 2
    bus = service.open_bus(args, SERVICE, cfg, announce=False)
    try:
        svc = DenoiseService(cfg, bus, gate_m=args.gate_m, lost_after_s=args.lost_after_s,
                             meas_std_m=args.meas_std_m)
    except ValueError as err:
        bus.close()
        log.error("%s", err)
        return 2
    bus.announce()  # alive once subscribed
    log.info("denoise %s started: fusing cam.tracks of every camera at %.1f Hz", args.instance,
             args.rate_hz)
    period = 1.0 / args.rate_hz
    try:
        while not stop.wait(period):
            svc.tick()
            last = svc.last_input_mono
            bus.healthy = last is None or time.monotonic() - last < args.lost_after_s
    finally:
        svc.close()
        bus.close()
        c = svc.fusion.counters
        log.info("denoise %s stopped: %d tracks in, %d vehicles, %d handovers, %d reacquired, "
                 "%d expired, %d rejected, %d late", args.instance, c.tracks_in, c.new_vehicles,
                 c.handovers, c.reacquired, c.expired, c.rejected, c.late)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
