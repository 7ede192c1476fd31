"""The OBU radio protocol without sockets: datagram format, authentication, replay and freshness,
rate limits, key provisioning, the OBU's advice state and its display."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.rsu_gateway import keys
from services.rsu_gateway import protocol as p
from services.rsu_gateway.keys import KeyStore, KeyStoreError, ObuKey
from services.rsu_gateway.obu import AdviceBoard, action, render
from services.rsu_gateway.security import (
    ObuSecurity,
    RateLimiter,
    ReplayWindow,
    RsuSecurity,
    SecurityConfig,
    TokenBucket,
)

ROOT = Path(__file__).resolve().parent.parent
NOW = 1_800_000_000_000_000_000
S = 1_000_000_000  # ns per s
KEY_1 = bytes(range(32))
KEY_2 = bytes(range(100, 132))
OBU_1 = ObuKey(obu_id="obu-1", key_id=1, key=KEY_1, rsu_id="rsu1")
OBU_2 = ObuKey(obu_id="obu-2", key_id=1, key=KEY_2, rsu_id="rsu1")
STORE = KeyStore(rsu_id="rsu1", keys={"obu-1": OBU_1, "obu-2": OBU_2})

FULL_STATUS = p.ObuStatus(part="r2", distance_m=42.5, x_m=-120.25, y_m=3.5, speed_mps=18.0,
                          heading_deg=271.5, pos_std_m=1.5, length_m=4.6)


def _instruction(obu_id: str = "obu-1", **kw) -> p.Instruction:
    base = dict(vehicle_id="r.12", obu_id=obu_id, speed_mps=19.5, accel_mps2=-0.75,
                reason="R2: gap behind m0.4", valid_until_ns=NOW + S, issued_ns=NOW - S // 10,
                distance_to_merge_m=140.0)
    return p.Instruction(**{**base, **kw})


def _rsu() -> RsuSecurity:
    return RsuSecurity(STORE)


def _uplink(mtype: p.MsgType, body, key: ObuKey = OBU_1, t_ns: int = NOW) -> bytes:
    return ObuSecurity(key).seal(mtype, body, t_ns)[1]


def _downlink(mtype: p.MsgType, body, obu_id: str = "obu-1", t_ns: int = NOW) -> bytes:
    return _rsu().seal(mtype, body, obu_id, t_ns)[1]


def _reason(exc: pytest.ExceptionInfo) -> p.Reason:
    return exc.value.reason


# ---------------------------------------------------------------------------------------------
# Format and round trips

UPLINK_SAMPLES = [
    (p.MsgType.REGISTRATION, FULL_STATUS),
    (p.MsgType.REGISTRATION, p.ObuStatus()),  # an OBU without positioning
    (p.MsgType.HEARTBEAT, FULL_STATUS),
    (p.MsgType.ACK, p.Ack(acked_seq=1_800_000_000_000_123, status="superseded")),
]
DOWNLINK_SAMPLES = [
    (p.MsgType.INSTRUCTION, _instruction()),
    (p.MsgType.INSTRUCTION, _instruction(distance_to_merge_m=None, reason="")),
    (p.MsgType.NO_ADVICE, p.NoAdvice(obu_id="obu-1", vehicle_id="r.12",
                                     reason="no advice: drive on your own", issued_ns=NOW)),
]


@pytest.mark.parametrize(("mtype", "body"), UPLINK_SAMPLES)
def test_uplink_round_trip(mtype, body):
    obu = ObuSecurity(OBU_1)
    seq, data = obu.seal(mtype, body, NOW)
    rec = _rsu().open(data, NOW + S // 100)
    assert rec.body == body
    h = rec.header
    assert (h.msg_type, h.sender_id, h.recipient_id, h.key_id, h.seq, h.t_ns) == (
        mtype, "obu-1", "rsu1", 1, seq, NOW)
    assert h.obu_id == "obu-1"


@pytest.mark.parametrize(("mtype", "body"), DOWNLINK_SAMPLES)
def test_downlink_round_trip(mtype, body):
    seq, data = _rsu().seal(mtype, body, "obu-1", NOW)
    rec = ObuSecurity(OBU_1).open(data, NOW)
    assert rec.body == body
    assert (rec.header.sender_id, rec.header.recipient_id, rec.header.seq) == (
        "rsu1", "obu-1", seq)
    assert rec.header.obu_id == "obu-1"


def test_datagram_layout():
    data = _uplink(p.MsgType.HEARTBEAT, FULL_STATUS)
    assert p.HEADER_BYTES == 58 and p.TAG_BYTES == 16
    assert data[:2] == b"RG" and data[2] == p.VERSION and data[3] == p.MsgType.HEARTBEAT
    body_len = int.from_bytes(data[4:6], "big")
    assert len(data) == p.HEADER_BYTES + body_len + p.TAG_BYTES
    body = msgpack.unpackb(data[p.HEADER_BYTES:p.HEADER_BYTES + body_len])
    assert body["speed_mps"] == 18.0 and body["part"] == "r2"  # a plain msgpack map


def test_sequence_numbers_start_at_the_clock_and_count_up():
    obu = ObuSecurity(OBU_1)
    seqs = [obu.seal(p.MsgType.HEARTBEAT, p.ObuStatus(), NOW + i * S)[0] for i in range(3)]
    assert seqs == [NOW // 1000, NOW // 1000 + 1, NOW // 1000 + 2]
    # a restarted OBU (a new object, later clock) starts above everything sent before
    assert ObuSecurity(OBU_1).seal(p.MsgType.HEARTBEAT, p.ObuStatus(), NOW + 5 * S)[0] > seqs[-1]


def test_largest_instruction_fits_the_datagram_limit():
    widest = _instruction(vehicle_id="\U0001d11e" * 8, obu_id="obu-1234567890ab",
                          reason="\U0001d11e" * 24, speed_mps=163.82, accel_mps2=-16.0,
                          valid_until_ns=p.I64_MAX, issued_ns=p.I64_MAX,
                          distance_to_merge_m=1e9)
    store = KeyStore(rsu_id="rsu-1234567890ab", keys={"obu-1234567890ab": ObuKey(
        obu_id="obu-1234567890ab", key_id=2**32 - 1, key=KEY_1, rsu_id="rsu-1234567890ab")})
    data = RsuSecurity(store).seal(p.MsgType.INSTRUCTION, widest, "obu-1234567890ab",
                                   p.I64_MAX)[1]
    assert len(data) <= p.MAX_DATAGRAM_BYTES


@pytest.mark.parametrize("kw", [
    dict(reason="x" * (p.MAX_REASON_BYTES + 1)),
    dict(vehicle_id="v" * (p.MAX_VEHICLE_ID_BYTES + 1)),
    dict(speed_mps=170.0), dict(speed_mps=-1.0), dict(accel_mps2=float("nan")),
    dict(accel_mps2=-17.0), dict(distance_to_merge_m=float("inf")), dict(obu_id="a/b"),
])
def test_invalid_bodies_are_refused_at_the_sender(kw):
    with pytest.raises(ValueError):
        p.encode_body(p.MsgType.INSTRUCTION, _instruction(**kw))


def test_clip_utf8_cuts_on_a_character_boundary():
    assert p.clip_utf8("abc", 5) == "abc"
    assert p.clip_utf8("é" * 10, 5) == "éé"
    assert len(p.clip_utf8("\U0001d11e" * 30, p.MAX_REASON_BYTES).encode()) <= p.MAX_REASON_BYTES


@pytest.mark.parametrize("bad", ["", "a" * 17, "-x", ".x", "a b", "a/b", "é", "a\0"])
def test_invalid_ids(bad):
    with pytest.raises(ValueError):
        p.check_obu_id(bad)


# ---------------------------------------------------------------------------------------------
# Authentication


def test_flipped_tag_bit_is_a_bad_tag():
    data = bytearray(_uplink(p.MsgType.HEARTBEAT, FULL_STATUS))
    data[-1] ^= 0x01
    with pytest.raises(p.ProtocolError) as e:
        _rsu().open(bytes(data), NOW)
    assert _reason(e) is p.Reason.BAD_TAG


def test_wrong_key_and_another_obus_key_are_bad_tags():
    forger = ObuKey(obu_id="obu-1", key_id=1, key=os.urandom(32), rsu_id="rsu1")
    as_obu_2 = ObuKey(obu_id="obu-1", key_id=1, key=KEY_2, rsu_id="rsu1")  # obu-2 posing
    for key in (forger, as_obu_2):
        with pytest.raises(p.ProtocolError) as e:
            _rsu().open(_uplink(p.MsgType.REGISTRATION, p.ObuStatus(), key=key), NOW)
        assert _reason(e) is p.Reason.BAD_TAG


def test_obu_accepts_only_its_own_instructions_signed_with_its_key():
    obu_1 = ObuSecurity(OBU_1)
    # addressed to obu-2: dropped before any MAC is computed
    with pytest.raises(p.ProtocolError) as e:
        obu_1.open(_downlink(p.MsgType.INSTRUCTION, _instruction("obu-2"), "obu-2"), NOW)
    assert _reason(e) is p.Reason.NOT_FOR_US
    # addressed to obu-1 but signed with obu-2's key (someone holding obu-2's key)
    keys_2 = p.link_keys(KEY_2)
    forged = p.seal(p.MsgType.INSTRUCTION, _instruction("obu-1"), sender_id="rsu1",
                    recipient_id="obu-1", key_id=1, seq=5, t_ns=NOW, key=keys_2.downlink)
    with pytest.raises(p.ProtocolError) as e:
        obu_1.open(forged, NOW)
    assert _reason(e) is p.Reason.BAD_TAG
    # signed with obu-1's uplink key (a reflected OBU key use): the direction keys differ
    keys_1 = p.link_keys(KEY_1)
    reflected = p.seal(p.MsgType.INSTRUCTION, _instruction("obu-1"), sender_id="rsu1",
                       recipient_id="obu-1", key_id=1, seq=5, t_ns=NOW, key=keys_1.uplink)
    with pytest.raises(p.ProtocolError) as e:
        obu_1.open(reflected, NOW)
    assert _reason(e) is p.Reason.BAD_TAG
    # from a different "RSU"
    other = KeyStore(rsu_id="rsu9", keys={"obu-1": OBU_1})
    with pytest.raises(p.ProtocolError) as e:
        obu_1.open(RsuSecurity(other).seal(p.MsgType.INSTRUCTION, _instruction(), "obu-1",
                                           NOW)[1], NOW)
    assert _reason(e) is p.Reason.UNKNOWN_SENDER


def test_direction_unknown_sender_key_id_and_recipient():
    rsu, obu = _rsu(), ObuSecurity(OBU_1)
    cases = [
        (rsu, _downlink(p.MsgType.INSTRUCTION, _instruction()), p.Reason.WRONG_DIRECTION),
        (obu, _uplink(p.MsgType.HEARTBEAT, p.ObuStatus()), p.Reason.WRONG_DIRECTION),
        (rsu, _uplink(p.MsgType.HEARTBEAT, p.ObuStatus(),
                      key=ObuKey(obu_id="ghost", key_id=1, key=KEY_1, rsu_id="rsu1")),
         p.Reason.UNKNOWN_SENDER),
        (rsu, _uplink(p.MsgType.HEARTBEAT, p.ObuStatus(),
                      key=ObuKey(obu_id="obu-1", key_id=7, key=KEY_1, rsu_id="rsu1")),
         p.Reason.UNKNOWN_KEY),
        (rsu, _uplink(p.MsgType.HEARTBEAT, p.ObuStatus(),
                      key=ObuKey(obu_id="obu-1", key_id=1, key=KEY_1, rsu_id="rsu2")),
         p.Reason.NOT_FOR_US),
    ]
    for end, data, reason in cases:
        with pytest.raises(p.ProtocolError) as e:
            end.open(data, NOW)
        assert _reason(e) is reason


def test_authentic_but_malformed_bodies():
    k = p.link_keys(KEY_1)
    head = dict(sender_id="rsu1", recipient_id="obu-1", key_id=1, t_ns=NOW, key=k.downlink)
    not_msgpack = p.pack(p.MsgType.INSTRUCTION, b"\xc1", seq=1, **head)
    wrong_types = p.pack(p.MsgType.INSTRUCTION, msgpack.packb({"speed_mps": "fast"}), seq=2,
                         **head)
    other_obu = p.pack(p.MsgType.INSTRUCTION,
                       p.encode_body(p.MsgType.INSTRUCTION, _instruction("obu-2")), seq=3,
                       **head)
    obu = ObuSecurity(OBU_1)
    for data, reason in [(not_msgpack, p.Reason.BAD_BODY), (wrong_types, p.Reason.BAD_BODY),
                         (other_obu, p.Reason.MISMATCH)]:
        with pytest.raises(p.ProtocolError) as e:
            obu.open(data, NOW)
        assert _reason(e) is reason


def test_unknown_body_fields_are_ignored():
    """Additive evolution: a newer RSU may add fields."""
    k = p.link_keys(KEY_1)
    fields = msgpack.unpackb(p.encode_body(p.MsgType.INSTRUCTION, _instruction()))
    data = p.pack(p.MsgType.INSTRUCTION, msgpack.packb({**fields, "lane_hint": 1}),
                  sender_id="rsu1", recipient_id="obu-1", key_id=1, seq=1, t_ns=NOW,
                  key=k.downlink)
    assert ObuSecurity(OBU_1).open(data, NOW).body == _instruction()


# ---------------------------------------------------------------------------------------------
# Structural rejects


def _valid() -> bytes:
    return _uplink(p.MsgType.HEARTBEAT, FULL_STATUS)


def _with_byte(data: bytes, i: int, value: int) -> bytes:
    out = bytearray(data)
    out[i] = value
    return bytes(out)


STRUCTURAL = [
    ("oversized", lambda: b"RG" + bytes(p.MAX_DATAGRAM_BYTES - 1), p.Reason.OVERSIZED),
    ("oversized junk", lambda: os.urandom(1500), p.Reason.OVERSIZED),
    ("empty", lambda: b"", p.Reason.BAD_MAGIC),
    ("bad magic", lambda: b"XX" + _valid()[2:], p.Reason.BAD_MAGIC),
    ("header only", lambda: _valid()[:p.HEADER_BYTES], p.Reason.TRUNCATED),
    ("one byte short", lambda: _valid()[:-1], p.Reason.TRUNCATED),
    ("trailing byte", lambda: _valid() + b"\0", p.Reason.BAD_LENGTH),
    ("version 2", lambda: _with_byte(_valid(), 2, 2), p.Reason.BAD_VERSION),
    ("type 0x7f", lambda: _with_byte(_valid(), 3, 0x7F), p.Reason.UNKNOWN_TYPE),
    ("sender not ascii", lambda: _with_byte(_valid(), 6, 0xFF), p.Reason.BAD_HEADER),
    ("sender with a hole", lambda: _with_byte(_valid(), 7, 0), p.Reason.BAD_HEADER),
]


@pytest.mark.parametrize(("name", "make", "reason"), STRUCTURAL, ids=[s[0] for s in STRUCTURAL])
def test_structural_rejects(name, make, reason):
    with pytest.raises(p.ProtocolError) as e:
        _rsu().open(make(), NOW)
    assert _reason(e) is reason


# ---------------------------------------------------------------------------------------------
# Replay and freshness


def test_replayed_datagram_is_refused():
    rsu, obu = _rsu(), ObuSecurity(OBU_1)
    first = obu.seal(p.MsgType.HEARTBEAT, p.ObuStatus(), NOW)[1]
    rsu.open(first, NOW)
    with pytest.raises(p.ProtocolError) as e:
        rsu.open(first, NOW + S // 2)
    assert _reason(e) is p.Reason.REPLAY


def test_reordered_datagrams_within_the_window_are_accepted_once():
    rsu, obu = _rsu(), ObuSecurity(OBU_1)
    sent = [obu.seal(p.MsgType.HEARTBEAT, p.ObuStatus(), NOW)[1] for _ in range(70)]
    rsu.open(sent[69], NOW)
    rsu.open(sent[10], NOW)  # 59 behind: within the 64 window
    with pytest.raises(p.ProtocolError) as e:
        rsu.open(sent[10], NOW)
    assert _reason(e) is p.Reason.REPLAY
    with pytest.raises(p.ProtocolError) as e:
        rsu.open(sent[5], NOW)  # 64 behind
    assert _reason(e) is p.Reason.TOO_OLD


@pytest.mark.parametrize(("offset_ns", "reason"), [
    (-2 * S - 1, p.Reason.STALE), (-10 * S, p.Reason.STALE),
    (2 * S + 1, p.Reason.FUTURE), (3600 * S, p.Reason.FUTURE),
    (-2 * S, None), (int(1.9 * S), None),
])
def test_timestamp_must_be_within_the_clock_skew(offset_ns, reason):
    data = _uplink(p.MsgType.HEARTBEAT, p.ObuStatus(), t_ns=NOW + offset_ns)
    if reason is None:
        _rsu().open(data, NOW)
        return
    with pytest.raises(p.ProtocolError) as e:
        _rsu().open(data, NOW)
    assert _reason(e) is reason


def test_a_stale_datagram_does_not_consume_its_sequence_number():
    """Only datagrams that pass every check move the window: a forged or stale one cannot be
    used to make the receiver refuse the genuine datagram with that number later."""
    rsu, obu = _rsu(), ObuSecurity(OBU_1)
    data = obu.seal(p.MsgType.HEARTBEAT, p.ObuStatus(), NOW)[1]
    with pytest.raises(p.ProtocolError):
        rsu.open(data, NOW + 3 * S)
    rsu.open(data, NOW + S)  # still accepted when it is fresh


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(0, 200), max_size=200), st.integers(1, 70))
def test_replay_window_against_a_model(seqs, size):
    win, accepted, highest = ReplayWindow(size), set(), None
    for s in seqs:
        want_ok = s not in accepted and (highest is None or s > highest - size)
        got = win.check(s)
        assert (got is None) == want_ok, (s, highest)
        if got is None:
            win.commit(s)
            accepted.add(s)
            highest = s if highest is None else max(highest, s)


# ---------------------------------------------------------------------------------------------
# Fuzzing: nothing but the protocol's own error, and nothing accepted that was changed

VALID_UP = [_uplink(t, b) for t, b in UPLINK_SAMPLES]
VALID_DOWN = [_downlink(t, b) for t, b in DOWNLINK_SAMPLES]


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=700))
def test_random_bytes_only_raise_protocol_errors(data):
    for end in (_rsu(), ObuSecurity(OBU_1)):
        with pytest.raises(p.ProtocolError) as e:
            end.open(data, NOW)
        assert isinstance(e.value.reason, p.Reason)


_mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10_000), st.integers(1, 255)),
    st.tuples(st.just("set"), st.integers(0, 10_000), st.integers(0, 255)),
    st.tuples(st.just("cut"), st.integers(0, 10_000), st.just(0)),
    st.tuples(st.just("insert"), st.integers(0, 10_000), st.integers(0, 255)),
    st.tuples(st.just("delete"), st.integers(0, 10_000), st.just(0)),
    st.tuples(st.just("append"), st.integers(0, 600), st.integers(0, 255)),
)


def _mutate(data: bytes, ops) -> bytes:
    out = bytearray(data)
    for op, pos, val in ops:
        i = pos % (len(out) + 1)
        if op == "flip" and out:
            out[i % len(out)] ^= val
        elif op == "set" and out:
            out[i % len(out)] = val
        elif op == "cut":
            del out[i:]
        elif op == "insert":
            out.insert(i, val)
        elif op == "delete" and out:
            del out[i % len(out)]
        elif op == "append":
            out += bytes([val]) * pos
    return bytes(out)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(range(len(VALID_UP) + len(VALID_DOWN))),
       st.lists(_mutation, min_size=1, max_size=4))
def test_mutated_datagrams_are_refused_unless_unchanged(which, ops):
    if which < len(VALID_UP):
        original, end = VALID_UP[which], _rsu()
    else:
        original, end = VALID_DOWN[which - len(VALID_UP)], ObuSecurity(OBU_1)
    mutated = _mutate(original, ops)
    if mutated == original:
        end.open(mutated, NOW)  # a "mutation" that changed nothing is the valid datagram
        return
    with pytest.raises(p.ProtocolError) as e:
        end.open(mutated, NOW)
    assert isinstance(e.value.reason, p.Reason)


# ---------------------------------------------------------------------------------------------
# Rate limits


def test_token_bucket_allows_its_burst_then_its_rate():
    b = TokenBucket(rate_per_s=10.0, burst=5, now_ns=NOW)
    assert [b.take(NOW) for _ in range(7)] == [True] * 5 + [False] * 2
    assert b.take(NOW + S // 10)  # one token per 100 ms
    assert not b.take(NOW + S // 10)
    assert sum(b.take(NOW + 10 * S) for _ in range(20)) == 5  # refills to the burst, no more


def test_rate_limiter_keeps_buckets_apart_and_bounded():
    rl = RateLimiter(rate_per_s=1.0, burst=2, max_keys=100)
    assert [rl.allow("a", NOW) for _ in range(3)] == [True, True, False]
    assert rl.allow("b", NOW)  # another source is not affected
    for i in range(1000):
        rl.allow(("10.0.0.1", i), NOW)
    assert len(rl) == 100


def test_security_config_is_validated():
    with pytest.raises(ValueError):
        SecurityConfig(max_skew_s=0)
    with pytest.raises(ValueError):
        SecurityConfig(replay_window=0)


# ---------------------------------------------------------------------------------------------
# Keys


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_provision_writes_private_files(tmp_path):
    store_dir = tmp_path / "keys"
    written = keys.provision(store_dir, ["obu-1", "obu-2"], rsu_id="rsu7")
    assert _mode(store_dir) == 0o700 and _mode(store_dir / "obu") == 0o700
    assert all(_mode(f) == 0o600 for f in written) and len(written) == 3
    store = keys.load_store(store_dir)
    assert store.rsu_id == "rsu7" and set(store.keys) == {"obu-1", "obu-2"}
    k1 = keys.load_obu_key(keys.obu_key_path(store_dir, "obu-1"))
    assert k1 == store.keys["obu-1"] and len(k1.key) == 32 and k1.rsu_id == "rsu7"
    assert k1.key != store.keys["obu-2"].key
    assert "key=" not in repr(k1)  # keys stay out of logs


def test_provision_refuses_to_overwrite_without_force(tmp_path):
    keys.provision(tmp_path / "k", ["obu-1"])
    before = keys.load_store(tmp_path / "k").keys["obu-1"]
    with pytest.raises(KeyStoreError, match="--force"):
        keys.provision(tmp_path / "k", ["obu-2", "obu-1"])
    assert set(keys.load_store(tmp_path / "k").keys) == {"obu-1"}  # nothing written
    keys.provision(tmp_path / "k", ["obu-2"])  # adding another OBU is fine
    after = keys.provision(tmp_path / "k", ["obu-1"], force=True)
    new = keys.load_store(tmp_path / "k").keys["obu-1"]
    assert new.key != before.key and new.key_id == before.key_id + 1
    assert set(keys.load_store(tmp_path / "k").keys) == {"obu-1", "obu-2"}
    assert keys.obu_key_path(tmp_path / "k", "obu-1") in after
    # the vehicle still holding the old key is refused as such, not as a forger
    old_store = KeyStore(rsu_id="rsu1", keys={"obu-1": before})
    data = ObuSecurity(before).seal(p.MsgType.HEARTBEAT, p.ObuStatus(), NOW)[1]
    RsuSecurity(old_store).open(data, NOW)
    with pytest.raises(p.ProtocolError) as e:
        RsuSecurity(keys.load_store(tmp_path / "k")).open(data, NOW)
    assert _reason(e) is p.Reason.UNKNOWN_KEY


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o644])
def test_loader_refuses_key_files_others_can_access(tmp_path, mode):
    keys.provision(tmp_path / "k", ["obu-1"])
    path = keys.obu_key_path(tmp_path / "k", "obu-1")
    os.chmod(path, mode)
    with pytest.raises(KeyStoreError, match="chmod 600"):
        keys.load_obu_key(path)
    os.chmod(keys.store_path(tmp_path / "k"), mode)
    with pytest.raises(KeyStoreError, match="group or others"):
        keys.load_store(tmp_path / "k")


def test_loader_refuses_broken_files(tmp_path):
    path = tmp_path / "x.key"
    for content in ["not json", json.dumps({"format": 1, "obu_id": "a", "rsu_id": "r",
                                            "key_id": 1, "key": "abcd"}), json.dumps([1])]:
        path.write_text(content)
        os.chmod(path, 0o600)
        with pytest.raises(KeyStoreError):
            keys.load_obu_key(path)
    with pytest.raises(KeyStoreError, match="does not exist"):
        keys.load_obu_key(tmp_path / "missing.key")
    with pytest.raises(KeyStoreError, match="invalid id"):
        keys.provision(tmp_path / "k", ["../evil"])


def test_keys_cli(tmp_path):
    store = tmp_path / "store"
    cmd = [sys.executable, "-m", "services.rsu_gateway.keys"]
    res = subprocess.run(cmd + ["provision", "--obu", "obu-1", "--obu", "obu-2", "--store",
                                str(store)], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert "obu/obu-1.key" in res.stdout
    assert _mode(keys.obu_key_path(store, "obu-2")) == 0o600
    assert keys.main(["provision", "--obu", "obu-1", "--store", str(store)]) == 1
    assert keys.main(["provision", "--obu", "obu-1", "--store", str(store), "--force"]) == 0
    assert keys.main(["show", "--store", str(store)]) == 0


# ---------------------------------------------------------------------------------------------
# The OBU's advice and its display


def test_advice_is_fresh_then_stale_at_valid_until():
    board = AdviceBoard(staleness_s=2.5)
    assert board.view(NOW).state == "none"
    assert board.on_instruction(10, _instruction(valid_until_ns=NOW + S), NOW) == "applied"
    v = board.view(NOW + S // 2)
    assert v.fresh and v.speed_mps == 19.5 and v.distance_to_merge_m == 140.0
    assert v.age_s == pytest.approx(0.6)  # from issued_ns, 0.1 s before NOW
    assert board.view(NOW + S).state == "stale"


def test_advice_is_stale_when_too_old_even_if_valid():
    board = AdviceBoard(staleness_s=1.0)
    board.on_instruction(10, _instruction(valid_until_ns=NOW + 60 * S), NOW)
    assert board.view(NOW + S // 2).fresh
    v = board.view(NOW + 2 * S)
    assert v.state == "stale" and v.note == "advice too old"


def test_withdrawal_clears_at_once_and_order_is_kept():
    board = AdviceBoard()
    board.on_instruction(10, _instruction(), NOW)
    wd = p.NoAdvice(obu_id="obu-1", reason="left guidance", issued_ns=NOW)
    assert board.on_no_advice(11, wd, NOW) == "applied"
    v = board.view(NOW)
    assert v.state == "none" and v.note == "left guidance"
    # an older instruction arriving late does not bring advice back
    assert board.on_instruction(9, _instruction(speed_mps=30.0), NOW) == "superseded"
    assert board.view(NOW).state == "none"
    assert board.on_instruction(12, _instruction(speed_mps=25.0), NOW) == "applied"
    assert board.view(NOW).speed_mps == 25.0
    assert board.on_instruction(11, _instruction(speed_mps=5.0), NOW) == "superseded"
    assert board.view(NOW).speed_mps == 25.0


def test_expired_on_arrival_is_stale_and_blocks_older_advice():
    board = AdviceBoard()
    board.on_instruction(10, _instruction(valid_until_ns=NOW + 5 * S), NOW)
    assert board.on_instruction(11, _instruction(valid_until_ns=NOW - 1), NOW) == "expired"
    assert board.view(NOW).state == "stale"
    assert board.on_instruction(10 - 1, _instruction(), NOW) == "superseded"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 40), st.integers(-3 * S, 3 * S),
                          st.integers(0, 4 * S), st.integers(0, S // 2), st.booleans()),
                max_size=40))
def test_board_never_shows_stale_advice_as_fresh(events):
    """Whatever arrives in whatever order: fresh means valid, young and the newest."""
    board = AdviceBoard(staleness_s=2.0)
    now, newest = NOW, None
    for seq, valid_off, issued_back, dt, withdraw in events:
        now += dt
        if withdraw:
            board.on_no_advice(seq, p.NoAdvice(obu_id="obu-1", issued_ns=now), now)
        else:
            body = _instruction(valid_until_ns=now + valid_off, issued_ns=now - issued_back,
                                speed_mps=float(seq))
            board.on_instruction(seq, body, now)
        if newest is None or seq > newest[0]:
            newest = (seq, None if withdraw else body, now)
        for later in (now, now + S // 3, now + 3 * S):
            v = board.view(later)
            if v.fresh:
                seq_n, body_n, recv_n = newest
                assert body_n is not None and v.seq == seq_n and v.speed_mps == body_n.speed_mps
                assert later < body_n.valid_until_ns
                assert later - body_n.issued_ns <= 2 * S and later - recv_n <= 2 * S


@pytest.mark.parametrize(("accel", "word"), [(0.8, "ACCELERATE"), (0.2, "HOLD SPEED"),
                                             (-0.29, "HOLD SPEED"), (-1.5, "BRAKE")])
def test_display_action_has_a_dead_band(accel, word):
    assert action(accel) == word
    board = AdviceBoard()
    board.on_instruction(1, _instruction(accel_mps2=accel, speed_mps=20.0), NOW)
    text = "\n".join(render(board.view(NOW), obu_id="obu-1", link_age_s=0.2))
    assert word in text and "72 km/h" in text and "merge in 140 m" in text
    assert "0.1 s old" in text and "RSU heard 0.2 s ago" in text


def test_display_of_stale_advice_shows_no_speed():
    board = AdviceBoard()
    board.on_instruction(1, _instruction(speed_mps=20.0, valid_until_ns=NOW + S), NOW)
    text = "\n".join(render(board.view(NOW + 2 * S), obu_id="obu-1", link_age_s=None))
    assert "NO ADVICE" in text and "km/h" not in text and "expired" in text
    assert "RSU not heard" in text
    board2 = AdviceBoard()
    board2.on_instruction(1, _instruction(distance_to_merge_m=None), NOW)
    assert "merge distance unknown" in "\n".join(render(board2.view(NOW)))


@settings(max_examples=300, deadline=None)
@given(vehicle_id=st.text(min_size=1, max_size=8), reason=st.text(max_size=30),
       speed=st.one_of(st.floats(0, 80), st.integers(0, 80)),
       accel=st.floats(-10, 10), valid=st.integers(1, p.I64_MAX),
       issued=st.integers(1, p.I64_MAX),
       dist=st.one_of(st.none(), st.floats(0, 1e9), st.integers(0, 10_000)))
def test_instruction_bytes_are_the_structs_encoding(vehicle_id, reason, speed, accel, valid,
                                                     issued, dist):
    # The radio's hot path encodes advice without building the Struct: it must write exactly
    # the bytes the Struct's encoding writes, defaults omitted included.
    body = p.Instruction(vehicle_id=vehicle_id, obu_id="obu-1", speed_mps=speed,
                         accel_mps2=accel, reason=reason, valid_until_ns=valid,
                         issued_ns=issued, distance_to_merge_m=dist)
    fast = p.instruction_bytes(vehicle_id, "obu-1", speed, accel, reason, valid, issued, dist)
    assert fast == p.encode_body(p.MsgType.INSTRUCTION, body, check=False)


def test_link_sealer_packs_what_pack_packs():
    key = bytes(range(32))
    sealer = p.LinkSealer("rsu-1", "obu-1", 7, key)
    body = p.encode_body(p.MsgType.INSTRUCTION, _instruction())
    for seq, t in ((1, NOW), (2**40, NOW + 1), (p.I64_MAX, p.I64_MAX)):
        assert sealer.pack(p.MsgType.INSTRUCTION, body, seq, t) == p.pack(
            p.MsgType.INSTRUCTION, body, sender_id="rsu-1", recipient_id="obu-1", key_id=7,
            seq=seq, t_ns=t, key=key)
    with pytest.raises(ValueError, match="out of range"):
        sealer.pack(p.MsgType.INSTRUCTION, body, -1, NOW)
    with pytest.raises(ValueError, match="does not fit"):
        sealer.pack(p.MsgType.INSTRUCTION, bytes(p.MAX_BODY_BYTES + 1), 1, NOW)
