"""Denoise service: every camera's tracks in, one fused `trajectories` stream out, on the bus.

The fusion itself is services/denoise/fusion.py (per-vehicle streaming robust smoothers of
services/denoise/streaming.py); this shell only feeds it and publishes. Its parameters are the
`denoise.*` keys of the parameter file (`--set denoise.lag_s=0.8`, ...).

Equipped vehicles. The RSU gateway publishes which fused vehicles carry a bound OBU
(`obu.bindings`); those are marked `equipped` in the published trajectories, so guidance
advises only vehicles it can reach. Bindings not republished for 3 s are dropped.

Counters. The fusion's counters (tracks in, vehicles, handovers, outliers gated, re-initialised
tracks, camera tracks that jumped, rejected and late inputs) are logged every 10 s when they
changed, and at stop.

Time. A published snapshot refers to the newest camera frame received (its t_ns), not to the wall
clock: the cameras may be a simulation running at any speed, and a snapshot stamped with a time
its content does not refer to would make guidance extrapolate wrongly. For the same reason
nothing is published while no new frame has arrived: the stream then falls silent and guidance
withdraws its advice as it does for any silent input, instead of being fed repeated states.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

from rampguide import bus as busmod
from rampguide import config, service
from rampguide.timegate import FUTURE, TimeGate
from schemas.messages import CameraTracks, ObuBindings
from services.denoise.fusion import Fusion
from services.guidance.core import Geometry

log = logging.getLogger("rampguide.denoise")
SERVICE = "denoise"
BINDINGS_STALE_S = 3.0  # the gateway republishes its bindings every second


class DenoiseService:
    def __init__(self, cfg: config.Config, bus: busmod.Bus) -> None:
        self.bus = bus
        self.site = cfg.site.name
        s = cfg.site
        p = cfg.params
        geo = Geometry.of_site(s)
        self.lost_after_s = float(p["denoise.lost_after_s"])
        self.fusion = Fusion.from_params(geo, p, self.lost_after_s)
        self.lock = threading.Lock()
        self.newest_ns = 0
        self.published_ns = 0
        # One TimeGate per camera (rampguide/timegate.py): a frame from the future is dropped
        # and counted, so newest_ns, and with it every later publication, cannot be poisoned.
        self.gates: dict[str, TimeGate] = {}
        self.params = p
        self.future = 0
        self.drop_reason = ""  # why the last frame was dropped ('' once one is taken again)
        self.last_input_mono: float | None = None
        self.equipped: frozenset[str] = frozenset()
        self.bindings_mono: float | None = None
        bus.add_counters(lambda: {"denoise.future": self.future})
        self.subs = [bus.subscribe("cam.tracks", self.on_tracks, camera=None),
                     bus.subscribe("obu.bindings", self.on_bindings)]

    def on_bindings(self, msg: ObuBindings, _key: str) -> None:
        with self.lock:
            self.equipped = frozenset(b.vehicle_id for b in msg.bindings)
            self.bindings_mono = time.monotonic()

    def on_tracks(self, msg: CameraTracks, key: str) -> None:
        with self.lock:
            gate = self.gates.get(key)  # per concrete key: one camera's stream
            if gate is None:
                gate = self.gates[key] = TimeGate.from_config(self.params)
            resyncs = gate.resyncs
            if gate.judge(msg.t_ns, source=msg.source, seq=msg.seq, now_ns=time.time_ns(),
                          mono_ns=time.monotonic_ns()) == FUTURE:
                self.future += 1
                self.drop_reason = (f"dropping cam.tracks: the last from {msg.source or '?'} "
                                    f"(camera {msg.camera_id}) at t_ns {msg.t_ns} is beyond "
                                    "the input bound")
                self.bus.drop("future", "cam.tracks", key or "?", "dropped cam.tracks",
                              ValueError(f"from {msg.source or '?'}: t_ns {msg.t_ns} is beyond "
                                         "the input bound"))
                return
            self.drop_reason = ""
            if gate.resyncs != resyncs:  # a new run of this camera: publish from its times
                self.newest_ns = self.published_ns = 0
            self.fusion.on_tracks(msg)
            self.newest_ns = max(self.newest_ns, msg.t_ns)
            self.last_input_mono = time.monotonic()

    def tick(self) -> bool:
        """Publish the fused state at the newest frame time, if there is a new frame."""
        with self.lock:
            if self.newest_ns <= self.published_ns:
                return False
            t_ns = self.published_ns = self.newest_ns
            # bindings the gateway has not confirmed for a while are not trusted: a vehicle is
            # advised only while an OBU is known to ride in it
            if (self.bindings_mono is not None
                    and time.monotonic() - self.bindings_mono > BINDINGS_STALE_S):
                self.equipped = frozenset()
            out = self.fusion.trajectories(t_ns, self.site, self.equipped)
        # Outside the lock: a blocking publish must not hold up the camera callbacks.
        self.bus.publish("trajectories", out)
        return True

    def close(self) -> None:
        for sub in self.subs:
            sub.close()


def _counters(svc: DenoiseService) -> str:
    with svc.lock:
        c = dataclasses.asdict(svc.fusion.counters)
        live = len(svc.fusion.vehicles)
    return f"{live} live vehicles, " + ", ".join(f"{k.replace('_', ' ')} {v}"
                                                for k, v in c.items())


def main(argv: list[str] | None = None) -> int:
    ap = service.parser("rampguide denoise", __doc__.splitlines()[0])
    ap.add_argument("--rate-hz", type=float, default=10.0,
                    help="trajectories published per wall-clock second at most (default 10)")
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
        svc = DenoiseService(cfg, bus)
    except ValueError as err:
        bus.close()
        log.error("%s", err)
        return 2
    bus.announce()  # alive once subscribed
    log.info("denoise %s started: fusing cam.tracks of every camera at %.1f Hz", args.instance,
             args.rate_hz)
    period = 1.0 / args.rate_hz
    logged, next_log = None, time.monotonic() + 10.0
    try:
        while not stop.wait(period):
            svc.tick()
            last = svc.last_input_mono
            bus.healthy = last is None or time.monotonic() - last < svc.lost_after_s
            if not bus.healthy:
                bus.unhealthy_reason = svc.drop_reason or (
                    f"no cam.tracks for {svc.lost_after_s:g} s")
            if time.monotonic() >= next_log:
                next_log += 10.0
                now = _counters(svc)
                if now != logged:
                    log.info("denoise %s: %s", args.instance, now)
                    logged = now
    finally:
        svc.close()
        bus.close()
        log.info("denoise %s stopped: %s", args.instance, _counters(svc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
