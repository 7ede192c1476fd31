"""The OBU radio protocol: the datagrams between the RSU and the vehicles' on-board units (OBUs).

Pure: no sockets and no clock; every time is passed in. The format is documented in
docs/OBU_PROTOCOL.md; this module is its one implementation, so the RSU radio, the OBU client,
the tests and the benchmark all pack and parse the same bytes.

A datagram is a fixed binary header, a msgpack body and a truncated HMAC-SHA256 tag:

    header (58 bytes, network byte order)   body (msgpack map)   tag (16 bytes)

The tag covers header and body, so nothing in a datagram can be changed without the key of the
OBU at the other end of the link. Parsing checks, cheapest first, everything that can be
checked without a key (size, magic, version, type, declared length, ids); the caller then picks
the key by the ids in the header and checks the tag before anything in the body is believed.
Every way a datagram can be bad raises ProtocolError with one Reason, which the caller counts.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import hmac
import re
import struct
from typing import Annotated, Any, Literal

import msgspec

from schemas.messages import Part

__all__ = [
    "HEADER",
    "HEADER_BYTES",
    "I64_MAX",
    "MAGIC",
    "MAX_DATAGRAM_BYTES",
    "MAX_REASON_BYTES",
    "MAX_VEHICLE_ID_BYTES",
    "TAG_BYTES",
    "VERSION",
    "Ack",
    "AckStatus",
    "Body",
    "Header",
    "Instruction",
    "LinkKeys",
    "MsgType",
    "NoAdvice",
    "ObuStatus",
    "ProtocolError",
    "Reason",
    "check_obu_id",
    "clip_utf8",
    "decode_body",
    "encode_body",
    "link_keys",
    "open_tag",
    "pack",
    "parse_header",
    "seal",
]

MAGIC = b"RG"
VERSION = 1
# Well under any path MTU (IPv6 guarantees 1280 bytes), so a datagram is never fragmented; a
# real V2X radio (ITS-G5, C-V2X PC5) carries messages of this size in one frame.
MAX_DATAGRAM_BYTES = 512
TAG_BYTES = 16  # HMAC-SHA256 truncated to 128 bits, as HMAC-SHA-256-128 in RFC 4868
MAX_ID_BYTES = 16
MAX_VEHICLE_ID_BYTES = 32
MAX_REASON_BYTES = 96

# magic, version, type, body length, sender id, recipient id, key id, sequence number, t_ns
HEADER = struct.Struct(">2sBBH16s16sIQQ")
HEADER_BYTES = HEADER.size  # 58
MIN_BODY_BYTES = 1  # the smallest msgpack map, {}
MAX_BODY_BYTES = MAX_DATAGRAM_BYTES - HEADER_BYTES - TAG_BYTES
# Sequence numbers and times are u64 in the header but kept below 2^63, so every one of them also
# fits a msgpack int64 in a body (an ack's acked_seq); ns since the epoch reach 2^63 in 2262.
I64_MAX = 2**63 - 1

# OBU and RSU ids: printable, short, and safe as a file name (key files are named after them).
_ID_RX = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,15}")


class Reason(enum.StrEnum):
    """Why a datagram was rejected: the key of the reject counters of both ends."""

    OVERSIZED = "oversized"            # longer than MAX_DATAGRAM_BYTES
    TRUNCATED = "truncated"            # shorter than a header, or than its declared length
    BAD_LENGTH = "bad_length"          # longer than its declared length (trailing bytes)
    BAD_MAGIC = "bad_magic"            # not ours at all
    BAD_VERSION = "bad_version"        # ours, but a version this end does not speak
    UNKNOWN_TYPE = "unknown_type"      # a message type this version does not define
    BAD_HEADER = "bad_header"          # an id that is not a valid id, a zero time
    WRONG_DIRECTION = "wrong_direction"  # an OBU message at an OBU, an RSU message at the RSU
    NOT_FOR_US = "not_for_us"          # addressed to another OBU or RSU
    UNKNOWN_SENDER = "unknown_sender"  # an OBU the RSU holds no key for, or not our RSU
    UNKNOWN_KEY = "unknown_key"        # a key id that is not the sender's current key
    BAD_TAG = "bad_tag"                # forged, corrupted, or signed with another key
    STALE = "stale"                    # timestamp older than the allowed clock skew
    FUTURE = "future"                  # timestamp further ahead than the allowed clock skew
    REPLAY = "replay"                  # a sequence number already accepted (a duplicate)
    TOO_OLD = "too_old"                # a sequence number below the reorder window
    BAD_BODY = "bad_body"              # authentic, but the body is not a valid message
    MISMATCH = "mismatch"              # authentic, but the body contradicts the header
    RATE_LIMITED_SOURCE = "rate_limited_source"  # the source address sent too much
    RATE_LIMITED_OBU = "rate_limited_obu"        # the OBU sent too much (after its tag checked)


class ProtocolError(ValueError):
    """A datagram that is rejected; reason says why (for counters), detail says more (for logs).

    The only exception parsing and verification raise for bad input, so a receive loop drops a
    bad datagram with one `except` and a bug still surfaces as something else."""

    def __init__(self, reason: Reason, detail: str = "") -> None:
        super().__init__(f"{reason.value}: {detail}" if detail else reason.value)
        self.reason = reason
        self.detail = detail


class MsgType(enum.IntEnum):
    """Message types. 0x0_ travel from an OBU to the RSU (uplink), 0x1_ from the RSU to an OBU
    (downlink), so a receiver can refuse the other direction's messages from the header."""

    REGISTRATION = 0x01
    HEARTBEAT = 0x02
    ACK = 0x03
    INSTRUCTION = 0x11
    NO_ADVICE = 0x12

    @property
    def uplink(self) -> bool:
        return self.value < 0x10


# ---------------------------------------------------------------------------------------------
# Bodies. msgpack maps, as on the bus (schemas/messages.py): a reader ignores fields it does not
# know and fills fields the writer did not send with their defaults, so a body can grow within a
# protocol version. The numeric limits are those of the V2X standards' fields where one exists
# (ETSI CDD / SAE J2735): speed 0..163.82 m/s, longitudinal acceleration -16..16 m/s^2.

_FMAX = 1.0e9  # positions and distances: any site fits, and inf/NaN are refused
Finite = Annotated[float, msgspec.Meta(ge=-_FMAX, le=_FMAX)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=_FMAX)]
SpeedMps = Annotated[float, msgspec.Meta(ge=0.0, le=163.82)]
AccelMps2 = Annotated[float, msgspec.Meta(ge=-16.0, le=16.0)]
HeadingDeg = Annotated[float, msgspec.Meta(ge=0.0, lt=360.0)]
TimeNs = Annotated[int, msgspec.Meta(ge=0, le=I64_MAX)]
IdStr = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,15}$")]


def _check_utf8_len(value: str, limit: int, what: str) -> None:
    # A byte limit, not a character limit: it is bytes that must fit the datagram.
    if len(value.encode("utf-8")) > limit:
        raise ValueError(f"{what} is longer than {limit} bytes in UTF-8")


class _Body(msgspec.Struct, kw_only=True, frozen=True, omit_defaults=True):
    pass


class ObuStatus(_Body, kw_only=True, frozen=True):
    """Registration and heartbeat (the OBU id is the header's sender): what the vehicle knows of
    itself, every field optional because not every OBU has a positioning unit or a vehicle bus.
    Like the basic container and high-frequency container of an ETSI CAM or the core data of a
    J2735 BSM, with site coordinates instead of WGS84.

    part, distance_m: where the vehicle is along the road, as in schemas.messages.Trajectory.
    x_m, y_m: site ground coordinates. heading_deg: clockwise from the site's north.
    pos_std_m: one standard deviation of the position. length_m: the vehicle's length.
    """

    part: Part | None = None
    distance_m: Finite | None = None
    x_m: Finite | None = None
    y_m: Finite | None = None
    speed_mps: SpeedMps | None = None
    heading_deg: HeadingDeg | None = None
    pos_std_m: NonNegative | None = None
    length_m: NonNegative | None = None


class Instruction(_Body, kw_only=True, frozen=True):
    """Speed advice for one vehicle; its sequence number is the header's. Like the advisory
    speed of a J2735 TIM / SPaT AdvisorySpeed or an ETSI IVIM, addressed to one station.

    vehicle_id: the roadside's id of the vehicle the advice was computed for.
    obu_id: the addressee, repeated from the header so a body never travels without it.
    speed_mps, accel_mps2: the recommended speed and acceleration.
    valid_until_ns: after this time (ns since the Unix epoch) the advice must not be shown.
    issued_ns: the time the advice refers to (the guidance snapshot), for its age.
    distance_to_merge_m: distance to the end of the merge lane, when the RSU knows it.
    """

    vehicle_id: Annotated[str, msgspec.Meta(min_length=1)]
    obu_id: IdStr
    speed_mps: SpeedMps
    accel_mps2: AccelMps2
    reason: str = ""
    valid_until_ns: TimeNs
    issued_ns: TimeNs
    distance_to_merge_m: NonNegative | None = None

    def __post_init__(self) -> None:
        _check_utf8_len(self.vehicle_id, MAX_VEHICLE_ID_BYTES, "vehicle_id")
        _check_utf8_len(self.reason, MAX_REASON_BYTES, "reason")


class NoAdvice(_Body, kw_only=True, frozen=True):
    """The explicit withdrawal: whatever the OBU shows must be cleared at once. Also the RSU's
    answer to a registration when it has no advice for the vehicle, so the OBU knows it is
    heard."""

    obu_id: IdStr
    vehicle_id: str = ""
    reason: str = ""
    issued_ns: TimeNs

    def __post_init__(self) -> None:
        _check_utf8_len(self.vehicle_id, MAX_VEHICLE_ID_BYTES, "vehicle_id")
        _check_utf8_len(self.reason, MAX_REASON_BYTES, "reason")


AckStatus = Literal["applied", "superseded", "expired"]


class Ack(_Body, kw_only=True, frozen=True):
    """That an OBU received the downlink datagram with sequence number acked_seq, and what it
    did with it: applied, superseded (a newer one was already shown) or expired on arrival."""

    acked_seq: TimeNs
    status: AckStatus = "applied"


Body = ObuStatus | Instruction | NoAdvice | Ack

BODY_TYPES: dict[MsgType, type[_Body]] = {
    MsgType.REGISTRATION: ObuStatus,
    MsgType.HEARTBEAT: ObuStatus,
    MsgType.ACK: Ack,
    MsgType.INSTRUCTION: Instruction,
    MsgType.NO_ADVICE: NoAdvice,
}

_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type[_Body], msgspec.msgpack.Decoder[Any]] = {
    t: msgspec.msgpack.Decoder(t) for t in set(BODY_TYPES.values())
}


def check_obu_id(value: str) -> str:
    """value if it can be an OBU or RSU id (1-16 of A-Z a-z 0-9 . _ -, not starting with . _ -),
    else ValueError."""
    if not isinstance(value, str) or not _ID_RX.fullmatch(value):
        raise ValueError(f"invalid id {value!r}: 1-16 characters of A-Z a-z 0-9 . _ -, "
                         "starting with a letter or digit")
    return value


def clip_utf8(text: str, limit_bytes: int) -> str:
    """text cut to at most limit_bytes of UTF-8, on a character boundary."""
    if len(text) * 4 <= limit_bytes:  # at most 4 bytes a character: short text always fits
        return text
    raw = text.encode("utf-8")
    if len(raw) <= limit_bytes:
        return text
    return raw[:limit_bytes].decode("utf-8", errors="ignore")


def encode_body(msg_type: MsgType, body: _Body, *, check: bool = True) -> bytes:
    """The body as msgpack, after the checks the receiver applies (a bug shows at the sender).

    check=False skips them (the decode that checks costs a third of a datagram's time): only for
    a sender that built the body from values it has checked itself, as the RSU radio does on
    its hot path; the receiver still checks everything."""
    want = BODY_TYPES[msg_type]
    if type(body) is not want:
        raise TypeError(f"{msg_type.name} carries {want.__name__}, not {type(body).__name__}")
    data = _ENCODER.encode(body)
    if not check:
        return data
    try:
        _DECODERS[want].decode(data)
    except (msgspec.DecodeError, ValueError) as e:
        raise ValueError(f"invalid {want.__name__}: {e}") from e
    return data


def decode_body(header: Header, data: bytes | memoryview) -> Body:
    """The body of a datagram whose header parsed and whose tag checked."""
    start = HEADER_BYTES
    raw = data[start:start + header.body_len]
    try:
        return _DECODERS[BODY_TYPES[header.msg_type]].decode(raw)
    except (msgspec.DecodeError, ValueError, TypeError, RecursionError) as e:
        raise ProtocolError(Reason.BAD_BODY, str(e)) from None


# ---------------------------------------------------------------------------------------------
# Keys and tags


@dataclasses.dataclass(frozen=True)
class LinkKeys:
    """The two directional keys of one OBU's link, derived from its provisioned 32-byte key.

    Separate keys per direction mean a datagram can never verify in the other direction, even
    if a type check somewhere were wrong (no reflection of the RSU's datagrams back at it)."""

    uplink: bytes
    downlink: bytes


def link_keys(master_key: bytes) -> LinkKeys:
    if not isinstance(master_key, bytes) or len(master_key) != 32:
        raise ValueError("an OBU key is 32 bytes")
    return LinkKeys(
        uplink=hmac.digest(master_key, b"rampguide obu radio v1 uplink", hashlib.sha256),
        downlink=hmac.digest(master_key, b"rampguide obu radio v1 downlink", hashlib.sha256))


# The keyed HMAC state per directional key, copied per datagram instead of re-keyed (a quarter
# less time per tag). Keys come from the key store, never from the wire, so this holds two per
# OBU; the bound only guards against a caller that makes up keys.
_MAC_BASES: dict[bytes, _MacStates] = {}
_MAC_BASES_MAX = 65536


_MacStates = tuple["hashlib._Hash", "hashlib._Hash"]


def _mac_states(key: bytes) -> _MacStates:
    """HMAC-SHA256 (RFC 2104) keyed once: the inner and outer hash states after the padded key,
    copied per tag (hashlib's objects directly; hmac.HMAC's Python wrappers cost as much as the
    hashing of a datagram)."""
    block = hashlib.sha256().block_size
    k = hashlib.sha256(key).digest() if len(key) > block else key
    k = k.ljust(block, b"\0")
    return hashlib.sha256(bytes(b ^ 0x36 for b in k)), hashlib.sha256(bytes(b ^ 0x5C for b in k))


def _tag_with(states: _MacStates, signed: bytes | memoryview) -> bytes:
    inner = states[0].copy()
    inner.update(signed)
    outer = states[1].copy()
    outer.update(inner.digest())
    return outer.digest()[:TAG_BYTES]


def _tag(key: bytes, signed: bytes | memoryview) -> bytes:
    states = _MAC_BASES.get(key)
    if states is None:
        if len(_MAC_BASES) >= _MAC_BASES_MAX:
            _MAC_BASES.clear()
        states = _MAC_BASES[key] = _mac_states(key)
    return _tag_with(states, signed)


# ---------------------------------------------------------------------------------------------
# Header


@dataclasses.dataclass(frozen=True, slots=True)
class Header:
    """The fixed header. sender_id and recipient_id are OBU or RSU ids; the key that signs a
    datagram is always that of the OBU end of the link (the sender of an uplink datagram, the
    recipient of a downlink one). key_id names which of that OBU's keys (for rotation). seq
    increases per sender and link; t_ns is the send time, ns since the Unix epoch."""

    msg_type: MsgType
    body_len: int
    sender_id: str
    recipient_id: str
    key_id: int
    seq: int
    t_ns: int
    version: int = VERSION

    @property
    def obu_id(self) -> str:
        """The OBU end of the link, whose key signs the datagram."""
        return self.sender_id if self.msg_type.uplink else self.recipient_id


@functools.lru_cache(maxsize=8192)
def _pack_id(value: str) -> bytes:
    check_obu_id(value)
    return value.encode("ascii").ljust(MAX_ID_BYTES, b"\0")


def _unpack_id(raw: bytes, what: str) -> str:
    text = raw.rstrip(b"\0")
    try:
        value = text.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(Reason.BAD_HEADER, f"{what} is not ASCII") from None
    if not _ID_RX.fullmatch(value):
        raise ProtocolError(Reason.BAD_HEADER, f"{what} {value!r} is not a valid id")
    return value


def parse_header(data: bytes | bytearray | memoryview) -> Header:
    """The header of a datagram, after every check that needs no key; ProtocolError if any
    fails. Checks run cheapest first, so a flood of junk costs little."""
    n = len(data)
    if n > MAX_DATAGRAM_BYTES:
        raise ProtocolError(Reason.OVERSIZED, f"{n} bytes > {MAX_DATAGRAM_BYTES}")
    if n < 2 or bytes(data[:2]) != MAGIC:
        # a 1-byte datagram cannot be ours either: count it with the foreign ones
        raise ProtocolError(Reason.BAD_MAGIC, "")
    if n < HEADER_BYTES + TAG_BYTES + MIN_BODY_BYTES:
        raise ProtocolError(Reason.TRUNCATED, f"{n} bytes")
    magic, version, type_code, body_len, sender, recipient, key_id, seq, t_ns = \
        HEADER.unpack_from(data)
    if version != VERSION:
        raise ProtocolError(Reason.BAD_VERSION, f"version {version}")
    try:
        msg_type = MsgType(type_code)
    except ValueError:
        raise ProtocolError(Reason.UNKNOWN_TYPE, f"type 0x{type_code:02x}") from None
    want = HEADER_BYTES + body_len + TAG_BYTES
    if n < want:
        raise ProtocolError(Reason.TRUNCATED, f"{n} bytes of {want}")
    if n > want:
        raise ProtocolError(Reason.BAD_LENGTH, f"{n} bytes, header says {want}")
    if body_len < MIN_BODY_BYTES:
        raise ProtocolError(Reason.BAD_LENGTH, "empty body")
    if t_ns == 0 or t_ns > I64_MAX or seq > I64_MAX:
        raise ProtocolError(Reason.BAD_HEADER, "timestamp or sequence number out of range")
    return Header(msg_type=msg_type, body_len=body_len,
                  sender_id=_unpack_id(sender, "sender id"),
                  recipient_id=_unpack_id(recipient, "recipient id"),
                  key_id=key_id, seq=seq, t_ns=t_ns, version=version)


def open_tag(data: bytes | bytearray | memoryview, key: bytes) -> None:
    """Raise ProtocolError(BAD_TAG) unless the datagram's tag is that of key (the directional
    key of the link) over its header and body. Constant-time comparison."""
    view = memoryview(data)
    signed, tag = view[:-TAG_BYTES], view[-TAG_BYTES:]
    if not hmac.compare_digest(_tag(key, signed), tag):
        raise ProtocolError(Reason.BAD_TAG, "")


def _signed(msg_type: MsgType, body_bytes: bytes, sender: bytes, recipient: bytes,
            key_id: int, seq: int, t_ns: int) -> bytes:
    """Header and body, the part the tag covers (sender and recipient already packed)."""
    if not 0 < t_ns <= I64_MAX or not 0 <= seq <= I64_MAX or not 0 <= key_id < 2**32:
        raise ValueError("t_ns, seq or key_id out of range")
    if len(body_bytes) > MAX_BODY_BYTES:
        raise ValueError(f"body of {len(body_bytes)} bytes does not fit a datagram "
                         f"({MAX_BODY_BYTES} at most)")
    return HEADER.pack(MAGIC, VERSION, int(msg_type), len(body_bytes), sender, recipient,
                       key_id, seq, t_ns) + body_bytes


def pack(msg_type: MsgType, body_bytes: bytes, *, sender_id: str, recipient_id: str,
         key_id: int, seq: int, t_ns: int, key: bytes) -> bytes:
    """A datagram from already encoded body bytes (tests use this to sign malformed bodies)."""
    signed = _signed(msg_type, body_bytes, _pack_id(sender_id), _pack_id(recipient_id), key_id,
                     seq, t_ns)
    return signed + _tag(key, signed)


class LinkSealer:
    """pack() for one link (sender, recipient, key id and key fixed): the ids are checked and
    packed and the HMAC keyed once, for a sender with many datagrams to seal per second. Its
    datagrams are byte for byte pack()'s."""

    __slots__ = ("_key_id", "_mac", "_recipient", "_sender")

    def __init__(self, sender_id: str, recipient_id: str, key_id: int, key: bytes) -> None:
        self._sender = _pack_id(sender_id)
        self._recipient = _pack_id(recipient_id)
        self._key_id = key_id
        self._mac = _mac_states(key)

    def pack(self, msg_type: MsgType, body_bytes: bytes, seq: int, t_ns: int) -> bytes:
        signed = _signed(msg_type, body_bytes, self._sender, self._recipient, self._key_id,
                         seq, t_ns)
        return signed + _tag_with(self._mac, signed)


def instruction_bytes(vehicle_id: str, obu_id: str, speed_mps: float, accel_mps2: float,
                      reason: str, valid_until_ns: int, issued_ns: int,
                      distance_to_merge_m: float | None) -> bytes:
    """The encoded body of the Instruction with these fields, byte for byte what
    encode_body(MsgType.INSTRUCTION, Instruction(...), check=False) writes, without building
    the Struct (whose own checks cost as much as the rest of the encoding): for a sender whose
    values are already checked, as the RSU radio's are. The map's keys in the Struct's field
    order, fields at their defaults omitted (omit_defaults)."""
    d: dict[str, Any] = {"vehicle_id": vehicle_id, "obu_id": obu_id, "speed_mps": speed_mps,
                         "accel_mps2": accel_mps2}
    if reason:
        d["reason"] = reason
    d["valid_until_ns"] = valid_until_ns
    d["issued_ns"] = issued_ns
    if distance_to_merge_m is not None:
        d["distance_to_merge_m"] = distance_to_merge_m
    return _ENCODER.encode(d)


def seal(msg_type: MsgType, body: _Body, *, sender_id: str, recipient_id: str, key_id: int,
         seq: int, t_ns: int, key: bytes, check: bool = True) -> bytes:
    """A complete datagram: header, the encoded body, and the tag under key (check: as in
    encode_body)."""
    return pack(msg_type, encode_body(msg_type, body, check=check), sender_id=sender_id,
                recipient_id=recipient_id, key_id=key_id, seq=seq, t_ns=t_ns, key=key)
