"""The closed loop as real processes over a real Zenoh session on loopback: twin -> trajectories
-> guidance (process) -> guidance -> rsu_gateway (process) -> OBU instructions -> twin."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from rampguide import bus as busmod
from rampguide import config
from sim.runner import run_arm
from sim.twin import run_twin
from tests.procs import free_port, processes, service, wait_for

pytestmark = pytest.mark.sumo

SHORT = ["sim.warmup_s=30", "sim.window_s=60", "sim.drain_max_s=200", "sim.ramp_vph=500"]
SETS = [a for s in SHORT for a in ("--set", s)]


def _twin_bus_with_heartbeats(hub: int) -> tuple[busmod.Bus, dict]:
    """The test's twin bus as the hub (a router), and the newest heartbeat of each service."""
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "twin", "test",
                          config.load().site.name, heartbeat_period_s=None)
    beats: dict = {}
    bus.subscribe("health", lambda m, _k: beats.__setitem__(m.service, m), service=None,
                  instance=None)
    return bus, beats


@contextmanager
def loop_services(hub: int, bus: busmod.Bus) -> Iterator[config.Config]:
    """Guidance and the RSU gateway as processes on the hub, on the short run, once both are
    alive (seen from bus); yields the short run's configuration."""
    with processes(service("services.guidance.main", hub, *SETS),
                   service("services.rsu_gateway.main", hub, *SETS)):
        assert wait_for(lambda: {("guidance", "a"), ("rsu_gateway", "1")}
                        <= set(bus.alive(timeout_s=0.3)), 20), "services did not come up"
        yield config.load(overrides=SHORT)


def test_closed_loop_over_the_bus_equals_the_in_process_evaluation():
    hub = free_port()
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "twin", "test",
                          config.load().site.name, heartbeat_period_s=None)
    try:
        with loop_services(hub, bus) as cfg:
            res = run_twin(cfg, 3, bus, lockstep=True, wait_s=3.0)
    finally:
        bus.close()
    ref = run_arm(cfg, 3, True)
    assert res["missed_cycles"] == 0
    assert res["collisions"] == 0
    assert res["advised_vehicles"] > 3 and res["advice_count"] > 20
    # Lockstep: advice takes effect in the same step as in-process, so the runs are identical.
    assert res["advice_count"] == ref.advice_count
    assert res["fuel_g"] == pytest.approx(ref.fuel_g, rel=1e-9)
    assert res["hard_brakes"] == ref.hard_brakes


def test_services_count_and_drop_malformed_messages_and_keep_serving():
    """Garbage, truncated and wrong-schema payloads on every key the services subscribe to are
    counted (their heartbeats say so) and dropped; the loop still runs identically."""
    import zenoh

    from schemas import topics
    from schemas.messages import SimClock, encode

    hub = free_port()
    site = config.load().site.name
    bus, beats = _twin_bus_with_heartbeats(hub)
    bad_payloads = [b"\xff\x00garbage", encode(SimClock(sim_time_s=1.0, real_time_factor=1.0)),
                    b"\x81\xa4site", b""]
    keys = [topics.key("trajectories", site=site), topics.key("guidance", site=site),
            topics.key("control", site=site, service="guidance")]
    try:
        with loop_services(hub, bus) as cfg:

            def poison(sim) -> None:
                # While the loop runs (every subscription is then in place): garbage on every
                # key the services and the twin subscribe to.
                if sim.k % 40 == 0:
                    for payload in bad_payloads:
                        for k in keys + [topics.key("obu.instruction", site=site,
                                                    vehicle="r.1")]:
                            bus.session.put(k, zenoh.ZBytes(payload))

            res = run_twin(cfg, 3, bus, lockstep=True, wait_s=3.0, on_cycle=poison)
            assert wait_for(lambda: bus.counters.get("decode_errors.obu.instruction", 0) >= 4,
                            10)
            assert wait_for(lambda: beats.get("guidance") is not None
                            and beats["guidance"].counters.get("decode_errors", 0) >= 12
                            and beats.get("rsu_gateway") is not None
                            and beats["rsu_gateway"].counters.get("decode_errors", 0) >= 4, 10)
    finally:
        bus.close()
    ref = run_arm(cfg, 3, True)
    g = beats["guidance"].counters
    assert g["decode_errors.trajectories"] >= 4 and g["decode_errors.guidance"] >= 4
    assert g["decode_errors.control"] >= 4
    assert beats["rsu_gateway"].counters["decode_errors.guidance"] >= 4
    assert res["missed_cycles"] == 0
    assert res["fuel_g"] == pytest.approx(ref.fuel_g, rel=1e-9)


def test_a_message_from_the_future_and_forged_cycles_leave_the_loop_as_it_was():
    """Mid-run, a schema-valid Trajectories from the year 2100 on the twin's own key, a Guidance
    from an unknown instance with cycle 10^12, and one with a consistent cycle of 2100: guidance
    drops the first (counted), the primary does not step down, the gateway keeps its cycle, and
    the loop gives the run it gives without them (every cycle advised in time)."""
    from schemas.messages import AdviceMsg, Guidance, Heartbeat, Trajectories

    hub = free_port()
    site = config.load().site.name
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "twin", "test", site,
                          heartbeat_period_s=None)
    evil = busmod.Bus.open(busmod.loopback_config(None, [hub]), "guidance", "evil", site,
                           heartbeat_period_s=None, announce=False)
    beats: dict[str, Heartbeat] = {}
    bus.subscribe("health", lambda m, _k: beats.__setitem__(m.service + "/" + m.instance, m),
                  service=None, instance=None)
    year_2100 = 4_102_444_800 * 1_000_000_000
    advice = [AdviceMsg(vehicle_id="r.1", accel_mps2=-2.0, speed_mps=0.0, leader_id=None,
                        gap_m=None, state="slot", reason="forged", valid_until_ns=year_2100)]
    try:
        with loop_services(hub, bus) as cfg:

            def attack(sim) -> None:
                if sim.k == 200:
                    bus.publish("trajectories", Trajectories(t_ns=year_2100, site=site,
                                                             trajectories=[]))
                    evil.publish("guidance", Guidance(t_ns=0, site=site, cycle=10 ** 12,
                                                      target_id=None, advice=advice,
                                                      inputs_stale=False))
                    evil.publish("guidance", Guidance(t_ns=year_2100, site=site,
                                                      cycle=year_2100 // 1_000_000_000,
                                                      target_id=None, advice=advice,
                                                      inputs_stale=False))

            res = run_twin(cfg, 3, bus, lockstep=True, wait_s=3.0, on_cycle=attack)
            assert wait_for(lambda: beats.get("guidance/a") is not None
                            and beats["guidance/a"].counters.get("guidance.future", 0) >= 1
                            and beats["guidance/a"].counters.get(
                                "guidance.ignored_peer_cycles", 0) >= 2
                            and beats.get("rsu_gateway/1") is not None
                            and beats["rsu_gateway/1"].counters.get("gateway.implausible", 0)
                            >= 1
                            and beats["rsu_gateway/1"].counters.get("gateway.future", 0) >= 1,
                            10), {k: b.counters for k, b in beats.items()}
            assert beats["guidance/a"].role == "primary"
    finally:
        evil.close()
        bus.close()
    ref = run_arm(cfg, 3, True)
    assert res["missed_cycles"] == 0
    assert res["fuel_g"] == pytest.approx(ref.fuel_g, rel=1e-9)


def test_guidance_says_it_is_unhealthy_and_why_while_it_drops_all_its_input():
    """Trajectories whose times are all beyond the input bound: guidance keeps none of them,
    and its heartbeat says healthy false with the reason, until usable ones come again."""
    import time

    from schemas.messages import Heartbeat, Trajectories

    hub = free_port()
    site = config.load().site.name
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "twin", "test", site,
                          heartbeat_period_s=None)
    beats: list[Heartbeat] = []
    bus.subscribe("health", lambda m, _k: beats.append(m), service="guidance", instance="a")
    year_2100 = 4_102_444_800 * 1_000_000_000

    def feed(seconds: float, far: bool) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t = time.time_ns() + (year_2100 if far else 0)
            bus.publish("trajectories", Trajectories(t_ns=t, site=site, trajectories=[]))
            time.sleep(0.1)

    try:
        with processes(service("services.guidance.main", hub)):
            assert wait_for(lambda: ("guidance", "a") in set(bus.alive(timeout_s=0.3)), 20)
            feed(1.5, far=False)
            assert wait_for(lambda: beats and beats[-1].healthy, 5)
            n = len(beats)
            feed(3.0, far=True)
            late = beats[n:]
            assert any(not b.healthy and "dropping all trajectories" in b.reason
                       for b in late), [(b.healthy, b.reason) for b in late]
            assert late[-1].counters["guidance.future"] >= 20
            feed(1.5, far=False)
            assert wait_for(lambda: beats[-1].healthy and beats[-1].reason == "", 5)
    finally:
        bus.close()


def test_hostile_payloads_on_every_key_and_a_flood_leave_the_loop_as_it_was():
    """Mid-run, on every registered key: random bytes, wrong-shape msgpack, 100 000-deep
    nesting, a 10 MB payload, NaN and infinity where numbers go, negative ids; then a second of
    garbage at full speed on the services' inputs. Every service keeps serving (each counts what
    it dropped) and the loop gives the run it gives without them."""
    import os
    import time

    import msgpack
    import zenoh

    from schemas import topics

    hub = free_port()
    site = config.load().site.name
    bus, beats = _twin_bus_with_heartbeats(hub)
    keys = [topics.key(t.name, **{f: (site if f == "site" else "x") for f in t.fields})
            for t in topics.TOPICS.values()]
    payloads = [os.urandom(64), msgpack.packb([1, 2, 3]), b"\x91" * 100_000 + b"\xc0",
                b"\x00" * 10_000_000,
                msgpack.packb({"t_ns": 1, "sim_time_s": float("nan"), "real_time_factor": 1.0}),
                msgpack.packb({"t_ns": 1, "sim_time_s": float("inf"), "real_time_factor": 1.0}),
                msgpack.packb({"t_ns": -1, "seq": -5, "cycle": -1, "site": site})]
    flood_keys = [topics.key("trajectories", site=site), topics.key("guidance", site=site)]
    flooded = [0]
    try:
        with loop_services(hub, bus) as cfg:

            def attack(sim) -> None:
                if sim.k == 150:
                    for k in keys:
                        for p in payloads:
                            bus.session.put(k, zenoh.ZBytes(p))
                if sim.k == 300:
                    end = time.monotonic() + 1.0
                    junk = zenoh.ZBytes(os.urandom(200))
                    while time.monotonic() < end:
                        for k in flood_keys:
                            bus.session.put(k, junk)
                            flooded[0] += 1

            res = run_twin(cfg, 3, bus, lockstep=True, wait_s=3.0, on_cycle=attack)
            assert wait_for(lambda: beats.get("guidance") is not None
                            and beats["guidance"].counters.get("decode_errors", 0)
                            >= 2 * len(payloads) + 1000
                            and beats.get("rsu_gateway") is not None
                            and beats["rsu_gateway"].counters.get("decode_errors", 0)
                            >= len(payloads) + 500, 15), \
                {k: b.counters.get("decode_errors") for k, b in beats.items()}
            assert wait_for(lambda: {("guidance", "a"), ("rsu_gateway", "1")}
                            <= set(bus.alive(timeout_s=0.3)), 5)
    finally:
        bus.close()
    assert flooded[0] > 2000
    ref = run_arm(cfg, 3, True)
    assert res["missed_cycles"] == 0
    assert res["fuel_g"] == pytest.approx(ref.fuel_g, rel=1e-9)
