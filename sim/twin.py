"""Digital twin: SUMO on the bus, closing the loop through the live services.

It runs one arm of the evaluation (same network, demand, drivers and measurements as
sim/runner.py, through sim/arm.py) and, every guidance cycle, publishes what the roadside would
observe as `trajectories` (ground truth, optionally with noise and dropouts) and the simulated
clock; the OBU instructions that come back over the bus are applied to the equipped vehicles the
way a driver follows an OBU screen. With no guidance running, it is the baseline arm.

Timing. `--lockstep` (the default) waits, after each published snapshot, for that cycle's
Guidance and for every instruction it leads to (bounded by --wait-s), then applies them in the
same simulation step, exactly as the in-process evaluation does: the closed-loop result then
equals the in-process one for the same seed. Without lockstep the twin runs at
--real-time-factor against the wall clock and applies whatever has arrived, as a real road
would: latency and cycle phase then shift when advice takes effect.

Times on the bus: t_ns = a start time aligned to the guidance cycle + the simulated time, so a
guidance cycle boundary of the simulation is a cycle boundary of the guidance service.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from rampguide import bus as busmod
from rampguide import config, service
from schemas.messages import Guidance, ObuInstruction, SimClock, Trajectories, Trajectory

log = logging.getLogger("rampguide.twin")


class _Inbox:
    """Instructions and guidance cycles received from the bus, handed to the simulation thread."""

    def __init__(self) -> None:
        self.lock = threading.Condition()
        self.instructions: list[ObuInstruction] = []
        self.guidance: dict[int, int] = {}  # t_ns -> instructions expected for that snapshot

    def on_instruction(self, msg: ObuInstruction, _key: str) -> None:
        with self.lock:
            self.instructions.append(msg)
            self.lock.notify_all()

    def on_guidance(self, msg: Guidance, _key: str) -> None:
        with self.lock:
            n = 0 if msg.inputs_stale else sum(1 for a in msg.advice if a.valid)
            self.guidance[msg.t_ns] = n
            self.lock.notify_all()

    def wait_cycle(self, t_ns: int, deadline: float, advised_before: set[str]) -> bool:
        """Until the guidance of snapshot t_ns and all its instructions have arrived."""
        with self.lock:
            while True:
                if t_ns in self.guidance:
                    got = sum(1 for m in self.instructions if m.t_ns == t_ns)
                    want = self.guidance[t_ns]
                    # Withdrawals for vehicles advised last cycle come in the same burst.
                    if got >= want:
                        return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.lock.wait(left)

    def take(self) -> list[ObuInstruction]:
        with self.lock:
            out, self.instructions = self.instructions, []
            return out


def observe(snapshot: list[Any], rng: np.random.Generator | None, pos_noise_m: float,
            speed_noise_mps: float, dropout: float) -> list[Trajectory]:
    """The roadside's view of the snapshot: truth, or truth plus noise and missing vehicles."""
    out = []
    for v in snapshot:
        dist, speed = v.distance_m, v.speed_mps
        if rng is not None:
            if dropout > 0 and rng.random() < dropout:
                continue
            dist += rng.normal(0.0, pos_noise_m) if pos_noise_m > 0 else 0.0
            speed = max(0.0, speed + (rng.normal(0.0, speed_noise_mps)
                                      if speed_noise_mps > 0 else 0.0))
        out.append(Trajectory(vehicle_id=v.vehicle_id, part=v.part.value, distance_m=dist,
                              lane=v.lane, speed_mps=speed, accel_mps2=v.accel_mps2,
                              length_m=v.length_m, equipped=v.equipped, pos_std_m=pos_noise_m,
                              speed_std_mps=speed_noise_mps))
    return out


def run_twin(cfg: config.Config, seed: int, bus: busmod.Bus, *, lockstep: bool = True,
             wait_s: float = 2.0, real_time_factor: float = 0.0, apply_advice: bool = True,
             pos_noise_m: float = 0.0, speed_noise_mps: float = 0.0, dropout: float = 0.0,
             stop: threading.Event | None = None, on_cycle: Any = None) -> dict[str, Any]:
    from sim.runner import open_arm, summarise_arm

    inbox = _Inbox()
    subs = [bus.subscribe("obu.instruction", inbox.on_instruction, vehicle=None)]
    if lockstep:
        subs.append(bus.subscribe("guidance", inbox.on_guidance))
    stop = stop or threading.Event()
    cycle_s = cfg.params["guidance.cycle_s"]
    cycle_ns = int(round(cycle_s * 1e9))
    base_ns = time.time_ns() // cycle_ns * cycle_ns
    noisy = pos_noise_m > 0 or speed_noise_mps > 0 or dropout > 0
    rng = np.random.default_rng([seed, 99]) if noisy else None
    missed = 0
    try:
        with open_arm(cfg, seed) as sim:
            wall0 = time.monotonic()
            while not sim.done() and not stop.is_set():
                sim.step()
                now_ns = base_ns + round(sim.t * 1e9)
                if sim.cycle_due():
                    bus.publish("sim.clock", SimClock(t_ns=now_ns, sim_time_s=sim.t,
                                                      real_time_factor=real_time_factor))
                    advised_before = {m.vehicle_id for m in inbox.instructions}
                    bus.publish("trajectories", Trajectories(
                        t_ns=now_ns, site=cfg.site.name, sim_time_s=sim.t,
                        trajectories=observe(sim.snapshot(), rng, pos_noise_m,
                                             speed_noise_mps, dropout)))
                    if lockstep and not inbox.wait_cycle(now_ns, time.monotonic() + wait_s,
                                                         advised_before):
                        missed += 1
                    if on_cycle is not None:
                        on_cycle(sim)
                for m in inbox.take():
                    if apply_advice and not m.withdraw and m.valid_until_ns >= now_ns:
                        sim.apply(m.vehicle_id, m.speed_mps, cycle_s)
                if real_time_factor > 0:
                    ahead = sim.t / real_time_factor - (time.monotonic() - wall0)
                    if ahead > 0:
                        time.sleep(ahead)
            res = summarise_arm(sim, cfg, seed, apply_advice)
    finally:
        for s in subs:
            s.close()
    out = res.as_dict()
    out["missed_cycles"] = missed
    out["stopped_early"] = stop.is_set()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = service.parser("rampguide twin", __doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-lockstep", dest="lockstep", action="store_false")
    ap.add_argument("--wait-s", type=float, default=2.0,
                    help="lockstep: longest wait for a cycle's advice (s)")
    ap.add_argument("--real-time-factor", type=float, default=0.0,
                    help="without lockstep: simulated seconds per wall second (0: flat out)")
    ap.add_argument("--baseline", action="store_true", help="ignore instructions")
    ap.add_argument("--pos-noise-m", type=float, default=0.0)
    ap.add_argument("--speed-noise-mps", type=float, default=0.0)
    ap.add_argument("--dropout", type=float, default=0.0)
    ap.add_argument("--report", type=Path, default=None, help="write the arm's result (JSON)")
    service.add_wait_for(ap, "guidance,rsu_gateway,recorder")
    args = service.parse(ap, argv)
    started = service.start(args, log)
    if started is None:
        return 2
    cfg, stop = started
    bus = service.open_bus(args, "twin", cfg)
    try:
        service.wait_for(bus, args.wait_for, args.wait_for_s, stop, log)
        log.info("twin seed %d on site %s: %s", args.seed, cfg.site.name,
                 "lockstep" if args.lockstep else f"real-time factor {args.real_time_factor}")
        res = run_twin(cfg, args.seed, bus, lockstep=args.lockstep, wait_s=args.wait_s,
                       real_time_factor=args.real_time_factor, apply_advice=not args.baseline,
                       pos_noise_m=args.pos_noise_m, speed_noise_mps=args.speed_noise_mps,
                       dropout=args.dropout, stop=stop)
    finally:
        bus.close()
    log.info("twin done: fuel %.1f g over %d vehicles, %d advised, %d collisions, "
             "%d missed cycles", res["fuel_g"], res["set_size"], res["advised_vehicles"],
             res["collisions"], res["missed_cycles"])
    if args.report:
        args.report.write_text(json.dumps(res, indent=2, default=lambda x: None
                                          if isinstance(x, float) and math.isnan(x) else x))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
