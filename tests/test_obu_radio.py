"""The OBU radio over real UDP sockets on 127.0.0.1: the RSU radio and OBU clients end to end,
through a lossy forwarder, and under a flood. Every loop is bounded in iterations and time."""

from __future__ import annotations

import os
import random
import select
import socket
import threading
import time
from collections.abc import Callable

import pytest

from schemas.messages import ObuInstruction
from services.rsu_gateway import keys
from services.rsu_gateway import obu as obumod
from services.rsu_gateway import protocol as p
from services.rsu_gateway.obu import ObuClient, ObuConfig
from services.rsu_gateway.radio import RadioConfig, RsuRadio
from services.rsu_gateway.security import ObuSecurity

S = 1_000_000_000
FAST = RadioConfig(ack_timeout_s=0.15, obu_timeout_s=0.6, withdraw_retries=2)


@pytest.fixture
def store_dir(tmp_path):
    keys.provision(tmp_path / "keys", ["obu-1", "obu-2"], rsu_id="rsu1")
    return tmp_path / "keys"


@pytest.fixture
def closing():
    """Collects sockets and endpoints and closes them after the test, whatever happens."""
    things: list = []
    yield things.append
    for t in things:
        t.close()


def _key(store_dir, obu_id: str = "obu-1") -> keys.ObuKey:
    return keys.load_obu_key(keys.obu_key_path(store_dir, obu_id))


def _pump(ends: list, until: Callable[[], bool], timeout_s: float = 2.0,
          each: Callable[[], None] | None = None) -> bool:
    """Poll every endpoint until `until()` or the timeout (at most 5000 rounds)."""
    deadline = time.monotonic() + timeout_s
    for _ in range(5000):
        if until():
            return True
        if time.monotonic() > deadline:
            return False
        select.select([e.fileno() for e in ends], [], [], 0.002)
        for e in ends:
            e.poll()
        if each is not None:
            each()
    return until()


def _instruction(vehicle_id: str, speed_mps: float = 20.0, valid_s: float = 2.0,
                 withdraw: bool = False, accel_mps2: float = 0.8) -> ObuInstruction:
    now = time.time_ns()
    return ObuInstruction(t_ns=now, vehicle_id=vehicle_id, obu_id=vehicle_id,
                          speed_mps=speed_mps, accel_mps2=accel_mps2,
                          reason="no advice" if withdraw else "R2: gap behind m0.3",
                          valid_until_ns=now + int(valid_s * S), withdraw=withdraw)


def test_register_advise_ack_withdraw_and_expire(store_dir, closing):
    rsu = RsuRadio(keys.load_store(store_dir), config=FAST)
    closing(rsu)
    status = p.ObuStatus(part="r2", distance_m=30.0, speed_mps=17.5, heading_deg=90.0)
    cli = ObuClient(_key(store_dir), rsu.address, config=ObuConfig(heartbeat_s=0.1),
                    status=lambda: status)
    closing(cli)
    cli.register()
    assert _pump([rsu, cli], lambda: "obu-1" in rsu.obus and cli.last_heard_ns is not None)
    assert rsu.obus["obu-1"].addr == cli.address
    assert rsu.obus["obu-1"].status == status
    assert cli.advice().state == "none"  # the RSU answered: heard, no advice yet
    assert _pump([rsu, cli], lambda: rsu.counters.heartbeats >= 2)

    binding = {"r.7": "obu-1"}
    rep = rsu.send([_instruction("r.7", speed_mps=25.0)], binding, {"r.7": 180.0})
    assert rep.sent == 1
    assert _pump([rsu, cli], lambda: cli.advice().fresh and rsu.counters.acks >= 2)
    view = cli.advice()
    assert view.speed_mps == 25.0 and view.distance_to_merge_m == 180.0
    assert view.vehicle_id == "r.7"
    text = "\n".join(obumod.render(view, obu_id="obu-1", link_age_s=cli.link_age_s()))
    assert "90 km/h" in text and "ACCELERATE" in text and "merge in 180 m" in text

    rsu.send([_instruction("r.7", withdraw=True)], binding)
    assert _pump([rsu, cli], lambda: cli.advice().state == "none")
    assert _pump([rsu, cli], lambda: rsu.counters.acks >= 3)
    assert rsu.counters.sent_withdrawals == 1 and rsu.counters.losses == 0

    # short-lived advice, then the RSU goes silent: the OBU must stop showing it by itself
    short = _instruction("r.7", speed_mps=22.0, valid_s=0.3)
    rsu.send([short], binding)
    assert _pump([rsu, cli], lambda: cli.advice().fresh)
    assert _pump([cli], lambda: not cli.advice().fresh, timeout_s=1.0)
    t_stale_ns = time.time_ns()
    # stale from its valid_until on (the board reads the same clock), and not much later
    assert short.valid_until_ns <= t_stale_ns < short.valid_until_ns + S // 5
    view = cli.advice()
    assert view.state == "stale" and view.note == "advice expired"
    assert "km/h" not in "\n".join(obumod.render(view))
    assert rsu.counters.rejects == {} and cli.counters.rejects == {}


def test_advice_beyond_the_protocols_limits_arrives_clipped_and_counted(store_dir, closing):
    # The radio's hot path builds the datagram without the body's Struct and its checks: it
    # must clip what the protocol cannot carry itself, and the OBU must accept the result.
    rsu = RsuRadio(keys.load_store(store_dir), config=FAST)
    closing(rsu)
    cli = ObuClient(_key(store_dir), rsu.address, config=ObuConfig(heartbeat_s=0.1))
    closing(cli)
    cli.register()
    assert _pump([rsu, cli], lambda: "obu-1" in rsu.obus and cli.last_heard_ns is not None)
    now = time.time_ns()
    wild = ObuInstruction(t_ns=now, vehicle_id="r.9", obu_id="r.9", speed_mps=500.0,
                          accel_mps2=-40.0, reason="\U0001d11e" * 200,
                          valid_until_ns=now + 2 * S)
    rep = rsu.send([wild], {"r.9": "obu-1"}, {"r.9": -5.0})
    assert rep.sent == 1 and rsu.counters.clipped == 1
    assert _pump([rsu, cli], lambda: cli.advice().fresh)
    view = cli.advice()
    assert view.speed_mps < 500.0 and -40.0 < view.accel_mps2 < 0.0
    assert view.distance_to_merge_m is None  # a negative distance is unknown, not wrong
    assert 0 < len(view.reason.encode()) <= p.MAX_REASON_BYTES
    assert cli.counters.rejects == {}
    # and a re-registering OBU gets the same advice again, built from what was sent
    again = rsu.obus["obu-1"].last_advice()
    assert again is not None and again.speed_mps == view.speed_mps
    assert again.reason == view.reason


def test_vehicle_binding_is_the_callers(store_dir, closing):
    rsu = RsuRadio(keys.load_store(store_dir), config=FAST)
    closing(rsu)
    cli = ObuClient(_key(store_dir, "obu-2"), rsu.address)
    closing(cli)
    cli.register()
    assert _pump([rsu, cli], lambda: "obu-2" in rsu.obus)
    rep = rsu.send([_instruction("r.1"), _instruction("r.2"), _instruction("r.3"),
                    _instruction("x" * 40)],
                   {"r.2": "obu-2", "r.3": "obu-1", "x" * 40: "obu-2"})
    # r.1 has no OBU, obu-1 is not in range, a 40-byte vehicle id does not fit the protocol
    assert (rep.sent, rep.unbound, rep.unreachable, rep.unencodable) == (1, 1, 1, 1)
    assert _pump([rsu, cli], lambda: cli.advice().fresh)
    assert cli.advice().vehicle_id == "r.2"


def test_every_bad_datagram_is_rejected_and_counted(store_dir, closing):
    store = keys.load_store(store_dir)
    rsu = RsuRadio(store, config=FAST)
    closing(rsu)
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closing(rogue)
    now = time.time_ns()
    legit = ObuSecurity(store.keys["obu-1"])
    genuine = legit.seal(p.MsgType.REGISTRATION, p.ObuStatus(), now)[1]
    forged_key = keys.ObuKey(obu_id="obu-1", key_id=1, key=os.urandom(32), rsu_id="rsu1")
    ghost = keys.ObuKey(obu_id="ghost", key_id=1, key=os.urandom(32), rsu_id="rsu1")
    bad = {
        p.Reason.OVERSIZED: b"RG" + bytes(600),
        p.Reason.TRUNCATED: genuine[:-3],
        p.Reason.BAD_MAGIC: b"hello",
        p.Reason.BAD_TAG: ObuSecurity(forged_key).seal(p.MsgType.REGISTRATION, p.ObuStatus(),
                                                       now)[1],
        p.Reason.UNKNOWN_SENDER: ObuSecurity(ghost).seal(p.MsgType.REGISTRATION,
                                                         p.ObuStatus(), now)[1],
        p.Reason.STALE: legit.seal(p.MsgType.HEARTBEAT, p.ObuStatus(), now - 5 * S)[1],
        p.Reason.WRONG_DIRECTION: rsu.security.seal(p.MsgType.NO_ADVICE,
                                                    p.NoAdvice(obu_id="obu-1", issued_ns=now),
                                                    "obu-1", now)[1],
    }
    rogue.sendto(genuine, rsu.address)
    for data in bad.values():
        rogue.sendto(data, rsu.address)
    rogue.sendto(genuine, rsu.address)  # replayed
    want = {r.value: 1 for r in bad} | {p.Reason.REPLAY.value: 1}
    assert _pump([rsu], lambda: rsu.counters.datagrams_in == len(bad) + 2)
    assert rsu.counters.rejects == want
    assert rsu.counters.accepted == 1 and list(rsu.obus) == ["obu-1"]
    assert rsu.counters.as_dict()["radio.reject.bad_tag"] == 1


def test_vanished_obu_is_counted_lost_and_expires(store_dir, closing):
    # the OBU's expiry well after the last resend, so a slow machine does not reorder them
    rsu = RsuRadio(keys.load_store(store_dir), config=RadioConfig(
        ack_timeout_s=0.1, obu_timeout_s=1.0, withdraw_retries=2))
    closing(rsu)
    cli = ObuClient(_key(store_dir), rsu.address)
    cli.register()
    assert _pump([rsu, cli], lambda: "obu-1" in rsu.obus and cli.last_heard_ns is not None)
    cli.close()  # the vehicle drives out of range
    binding = {"r.7": "obu-1"}
    assert rsu.send([_instruction("r.7")], binding).sent == 1
    assert rsu.send([_instruction("r.7", withdraw=True)], binding).sent == 1
    # the instruction is lost; the withdrawal is lost and resent twice, each lost again
    assert _pump([rsu], lambda: rsu.counters.losses >= 4, timeout_s=1.5)
    assert rsu.counters.retransmissions == 2
    assert _pump([rsu], lambda: not rsu.obus, timeout_s=2.0)
    assert rsu.counters.expired_obus == 1 and rsu.counters.losses == 4
    assert rsu.send([_instruction("r.7")], binding).unreachable == 1


def test_returning_obu_registers_implicitly_and_gets_its_advice_again(store_dir, closing):
    rsu = RsuRadio(keys.load_store(store_dir), config=FAST)
    closing(rsu)
    cli = ObuClient(_key(store_dir), rsu.address)
    closing(cli)
    cli.register()
    assert _pump([rsu, cli], lambda: "obu-1" in rsu.obus)
    rsu.send([_instruction("r.7", speed_mps=21.0)], {"r.7": "obu-1"})
    assert _pump([rsu, cli], lambda: cli.advice().fresh)
    # the OBU restarts (new process, empty state) and registers again
    cli2 = ObuClient(_key(store_dir), rsu.address)
    closing(cli2)
    cli2.register()
    assert _pump([rsu, cli2], lambda: cli2.advice().fresh)
    assert cli2.advice().speed_mps == 21.0 and rsu.counters.sent_replies == 2
    # dropped from the table (silent too long), then a heartbeat: back without a registration
    del rsu.obus["obu-1"]
    cli2.maybe_heartbeat(time.time_ns() + 2 * S)
    assert _pump([rsu], lambda: "obu-1" in rsu.obus)
    assert rsu.counters.implicit_registrations == 1


class LossyShim:
    """A UDP forwarder between one OBU and the RSU that drops, duplicates and reorders
    (delays by a random amount) datagrams in both directions, from a seeded RNG."""

    def __init__(self, rsu_addr, seed: int, drop: float = 0.2, dup: float = 0.2,
                 max_delay_s: float = 0.05) -> None:
        self.rng = random.Random(seed)
        self.drop, self.dup, self.max_delay_s = drop, dup, max_delay_s
        self.rsu_addr = rsu_addr
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the OBU's side
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the RSU's side
        for s in (self.front, self.back):
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        self.obu_addr = None
        self.held: list[tuple[float, int, socket.socket, bytes, tuple]] = []
        self.n = 0
        self.stats = {"dropped": 0, "duplicated": 0, "reordered": 0}

    @property
    def address(self):
        return self.front.getsockname()

    def fileno(self) -> int:
        return self.front.fileno()

    def _take(self, sock, out, dest) -> None:
        for _ in range(100):
            try:
                data, addr = sock.recvfrom(4096)
            except BlockingIOError:
                return
            if sock is self.front:
                self.obu_addr = addr
            dest = self.rsu_addr if sock is self.front else self.obu_addr
            if dest is None or self.rng.random() < self.drop:
                self.stats["dropped"] += 1
                continue
            copies = 2 if self.rng.random() < self.dup else 1
            self.stats["duplicated"] += copies - 1
            for _ in range(copies):
                self.n += 1
                due = time.monotonic() + self.rng.uniform(0, self.max_delay_s)
                self.held.append((due, self.n, out, data, dest))

    def poll(self) -> None:
        self._take(self.front, self.back, None)
        self._take(self.back, self.front, None)
        now = time.monotonic()
        ready = sorted(h for h in self.held if h[0] <= now)
        self.held = [h for h in self.held if h[0] > now]
        last_n = 0
        for _, n, sock, data, dest in ready:
            if n < last_n:
                self.stats["reordered"] += 1
            last_n = max(last_n, n)
            sock.sendto(data, dest)

    def close(self) -> None:
        self.front.close()
        self.back.close()


@pytest.mark.parametrize("seed", [1, 2])
def test_lossy_radio_never_shows_stale_advice_as_fresh(store_dir, closing, seed):
    rsu = RsuRadio(keys.load_store(store_dir), config=FAST)
    closing(rsu)
    shim = LossyShim(rsu.address, seed)
    closing(shim)
    staleness_s = 0.25
    cli = ObuClient(_key(store_dir), shim.address,
                    config=ObuConfig(heartbeat_s=0.05, staleness_s=staleness_s))
    closing(cli)
    seen: dict[int, p.Instruction | p.NoAdvice] = {}
    applied: list[int] = []

    def on_message(rec, status):
        assert rec.header.seq not in seen, "a duplicate reached the OBU's state"
        seen[rec.header.seq] = rec.body
        if status != "superseded":
            applied.append(rec.header.seq)

    cli.on_message = on_message
    cli.register()
    assert _pump([rsu, shim, cli], lambda: "obu-1" in rsu.obus, timeout_s=2.0)
    binding = {"r.7": "obu-1"}
    speed_of_seq: dict[int, float] = {}
    checks = {"fresh": 0, "not fresh": 0}
    k = [0]
    next_send = [time.monotonic()]

    def check() -> None:
        now_ns = time.time_ns()
        v = cli.advice(now_ns)
        if v.fresh:
            checks["fresh"] += 1
            body = seen[v.seq]
            newest = max(seen)
            assert v.seq == newest, "an older instruction overwrote a newer one"
            assert isinstance(body, p.Instruction) and v.speed_mps == body.speed_mps
            assert now_ns < body.valid_until_ns and now_ns - body.issued_ns <= staleness_s * S
        else:
            checks["not fresh"] += 1
        # the RSU advises at 50 Hz for 1.5 s, every 10th is a withdrawal, each valid 0.12 s
        if time.monotonic() >= next_send[0] and k[0] < 75:
            k[0] += 1
            withdraw = k[0] % 10 == 0
            inst = _instruction("r.7", speed_mps=10.0 + k[0] * 0.1, valid_s=0.12,
                                withdraw=withdraw)
            if rsu.send([inst], binding).sent == 1:
                speed_of_seq[rsu.obus["obu-1"].last_seq] = inst.speed_mps
            next_send[0] += 0.02

    _pump([rsu, shim, cli], lambda: k[0] >= 75, timeout_s=4.0, each=check)
    # the RSU falls silent: whatever was shown must go stale or away by itself
    _pump([rsu, shim, cli], lambda: False, timeout_s=0.3, each=check)
    assert not cli.advice().fresh
    assert applied == sorted(applied) and len(set(applied)) == len(applied)
    # the shim did its job, and each kind of damage was seen and handled
    assert shim.stats["dropped"] > 5 and shim.stats["duplicated"] > 5
    assert shim.stats["reordered"] > 0
    assert cli.counters.rejects.get("replay", 0) > 0  # duplicates refused
    assert cli.counters.superseded > 0  # late older instructions not applied
    assert rsu.counters.losses > 0 and rsu.counters.acks > 0
    assert checks["fresh"] > 20 and checks["not fresh"] > 0
    # what was applied is what the RSU sent under that sequence number
    for seq in applied:
        body = seen[seq]
        if isinstance(body, p.Instruction) and seq in speed_of_seq:
            assert body.speed_mps == speed_of_seq[seq]


def test_flood_is_rate_limited_while_the_legitimate_obu_is_served(store_dir, closing):
    store = keys.load_store(store_dir)
    rsu = RsuRadio(store, config=RadioConfig(ack_timeout_s=0.3, source_rate_per_s=50,
                                             source_burst=50))
    closing(rsu)
    cli = ObuClient(_key(store_dir), rsu.address, config=ObuConfig(heartbeat_s=0.1))
    closing(cli)
    cli.register()
    assert _pump([rsu, cli], lambda: "obu-1" in rsu.obus)
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closing(rogue)
    rogue.bind(("127.0.0.1", 0))
    rogue.setblocking(False)
    forged_key = keys.ObuKey(obu_id="obu-1", key_id=1, key=os.urandom(32), rsu_id="rsu1")
    ghost = keys.ObuKey(obu_id="ghost", key_id=1, key=os.urandom(32), rsu_id="rsu1")
    forgers = [ObuSecurity(forged_key), ObuSecurity(ghost)]
    rng = random.Random(7)
    flood = {"sent": 0}
    served = {"sent": 0}
    next_send = [time.monotonic()]
    t_start = time.monotonic()

    def attack_and_serve() -> None:
        for _ in range(40):  # 40 per round: thousands per second
            kind = rng.randrange(3)
            if kind == 0:
                data = rng.randbytes(rng.randrange(1, 300))
            else:
                data = forgers[kind - 1].seal(p.MsgType.REGISTRATION, p.ObuStatus(),
                                              time.time_ns())[1]
            try:
                rogue.sendto(data, rsu.address)
                flood["sent"] += 1
            except BlockingIOError:
                break
        if time.monotonic() >= next_send[0]:
            rsu.send([_instruction("r.7", speed_mps=20.0 + served["sent"] % 5)],
                     {"r.7": "obu-1", "rogue-car": "ghost"})
            rsu.send([_instruction("rogue-car")], {"r.7": "obu-1", "rogue-car": "ghost"})
            served["sent"] += 1
            next_send[0] += 0.05

    _pump([rsu, cli], lambda: served["sent"] >= 20, timeout_s=3.0, each=attack_and_serve)
    _pump([rsu, cli], lambda: rsu.counters.acks >= served["sent"] + 1, timeout_s=0.5)
    elapsed_s = time.monotonic() - t_start
    c = rsu.counters
    limited = c.rejects.get("rate_limited_source", 0)
    # what got through the source bucket is at most its burst plus its rate over the run
    passed = c.rejects.get("bad_tag", 0) + c.rejects.get("unknown_sender", 0) + \
        c.rejects.get("bad_magic", 0) + c.rejects.get("truncated", 0) + \
        c.rejects.get("bad_length", 0) + c.rejects.get("oversized", 0)
    assert flood["sent"] > 1000
    assert limited > 0.8 * flood["sent"] - passed - 200  # the kernel may drop some itself
    assert passed <= 50 + 50 * elapsed_s + 5
    # the legitimate OBU was served throughout: all but a few acknowledged, advice fresh
    assert c.acks >= 0.9 * (served["sent"] + 1)
    assert cli.advice().fresh
    assert rsu.obus["obu-1"].addr == cli.address
    # the rogue made the gateway instruct no one: no datagram ever came back to it
    assert set(rsu.obus) == {"obu-1"} and c.unreachable == served["sent"]
    with pytest.raises(BlockingIOError):
        rogue.recvfrom(2048)


def test_per_obu_limit_is_spent_only_by_the_key_holder(store_dir, closing):
    store = keys.load_store(store_dir)
    rsu = RsuRadio(store, config=RadioConfig(obu_rate_per_s=0.1, obu_burst=5))
    closing(rsu)
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closing(rogue)
    forger = ObuSecurity(keys.ObuKey(obu_id="obu-1", key_id=1, key=os.urandom(32),
                                     rsu_id="rsu1"))
    for _ in range(30):  # forged in obu-1's name: refused on the tag, obu-1's budget untouched
        rogue.sendto(forger.seal(p.MsgType.HEARTBEAT, p.ObuStatus(), time.time_ns())[1],
                     rsu.address)
    assert _pump([rsu], lambda: rsu.counters.datagrams_in == 30)
    legit = ObuSecurity(store.keys["obu-1"])
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closing(sender)
    for _ in range(12):  # the real obu-1 misbehaving: its own budget is what limits it
        sender.sendto(legit.seal(p.MsgType.HEARTBEAT, p.ObuStatus(), time.time_ns())[1],
                      rsu.address)
    assert _pump([rsu], lambda: rsu.counters.datagrams_in == 42)
    assert rsu.counters.rejects["bad_tag"] == 30
    assert rsu.counters.accepted == 5 and rsu.counters.rejects["rate_limited_obu"] == 7


def test_obu_cli_once_shows_the_advice(store_dir, closing, capsys):
    rsu = RsuRadio(keys.load_store(store_dir), config=FAST)
    closing(rsu)
    result: dict[str, int] = {}
    argv = ["--obu", "obu-1", "--key", str(keys.obu_key_path(store_dir, "obu-1")),
            "--rsu", f"127.0.0.1:{rsu.address[1]}", "--once", "--wait-s", "2"]
    th = threading.Thread(target=lambda: result.setdefault("rc", obumod.main(argv)))
    th.start()
    try:
        assert _pump([rsu], lambda: "obu-1" in rsu.obus, timeout_s=2.0)
        rsu.send([_instruction("r.7", speed_mps=15.0, accel_mps2=-2.0)], {"r.7": "obu-1"})
        assert _pump([rsu], lambda: not th.is_alive(), timeout_s=3.0)
    finally:
        th.join(timeout=3.0)
    out = capsys.readouterr().out
    assert result["rc"] == 0
    assert "54 km/h" in out and "BRAKE" in out and "OBU obu-1" in out


def test_obu_cli_refuses_a_foreign_or_open_key_file(store_dir, capsys):
    path = keys.obu_key_path(store_dir, "obu-2")
    assert obumod.main(["--obu", "obu-1", "--key", str(path), "--rsu", "127.0.0.1:9",
                        "--once"]) == 2
    os.chmod(path, 0o644)
    assert obumod.main(["--obu", "obu-2", "--key", str(path), "--rsu", "127.0.0.1:9",
                        "--once"]) == 2
    assert "chmod 600" in capsys.readouterr().err
