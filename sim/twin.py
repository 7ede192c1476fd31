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

OBUs over UDP (`--obu-udp --rsu HOST:PORT --key-store DIR`): instead of reading the bus's
instructions, every equipped vehicle on the road runs its own OBU client (services/rsu_gateway/
obu.py, one loopback UDP socket each, the key provisioned into DIR at start, the OBU id = the
vehicle id) registered with the gateway's radio, reporting its road position, x/y, heading and
speed every second, and its driver follows what the OBU screen shows: fresh advice once per
advice issued, nothing when it is stale or withdrawn. The OBUs live in simulated time (their
clock is the twin's), so the gateway must run with rsu_gateway.clock = "sim"; in lockstep the
twin waits, after a cycle's instructions are on the bus, until every one the gateway says it
sent by radio has arrived at its OBU. The bus instructions are then bookkeeping only: what a
vehicle does comes from its OBU.
"""

from __future__ import annotations

import json
import logging
import math
import selectors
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


class TwinObus:
    """The OBUs of the equipped vehicles on the road: one ObuClient (one loopback UDP socket)
    per vehicle, created when it departs and closed when it arrives, all driven from the
    simulation thread through one selector. The vehicles' drivers follow their OBU screens."""

    def __init__(self, store_dir: Path, rsu_addr: tuple[str, int], clock: Any,
                 heartbeat_s: float = 1.0) -> None:
        from services.rsu_gateway.obu import ObuConfig

        self.store_dir = Path(store_dir)
        self.rsu_addr = rsu_addr
        self.clock = clock
        self.obu_config = ObuConfig(heartbeat_s=heartbeat_s)
        self.clients: dict[str, Any] = {}
        self.sel = selectors.DefaultSelector()
        self.issued: dict[str, set[int]] = {}  # vehicle -> issued_ns of what its OBU received
        self.applied: dict[str, int] = {}  # vehicle -> issued_ns of the advice last followed
        self.counters = {"obus": 0, "instructions": 0, "withdrawals": 0, "followed": 0,
                         "not_fresh": 0, "waits_timed_out": 0}
        self._states: dict[str, Any] = {}
        self._states_k = -1
        self.sim: Any = None

    def provision(self, vehicle_ids: list[str]) -> None:
        """A key for every equipped vehicle of the run, into the store the gateway reads (force:
        a store left by an earlier run of the twin is the twin's own)."""
        from services.rsu_gateway import keys

        keys.provision(self.store_dir, vehicle_ids, force=True)

    def _status(self, vid: str) -> Any:
        from services.rsu_gateway.protocol import ObuStatus

        sim = self.sim
        if self._states_k != sim.k:
            self._states = {v.vehicle_id: v for v in sim.snapshot()}
            self._states_k = sim.k
        v = self._states.get(vid)
        if v is None:
            return ObuStatus()
        x_m, y_m = sim.traci.vehicle.getPosition(vid)
        heading = sim.traci.vehicle.getAngle(vid) % 360.0
        return ObuStatus(part=v.part.value, distance_m=v.distance_m, x_m=x_m, y_m=y_m,
                         speed_mps=min(v.speed_mps, 163.82), heading_deg=heading,
                         length_m=v.length_m)

    def sync(self, sim: Any) -> None:
        """Clients for equipped vehicles that entered the road, none for those that left."""
        from services.rsu_gateway import keys
        from services.rsu_gateway.obu import ObuClient

        self.sim = sim
        on_road = sim.results
        for vid in [v for v in self.clients if v not in on_road]:
            client = self.clients.pop(vid)
            self.sel.unregister(client.sock)
            client.close()
        for vid in on_road:
            if vid in self.clients or not sim.records[vid].equipped:
                continue
            key = keys.load_obu_key(keys.obu_key_path(self.store_dir, vid))
            client = ObuClient(key, self.rsu_addr, config=self.obu_config, clock=self.clock,
                               status=lambda vid=vid: self._status(vid))
            client.on_message = lambda rec, _st, vid=vid: self._on_message(vid, rec)
            self.clients[vid] = client
            self.sel.register(client.sock, selectors.EVENT_READ, client)
            self.counters["obus"] += 1
            client.register()

    def _on_message(self, vid: str, rec: Any) -> None:
        from services.rsu_gateway.protocol import MsgType

        kind = "instructions" if rec.header.msg_type is MsgType.INSTRUCTION else "withdrawals"
        self.counters[kind] += 1
        self.issued.setdefault(vid, set()).add(rec.body.issued_ns)

    def pump(self, timeout_s: float = 0.0) -> None:
        """Receive (and acknowledge) what has arrived, send the heartbeats that are due."""
        if not self.clients:
            if timeout_s > 0:
                time.sleep(timeout_s)
            return
        for sk, _ in self.sel.select(timeout_s):
            sk.data.on_readable()
        for client in self.clients.values():
            client.maybe_heartbeat()

    def wait(self, expected: dict[str, int], deadline: float) -> bool:
        """Until each vehicle's OBU has received the message issued at the given time."""
        while True:
            missing = [v for v, t in expected.items()
                       if v in self.clients and t not in self.issued.get(v, ())]
            if not missing:
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                self.counters["waits_timed_out"] += 1
                return False
            self.pump(min(left, 0.05))

    def follow(self, sim: Any, duration_s: float, apply: bool = True) -> None:
        """Each driver follows fresh advice on their screen, once per advice issued."""
        for vid, client in self.clients.items():
            cur = client.board.current
            if cur is None or self.applied.get(vid) == cur.issued_ns:
                continue
            if not client.advice().fresh:
                self.counters["not_fresh"] += 1
                self.applied[vid] = cur.issued_ns
                continue
            self.applied[vid] = cur.issued_ns
            if apply and sim.apply(vid, cur.speed_mps, duration_s):
                self.counters["followed"] += 1

    def close(self) -> None:
        for client in self.clients.values():
            client.close()
        self.clients.clear()
        self.sel.close()


def run_twin(cfg: config.Config, seed: int, bus: busmod.Bus, *, lockstep: bool = True,
             wait_s: float = 2.0, real_time_factor: float = 0.0, apply_advice: bool = True,
             pos_noise_m: float = 0.0, speed_noise_mps: float = 0.0, dropout: float = 0.0,
             stop: threading.Event | None = None, on_cycle: Any = None,
             obu_udp: tuple[str, int] | None = None, key_store: Path | None = None
             ) -> dict[str, Any]:
    """One arm on the bus. obu_udp: the gateway radio's address, to reach the equipped vehicles
    through their own OBUs over UDP (key_store: where their keys are provisioned)."""
    from sim.runner import open_arm, summarise_arm

    if obu_udp is not None and key_store is None:
        raise ValueError("obu_udp needs key_store, the directory the gateway reads keys from")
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
    undelivered = 0
    clock_ns = [base_ns]
    obus = TwinObus(key_store, obu_udp, lambda: clock_ns[0]) if obu_udp is not None else None
    try:
        with open_arm(cfg, seed) as sim:
            if obus is not None:
                equipped = sorted(v for v, r in sim.records.items() if r.equipped)
                obus.provision(equipped)
                log.info("provisioned OBU keys for %d equipped vehicles in %s; radio at %s:%d",
                         len(equipped), key_store, *obu_udp)
            wall0 = time.monotonic()
            while not sim.done() and not stop.is_set():
                sim.step()
                now_ns = base_ns + round(sim.t * 1e9)
                clock_ns[0] = now_ns
                if obus is not None:
                    obus.sync(sim)
                    obus.pump()
                if sim.cycle_due():
                    bus.publish("sim.clock", SimClock(t_ns=now_ns, sim_time_s=sim.t,
                                                      real_time_factor=real_time_factor))
                    advised_before = {m.vehicle_id for m in inbox.instructions}
                    bus.publish("trajectories", Trajectories(
                        t_ns=now_ns, site=cfg.site.name, sim_time_s=sim.t,
                        trajectories=observe(sim.snapshot(), rng, pos_noise_m,
                                             speed_noise_mps, dropout)))
                    deadline = time.monotonic() + wait_s
                    if lockstep and not inbox.wait_cycle(now_ns, deadline, advised_before):
                        missed += 1
                    elif lockstep and obus is not None:
                        # what the gateway says it sent by radio for this snapshot must have
                        # reached the OBUs before the drivers look at their screens
                        with inbox.lock:
                            mine = [m for m in inbox.instructions if m.t_ns == now_ns]
                        undelivered += sum(1 for m in mine if not m.withdraw
                                           and m.radio != "sent")
                        if not obus.wait({m.obu_id: m.t_ns for m in mine if m.radio == "sent"},
                                         deadline):
                            missed += 1
                    if on_cycle is not None:
                        on_cycle(sim)
                if obus is not None:
                    inbox.take()  # bookkeeping only: the drivers follow their OBUs
                    obus.follow(sim, cycle_s, apply_advice)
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
        if obus is not None:
            obus.close()
    out = res.as_dict()
    out["missed_cycles"] = missed
    out["stopped_early"] = stop.is_set()
    if obus is not None:
        out["obu_udp"] = dict(obus.counters, undelivered=undelivered)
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
    ap.add_argument("--obu-udp", action="store_true",
                    help="the equipped vehicles follow their own OBU clients over UDP instead "
                         "of the bus instructions (needs --rsu and --key-store; the gateway "
                         "with rsu_gateway.clock=sim)")
    ap.add_argument("--rsu", default=None, metavar="HOST:PORT",
                    help="with --obu-udp: the gateway's radio address")
    ap.add_argument("--key-store", type=Path, default=None, metavar="DIR",
                    help="with --obu-udp: where to provision the OBU keys (the gateway's "
                         "rsu_gateway.radio.key_store)")
    service.add_wait_for(ap, "guidance,rsu_gateway,recorder")
    args = service.parse(ap, argv)
    started = service.start(args, log)
    if started is None:
        return 2
    cfg, stop = started
    obu_udp = None
    if args.obu_udp:
        host, _, port = (args.rsu or "").rpartition(":")
        if not host or not port.isdigit() or args.key_store is None:
            log.error("--obu-udp needs --rsu HOST:PORT (the gateway's radio) and --key-store DIR")
            return 2
        obu_udp = (host, int(port))
    bus = service.open_bus(args, "twin", cfg)
    try:
        service.wait_for(bus, args.wait_for, args.wait_for_s, stop, log)
        log.info("twin seed %d on site %s: %s", args.seed, cfg.site.name,
                 "lockstep" if args.lockstep else f"real-time factor {args.real_time_factor}")
        res = run_twin(cfg, args.seed, bus, lockstep=args.lockstep, wait_s=args.wait_s,
                       real_time_factor=args.real_time_factor, apply_advice=not args.baseline,
                       pos_noise_m=args.pos_noise_m, speed_noise_mps=args.speed_noise_mps,
                       dropout=args.dropout, stop=stop, obu_udp=obu_udp,
                       key_store=args.key_store)
    finally:
        bus.close()
    log.info("twin done: fuel %.1f g over %d vehicles, %d advised, %d collisions, "
             "%d missed cycles", res["fuel_g"], res["set_size"], res["advised_vehicles"],
             res["collisions"], res["missed_cycles"])
    if "obu_udp" in res:
        log.info("OBUs over UDP: %s", ", ".join(f"{k} {v}" for k, v in res["obu_udp"].items()))
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(json.dumps(res, indent=2, default=lambda x: None
                                          if isinstance(x, float) and math.isnan(x) else x))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
