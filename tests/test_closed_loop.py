"""The closed loop as real processes over a real Zenoh session on loopback: twin -> trajectories
-> guidance (process) -> guidance -> rsu_gateway (process) -> OBU instructions -> twin."""

from __future__ import annotations

import pytest

from rampguide import bus as busmod
from rampguide import config
from sim.runner import run_arm
from sim.twin import run_twin
from tests.procs import free_port, processes, service, wait_for

pytestmark = pytest.mark.sumo

SHORT = ["sim.warmup_s=30", "sim.window_s=60", "sim.drain_max_s=200", "sim.ramp_vph=500"]


def test_closed_loop_over_the_bus_equals_the_in_process_evaluation():
    hub = free_port()
    sets = [a for s in SHORT for a in ("--set", s)]
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "twin", "test",
                          config.load().site.name, heartbeat_period_s=None)
    try:
        with processes(service("services.guidance.main", hub, *sets),
                       service("services.rsu_gateway.main", hub, *sets)):
            assert wait_for(lambda: {("guidance", "a"), ("rsu_gateway", "1")}
                            <= set(bus.alive(timeout_s=0.3)), 20), "services did not come up"
            cfg = config.load(overrides=SHORT)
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
    from schemas.messages import Heartbeat, SimClock, encode

    hub = free_port()
    sets = [a for s in SHORT for a in ("--set", s)]
    site = config.load().site.name
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "twin", "test", site,
                          heartbeat_period_s=None)
    beats: dict[str, Heartbeat] = {}
    bus.subscribe("health", lambda m, _k: beats.__setitem__(m.service, m), service=None,
                  instance=None)
    bad_payloads = [b"\xff\x00garbage", encode(SimClock(sim_time_s=1.0, real_time_factor=1.0)),
                    b"\x81\xa4site", b""]
    keys = [topics.key("trajectories", site=site), topics.key("guidance", site=site),
            topics.key("control", site=site, service="guidance")]
    try:
        with processes(service("services.guidance.main", hub, *sets),
                       service("services.rsu_gateway.main", hub, *sets)):
            assert wait_for(lambda: {("guidance", "a"), ("rsu_gateway", "1")}
                            <= set(bus.alive(timeout_s=0.3)), 20)
            cfg = config.load(overrides=SHORT)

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
