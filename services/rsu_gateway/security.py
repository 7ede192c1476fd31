"""Security of the OBU radio: who may send what, and what is refused. Pure: time is passed in.

* Per-OBU keys (services/rsu_gateway/keys.py): the RSU holds every OBU's key, an OBU only its
  own. Every datagram carries a tag under the key of the OBU end of its link, so an OBU accepts
  only what was signed with its own key, and without a key nobody can make the RSU believe a
  registration, a heartbeat or an acknowledgement.
* Replay protection: per link and direction a sliding window over sequence numbers (as the
  anti-replay window of IPsec ESP, RFC 4303 section 3.4.3): a new highest number is accepted,
  a number within the window below it is accepted once (the radio may reorder), anything older
  or seen before is refused; and the header timestamp must lie within a clock skew of the
  receiver's clock, so a datagram recorded earlier is refused even by a receiver that has just
  restarted and lost its windows (it could replay only within the skew).
* Rate limits: token buckets per source address (before any parsing, so a flood costs almost
  nothing) and per OBU id (only once a datagram has proven to come from that OBU's key holder,
  so a forger cannot spend a legitimate OBU's budget and lock it out).

Sequence numbers start, per process and link, at the clock in microseconds and then count up by
one, so a restarted sender starts above everything it sent before (as long as its clock does
not step back across the restart) without storing anything.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Hashable

from services.rsu_gateway import protocol as p
from services.rsu_gateway.keys import KeyStore, ObuKey

__all__ = ["ObuSecurity", "RateLimiter", "Received", "ReplayWindow", "RsuSecurity",
           "SecurityConfig", "TokenBucket"]


@dataclasses.dataclass(frozen=True)
class SecurityConfig:
    """max_skew_s: how far a header timestamp may be from the receiver's clock (either way).
    replay_window: how many sequence numbers below the highest are still accepted once."""

    max_skew_s: float = 2.0
    replay_window: int = 64

    def __post_init__(self) -> None:
        if not self.max_skew_s > 0 or not 1 <= self.replay_window <= 4096:
            raise ValueError("max_skew_s must be > 0 and replay_window in 1..4096")


class ReplayWindow:
    """Which sequence numbers of one sender have been accepted. highest is None before the
    first; bit i of seen is set when highest - i was accepted."""

    def __init__(self, size: int = 64) -> None:
        self.size = size
        self.highest: int | None = None
        self.seen = 0

    def check(self, seq: int) -> p.Reason | None:
        """Why seq must be refused, or None if it is new."""
        if self.highest is None or seq > self.highest:
            return None
        behind = self.highest - seq
        if behind >= self.size:
            return p.Reason.TOO_OLD
        if self.seen >> behind & 1:
            return p.Reason.REPLAY
        return None

    def commit(self, seq: int) -> None:
        """Record seq as accepted (call after check returned None)."""
        if self.highest is None:
            self.highest, self.seen = seq, 1
        elif seq > self.highest:
            shift = seq - self.highest
            self.seen = ((self.seen << shift) | 1) & ((1 << self.size) - 1) if shift < self.size \
                else 1
            self.highest = seq
        else:
            self.seen |= 1 << (self.highest - seq)

    def accept(self, seq: int) -> None:
        why = self.check(seq)
        if why is not None:
            raise p.ProtocolError(why, f"seq {seq}, highest {self.highest}")
        self.commit(seq)


class TokenBucket:
    """burst tokens at most, refilled at rate_per_s; each datagram takes one."""

    __slots__ = ("burst", "last_ns", "rate_per_ns", "tokens")

    def __init__(self, rate_per_s: float, burst: float, now_ns: int) -> None:
        self.rate_per_ns = rate_per_s / 1e9
        self.burst = float(burst)
        self.tokens = float(burst)
        self.last_ns = now_ns

    def take(self, now_ns: int) -> bool:
        if now_ns > self.last_ns:
            self.tokens = min(self.burst, self.tokens + (now_ns - self.last_ns) * self.rate_per_ns)
            self.last_ns = now_ns
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class RateLimiter:
    """A token bucket per key (a source address, an OBU id), at most max_keys of them: beyond
    that the oldest are forgotten, so a flood from many addresses cannot exhaust memory (a
    forgotten key starts again with a full bucket, which only ever favours the sender)."""

    def __init__(self, rate_per_s: float, burst: float, max_keys: int = 4096) -> None:
        if not rate_per_s > 0 or not burst >= 1 or max_keys < 1:
            raise ValueError("rate_per_s > 0, burst >= 1 and max_keys >= 1 are required")
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.max_keys = max_keys
        self._buckets: dict[Hashable, TokenBucket] = {}

    def allow(self, key: Hashable, now_ns: int) -> bool:
        bucket = self._buckets.get(key)
        if bucket is None:
            if len(self._buckets) >= self.max_keys:
                # dicts keep insertion order: the first key is the oldest
                del self._buckets[next(iter(self._buckets))]
            bucket = self._buckets[key] = TokenBucket(self.rate_per_s, self.burst, now_ns)
        return bucket.take(now_ns)

    def __len__(self) -> int:
        return len(self._buckets)


@dataclasses.dataclass(frozen=True, slots=True)
class Received:
    """An accepted datagram: authentic, fresh, not seen before, with a valid body."""

    header: p.Header
    body: p.Body


class _Link:
    """The state of one OBU's link at one end: its keys, the replay window of what comes in,
    and the sequence counter of what goes out."""

    __slots__ = ("key_id", "keys", "next_seq", "sealer", "window")

    def __init__(self, key: ObuKey, window: int, sender_id: str, recipient_id: str, *,
                 rsu_end: bool) -> None:
        self.key_id = key.key_id
        self.keys = p.link_keys(key.key)
        self.window = ReplayWindow(window)
        self.next_seq: int | None = None
        # what this end sends: downlink from the RSU end, uplink from the OBU end
        self.sealer = p.LinkSealer(sender_id, recipient_id, key.key_id,
                                   self.keys.downlink if rsu_end else self.keys.uplink)

    def take_seq(self, now_ns: int) -> int:
        if self.next_seq is None:
            self.next_seq = max(1, now_ns // 1000)
        seq = self.next_seq
        self.next_seq += 1
        return seq


def _check_fresh(t_ns: int, now_ns: int, skew_ns: int) -> None:
    if t_ns < now_ns - skew_ns:
        raise p.ProtocolError(p.Reason.STALE, f"{(now_ns - t_ns) / 1e9:.3f} s old")
    if t_ns > now_ns + skew_ns:
        raise p.ProtocolError(p.Reason.FUTURE, f"{(t_ns - now_ns) / 1e9:.3f} s ahead")


_DOWNLINK = frozenset(t for t in p.MsgType if not t.uplink)


class RsuSecurity:
    """The RSU end: verifies uplink datagrams from any provisioned OBU, seals downlink ones."""

    def __init__(self, store: KeyStore, config: SecurityConfig | None = None) -> None:
        self.config = config or SecurityConfig()
        self.rsu_id = p.check_obu_id(store.rsu_id)
        self._store = store
        self._links: dict[str, _Link] = {}
        self._skew_ns = int(self.config.max_skew_s * 1e9)

    def knows(self, obu_id: str) -> bool:
        return obu_id in self._store.keys

    def use_store(self, store: KeyStore) -> None:
        """A re-read store of the same RSU: links of OBUs whose key id and key are unchanged
        are kept (replay windows, sequence numbers); the others start afresh or are gone."""
        if store.rsu_id != self.rsu_id:
            raise ValueError(f"key store of RSU {store.rsu_id!r}, not {self.rsu_id!r}")
        old = self._store.keys
        self._store = store
        for oid in list(self._links):
            new, was = store.keys.get(oid), old.get(oid)
            if new is None or was is None or (new.key_id, new.key) != (was.key_id, was.key):
                del self._links[oid]

    def _link(self, obu_id: str) -> _Link | None:
        link = self._links.get(obu_id)
        if link is None:
            key = self._store.keys.get(obu_id)
            if key is None:
                return None
            link = self._links[obu_id] = _Link(key, self.config.replay_window, self.rsu_id,
                                               obu_id, rsu_end=True)
        return link

    def open(self, data: bytes | bytearray | memoryview, now_ns: int) -> Received:
        """The accepted datagram, or ProtocolError with the reason it is refused."""
        h = p.parse_header(data)
        if not h.msg_type.uplink:
            raise p.ProtocolError(p.Reason.WRONG_DIRECTION, h.msg_type.name)
        if h.recipient_id != self.rsu_id:
            raise p.ProtocolError(p.Reason.NOT_FOR_US, f"for {h.recipient_id}")
        link = self._link(h.sender_id)
        if link is None:
            raise p.ProtocolError(p.Reason.UNKNOWN_SENDER, h.sender_id)
        if h.key_id != link.key_id:
            raise p.ProtocolError(p.Reason.UNKNOWN_KEY, f"{h.sender_id} key id {h.key_id}")
        p.open_tag(data, link.keys.uplink)
        _check_fresh(h.t_ns, now_ns, self._skew_ns)
        link.window.accept(h.seq)
        return Received(h, p.decode_body(h, data))

    def seal(self, msg_type: p.MsgType, body: p.Instruction | p.NoAdvice, obu_id: str,
             now_ns: int, *, check: bool = True) -> tuple[int, bytes]:
        """(sequence number, datagram) of a downlink message to obu_id, sent at now_ns (check:
        as in protocol.encode_body)."""
        return self.seal_bytes(msg_type, p.encode_body(msg_type, body, check=check), obu_id,
                               now_ns)

    def seal_bytes(self, msg_type: p.MsgType, body_bytes: bytes, obu_id: str, now_ns: int
                   ) -> tuple[int, bytes]:
        """seal() of an already encoded body (protocol.instruction_bytes: the radio's hot
        path)."""
        if msg_type not in _DOWNLINK:
            raise ValueError(f"the RSU does not send {msg_type.name}")
        link = self._link(obu_id)
        if link is None:
            raise KeyError(f"no key for OBU {obu_id!r}")
        seq = link.take_seq(now_ns)
        return seq, link.sealer.pack(msg_type, body_bytes, seq, now_ns)


class ObuSecurity:
    """The OBU end: verifies downlink datagrams from its RSU, signed with its own key and
    addressed to it; seals uplink ones."""

    def __init__(self, key: ObuKey, config: SecurityConfig | None = None) -> None:
        self.config = config or SecurityConfig()
        self.obu_id = p.check_obu_id(key.obu_id)
        self.rsu_id = p.check_obu_id(key.rsu_id)
        self._link = _Link(key, self.config.replay_window, self.obu_id, self.rsu_id,
                           rsu_end=False)
        self._skew_ns = int(self.config.max_skew_s * 1e9)

    def open(self, data: bytes | bytearray | memoryview, now_ns: int) -> Received:
        h = p.parse_header(data)
        if h.msg_type.uplink:
            raise p.ProtocolError(p.Reason.WRONG_DIRECTION, h.msg_type.name)
        if h.recipient_id != self.obu_id:
            # another OBU's datagram: on a shared radio channel that is normal, not an attack
            raise p.ProtocolError(p.Reason.NOT_FOR_US, f"for {h.recipient_id}")
        if h.sender_id != self.rsu_id:
            raise p.ProtocolError(p.Reason.UNKNOWN_SENDER, h.sender_id)
        if h.key_id != self._link.key_id:
            raise p.ProtocolError(p.Reason.UNKNOWN_KEY, f"key id {h.key_id}")
        p.open_tag(data, self._link.keys.downlink)
        _check_fresh(h.t_ns, now_ns, self._skew_ns)
        self._link.window.accept(h.seq)
        body = p.decode_body(h, data)
        if getattr(body, "obu_id", h.recipient_id) != h.recipient_id:
            raise p.ProtocolError(p.Reason.MISMATCH, "body obu_id is not the header's")
        return Received(h, body)

    def seal(self, msg_type: p.MsgType, body: p.ObuStatus | p.Ack, now_ns: int
             ) -> tuple[int, bytes]:
        if not msg_type.uplink:
            raise ValueError(f"an OBU does not send {msg_type.name}")
        seq = self._link.take_seq(now_ns)
        return seq, self._link.sealer.pack(msg_type, p.encode_body(msg_type, body), seq, now_ns)
