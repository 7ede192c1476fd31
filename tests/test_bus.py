"""The bus over real Zenoh sessions, on loopback only (explicit 127.0.0.1 ports, no multicast)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import threading
import time

import msgpack
import pytest
import zenoh

from rampguide import bus as busmod
from rampguide.bus import Bus, loopback_config, zenoh_config
from schemas import messages as m
from schemas import topics
from tests.procs import Inbox, free_port
from tests.procs import expect as wait_for

SITE = "t1"
TIMEOUT_S = 5.0






def clock(t: float = 1.0) -> m.SimClock:
    return m.SimClock(sim_time_s=t, real_time_factor=1.0)


def traj(site: str = SITE) -> m.Trajectories:
    return m.Trajectories(site=site, trajectories=[m.Trajectory(
        vehicle_id="ramp.1", part="r2", distance_m=50.0, lane=0, speed_mps=15.0, accel_mps2=0.5,
        length_m=4.5, equipped=True, pos_std_m=0.3, speed_std_mps=0.2)])


def tracks(camera: str, frame: int) -> m.CameraTracks:
    return m.CameraTracks(camera_id=camera, frame_index=frame, tracks=[])


@pytest.fixture
def pair():
    """Two buses: a listens on one loopback port, b listens on another and connects to a."""
    pa, pb = free_port(), free_port()
    a = Bus.open(loopback_config(pa), "sim", "1", SITE, heartbeat_period_s=0.1)
    try:
        b = Bus.open(loopback_config(pb, [pa]), "guidance", "1", SITE, heartbeat_period_s=0.1,
                     role="primary")
    except BaseException:
        a.close()
        raise
    try:
        wait_for(lambda: a.session.info.peers_zid() and b.session.info.peers_zid(),
                 what="the two sessions to connect")
        yield a, b
    finally:
        b.close()
        a.close()


def until_received(sender: Bus, inbox: Inbox, topic: str, msg: m.Message, n: int = 1,
                   **fields: str) -> None:
    wait_for(lambda: len(inbox.snapshot()) >= n, poke=lambda: sender.publish(topic, msg, **fields),
             what=f"{topic} to arrive")


# ---------------------------------------------------------------------------------------------
# Typed exchange


def test_typed_messages_are_exchanged_and_stamped(pair):
    a, b = pair
    inbox = Inbox()
    b.subscribe("trajectories", inbox)
    until_received(a, inbox, "trajectories", traj())
    msg, key = inbox.snapshot()[0]
    assert key == topics.key("trajectories", site=SITE)
    assert isinstance(msg, m.Trajectories)
    assert msg.trajectories == traj().trajectories
    assert msg.source == "sim/1" and msg.seq >= 1 and msg.t_ns > 0 and not msg.replay
    assert abs(msg.t_ns - time.time_ns()) < 60e9
    assert b.counters["received.trajectories"] >= 1
    assert a.counters["published.trajectories"] >= 1


def test_publish_returns_what_was_sent_and_keeps_a_given_time(pair):
    a, b = pair
    inbox = Inbox()
    b.subscribe("sim.clock", inbox)
    stamped = m.SimClock(t_ns=123, sim_time_s=2.0, real_time_factor=0.5)
    until_received(a, inbox, "sim.clock", stamped)
    sent = a.publish("sim.clock", stamped)
    assert sent.t_ns == 123 and sent.source == "sim/1"
    wait_for(lambda: any(x.seq == sent.seq for x, _ in inbox.snapshot()), what="the copy")
    assert all(x.t_ns == 123 for x, _ in inbox.snapshot())


def test_seq_is_monotonic_per_key(pair):
    a, b = pair
    inbox = Inbox()
    b.subscribe("cam.tracks", inbox)  # every camera of the site
    until_received(a, inbox, "cam.tracks", tracks("c1", 0), camera="c1")
    for frame in range(1, 6):
        a.publish("cam.tracks", tracks("c1", frame), camera="c1")
        a.publish("cam.tracks", tracks("c2", frame), camera="c2")
    wait_for(lambda: sum(1 for x, _ in inbox.snapshot() if x.camera_id == "c2") == 5,
             what="five frames of c2")
    wait_for(lambda: any(x.camera_id == "c1" and x.frame_index == 5 for x, _ in inbox.snapshot()),
             what="the last frame of c1")
    by_key: dict[str, list[int]] = {}
    for x, key in inbox.snapshot():
        by_key.setdefault(key, []).append(x.seq)
    assert set(by_key) == {topics.key("cam.tracks", site=SITE, camera=c) for c in ("c1", "c2")}
    for seqs in by_key.values():
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert by_key[topics.key("cam.tracks", site=SITE, camera="c2")] == [1, 2, 3, 4, 5]


def test_subscription_fields_filter(pair):
    a, b = pair
    only_c2, any_site, other_site = Inbox(), Inbox(), Inbox()
    b.subscribe("cam.tracks", only_c2, camera="c2")
    b.subscribe("trajectories", any_site, site=None)
    b.subscribe("trajectories", other_site, site="t2")
    until_received(a, only_c2, "cam.tracks", tracks("c2", 1), camera="c2")
    until_received(a, other_site, "trajectories", traj("t2"), site="t2")
    a.publish("cam.tracks", tracks("c1", 1), camera="c1")
    a.publish("trajectories", traj())
    marker = a.publish("cam.tracks", tracks("c2", 99), camera="c2")
    wait_for(lambda: any(x.seq == marker.seq for x, _ in only_c2.snapshot()), what="marker")
    wait_for(lambda: any(topics.match(k)[1]["site"] == SITE for _, k in any_site.snapshot()),
             what="own site on the any-site subscription")
    assert {x.camera_id for x, _ in only_c2.snapshot()} == {"c2"}
    assert {k for _, k in any_site.snapshot()} == {topics.key("trajectories", site=s)
                                                   for s in ("t1", "t2")}
    assert {k for _, k in other_site.snapshot()} == {topics.key("trajectories", site="t2")}


def test_closing_a_subscription_stops_delivery(pair):
    a, b = pair
    inbox, other = Inbox(), Inbox()
    sub = b.subscribe("sim.clock", inbox)
    b.subscribe("sim.clock", other)
    until_received(a, inbox, "sim.clock", clock())
    until_received(a, other, "sim.clock", clock())
    sub.close()
    sub.close()
    n = len(inbox.snapshot())
    marker = a.publish("sim.clock", clock(7.0))
    wait_for(lambda: any(x.seq == marker.seq for x, _ in other.snapshot()), what="marker")
    assert len(inbox.snapshot()) == n


# ---------------------------------------------------------------------------------------------
# Bad input never reaches the service, never breaks the subscription


def test_invalid_messages_are_counted_logged_and_dropped(pair, caplog):
    a, b = pair
    caplog.set_level(logging.WARNING, logger="rampguide.guidance")
    inbox = Inbox()
    b.subscribe("sim.clock", inbox)
    until_received(a, inbox, "sim.clock", clock())
    before = len(inbox.snapshot())
    k = topics.key("sim.clock", site=SITE)
    a.session.put(k, b"\xc1 this is not msgpack")
    a.session.put(k, m.encode(m.Heartbeat(service="x", instance="1", pid=1, role="",
                                          healthy=True, counters={})))
    a.session.put(k, msgpack.packb({"t_ns": 1, "seq": 1, "source": "x", "sim_time_s": 1.0}))
    a.session.put(k, msgpack.packb({"sim_time_s": float("nan"), "real_time_factor": 1.0}))
    marker = a.publish("sim.clock", clock(42.0))
    wait_for(lambda: any(x.seq == marker.seq for x, _ in inbox.snapshot()),
             what="the valid message after the bad ones")
    # Late copies of the probe (sim_time_s 1.0) may still arrive; nothing else may.
    got = [x.sim_time_s for x, _ in inbox.snapshot()[before:] if x.sim_time_s != 1.0]
    assert got == [42.0]
    c = b.counters
    assert c["decode_errors"] == 4 and c["decode_errors.sim.clock"] == 4
    assert c.get("callback_errors", 0) == 0
    reports = [r for r in caplog.records if r.name == "rampguide.guidance"]
    # Throttled: one line for the key, naming it and the error; the other three are counted.
    assert len(reports) == 1
    text = reports[0].getMessage()
    assert k in text and "invalid SimClock message" in text and "malformed" in text


def test_a_callback_that_raises_is_counted_and_the_subscription_keeps_working(pair, caplog):
    a, b = pair
    caplog.set_level(logging.WARNING, logger="rampguide.guidance")
    seen: list[float] = []

    def flaky(msg: m.SimClock, key: str) -> None:
        seen.append(msg.sim_time_s)
        if msg.sim_time_s < 10.0:
            raise RuntimeError(f"cannot handle {msg.sim_time_s}")

    b.subscribe("sim.clock", flaky)
    wait_for(lambda: seen, poke=lambda: a.publish("sim.clock", clock(1.0)), what="first call")
    a.publish("sim.clock", clock(2.0))
    a.publish("sim.clock", clock(11.0))
    wait_for(lambda: 11.0 in seen, what="a call after the failures")
    failures = sum(1 for t in seen if t < 10.0)
    c = b.counters
    assert c["callback_errors"] == failures >= 2
    assert c["callback_errors.sim.clock"] == failures
    assert c["received.sim.clock"] == len(seen)
    reports = [r for r in caplog.records if r.name == "rampguide.guidance"]
    assert len(reports) == 1 and "cannot handle" in reports[0].getMessage()
    assert reports[0].exc_info is not None  # the traceback is kept


def test_publish_refuses_what_would_be_dropped(pair):
    a, b = pair
    inbox = Inbox()
    b.subscribe("sim.clock", inbox)
    until_received(a, inbox, "sim.clock", clock())
    published = a.counters["published.sim.clock"]
    with pytest.raises(m.SchemaError, match="invalid SimClock message"):
        a.publish("sim.clock", m.SimClock(sim_time_s=-1.0, real_time_factor=1.0))
    with pytest.raises(TypeError, match="carries SimClock, not Trajectories"):
        a.publish("sim.clock", traj())
    with pytest.raises(ValueError, match="unknown topic"):
        a.publish("sim.clocks", clock())
    with pytest.raises(ValueError, match="unknown topic"):
        a.publish("alive", clock())
    with pytest.raises(ValueError, match="field 'camera' is missing"):
        a.publish("cam.tracks", tracks("c1", 0))
    with pytest.raises(ValueError, match="field 'camera'"):
        a.publish("cam.tracks", tracks("c1", 0), camera="c/1")
    assert a.counters["published.sim.clock"] == published
    marker = a.publish("sim.clock", clock(5.0))
    wait_for(lambda: any(x.seq == marker.seq for x, _ in inbox.snapshot()), what="marker")
    assert b.counters.get("decode_errors", 0) == 0
    assert marker.seq == published + 1  # refused messages used no sequence number


def test_replayed_messages_keep_their_header(pair):
    a, b = pair
    inbox = Inbox()
    b.subscribe("sim.clock", inbox)
    until_received(a, inbox, "sim.clock", clock())
    old = m.SimClock(t_ns=5, seq=777, source="sumo/0", replay=True, sim_time_s=3.0,
                     real_time_factor=1.0)
    a.publish("sim.clock", old, keep_header=True)
    wait_for(lambda: any(x.seq == 777 for x, _ in inbox.snapshot()), what="replayed message")
    assert [x for x, _ in inbox.snapshot() if x.seq == 777] == [old]


# ---------------------------------------------------------------------------------------------
# Heartbeats and liveliness


def test_heartbeat_arrives_on_the_health_topic(pair):
    a, b = pair
    inbox = Inbox()
    a.subscribe("health", inbox, service="guidance")
    b.healthy = False
    wait_for(lambda: any(not x.healthy for x, _ in inbox.snapshot()), what="a heartbeat of b")
    hb, key = next((x, k) for x, k in inbox.snapshot() if not x.healthy)
    assert isinstance(hb, m.Heartbeat)
    assert key == topics.key("health", site=SITE, service="guidance", instance="1")
    assert (hb.service, hb.instance, hb.role, hb.pid) == ("guidance", "1", "primary", os.getpid())
    assert hb.source == "guidance/1"
    assert isinstance(hb.counters, dict)
    n = len(inbox.snapshot())
    wait_for(lambda: len(inbox.snapshot()) >= n + 2, what="more heartbeats")
    seqs = [x.seq for x, _ in inbox.snapshot()]
    assert seqs == sorted(seqs)
    assert inbox.snapshot()[-1][0].counters.get("published.health", 0) >= 1


def test_liveliness_token_is_visible_and_withdrawn_on_close():
    pa, pb = free_port(), free_port()
    with Bus.open(loopback_config(pa), "supervisor", "1", SITE, heartbeat_period_s=None) as a:
        events: list[tuple[str, str]] = []
        lock = threading.Lock()

        def on_token(sample: zenoh.Sample) -> None:
            with lock:
                events.append((str(sample.kind), str(sample.key_expr)))

        watch = a.session.liveliness().declare_subscriber(
            topics.wildcard("alive", site=SITE), on_token, history=True)
        b = Bus.open(loopback_config(pb, [pa]), "guidance", "2", SITE, heartbeat_period_s=None)
        b_key = topics.key("alive", site=SITE, service="guidance", instance="2")
        try:
            wait_for(lambda: ("guidance", "2") in a.alive(timeout_s=0.5), what="b's token")
            replies = list(a.session.liveliness().get(topics.wildcard("alive", site=SITE),
                                                      timeout=1.0))
            keys = {str(r.ok.key_expr) for r in replies if r.ok is not None}
            assert b_key in keys
            assert topics.key("alive", site=SITE, service="supervisor", instance="1") in keys
            assert a.alive(service="guidance") == [("guidance", "2")]
            assert a.alive(site="elsewhere", timeout_s=0.5) == []
        finally:
            b.close()
        wait_for(lambda: any("DELETE" in kind and k == b_key for kind, k in list(events)),
                 what="b's token to be withdrawn")
        assert ("guidance", "2") not in a.alive(timeout_s=0.5)
        watch.undeclare()


def test_close_stops_everything_and_is_idempotent():
    b = Bus.open(loopback_config(free_port()), "guidance", "3", SITE, heartbeat_period_s=0.05)
    thread = b._heartbeat
    assert thread is not None and thread.is_alive()
    b.subscribe("sim.clock", Inbox())
    b.close()
    b.close()
    assert b.closed and not thread.is_alive() and b.session.is_closed()
    with pytest.raises(RuntimeError, match="closed"):
        b.publish("sim.clock", clock())


def test_bad_identity_is_refused_before_opening_anything():
    with pytest.raises(ValueError, match="field 'service'"):
        Bus.open(loopback_config(None), "a/b", "1", SITE)
    with pytest.raises(ValueError, match="field 'site'"):
        Bus.open(loopback_config(None), "guidance", "1", "")
    with pytest.raises(ValueError, match="role"):
        Bus.open(loopback_config(None), "guidance", "1", SITE, role="boss")
    with pytest.raises(ValueError, match="heartbeat_period_s"):
        Bus.open(loopback_config(None), "guidance", "1", SITE, heartbeat_period_s=-1.0)


# ---------------------------------------------------------------------------------------------
# Configuration


def _get(cfg: zenoh.Config, path: str):
    return json.loads(cfg.get_json(path))


def test_zenoh_args():
    parser = busmod.add_zenoh_args(argparse.ArgumentParser())
    args = parser.parse_args([])
    assert (args.mode, args.connect, args.listen, args.zenoh_config) == (None, None, None, None)
    args = parser.parse_args(["--mode", "client", "--connect", "tcp/127.0.0.1:7001",
                              "--connect", "tcp/127.0.0.1:7002", "--listen",
                              "tcp/127.0.0.1:7003", "--zenoh-config", "z.json5"])
    assert args.mode == "client"
    assert args.connect == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]
    assert args.listen == ["tcp/127.0.0.1:7003"] and args.zenoh_config == "z.json5"
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "bogus"])


def test_default_config_is_loopback_only():
    cfg = zenoh_config(busmod.add_zenoh_args(argparse.ArgumentParser()).parse_args([]))
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "listen/endpoints") == [busmod.DEFAULT_RENDEZVOUS, "tcp/127.0.0.1:0"]
    assert _get(cfg, "connect/endpoints") == []
    assert busmod.DEFAULT_RENDEZVOUS.startswith("tcp/127.0.0.1:")


def test_config_options_override_the_default():
    cfg = zenoh_config({"listen": ["tcp/127.0.0.1:7101"]})
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7101"]
    assert _get(cfg, "connect/endpoints") == [busmod.DEFAULT_RENDEZVOUS]
    cfg = zenoh_config({"mode": "client"})
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "listen/endpoints") == []
    assert _get(cfg, "connect/endpoints") == [busmod.DEFAULT_RENDEZVOUS]
    cfg = zenoh_config({"mode": "router", "connect": ["tcp/127.0.0.1:7102"]})
    assert _get(cfg, "mode") == "router"
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7102"]
    assert _get(cfg, "scouting/multicast/enabled") is False


def test_config_file_is_the_base_and_options_override_it(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text("{ // a comment: this is JSON5\n mode: 'client',\n"
                    " connect: { endpoints: ['tcp/127.0.0.1:7201'] },\n"
                    " scouting: { multicast: { enabled: false } } }\n")
    cfg = zenoh_config({"zenoh_config": str(path)})
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7201"]
    cfg = zenoh_config({"zenoh_config": str(path), "mode": "peer",
                        "connect": ["tcp/127.0.0.1:7202"], "listen": ["tcp/127.0.0.1:7203"]})
    assert _get(cfg, "mode") == "peer"
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7202"]
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7203"]


def test_bad_configuration_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="endpoint 'nonsense'"):
        zenoh_config({"connect": ["nonsense"]})
    with pytest.raises(ValueError, match="listen"):
        zenoh_config({"listen": ["tcp/"]})
    with pytest.raises(ValueError, match="mode"):
        zenoh_config({"mode": "bogus"})
    with pytest.raises(ValueError, match="missing.json5"):
        zenoh_config({"zenoh_config": str(tmp_path / "missing.json5")})
    bad = tmp_path / "bad.json5"
    bad.write_text("{ no_such_section: 1 }")
    with pytest.raises(ValueError, match="bad.json5"):
        zenoh_config({"zenoh_config": str(bad)})


def test_loopback_config():
    cfg = loopback_config(7301, [7302, 7303])
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7301"]
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7302", "tcp/127.0.0.1:7303"]
    assert _get(loopback_config(None), "listen/endpoints") == []


def test_default_configuration_elects_a_rendezvous_host_and_meshes():
    """The embedded default on a private rendezvous port: the first process hosts it, the others
    join, data flows between joiners directly, and a newcomer takes over when the host leaves."""
    rendezvous = f"tcp/127.0.0.1:{free_port()}"
    names = ["host", "j1", "j2"]
    buses = {n: Bus.open(None, n, "1", SITE, heartbeat_period_s=None, rendezvous=rendezvous)
             for n in names}
    try:
        port = int(rendezvous.rsplit(":", 1)[1])
        with socket.socket() as s, pytest.raises(OSError):
            s.bind(("127.0.0.1", port))  # one of them hosts it
        everyone = [(n, "1") for n in names]
        wait_for(lambda: all(b.alive(timeout_s=0.5) == sorted(everyone)
                             for b in buses.values()), what="all three to see each other")
        inbox = Inbox()
        buses["j2"].subscribe("sim.clock", inbox)
        until_received(buses["j1"], inbox, "sim.clock", clock())
        buses.pop("host").close()
        n = len(inbox.snapshot())
        until_received(buses["j1"], inbox, "sim.clock", clock(2.0), n=n + 1)
        buses["new"] = Bus.open(None, "new", "1", SITE, heartbeat_period_s=None,
                                rendezvous=rendezvous)
        wait_for(lambda: ("new", "1") in buses["j1"].alive(timeout_s=0.5),
                 what="the newcomer to reach the remaining processes", timeout_s=10.0)
        newbox = Inbox()
        buses["new"].subscribe("sim.clock", newbox)
        until_received(buses["j2"], newbox, "sim.clock", clock(3.0))
    finally:
        for b in buses.values():
            b.close()



def test_deployments_on_one_rendezvous_never_hear_each_other():
    """Two deployments with the same site, services and instance names on one rendezvous (two
    demos on one host): each hears only its own, on the wire its keys sit under its namespace,
    and the unnamed deployment hears neither."""
    rendezvous = f"tcp/127.0.0.1:{free_port()}"

    def join(deployment: str, service: str) -> Bus:
        return Bus.open(zenoh_config({"deployment": deployment}, rendezvous=rendezvous),
                        service, "a", SITE, heartbeat_period_s=None, rendezvous=rendezvous)

    buses = [join("one", "sim"), join("one", "guidance"), join("two", "sim"),
             join("two", "guidance"), join("", "guidance")]
    sim1, guid1, sim2, guid2, unnamed = buses
    try:
        wire: list[str] = []
        lock = threading.Lock()
        tap = zenoh.open(zenoh_config({"deployment": "", "mode": "client"},
                                      rendezvous=rendezvous))

        def on_wire(sample: zenoh.Sample) -> None:
            with lock:
                wire.append(str(sample.key_expr))

        tap_sub = tap.declare_subscriber("**", on_wire)
        boxes = {id(b): Inbox() for b in (guid1, guid2, unnamed)}
        for b in (guid1, guid2, unnamed):
            b.subscribe("trajectories", boxes[id(b)])
        until_received(sim1, boxes[id(guid1)], "trajectories", traj())
        until_received(sim2, boxes[id(guid2)], "trajectories", traj())
        n1, n2 = len(boxes[id(guid1)].snapshot()), len(boxes[id(guid2)].snapshot())
        for _ in range(5):
            sim1.publish("trajectories", traj())
        wait_for(lambda: len(boxes[id(guid1)].snapshot()) >= n1 + 5, what="deployment one")
        time.sleep(0.3)
        assert all(msg.source == "sim/a" for msg, _ in boxes[id(guid2)].snapshot())
        assert len(boxes[id(guid2)].snapshot()) == n2  # nothing of deployment one
        assert boxes[id(unnamed)].snapshot() == []
        assert ("sim", "a") in guid1.alive(timeout_s=0.5)
        assert unnamed.alive(service="sim", timeout_s=0.5) == []
        with lock:
            seen = set(wire)
        assert "deployment/one/" + topics.key("trajectories", site=SITE) in seen
        assert topics.key("trajectories", site=SITE) not in seen
        tap_sub.undeclare()
        tap.close()
    finally:
        for b in buses:
            b.close()


def test_the_deployment_comes_from_the_option_or_the_environment(monkeypatch):
    monkeypatch.delenv(busmod.DEPLOYMENT_ENV, raising=False)
    assert busmod.deployment_of(zenoh_config({})) == ""
    assert busmod.deployment_of(zenoh_config({"deployment": "d1"})) == "d1"
    monkeypatch.setenv(busmod.DEPLOYMENT_ENV, "d2")
    assert busmod.deployment_of(zenoh_config({})) == "d2"
    assert busmod.deployment_of(zenoh_config({"deployment": "d3"})) == "d3"
    with pytest.raises(ValueError, match="must not contain"):
        zenoh_config({"deployment": "a/b"})
    args = busmod.add_zenoh_args(argparse.ArgumentParser()).parse_args(["--deployment", "x"])
    assert busmod.deployment_of(zenoh_config(args)) == "x"


def test_only_the_named_publishers_of_a_topic_are_heard():
    """A bus given who may publish a topic drops (and counts) a message from anyone else; a
    topic it does not name stays open."""
    pa, pb = free_port(), free_port()
    rx = Bus(zenoh.open(loopback_config(pa)), "rsu_gateway", "1", SITE,
             heartbeat_period_s=None, publishers={"guidance": ["guidance/*"]})
    good = Bus.open(loopback_config(free_port(), [pa]), "guidance", "a", SITE,
                    heartbeat_period_s=None)
    evil = Bus.open(loopback_config(pb, [pa]), "intruder", "x", SITE, heartbeat_period_s=None)
    try:
        inbox, clocks = Inbox(), Inbox()
        rx.subscribe("guidance", inbox)
        rx.subscribe("sim.clock", clocks)
        g = m.Guidance(site=SITE, cycle=1, target_id=None, advice=[], inputs_stale=False)
        until_received(good, inbox, "guidance", g)
        until_received(evil, clocks, "sim.clock", clock())  # not named: open
        for _ in range(3):
            evil.publish("guidance", g)
        wait_for(lambda: rx.counters.get("unauthorised.guidance", 0) >= 3,
                 what="the intruder's guidance to be dropped")
        assert {msg.source for msg, _ in inbox.snapshot()} == {"guidance/a"}
    finally:
        for b in (rx, good, evil):
            b.close()


def test_publishers_from_the_environment_and_bad_lists(monkeypatch):
    monkeypatch.setenv(busmod.PUBLISHERS_ENV, json.dumps({"guidance": ["guidance/*"]}))
    assert busmod._publishers(None) == {"guidance": ("guidance/*",)}
    monkeypatch.delenv(busmod.PUBLISHERS_ENV)
    assert busmod._publishers(None) == {}
    with pytest.raises(ValueError, match="unknown topic 'guidnce'"):
        busmod._publishers({"guidnce": ["guidance/*"]})
    with pytest.raises(ValueError, match="list of 'service/instance'"):
        busmod._publishers({"guidance": "guidance/*"})
