"""The closed loop through the radio, as real processes on loopback: twin (this process, its
equipped vehicles each with an OBU client on its own UDP socket) -> trajectories -> guidance
(process) -> guidance -> rsu_gateway (process, its radio on UDP) -> signed datagrams -> the OBUs
-> what the drivers follow. In lockstep it must give exactly the bus-only loop's result."""

from __future__ import annotations

import pytest

from rampguide import bus as busmod
from rampguide import config
from schemas.messages import Heartbeat, ObuInstruction
from sim.runner import run_arm
from sim.twin import run_twin
from tests.procs import free_port, output, processes, service, wait_for

pytestmark = [pytest.mark.sumo, pytest.mark.slow]

SHORT = ["sim.warmup_s=30", "sim.window_s=60", "sim.drain_max_s=200", "sim.ramp_vph=500"]


def _udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _settled(c: dict[str, int], n_advice: int) -> bool:
    sent = sum(c.get(f"radio.{k}", 0) for k in ("sent_instructions", "sent_withdrawals",
                                                 "sent_replies", "retransmissions"))
    return (c.get("radio.sent_instructions", 0) >= n_advice
            and c.get("radio.acks", 0) + c.get("radio.losses", 0) == sent)


@pytest.mark.parametrize("binding", ["identity", "track"])
def test_closed_loop_through_udp_obus_equals_the_bus_only_loop(tmp_path, binding):
    """identity: each OBU is bound to the vehicle of its id. track: bound by the positions the
    OBUs report (two heartbeats, 2 s after the vehicle enters R1, long before guidance
    advises it from the R2 entry on), so the result is the same."""
    hub = free_port()
    radio_port = _udp_port()
    store = tmp_path / "keys"  # the twin provisions its vehicles' keys here at start
    sets = [a for s in SHORT for a in ("--set", s)]
    gw_sets = sets + ["--set", "rsu_gateway.clock=sim", "--set", "rsu_gateway.stats_log_s=1",
                      "--set", "rsu_gateway.radio.key_reload_s=0.2"]
    site = config.load().site.name
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "twin", "test", site,
                          heartbeat_period_s=None)
    instructions: list[ObuInstruction] = []
    beats: list[Heartbeat] = []
    bus.subscribe("obu.instruction", lambda m, _k: instructions.append(m), vehicle=None)
    bus.subscribe("health", lambda m, _k: beats.append(m), service="rsu_gateway", instance=None)
    gateway = service("services.rsu_gateway.main", hub, *gw_sets, "--radio-bind",
                      f"127.0.0.1:{radio_port}", "--key-store", str(store), "--binding",
                      binding)
    try:
        with processes(service("services.guidance.main", hub, *sets), gateway):
            assert wait_for(lambda: {("guidance", "a"), ("rsu_gateway", "1")}
                            <= set(bus.alive(timeout_s=0.3)), 20), "services did not come up"
            cfg = config.load(overrides=SHORT)
            res = run_twin(cfg, 3, bus, lockstep=True, wait_s=3.0,
                           obu_udp=("127.0.0.1", radio_port), key_store=store)
            n_advice = sum(1 for m in instructions if not m.withdraw)
            # the gateway's heartbeat carries its radio counters (1 Hz): wait for one that
            # counts the whole run, settled (every datagram acknowledged or counted lost)
            assert wait_for(lambda: any(_settled(b.counters, n_advice) for b in beats), 10), \
                output(gateway)
            assert wait_for(lambda: "radio: " in output(gateway), 5)
            log = output(gateway)
    finally:
        bus.close()
    udp = res["obu_udp"]
    # advice arrived by radio and was followed: every advice the bus saw was sent by radio
    assert res["missed_cycles"] == 0, (udp, log[-3000:])
    assert udp["undelivered"] == 0 and udp["waits_timed_out"] == 0
    advice = [m for m in instructions if not m.withdraw]
    assert advice and all(m.radio == "sent" for m in advice)
    assert udp["followed"] == res["advice_count"] == len(advice)
    assert udp["instructions"] >= len(advice)  # plus the answers to re-registrations
    assert udp["obus"] >= res["advised_vehicles"] > 3
    radio = [b.counters for b in beats if _settled(b.counters, len(advice))][-1]
    assert radio["radio.sent_instructions"] == len(advice)
    if binding == "identity":
        assert radio["binding.bound.identity"] == udp["obus"]
    else:
        assert radio["binding.bound.confirmed"] >= res["advised_vehicles"]
        assert radio.get("binding.ambiguous", 0) == 0
    # every advice went to the OBU in that very car (the twin's OBU ids are its vehicle ids)
    assert all(m.obu_id == m.vehicle_id for m in advice)
    # (datagrams lost, if any, were to vehicles that had just left the road with a datagram in
    # flight, or acknowledgements later than ack_timeout_s on a loaded machine: they change
    # nothing, every advice above arrived)
    assert "acknowledged" in log  # the gateway's delivery log line

    # the same seed, bus only, in-process: identical to the last bit
    ref = run_arm(cfg, 3, True)
    assert res["collisions"] == 0
    assert res["advice_count"] == ref.advice_count
    assert res["advised_vehicles"] == ref.advised_vehicles
    assert res["fuel_g"] == pytest.approx(ref.fuel_g, rel=1e-9)
    assert res["hard_brakes"] == ref.hard_brakes
