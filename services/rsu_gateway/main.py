"""RSU gateway service: Guidance in, one instruction per advised vehicle out, on the bus and over
the radio to the vehicles' OBUs.

Every cycle's instructions are published on the bus (`obu.instruction`, as before the radio
existed: the bus-level twin and the recorder read them there). With the radio on
(rsu_gateway.radio.bind), each one is also sent as a signed datagram to the OBU bound to the
vehicle (services/rsu_gateway/binding.py, fed with `trajectories` and the OBUs' own reports), and
the bus message says what the radio did with it (`radio`: sent, unbound, unreachable ...).

Advice is withdrawn, on the bus and by radio: when a vehicle is no longer advised (it left the
merge area, or guidance stopped advising it), when guidance falls silent for more than two
cycles, and, by radio only, when an OBU's binding ends while it still shows that vehicle's
advice (the track vanished, the operator unbound it). An OBU that vanishes costs nothing but
counters: its datagrams are counted lost, and the radio drops it after obu_timeout_s.

Threads: Zenoh's callback threads (guidance, trajectories, sim.clock, control) and the main
thread (the radio's socket, the timed work); one lock around the core, the binder and the radio,
which is not thread-safe.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import select
import threading
import time
from pathlib import Path
from typing import Any

import msgspec

from rampguide import bus as busmod
from rampguide import config, service
from rampguide.timegate import TimeGate
from schemas.messages import (
    Control,
    Guidance,
    ObuBinding,
    ObuBindings,
    ObuInstruction,
    SimClock,
    Trajectories,
)
from services.guidance.core import Geometry, Part, VehicleState
from services.rsu_gateway.binding import Binder, BindingConfig, BindingEvent, ObuReport
from services.rsu_gateway.core import Gateway
from services.rsu_gateway.keys import KeyStore, KeyStoreError, load_store, store_path
from services.rsu_gateway.radio import RadioConfig, RsuRadio
from services.rsu_gateway.security import SecurityConfig

log = logging.getLogger("rampguide.rsu_gateway")

SERVICE = "rsu_gateway"
# An operator command repeated within this (the CLI repeats until it hears an answer) gets the
# first answer again instead of being applied twice.
_REPEAT_S = 10.0


class GatewayClock:
    """The time the radio stamps and judges datagrams by.

    wall: the system clock (a real site: OBUs take theirs from GNSS, the RSU from NTP/PTP).
    sim: the site's simulated time, for the twin, whose OBUs live in simulated time: the latest
    time the bus carried (sim.clock, trajectories, guidance), carried forward by the wall clock
    at the twin's real-time factor (0, flat out: it waits for the next message). It never runs
    backwards, except when sim.clock jumps back by more than a minute: a new simulation run."""

    def __init__(self, mode: str) -> None:
        if mode not in ("wall", "sim"):
            raise ValueError(f"clock {mode!r} is not 'wall' or 'sim'")
        self.mode = mode
        self._lock = threading.Lock()
        self._sim_ns = time.time_ns()  # until the simulation is heard from
        self._at_mono_ns = time.monotonic_ns()
        self._rtf = 0.0
        self._last = 0

    def observe(self, t_ns: int, real_time_factor: float | None = None) -> None:
        if self.mode != "sim" or t_ns <= 0:
            return
        with self._lock:
            restart = real_time_factor is not None and t_ns < self._sim_ns - 60 * 10**9
            if restart:
                log.info("simulated time went back by %.0f s: a new run",
                         (self._sim_ns - t_ns) / 1e9)
                self._last = 0
            if t_ns > self._sim_ns or restart:
                self._sim_ns, self._at_mono_ns = t_ns, time.monotonic_ns()
            if real_time_factor is not None:
                self._rtf = real_time_factor

    def __call__(self) -> int:
        if self.mode == "wall":
            return time.time_ns()
        with self._lock:
            now = self._sim_ns + int((time.monotonic_ns() - self._at_mono_ns) * self._rtf)
            # strictly increasing, so two datagrams never share a timestamp
            self._last = max(now, self._last + 1)
            return self._last


def radio_config(p: dict[str, Any]) -> RadioConfig:
    r = "rsu_gateway.radio."
    return RadioConfig(ack_timeout_s=p[r + "ack_timeout_s"], obu_timeout_s=p[r + "obu_timeout_s"],
                       withdraw_retries=p[r + "withdraw_retries"],
                       source_rate_per_s=p[r + "source_rate_per_s"],
                       source_burst=p[r + "source_burst"], obu_rate_per_s=p[r + "obu_rate_per_s"],
                       obu_burst=p[r + "obu_burst"],
                       security=SecurityConfig(max_skew_s=p[r + "max_skew_s"]))


def binding_config(p: dict[str, Any]) -> BindingConfig:
    b = "rsu_gateway.binding."
    return BindingConfig(mode=p[b + "mode"], gate_m=p[b + "gate_m"],
                         speed_gate_mps=p[b + "speed_gate_mps"], margin_m=p[b + "margin_m"],
                         confirm_reports=p[b + "confirm_reports"],
                         release_reports=p[b + "release_reports"],
                         max_report_age_s=p[b + "max_report_age_s"],
                         rebind_window_s=p[b + "rebind_window_s"])


def parse_bind(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


class KeyWatcher:
    """Re-reads the RSU key store when its file changes (OBUs provisioned while the gateway
    runs, or a store that did not exist yet when it started)."""

    def __init__(self, store_dir: Path, period_s: float) -> None:
        self.path = store_path(store_dir)
        self.period_s = period_s
        self._seen: tuple[int, int, int] | None = None
        self._next = 0.0
        self._missing_logged = False

    def check(self, force: bool = False) -> KeyStore | None:
        """A newly read store when the file changed since the last look, else None."""
        now = time.monotonic()
        if not force and now < self._next:
            return None
        self._next = now + self.period_s
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            if not self._missing_logged:
                log.warning("key store %s does not exist yet: no OBU can register until it "
                            "does (rampguide keys provision --store %s --obu ID)", self.path,
                            self.path.parent)
                self._missing_logged = True
            return None
        stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
        if stamp == self._seen:
            return None
        self._seen = stamp
        try:
            store = load_store(self.path.parent)
        except KeyStoreError as e:
            log.error("key store not used: %s", e)
            return None
        self._missing_logged = False
        return store


class GatewayService:
    def __init__(self, bus: busmod.Bus, cfg: config.Config, *, radio: RsuRadio | None = None,
                 keys: KeyWatcher | None = None, clock: GatewayClock | None = None) -> None:
        p = cfg.params
        self.bus = bus
        self.cfg = cfg
        self.lock = threading.RLock()
        self.cycle_s = p["guidance.cycle_s"]
        self.clock = clock or GatewayClock(p["rsu_gateway.clock"])
        self.radio = radio
        self.keys = keys
        s = cfg.site
        self.geo = Geometry.of_site(s)
        self.binder = Binder(binding_config(p), self.geo) if radio is not None else None
        self.core = Gateway(obu_of=self._obu_of, cycle_ns=int(round(self.cycle_s * 1e9)),
                            gate=TimeGate.from_config(p))
        self.last_guidance_ns = self.clock()
        self.last_t_ns = 0
        self.distance_to_merge_m: dict[str, float] = {}
        # which vehicle's advice each OBU shows (as far as the RSU sent it), and back
        self.shown_by_obu: dict[str, str] = {}
        self.shown_on: dict[str, str] = {}
        self.answers: dict[tuple[str, str, str, str], tuple[float, Control]] = {}
        self.counters: dict[str, int] = {"gateway.radio_withdrawals": 0,
                                         "gateway.nothing_shown": 0,
                                         "gateway.commands": 0}
        self._radio_epoch: tuple[int, int] = (-1, -1)
        self._unknown_senders = 0
        self._keys_forced_at = 0.0
        self._lane_map_tried = False
        self._bindings_sent: tuple[tuple[str, str], ...] | None = None
        self._bindings_next = time.monotonic()
        self._stats_next = time.monotonic() + p["rsu_gateway.stats_log_s"]
        self.subs = [bus.subscribe("guidance", self.on_guidance)]
        if radio is not None:
            self.subs += [bus.subscribe("trajectories", self.on_trajectories),
                          bus.subscribe("sim.clock", self.on_sim_clock)]
        self.subs.append(bus.subscribe("control", self.on_control, service=SERVICE))
        bus.add_counters(self.counter_snapshot)

    # -- the binding ---------------------------------------------------------------------

    def _obu_of(self, vehicle_id: str) -> str:
        if self.binder is None:
            return vehicle_id
        return self.binder.obu_of.get(vehicle_id, vehicle_id)

    def _reports(self) -> dict[str, ObuReport]:
        assert self.radio is not None
        return {oid: ObuReport(oid, e.status_ns, e.status) for oid, e in self.radio.obus.items()}

    def _maybe_lane_map(self) -> None:
        """OBUs that report x/y but no road position need the site's lane map: built once, the
        first time such a report could not be placed, in the background (netconvert takes
        about a second, which the advice of that moment should not wait for)."""
        if self._lane_map_tried or self.radio is None or self.binder is None:
            return
        if not any(e.status.part is None and e.status.x_m is not None
                   for e in self.radio.obus.values()):
            return
        self._lane_map_tried = True

        def build() -> None:
            try:
                from services.rsu_gateway.sitemap import site_lane_map

                lane_map = site_lane_map(self.cfg.site, self.geo)
            except Exception as e:  # no SUMO on this machine: such OBUs bind only explicitly
                log.error("no lane map for OBUs reporting x/y (%s): they bind only by operator "
                          "command", e)
                return
            with self.lock:
                assert self.binder is not None
                self.binder.lane_map = lane_map
            log.info("lane map of site %s built for OBUs that report x/y", self.cfg.site.name)

        threading.Thread(target=build, name="lane-map", daemon=True).start()

    def _on_events(self, events: list[BindingEvent]) -> None:
        for ev in events:
            if ev.kind == "bound":
                log.info("OBU %s bound to vehicle %s (%s)", ev.obu_id, ev.vehicle_id, ev.reason)
                continue
            log.info("OBU %s unbound from vehicle %s (%s)", ev.obu_id, ev.vehicle_id, ev.reason)
            if self.shown_by_obu.get(ev.obu_id) != ev.vehicle_id:
                continue
            # the OBU shows advice computed for a vehicle it is no longer known to be in
            self._forget_shown(ev.obu_id)
            if ev.reason == "obu_left" or self.radio is None:
                continue
            now = self.clock()
            w = ObuInstruction(t_ns=now, vehicle_id=ev.vehicle_id, obu_id=ev.obu_id,
                               speed_mps=0.0, accel_mps2=0.0,
                               reason="advice ended: this car is no longer identified",
                               valid_until_ns=now, withdraw=True)
            if self.radio.send([w], {ev.vehicle_id: ev.obu_id}).sent:
                self.counters["gateway.radio_withdrawals"] += 1

    def _forget_shown(self, obu_id: str) -> None:
        vid = self.shown_by_obu.pop(obu_id, None)
        if vid is not None and self.shown_on.get(vid) == obu_id:
            del self.shown_on[vid]

    def _sync_obus(self) -> None:
        """After the radio's table changed (registrations, expiries)."""
        if self.radio is None or self.binder is None:
            return
        c = self.radio.counters
        epoch = (c.registrations + c.implicit_registrations, c.expired_obus)
        if epoch == self._radio_epoch:
            return
        self._radio_epoch = epoch
        for oid in [o for o in self.shown_by_obu if o not in self.radio.obus]:
            self._forget_shown(oid)
        self._on_events(self.binder.sync_obus(self.radio.obus, self.clock()))

    # -- bus inputs ----------------------------------------------------------------------

    def on_sim_clock(self, msg: SimClock, _key: str) -> None:
        self.clock.observe(msg.t_ns, msg.real_time_factor)

    def on_trajectories(self, msg: Trajectories, _key: str) -> None:
        self.clock.observe(msg.t_ns)
        with self.lock:
            if self.binder is None or self.radio is None:
                return
            self._sync_obus()
            self._on_events(self.binder.update(msg.t_ns, msg.trajectories, self._reports()))
            if self.binder.counters.unlocatable and self.binder.lane_map is None:
                self._maybe_lane_map()
            dist: dict[str, float] = {}
            end_m = self.geo.r3_length_m
            for t in msg.trajectories:
                if t.part != "mainline":
                    station = self.geo.station(VehicleState("", Part(t.part), t.distance_m, 0.0))
                    dist[t.vehicle_id] = max(0.0, end_m - station)
            self.distance_to_merge_m = dist

    def on_guidance(self, g: Guidance, key: str) -> None:
        with self.lock:
            out = self.core.on_guidance(g, now_ns=time.time_ns(), mono_ns=time.monotonic_ns())
            if self.core.last_dropped:
                # Neither the cycle nor the clock moves for it; the heartbeat says so while
                # nothing else arrives.
                self.bus.healthy = False
                self.bus.unhealthy_reason = (f"dropping guidance: from {g.source} on {key}: "
                                             f"{self.core.last_dropped}")
                self.bus.drop("dropped", "guidance", key, "dropped guidance",
                              ValueError(f"from {g.source}: {self.core.last_dropped}"))
                return
            self.bus.healthy = True
            self.clock.observe(g.t_ns)
            self.last_guidance_ns = self.clock()
            self.last_t_ns = g.t_ns
            self._publish(out)

    def _deliver(self, instructions: list[ObuInstruction]) -> list[tuple[str, str | None]]:
        """Send instructions by radio: what became of each (ObuInstruction.radio) and the OBU
        it was for."""
        out: list[tuple[str, str | None]] = [("", None)] * len(instructions)
        if self.radio is None or self.binder is None:
            return out
        self._sync_obus()
        mapping: dict[str, str] = {}
        todo: list[int] = []
        for k, inst in enumerate(instructions):
            if inst.withdraw:
                # to the OBU that shows this vehicle's advice, bound or not any more
                obu = self.shown_on.get(inst.vehicle_id)
                if obu is None:
                    out[k] = ("nothing_shown", None)
                    self.counters["gateway.nothing_shown"] += 1
                    continue
            else:
                obu = self.binder.obu_of.get(inst.vehicle_id)
            if obu is not None:
                mapping[inst.vehicle_id] = obu
            todo.append(k)
        report = self.radio.send([instructions[k] for k in todo], mapping,
                                 self.distance_to_merge_m)
        for k, outcome in zip(todo, report.outcomes, strict=True):
            inst = instructions[k]
            obu = mapping.get(inst.vehicle_id)
            out[k] = (outcome, obu)
            if outcome != "sent" or obu is None:
                continue
            self._forget_shown(obu)
            if not inst.withdraw:
                old = self.shown_on.get(inst.vehicle_id)
                if old is not None:
                    self.shown_by_obu.pop(old, None)
                self.shown_by_obu[obu] = inst.vehicle_id
                self.shown_on[inst.vehicle_id] = obu
        return out

    def _publish(self, instructions: list[ObuInstruction]) -> None:
        for m, (outcome, obu) in zip(instructions, self._deliver(instructions), strict=True):
            if outcome:
                m = msgspec.structs.replace(m, radio=outcome, obu_id=obu or m.obu_id)
            self.bus.publish("obu.instruction", m, vehicle=m.vehicle_id)

    def on_control(self, msg: Control, _key: str) -> None:
        if msg.command not in ("bind", "unbind"):
            return  # our own answers, and commands for nobody here
        key = (msg.from_instance, msg.command, msg.obu_id, msg.vehicle_id)
        with self.lock:
            now = time.monotonic()
            self.answers = {k: v for k, v in self.answers.items() if now - v[0] < _REPEAT_S}
            if key in self.answers:
                answer = self.answers[key][1]
            else:
                self.counters["gateway.commands"] += 1
                ok, detail = self._command(msg)
                log.info("operator %s %s %s %s: %s", msg.from_instance or "?", msg.command,
                         msg.obu_id, msg.vehicle_id, detail)
                answer = Control(service=SERVICE, command="binding",
                                 from_instance=self.bus.instance, to_instance=msg.from_instance,
                                 obu_id=msg.obu_id, vehicle_id=msg.vehicle_id, ok=ok,
                                 detail=detail)
                self.answers[key] = (now, answer)
        self.bus.publish("control", answer, service=SERVICE)

    def _command(self, msg: Control) -> tuple[bool, str]:
        if self.binder is None:
            return False, "this gateway has no radio (rsu_gateway.radio.bind is empty)"
        self._sync_obus()
        if msg.command == "bind":
            ok, detail, events = self.binder.bind(msg.obu_id, msg.vehicle_id, self.clock())
        else:
            ok, detail, events = self.binder.unbind(msg.obu_id, self.clock())
        self._on_events(events)
        return ok, detail

    # -- timed work ----------------------------------------------------------------------

    def poll_radio(self) -> None:
        if self.radio is None:
            return
        with self.lock:
            self.radio.poll()
            self._sync_obus()
            unknown = self.radio.counters.rejects.get("unknown_sender", 0)
        if unknown != self._unknown_senders:
            # an OBU the store does not know: it may have just been provisioned
            self._unknown_senders = unknown
            if time.monotonic() >= self._keys_forced_at + 0.1:
                self._keys_forced_at = time.monotonic()
                self.check_keys(force=True)

    def check_keys(self, force: bool = False) -> None:
        if self.radio is None or self.keys is None:
            return
        store = self.keys.check(force)
        if store is not None:
            with self.lock:
                self.radio.use_store(store)
                self._radio_epoch = (-1, -1)
                self._sync_obus()
            log.info("key store %s: RSU %s, %d OBU(s)", self.keys.path, store.rsu_id,
                     len(store.keys))

    def check_stale(self) -> None:
        with self.lock:
            silent_s = (self.clock() - self.last_guidance_ns) / 1e9
            if self.core.instructed and silent_s > 2 * self.cycle_s:
                t_ns = self.last_t_ns + int(silent_s * 1e9)
                log.warning("no guidance for %.1f s: withdrawing advice from %d vehicles",
                            silent_s, len(self.core.instructed))
                self._publish([ObuInstruction(
                    t_ns=t_ns, vehicle_id=vid, obu_id=self.core.obu_of(vid), speed_mps=0.0,
                    accel_mps2=0.0, reason="guidance unavailable",
                    valid_until_ns=t_ns, withdraw=True) for vid in sorted(self.core.instructed)])
                self.core.counters.withdrawals += len(self.core.instructed)
                self.core.instructed = set()

    def counter_snapshot(self) -> dict[str, int]:
        with self.lock:
            out = {f"gateway.{k}": v
                   for k, v in dataclasses.asdict(self.core.counters).items()}
            out.update(self.counters)
            if self.radio is not None and self.binder is not None:
                out.update(self.radio.counters.as_dict())
                out.update(self.binder.counters.as_dict())
                out["radio.obus_in_range"] = len(self.radio.obus)
                out["binding.bound_now"] = len(self.binder.obu_of)
        return out

    def stats_line(self) -> str:
        with self.lock:
            if self.radio is None or self.binder is None:
                c = self.core.counters
                return (f"{c.cycles} cycles, {c.instructions} instructions, {c.withdrawals} "
                        "withdrawals on the bus (no radio)")
            r = self.radio.counters
            refused = ", ".join(f"{k} {v}" for k, v in sorted(r.rejects.items())) or "none"
            rtt = sorted(self.radio.ack_rtt_ns)
            rtt_ms = f"{rtt[len(rtt) // 2] / 1e6:.1f} ms" if rtt else "-"
            return (f"radio: {len(self.radio.obus)} OBU(s) in range, "
                    f"{len(self.binder.obu_of)} bound; sent {r.sent_instructions} instructions, "
                    f"{r.sent_withdrawals} withdrawals, {r.sent_replies} replies, "
                    f"{r.retransmissions} resent; {r.acks} acknowledged (ack p50 {rtt_ms}), "
                    f"{r.losses} lost; advice for unbound vehicles {r.unbound}, unreachable "
                    f"{r.unreachable}; {r.expired_obus} OBU(s) expired; datagrams refused: "
                    f"{refused}")

    def publish_bindings(self, force: bool = False) -> bool:
        """Publish the bindings (obu.bindings) when they changed, or every second (force):
        the denoise service marks the bound vehicles equipped, so guidance advises exactly the
        vehicles that can be reached. No radio: nothing is published (the twin's vehicles
        carry their equipped flag themselves)."""
        if self.binder is None:
            return False
        with self.lock:
            pairs = tuple(sorted(self.binder.obu_of.items()))
            if not force and pairs == self._bindings_sent:
                return False
            self._bindings_sent = pairs
            msg = ObuBindings(t_ns=self.clock(), bindings=[
                ObuBinding(vehicle_id=v, obu_id=o,
                           how="operator" if self.binder.pinned(o) else "track")
                for v, o in pairs])
        self.bus.publish("obu.bindings", msg)
        return True

    def tick(self) -> None:
        """The timed work, from the main loop."""
        self.check_keys()
        self.check_stale()
        now_mono = time.monotonic()
        self.publish_bindings(force=now_mono >= self._bindings_next)
        if now_mono >= self._bindings_next:
            self._bindings_next = now_mono + 1.0
        now = time.monotonic()
        if now >= self._stats_next:
            self._stats_next = now + self.cfg.params["rsu_gateway.stats_log_s"]
            log.info("%s", self.stats_line())

    def close(self) -> None:
        for s in self.subs:
            s.close()
        if self.radio is not None:
            self.radio.close()


def open_radio(cfg: config.Config, clock: GatewayClock) -> tuple[RsuRadio, KeyWatcher] | None:
    p = cfg.params
    if not p["rsu_gateway.radio.bind"]:
        return None
    keys = KeyWatcher(Path(p["rsu_gateway.radio.key_store"]), p["rsu_gateway.radio.key_reload_s"])
    store = keys.check(force=True) or KeyStore(rsu_id="rsu1", keys={})
    # round trips are timed on the monotonic clock: the datagrams cross a real network even
    # when the OBUs live in the twin's simulated time
    radio = RsuRadio(store, parse_bind(p["rsu_gateway.radio.bind"]), radio_config(p), clock,
                     time.monotonic_ns)
    return radio, keys


def main(argv: list[str] | None = None) -> int:
    ap = service.parser("rampguide rsu-gateway", __doc__.splitlines()[0])
    ap.add_argument("--radio-bind", default=None, metavar="HOST:PORT",
                    help="turn the radio on, listening here (= --set rsu_gateway.radio.bind=...)")
    ap.add_argument("--key-store", default=None, metavar="DIR",
                    help="the RSU key store (= --set rsu_gateway.radio.key_store=...)")
    ap.add_argument("--binding", choices=("track", "identity"), default=None,
                    help="binding mode (= --set rsu_gateway.binding.mode=...)")
    args = service.parse(ap, argv)
    for flag, key in (("radio_bind", "radio.bind"), ("key_store", "radio.key_store"),
                      ("binding", "binding.mode")):
        value = getattr(args, flag)
        if value is not None:
            args.overrides.append(f"rsu_gateway.{key}={value}")
    started = service.start(args, log)
    if started is None:
        return 2
    cfg, stop = started
    clock = GatewayClock(cfg.params["rsu_gateway.clock"])
    try:
        opened = open_radio(cfg, clock)
    except OSError as e:
        log.error("cannot open the radio on %s: %s", cfg.params["rsu_gateway.radio.bind"], e)
        return 2
    radio, keys = opened if opened is not None else (None, None)
    if radio is not None:
        log.info("radio on udp %s:%d (clock %s, binding %s), key store %s", *radio.address,
                 clock.mode, cfg.params["rsu_gateway.binding.mode"],
                 cfg.params["rsu_gateway.radio.key_store"])
    bus = service.open_bus(args, SERVICE, cfg, announce=False)
    svc = GatewayService(bus, cfg, radio=radio, keys=keys, clock=clock)
    bus.announce()  # alive once subscribed
    try:
        while not stop.is_set():
            if radio is not None:
                try:
                    select.select([radio.fileno()], [], [], 0.05)
                except (OSError, ValueError):
                    stop.wait(0.05)  # interrupted by a signal
                svc.poll_radio()
            else:
                stop.wait(0.1)
            svc.tick()
    finally:
        svc.close()
        bus.close()
        log.info("gateway stopped: %s", svc.stats_line())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
