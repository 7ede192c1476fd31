"""RSU gateway service: Guidance in, one OBU instruction per advised vehicle out, on the bus.

If guidance falls silent for longer than two cycles every instructed vehicle gets an explicit
withdrawal, so no driver is left with advice nobody stands behind. The radio side (UDP to real
OBUs, authentication, binding tracks to OBUs) is its own piece of work.
"""

from __future__ import annotations

import logging
import threading
import time

from rampguide import bus as busmod
from rampguide import service
from schemas.messages import Guidance, ObuInstruction
from services.rsu_gateway.core import Gateway

log = logging.getLogger("rampguide.rsu_gateway")


class GatewayService:
    def __init__(self, bus: busmod.Bus, cycle_s: float) -> None:
        self.bus = bus
        self.core = Gateway()
        self.lock = threading.Lock()
        self.cycle_s = cycle_s
        self.last_mono = time.monotonic()
        self.last_t_ns = 0
        self.sub = bus.subscribe("guidance", self.on_guidance)

    def on_guidance(self, g: Guidance, _key: str) -> None:
        with self.lock:
            self.last_mono = time.monotonic()
            self.last_t_ns = g.t_ns
            for m in self.core.on_guidance(g):
                self.bus.publish("obu.instruction", m, vehicle=m.vehicle_id)

    def check_stale(self) -> None:
        with self.lock:
            silent = time.monotonic() - self.last_mono
            if self.core.instructed and silent > 2 * self.cycle_s:
                t_ns = self.last_t_ns + int(silent * 1e9)
                log.warning("no guidance for %.1f s: withdrawing advice from %d vehicles",
                            silent, len(self.core.instructed))
                for vid in sorted(self.core.instructed):
                    self.bus.publish("obu.instruction", ObuInstruction(
                        t_ns=t_ns, vehicle_id=vid, obu_id=self.core.obu_of(vid), speed_mps=0.0,
                        accel_mps2=0.0, reason="guidance unavailable: drive on your own",
                        valid_until_ns=t_ns, withdraw=True), vehicle=vid)
                    self.core.counters.withdrawals += 1
                self.core.instructed = set()


def main(argv: list[str] | None = None) -> int:
    ap = service.parser("rampguide rsu-gateway", __doc__.splitlines()[0])
    args = service.parse(ap, argv)
    started = service.start(args, log)
    if started is None:
        return 2
    cfg, stop = started
    bus = service.open_bus(args, "rsu_gateway", cfg, announce=False)
    svc = GatewayService(bus, cfg.params["guidance.cycle_s"])
    bus.announce()  # alive once subscribed
    try:
        while not stop.wait(0.1):
            svc.check_stale()
    finally:
        svc.sub.close()
        bus.close()
        c = svc.core.counters
        log.info("gateway stopped: %d cycles, %d instructions, %d withdrawals", c.cycles,
                 c.instructions, c.withdrawals)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
