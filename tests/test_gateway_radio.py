"""The RSU gateway service with its radio on, as a real process on loopback: this test plays the
road (trajectories of cars on the ramp, on the wall clock) and guidance on the bus, and runs the
cars' OBU clients on UDP. Binding by the OBUs' reported positions, delivery, withdrawal, the
operator's bind/unbind, a track that changes id, OBUs that vanish, and the counters in the
heartbeat. Every wait is bounded."""

from __future__ import annotations

import select
import socket
import subprocess
import sys
import threading
import time

import pytest

from rampguide import bus as busmod
from rampguide import config
from schemas.messages import (
    AdviceMsg,
    Guidance,
    Heartbeat,
    ObuInstruction,
    Trajectories,
    Trajectory,
)
from services.rsu_gateway import keys
from services.rsu_gateway.obu import ObuClient, ObuConfig
from services.rsu_gateway.protocol import ObuStatus
from tests.procs import expect, free_port, output, processes, service, wait_for

S = 1_000_000_000
CYCLE_S = 0.5  # guidance cycle for these tests: stale after two silent cycles, 1 s
SITE = config.load().site.name


def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Road:
    """Cars moving along R2 at constant speed on the wall clock (distance along R2, m)."""

    def __init__(self) -> None:
        self.t0 = time.time()
        self.lock = threading.Lock()
        self.cars: dict[str, tuple[float, float]] = {}  # id -> (distance at t0, speed)

    def put(self, vid: str, dist_m: float, speed_mps: float) -> None:
        """Place a car at dist_m now."""
        with self.lock:
            self.cars[vid] = (dist_m - speed_mps * (time.time() - self.t0), speed_mps)

    def rename(self, old: str, new: str) -> None:
        """The same car under a new track id (the fusion lost and re-found it)."""
        with self.lock:
            self.cars[new] = self.cars.pop(old)

    def at(self, vid: str, t_s: float | None = None) -> float:
        t_s = time.time() if t_s is None else t_s
        with self.lock:
            d0, v = self.cars[vid]
        return d0 + v * (t_s - self.t0)

    def snapshot(self, t_ns: int) -> Trajectories:
        with self.lock:
            cars = dict(self.cars)
        trajs = [Trajectory(vehicle_id=vid, part="r2", distance_m=d0 + v * (t_ns / S - self.t0),
                            lane=0, speed_mps=v, accel_mps2=0.0, length_m=5.0, equipped=True,
                            pos_std_m=0.5, speed_std_mps=0.2) for vid, (d0, v) in cars.items()]
        return Trajectories(t_ns=t_ns, site=SITE, trajectories=trajs)


class Obus:
    """OBU clients in the test process, pumped by one thread; each rides in a car of the road
    (or nowhere: reports a place with no car)."""

    def __init__(self, store, rsu_port: int, road: Road) -> None:
        self.store, self.port, self.road = store, rsu_port, road
        self.clients: dict[str, ObuClient] = {}
        self.rides: dict[str, str | float] = {}  # obu -> car id, or a fixed distance on R2
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def add(self, obu_id: str, ride: str | float) -> None:
        key = keys.load_obu_key(keys.obu_key_path(self.store, obu_id))

        def status() -> ObuStatus:
            where = self.rides[obu_id]
            dist = self.road.at(where) if isinstance(where, str) else where
            speed = self.road.cars[where][1] if isinstance(where, str) else 0.0
            return ObuStatus(part="r2", distance_m=dist, speed_mps=speed)

        with self.lock:
            self.rides[obu_id] = ride
            self.clients[obu_id] = ObuClient(key, ("127.0.0.1", self.port),
                                             config=ObuConfig(heartbeat_s=0.2, reregister_s=1.0),
                                             status=status)

    def vanish(self, obu_id: str) -> None:
        with self.lock:
            self.clients.pop(obu_id).close()

    def view(self, obu_id: str):
        with self.lock:
            return self.clients[obu_id].advice()

    def _run(self) -> None:
        while not self.stop.is_set():
            with self.lock:
                clients = list(self.clients.values())
                socks = [c.sock for c in clients]
            if socks:
                select.select(socks, [], [], 0.02)
            else:
                time.sleep(0.02)
            with self.lock:
                for c in self.clients.values():
                    c.poll()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        for c in self.clients.values():
            c.close()


class World:
    """The test's bus session (the hub), publishing trajectories at 10 Hz and, when asked,
    guidance every cycle for the cars in `advise`."""

    def __init__(self, hub: int, road: Road) -> None:
        self.bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "test", "world",
                                   SITE, heartbeat_period_s=None)
        self.road = road
        self.advise: dict[str, float] = {}  # vehicle -> advised speed
        self.guiding = threading.Event()
        self.instructions: list[ObuInstruction] = []
        self.beats: list[Heartbeat] = []
        self.bus.subscribe("obu.instruction", lambda m, _k: self.instructions.append(m),
                           vehicle=None)
        self.bus.subscribe("health", lambda m, _k: self.beats.append(m), service="rsu_gateway",
                           instance=None)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.cycle = 0

    def _run(self) -> None:
        next_guidance = time.monotonic()
        while not self.stop.wait(0.1):
            t_ns = time.time_ns()
            self.bus.publish("trajectories", self.road.snapshot(t_ns))
            if self.guiding.is_set() and time.monotonic() >= next_guidance:
                next_guidance += CYCLE_S
                self.cycle = t_ns // int(CYCLE_S * S)  # the cycle of its time, as guidance's
                advice = [AdviceMsg(vehicle_id=v, accel_mps2=0.5, speed_mps=speed,
                                    leader_id=None, gap_m=None, state="gap",
                                    reason="R2: gap behind m.4", valid_until_ns=t_ns + 2 * S)
                          for v, speed in sorted(self.advise.items())]
                self.bus.publish("guidance", Guidance(t_ns=t_ns, site=SITE, cycle=self.cycle,
                                                      target_id=None, advice=advice,
                                                      inputs_stale=False))

    def counters(self) -> dict[str, int]:
        return self.beats[-1].counters if self.beats else {}

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.bus.close()


@pytest.fixture
def rig(tmp_path):
    """A gateway process (radio on, binding by position, fast timeouts) whose key store does not
    exist yet when it starts, the road, the world and the OBUs."""
    hub, port = free_port(), _udp_port()
    store = tmp_path / "keys"
    sets = ["guidance.cycle_s=0.5", "rsu_gateway.radio.obu_timeout_s=1.0",
            "rsu_gateway.radio.ack_timeout_s=0.3", "rsu_gateway.radio.key_reload_s=0.2",
            "rsu_gateway.stats_log_s=1", "rsu_gateway.binding.confirm_reports=2"]
    args = [a for s in sets for a in ("--set", s)]
    gateway = service("services.rsu_gateway.main", hub, *args, "--radio-bind",
                      f"127.0.0.1:{port}", "--key-store", str(store))
    road = Road()
    world = World(hub, road)
    obus = Obus(store, port, road)
    try:
        with processes(gateway):
            assert wait_for(lambda: ("rsu_gateway", "1") in set(world.bus.alive(timeout_s=0.3)),
                            20), output(gateway)
            world.thread.start()
            yield dict(gateway=gateway, road=road, world=world, obus=obus, store=store, hub=hub,
                       port=port)
    finally:
        obus.close()
        world.close()


def test_bound_by_position_advised_withdrawn_and_survives_vanishing_obus(rig):
    road, world, obus, gw = rig["road"], rig["world"], rig["obus"], rig["gateway"]
    bindings: list = []
    world.bus.subscribe("obu.bindings", lambda m, _k: bindings.append(m))
    # provisioned after the gateway started: it picks the store up
    keys.provision(rig["store"], ["obu-a", "obu-b", "obu-c"])
    road.put("f1", 20.0, 8.0)
    road.put("f2", 12.0, 8.0)  # 8 m behind f1: a queue forming
    obus.add("obu-a", "f1")
    obus.add("obu-b", "f2")
    obus.add("obu-c", 70.0)  # reports a place where no car is
    obus.thread.start()
    expect(lambda: world.counters().get("binding.bound_now") == 2, 10,
           what=f"two bindings; gateway log:\n{output(gw)[-2000:]}")
    assert world.counters().get("binding.bound.confirmed") == 2
    # the bindings are published for the denoise service (which marks these vehicles equipped)
    expect(lambda: bindings and {(b.vehicle_id, b.obu_id) for b in bindings[-1].bindings}
           == {("f1", "obu-a"), ("f2", "obu-b")}, 3, what="obu.bindings on the bus")

    world.advise = {"f1": 15.0, "f2": 12.0}
    world.guiding.set()
    expect(lambda: obus.view("obu-a").fresh and obus.view("obu-b").fresh, 5,
           what="advice on both OBUs")
    a, b = obus.view("obu-a"), obus.view("obu-b")
    assert (a.vehicle_id, a.speed_mps) == ("f1", 15.0)
    assert (b.vehicle_id, b.speed_mps) == ("f2", 12.0)
    # to the end of the merge lane: the rest of R2 (100 m) and all of R3 (150 m)
    assert a.distance_to_merge_m == pytest.approx(250.0 - road.at("f1"), abs=6.0)
    assert obus.view("obu-c").state == "none"
    # on the bus too (published after the datagram left), with where it went
    expect(lambda: {(m.vehicle_id, m.obu_id, m.radio) for m in world.instructions
                    if not m.withdraw} == {("f1", "obu-a", "sent"), ("f2", "obu-b", "sent")},
           3, what="the bus instructions")

    # f2 is no longer advised (it left guidance): its OBU is told at once
    world.advise = {"f1": 15.0}
    expect(lambda: obus.view("obu-b").state == "none", 5, what="withdrawal on obu-b")
    assert obus.view("obu-a").fresh

    # the fusion loses f1 and finds the car again as f9: rebound at the next heartbeat, and the
    # advice computed for f1 is withdrawn from its screen until f9's arrives
    with obus.lock:  # the car is the same, so is the OBU in it
        road.rename("f1", "f9")
        obus.rides["obu-a"] = "f9"
    world.advise = {"f9": 14.0}
    expect(lambda: world.counters().get("binding.bound.rebound", 0) == 1, 5,
           what="rebinding to f9")
    expect(lambda: obus.view("obu-a").fresh and obus.view("obu-a").vehicle_id == "f9", 5,
           what="f9's advice on obu-a")
    assert world.counters().get("binding.unbound.track_gone", 0) == 1

    # guidance falls silent: after two cycles the gateway withdraws, the OBU shows no advice
    world.guiding.clear()
    expect(lambda: obus.view("obu-a").state == "none", 5, what="stale withdrawal")
    assert "guidance unavailable" in obus.view("obu-a").note

    # an OBU that vanishes (the car drove off with it switched off): counted, expired, and the
    # others are still served
    obus.vanish("obu-b")
    world.advise = {"f9": 13.0}
    world.guiding.set()
    expect(lambda: world.counters().get("radio.expired_obus", 0) >= 1, 5,
           what="obu-b expired")
    expect(lambda: obus.view("obu-a").fresh and obus.view("obu-a").speed_mps == 13.0, 5,
           what="obu-a still served")
    c = world.counters()
    assert c["binding.unbound.obu_left"] == 1 and c["radio.obus_in_range"] == 2
    assert c["radio.acks"] >= c["radio.sent_instructions"] >= 4
    assert c["gateway.cycles"] >= 3
    log = output(gw)
    assert "OBU obu-a bound to vehicle f1 (confirmed)" in log
    assert "OBU obu-a bound to vehicle f9 (rebound)" in log
    assert "radio: " in log and "acknowledged" in log


def _cli(hub: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rampguide.cli", "obu", *args,
                           "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect",
                           f"tcp/127.0.0.1:{hub}", "--timeout-s", "10"],
                          capture_output=True, text=True, cwd=config.ROOT, timeout=60)


def test_operator_binds_and_unbinds_from_the_command_line(rig):
    road, world, obus = rig["road"], rig["world"], rig["obus"]
    keys.provision(rig["store"], ["obu-x", "obu-y"])
    road.put("f1", 20.0, 0.0)  # stopped
    road.put("f2", 50.0, 0.0)
    obus.add("obu-x", 90.0)  # its GNSS says 40 m past any car: never bound by position
    obus.add("obu-y", "f2")
    obus.thread.start()
    expect(lambda: world.counters().get("radio.obus_in_range") == 2, 10, what="OBUs heard")
    world.advise = {"f1": 9.0, "f2": 11.0}
    world.guiding.set()
    expect(lambda: obus.view("obu-y").fresh, 5, what="obu-y bound by position and advised")
    assert obus.view("obu-x").state == "none"

    res = _cli(rig["hub"], "bind", "obu-x", "f1")
    assert res.returncode == 0, res.stderr
    assert "bound obu-x to f1" in res.stdout
    expect(lambda: obus.view("obu-x").fresh and obus.view("obu-x").speed_mps == 9.0, 5,
           what="f1's advice on obu-x")

    res = _cli(rig["hub"], "unbind", "obu-y")
    assert res.returncode == 0 and "unbound obu-y from f2" in res.stdout, res.stderr
    # the operator said obu-y is not in f2: its advice goes, and the positions do not bring
    # the binding back
    expect(lambda: obus.view("obu-y").state == "none", 5, what="obu-y withdrawn")
    assert "no longer identified" in obus.view("obu-y").note
    time.sleep(1.5)  # several heartbeats that still match f2
    assert obus.view("obu-y").state == "none"

    res = _cli(rig["hub"], "bind", "obu-x", "f7")
    assert res.returncode == 1 and "no vehicle f7" in res.stdout
    expect(lambda: world.counters().get("gateway.commands") == 3, 3, what="the heartbeat")
    assert world.counters()["binding.bound.operator"] == 1


def test_a_bad_radio_configuration_is_refused_before_anything_starts():
    res = subprocess.run([sys.executable, "-m", "services.rsu_gateway.main", "--radio-bind",
                          "127.0.0.1:4780"], capture_output=True, text=True, cwd=config.ROOT,
                         timeout=60)
    assert res.returncode == 2
    assert "rsu_gateway.radio.key_store" in res.stderr and "Traceback" not in res.stderr
    res = subprocess.run([sys.executable, "-m", "services.rsu_gateway.main", "--set",
                          "rsu_gateway.radio.bind=localhost"], capture_output=True, text=True,
                         cwd=config.ROOT, timeout=60)
    assert res.returncode == 2 and "expected HOST:PORT" in res.stderr


def test_the_bus_heartbeat_carries_a_services_own_counters():
    hub = free_port()
    watcher = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "test", "watch", SITE,
                              heartbeat_period_s=None)
    beats: list[Heartbeat] = []
    watcher.subscribe("health", lambda m, _k: beats.append(m), service="svc", instance=None)
    svc = busmod.Bus.open(busmod.loopback_config(free_port(), [hub]), "svc", "1", SITE,
                          heartbeat_period_s=0.1)
    calls = {"n": 0}

    def broken() -> dict[str, int]:
        raise RuntimeError("a bug in the service's counters")

    def radio() -> dict[str, int]:
        calls["n"] += 1
        return {"radio.sent": 7 * calls["n"], "published": -1}  # cannot shadow the bus's own

    try:
        svc.add_counters(broken)
        svc.add_counters(radio)
        expect(lambda: len(beats) >= 3, 10, what="heartbeats")
    finally:
        svc.close()
        watcher.close()
    last = beats[-1].counters
    assert last["radio.sent"] >= 7 and last["published"] >= 2
    assert last["heartbeat_errors"] >= 1  # the broken source, counted; the beat still went


def test_the_sim_clock_follows_the_twin_and_never_runs_back_except_for_a_new_run():
    from services.rsu_gateway.main import GatewayClock

    clock = GatewayClock("sim")
    t0 = 1_900_000_000 * S
    clock.observe(t0, real_time_factor=0.0)  # flat out: frozen between messages
    a, b = clock(), clock()
    assert t0 <= a < b < t0 + 1000  # strictly increasing, by a nanosecond
    clock.observe(t0 + 5 * S)  # a trajectories message moves it on
    assert clock() >= t0 + 5 * S
    clock.observe(t0 + 2 * S)  # an older message does not move it back
    assert clock() >= t0 + 5 * S
    clock.observe(t0 - 3600 * S, real_time_factor=0.0)  # sim.clock an hour back: a new run
    assert t0 - 3600 * S <= clock() < t0 - 3599 * S
    clock.observe(t0 - 3600 * S, real_time_factor=100.0)  # 100x real time: it runs on
    x = clock()
    time.sleep(0.05)
    assert clock() - x >= 4 * S
    assert abs(GatewayClock("wall")() - time.time_ns()) < S
