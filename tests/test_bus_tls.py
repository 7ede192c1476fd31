"""The bus across hosts secured by Zenoh (rampguide/bustls.py), on loopback with certificates
made in the test: mutual TLS keeps out a session without this CA's certificate, and the
router's access control lets each identity publish only its own topics."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from rampguide import bustls
from rampguide.bus import Bus, zenoh_config
from schemas import messages as m
from tests.procs import Inbox, free_port
from tests.procs import expect as wait_for

SITE = "t1"


@pytest.fixture
def tls_bus(tmp_path):
    port = free_port()
    d = tmp_path / "bus"
    bustls.make(d, f"tls/127.0.0.1:{port}", {"twin": ["trajectories"],
                                               "guidance": ["guidance", "control"],
                                               "viewer": []})
    router = zenoh.open(zenoh.Config.from_file(str(d / "router.json5")))
    buses: list[Bus] = []

    def join(identity: str, service: str, **kw: object) -> Bus:
        b = Bus.open(zenoh_config({"zenoh_config": str(d / f"{identity}.json5")}), service,
                     "1", SITE, **kw)  # type: ignore[arg-type]
        buses.append(b)
        return b

    yield d, join
    for b in buses:
        b.close()
    router.close()


def test_each_identity_publishes_only_its_own_topics(tls_bus):
    d, join = tls_bus
    twin = join("twin", "twin", heartbeat_period_s=None)
    guidance = join("guidance", "guidance", heartbeat_period_s=None)
    viewer = join("viewer", "viewer", heartbeat_period_s=0.1)
    traj, adv, beats = Inbox(), Inbox(), Inbox()
    guidance.subscribe("trajectories", traj)
    twin.subscribe("guidance", adv)
    twin.subscribe("health", beats, service="viewer", instance="1")
    scene = m.Trajectories(site=SITE, trajectories=[])
    wait_for(lambda: traj.snapshot(), poke=lambda: twin.publish("trajectories", scene),
             what="the twin's trajectories through the router")
    g = m.Guidance(site=SITE, cycle=1, target_id=None, advice=[], inputs_stale=False)
    wait_for(lambda: adv.snapshot(), poke=lambda: guidance.publish("guidance", g),
             what="guidance's advice through the router")
    wait_for(lambda: beats.snapshot(), what="the viewer's heartbeat (everyone may send one)")
    n = len(adv.snapshot())
    for _ in range(20):
        viewer.publish("guidance", g)  # not its topic: the router drops it
        viewer.publish("trajectories", scene)
        time.sleep(0.01)
    guidance.publish("guidance", g)
    wait_for(lambda: len(adv.snapshot()) > n, what="guidance's next advice")
    time.sleep(0.3)
    assert {msg.source for msg, _ in adv.snapshot()} == {"guidance/1"}
    assert {msg.source for msg, _ in traj.snapshot()} == {"twin/1"}


def test_a_session_without_this_cas_certificate_cannot_connect(tls_bus, tmp_path):
    d, join = tls_bus
    join("twin", "twin", heartbeat_period_s=None)  # the router is up and takes its clients
    plain = json.loads((d / "viewer.json5").read_text())
    plain["transport"]["link"]["tls"] = {"root_ca_certificate": str(d / "ca.pem")}
    (tmp_path / "nocert.json5").write_text(json.dumps(plain))
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(zenoh.Config.from_file(str(tmp_path / "nocert.json5")))
    other = tmp_path / "other"
    bustls.make(other, plain["connect"]["endpoints"][0], {"viewer": []})
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(zenoh.Config.from_file(str(other / "viewer.json5")))


def test_bad_identities_and_endpoints_are_refused(tmp_path):
    with pytest.raises(ValueError, match="TLS endpoint"):
        bustls.make(tmp_path / "a", "tcp/127.0.0.1:7447", {"twin": []})
    with pytest.raises(ValueError, match="unknown topic 'guidnce'"):
        bustls.make(tmp_path / "b", "tls/127.0.0.1:7447", {"twin": ["guidnce"]})
    with pytest.raises(ValueError, match="taken by the CA or the router"):
        bustls.make(tmp_path / "c", "tls/127.0.0.1:7447", {"router": []})
    assert not (tmp_path / "b").exists()


def test_private_keys_are_for_their_owner_only(tmp_path):
    d = tmp_path / "bus"
    bustls.make(d, "tls/127.0.0.1:7447", {"twin": ["trajectories"]})
    assert (d.stat().st_mode & 0o777) == 0o700
    for key in d.glob("*.key"):
        assert (key.stat().st_mode & 0o077) == 0, key


def test_a_router_on_every_interface_needs_the_address_clients_connect_to(tmp_path):
    with pytest.raises(ValueError, match="--router-host"):
        bustls.make(tmp_path / "a", "tls/0.0.0.0:7447", {"twin": []})
    bustls.make(tmp_path / "b", "tls/0.0.0.0:7447", {"twin": []}, router_hosts=["10.0.0.5"])
    client = json.loads((tmp_path / "b" / "twin.json5").read_text())
    assert client["connect"]["endpoints"] == ["tls/10.0.0.5:7447"]
