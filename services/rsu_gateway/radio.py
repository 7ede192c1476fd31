"""The RSU's radio: the UDP endpoint that OBUs register with and that sends them their advice.

One non-blocking socket. `poll()` reads what has arrived (registrations, heartbeats,
acknowledgements), keeps the table of OBUs in range (address, last seen, what they report of
themselves), and does the timed work: an instruction not acknowledged within ack_timeout_s is
counted lost, an unacknowledged withdrawal is sent again (a few times: it is the one message
whose loss leaves a driver with advice nobody stands behind, until it expires), and an OBU not
heard for obu_timeout_s is dropped from the table. `send()` turns the gateway's instructions into
datagrams to the OBUs they are for.

Which OBU a vehicle carries is not decided here: `send()` takes the mapping vehicle_id -> obu_id
from the caller (the binding of perceived tracks to OBUs is its own step). What this file knows
of an OBU is only what came over the radio, authenticated.

Not thread-safe: call poll() and send() from one thread, or under one lock.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import socket
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from schemas.messages import ObuInstruction
from services.rsu_gateway import protocol as p
from services.rsu_gateway.keys import KeyStore
from services.rsu_gateway.security import RateLimiter, RsuSecurity, SecurityConfig

__all__ = ["ObuEntry", "RadioConfig", "RadioCounters", "RsuRadio", "SendReport"]

log = logging.getLogger("rampguide.rsu_gateway.radio")

# Larger than MAX_DATAGRAM_BYTES, so an oversized datagram is read whole enough to be counted
# as oversized rather than cut to a size that passes.
_RECV_BYTES = 2048
_SPEED_MAX_MPS = 163.82
_ACCEL_MAX_MPS2 = 16.0


@dataclasses.dataclass(frozen=True)
class RadioConfig:
    """ack_timeout_s: an instruction not acknowledged within this is counted lost.
    obu_timeout_s: an OBU not heard for this long has left (its heartbeat is 1 Hz).
    withdraw_retries: how often an unacknowledged withdrawal is sent again.
    source_rate_per_s, source_burst: token bucket per source address (ip, port).
    obu_rate_per_s, obu_burst: token bucket per OBU id, for authentic datagrams. An OBU sends
        a heartbeat a second and an acknowledgement per instruction (10 Hz at most), so the
        defaults leave it several times its need.
    recv_batch: datagrams read per poll() at most, so one poll never takes unbounded time.
    """

    ack_timeout_s: float = 0.5
    obu_timeout_s: float = 5.0
    withdraw_retries: int = 2
    source_rate_per_s: float = 50.0
    source_burst: float = 100.0
    obu_rate_per_s: float = 30.0
    obu_burst: float = 60.0
    recv_batch: int = 512
    security: SecurityConfig = dataclasses.field(default_factory=SecurityConfig)


@dataclasses.dataclass
class ObuEntry:
    """One OBU in range, as it reported itself. addr is where its last authentic datagram came
    from; status its last registration or heartbeat, status_ns that datagram's (authenticated)
    send time, which is when the reported position was true."""

    obu_id: str
    addr: tuple[str, int]
    registered_ns: int
    last_seen_ns: int
    status: p.ObuStatus
    status_ns: int = 0
    heartbeats: int = 0
    last_seq: int = 0  # the last downlink sequence number sent to it
    last_body: p.Instruction | p.NoAdvice | None = None
    # The last instruction as the fields send() encoded it, until last_advice() needs the
    # Struct (building one per datagram would cost a tenth of the send path).
    last_fields: tuple[Any, ...] | None = None

    def last_advice(self) -> p.Instruction | p.NoAdvice | None:
        """The body of the last instruction or withdrawal sent to this OBU."""
        if self.last_fields is not None:
            (vid, oid, speed, accel, reason, valid, issued, dist) = self.last_fields
            self.last_body = p.Instruction(vehicle_id=vid, obu_id=oid, speed_mps=speed,
                                           accel_mps2=accel, reason=reason,
                                           valid_until_ns=valid, issued_ns=issued,
                                           distance_to_merge_m=dist)
            self.last_fields = None
        return self.last_body


@dataclasses.dataclass
class RadioCounters:
    datagrams_in: int = 0
    accepted: int = 0
    registrations: int = 0
    implicit_registrations: int = 0  # a heartbeat from an OBU not in the table (it had expired)
    heartbeats: int = 0
    acks: int = 0
    acks_superseded: int = 0
    acks_expired: int = 0
    acks_unmatched: int = 0  # for nothing pending: late (already counted lost) or duplicate
    sent_instructions: int = 0
    sent_withdrawals: int = 0
    sent_replies: int = 0  # the answers to registrations
    retransmissions: int = 0
    losses: int = 0
    unbound: int = 0  # a vehicle with no OBU in the mapping
    unreachable: int = 0  # an OBU not (or no longer) in range
    unencodable: int = 0  # a vehicle id too long for the protocol
    clipped: int = 0  # a speed or acceleration beyond the protocol's range, sent at its limit
    send_errors: int = 0
    recv_errors: int = 0
    expired_obus: int = 0
    rejects: dict[str, int] = dataclasses.field(default_factory=dict)

    def reject(self, reason: p.Reason) -> None:
        self.rejects[reason.value] = self.rejects.get(reason.value, 0) + 1

    @property
    def sent(self) -> int:
        return self.sent_instructions + self.sent_withdrawals + self.sent_replies

    def as_dict(self) -> dict[str, int]:
        """Flat, for a heartbeat's counters: radio.<name> and radio.reject.<reason>."""
        out = {f"radio.{k}": v for k, v in dataclasses.asdict(self).items() if k != "rejects"}
        out.update({f"radio.reject.{k}": v for k, v in self.rejects.items()})
        return out


@dataclasses.dataclass
class SendReport:
    """What one send() did. outcomes: per instruction, in order, "sent", "unbound",
    "unreachable", "unencodable" or "send_error". sent_perf_ns: time.perf_counter_ns() after
    each datagram left, when traced (for the benchmark)."""

    sent: int = 0
    unbound: int = 0
    unreachable: int = 0
    unencodable: int = 0
    send_errors: int = 0
    outcomes: list[str] = dataclasses.field(default_factory=list)
    sent_perf_ns: list[int] | None = None


@dataclasses.dataclass(slots=True)
class _Pending:
    sent_ns: int
    body: p.NoAdvice | None  # a withdrawal is resent when unacknowledged; advice is not
    retries: int


class RsuRadio:
    def __init__(self, store: KeyStore, bind: tuple[str, int] = ("127.0.0.1", 0),
                 config: RadioConfig | None = None,
                 clock: Callable[[], int] = time.time_ns,
                 timer: Callable[[], int] | None = None) -> None:
        """clock: the time datagrams are stamped and judged by (ns since the epoch, as the
        OBUs keep it). timer: the time round trips are measured in (acknowledgement timeouts,
        round-trip times), by default the clock; a digital twin whose OBUs live in simulated
        time passes the wall's monotonic clock here, because the datagrams still cross a real
        network."""
        self.config = config or RadioConfig()
        self.security = RsuSecurity(store, self.config.security)
        self.clock = clock
        self.timer = timer or clock
        self.obus: dict[str, ObuEntry] = {}
        self.counters = RadioCounters()
        self.ack_rtt_ns: collections.deque[int] = collections.deque(maxlen=4096)
        self._by_source = RateLimiter(self.config.source_rate_per_s, self.config.source_burst)
        self._by_obu = RateLimiter(self.config.obu_rate_per_s, self.config.obu_burst)
        self._pending: dict[tuple[str, int], _Pending] = {}
        # (deadline, key) in send order: deadlines grow with it, so expiry pops from the left
        self._deadlines: collections.deque[tuple[int, tuple[str, int]]] = collections.deque()
        self._ack_timeout_ns = int(self.config.ack_timeout_s * 1e9)
        self._obu_timeout_ns = int(self.config.obu_timeout_s * 1e9)
        self._next_expiry_ns = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # room for a burst of acknowledgements from every OBU at once (the kernel caps it)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.bind(bind)
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def use_store(self, store: KeyStore) -> None:
        """Take a re-read key store (OBUs provisioned while the RSU runs). Links whose key is
        unchanged keep their replay windows and sequence numbers; a re-keyed OBU starts a new
        link, so its old key stops working at once. A store of another RSU id replaces the
        security state as a whole (every OBU then has to be heard again)."""
        if store.rsu_id != self.security.rsu_id:
            self.security = RsuSecurity(store, self.config.security)
            self.obus.clear()
            return
        self.security.use_store(store)
        for oid in [oid for oid in self.obus if oid not in store.keys]:
            del self.obus[oid]  # its key was revoked: nothing it sends is believed any more

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> RsuRadio:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    # -- receiving -----------------------------------------------------------------------

    def poll(self) -> int:
        """Read what has arrived (at most recv_batch datagrams), then count losses, resend
        withdrawals and expire OBUs that left. Returns the number of datagrams read."""
        n = 0
        for _ in range(self.config.recv_batch):
            try:
                data, addr = self.sock.recvfrom(_RECV_BYTES)
            except BlockingIOError:
                break
            except OSError:
                # an ICMP error reported on the socket: nothing to read, nothing to fix
                self.counters.recv_errors += 1
                continue
            n += 1
            self._on_datagram(data, addr, self.clock())
        self._housekeep(self.clock())
        return n

    def _on_datagram(self, data: bytes, addr: tuple[str, int], now_ns: int) -> None:
        c = self.counters
        c.datagrams_in += 1
        if not self._by_source.allow(addr, now_ns):
            c.reject(p.Reason.RATE_LIMITED_SOURCE)
            return
        try:
            rec = self.security.open(data, now_ns)
        except p.ProtocolError as e:
            c.reject(e.reason)
            return
        obu_id = rec.header.sender_id
        if not self._by_obu.allow(obu_id, now_ns):
            c.reject(p.Reason.RATE_LIMITED_OBU)
            return
        c.accepted += 1
        entry = self.obus.get(obu_id)
        mtype = rec.header.msg_type
        if mtype is p.MsgType.ACK:
            if entry is not None:
                entry.last_seen_ns, entry.addr = now_ns, addr
            self._on_ack(obu_id, rec.body, now_ns)  # type: ignore[arg-type]
            return
        status: p.ObuStatus = rec.body  # type: ignore[assignment]
        if mtype is p.MsgType.HEARTBEAT:
            c.heartbeats += 1
            if entry is not None:
                entry.addr, entry.last_seen_ns, entry.status = addr, now_ns, status
                entry.status_ns = rec.header.t_ns
                entry.heartbeats += 1
                return
            c.implicit_registrations += 1
        else:
            c.registrations += 1
        if entry is None:
            entry = self.obus[obu_id] = ObuEntry(obu_id=obu_id, addr=addr, registered_ns=now_ns,
                                                 last_seen_ns=now_ns, status=status,
                                                 status_ns=rec.header.t_ns)
            log.debug("OBU %s registered from %s:%d", obu_id, *addr)
        else:
            entry.addr, entry.last_seen_ns, entry.status = addr, now_ns, status
            entry.status_ns = rec.header.t_ns
        self._reply_to_registration(entry, now_ns)

    def _reply_to_registration(self, entry: ObuEntry, now_ns: int) -> None:
        """Tell a (re)registering OBU that it is heard: its advice again if it has one still
        valid (an OBU that restarted has lost it), otherwise 'no advice'."""
        body = entry.last_advice()
        if isinstance(body, p.Instruction) and body.valid_until_ns > now_ns:
            if self._transmit(entry, p.MsgType.INSTRUCTION, body, now_ns, retries=0):
                self.counters.sent_replies += 1
            return
        reply = p.NoAdvice(obu_id=entry.obu_id, reason="RSU in range, no advice for now",
                           issued_ns=now_ns)
        if self._transmit(entry, p.MsgType.NO_ADVICE, reply, now_ns, retries=0):
            self.counters.sent_replies += 1

    def _on_ack(self, obu_id: str, ack: p.Ack, now_ns: int) -> None:
        c = self.counters
        pend = self._pending.pop((obu_id, ack.acked_seq), None)
        if pend is None:
            c.acks_unmatched += 1
            return
        c.acks += 1
        if ack.status == "superseded":
            c.acks_superseded += 1
        elif ack.status == "expired":
            c.acks_expired += 1
        self.ack_rtt_ns.append(self.timer() - pend.sent_ns)

    def _housekeep(self, now_ns: int) -> None:
        c = self.counters
        timer_ns = self.timer()
        while self._deadlines and self._deadlines[0][0] <= timer_ns:
            _, key = self._deadlines.popleft()
            pend = self._pending.pop(key, None)
            if pend is None:
                continue  # acknowledged in time
            c.losses += 1
            entry = self.obus.get(key[0])
            # resend a withdrawal only while it is still the last word to that OBU
            if (isinstance(pend.body, p.NoAdvice) and pend.retries < self.config.withdraw_retries
                    and entry is not None and entry.last_seq == key[1]):
                if self._transmit(entry, p.MsgType.NO_ADVICE, pend.body, now_ns,
                                  retries=pend.retries + 1):
                    c.retransmissions += 1
        if now_ns >= self._next_expiry_ns:
            self._next_expiry_ns = now_ns + min(self._obu_timeout_ns // 4, 250_000_000)
            gone = [oid for oid, e in self.obus.items()
                    if now_ns - e.last_seen_ns > self._obu_timeout_ns]
            for oid in gone:
                del self.obus[oid]
                c.expired_obus += 1
                log.debug("OBU %s not heard for %.1f s: dropped", oid,
                          self.config.obu_timeout_s)

    # -- sending -------------------------------------------------------------------------

    def _transmit(self, entry: ObuEntry, mtype: p.MsgType, body: p.Instruction | p.NoAdvice,
                  now_ns: int, retries: int) -> bool:
        # Every body sent here is built by this class from checked values (_body, the replies),
        # so the sender-side re-check of protocol.encode_body is skipped: it would cost a third
        # of a datagram's time, and the OBU checks everything anyway.
        seq, data = self.security.seal(mtype, body, entry.obu_id, now_ns, check=False)
        if not self._put(entry, seq, data, body if isinstance(body, p.NoAdvice) else None,
                         retries):
            return False
        entry.last_body, entry.last_fields = body, None
        return True

    def _put(self, entry: ObuEntry, seq: int, data: bytes, withdrawal: p.NoAdvice | None,
             retries: int) -> bool:
        """Send one sealed datagram and await its acknowledgement (False: it was lost)."""
        try:
            self.sock.sendto(data, entry.addr)
        except OSError:
            # a full send buffer (non-blocking) or an unreachable address: the datagram is lost
            self.counters.send_errors += 1
            return False
        entry.last_seq = seq
        key = (entry.obu_id, seq)
        sent_ns = self.timer()
        self._pending[key] = _Pending(sent_ns, withdrawal, retries)
        self._deadlines.append((sent_ns + self._ack_timeout_ns, key))
        return True

    @staticmethod
    def _withdrawal(inst: ObuInstruction, obu_id: str, now_ns: int) -> p.NoAdvice:
        """The body of a withdrawal, every field within the protocol's limits (the caller has
        checked the vehicle id's length; obu_id is an OBU of the table, whose id its
        authenticated registration proved valid)."""
        return p.NoAdvice(obu_id=obu_id, vehicle_id=inst.vehicle_id,
                          reason=p.clip_utf8(inst.reason, p.MAX_REASON_BYTES),
                          issued_ns=min(inst.t_ns or now_ns, p.I64_MAX))

    def _send_instruction(self, inst: ObuInstruction, entry: ObuEntry,
                          distance_m: float | None, now_ns: int) -> bool:
        """Seal and send advice, every field clipped to the protocol's limits, encoded by
        protocol.instruction_bytes without building the body's Struct (the same bytes,
        tests/test_obu_protocol.py): the hot path of a cycle's send()."""
        speed_mps = min(inst.speed_mps, _SPEED_MAX_MPS)
        accel_mps2 = max(-_ACCEL_MAX_MPS2, min(_ACCEL_MAX_MPS2, inst.accel_mps2))
        if speed_mps != inst.speed_mps or accel_mps2 != inst.accel_mps2:
            self.counters.clipped += 1
        if distance_m is not None and not 0.0 <= distance_m <= 1e9:
            distance_m = None  # unknown rather than wrong
        fields = (inst.vehicle_id, entry.obu_id, speed_mps, accel_mps2,
                  p.clip_utf8(inst.reason, p.MAX_REASON_BYTES),
                  min(inst.valid_until_ns, p.I64_MAX), min(inst.t_ns or now_ns, p.I64_MAX),
                  distance_m)
        seq, data = self.security.seal_bytes(p.MsgType.INSTRUCTION, p.instruction_bytes(*fields),
                                             entry.obu_id, now_ns)
        if not self._put(entry, seq, data, None, 0):
            return False
        entry.last_body, entry.last_fields = None, fields
        return True

    def send(self, instructions: Iterable[ObuInstruction], obu_of: Mapping[str, str],
             distance_to_merge_m: Mapping[str, float] | None = None, *, trace: bool = False
             ) -> SendReport:
        """Send each instruction (or withdrawal) to the OBU that obu_of binds its vehicle to.
        A vehicle without an OBU in obu_of, or whose OBU is not in range, is counted and
        skipped; the instruction's own obu_id is not used, the binding is the caller's."""
        c = self.counters
        report = SendReport(sent_perf_ns=[] if trace else None)
        now_ns = self.clock()
        for inst in instructions:
            obu_id = obu_of.get(inst.vehicle_id)
            if obu_id is None:
                report.unbound += 1
                c.unbound += 1
                report.outcomes.append("unbound")
                continue
            entry = self.obus.get(obu_id)
            if entry is None:
                report.unreachable += 1
                c.unreachable += 1
                report.outcomes.append("unreachable")
                continue
            if len(inst.vehicle_id.encode("utf-8")) > p.MAX_VEHICLE_ID_BYTES:
                report.unencodable += 1
                c.unencodable += 1
                report.outcomes.append("unencodable")
                continue
            distance_m = distance_to_merge_m.get(inst.vehicle_id) if distance_to_merge_m \
                else None
            if inst.withdraw:
                ok = self._transmit(entry, p.MsgType.NO_ADVICE,
                                    self._withdrawal(inst, obu_id, now_ns), now_ns, retries=0)
            else:
                ok = self._send_instruction(inst, entry, distance_m, now_ns)
            if ok:
                report.sent += 1
                report.outcomes.append("sent")
                if inst.withdraw:
                    c.sent_withdrawals += 1
                else:
                    c.sent_instructions += 1
            else:
                report.send_errors += 1
                report.outcomes.append("send_error")
            if report.sent_perf_ns is not None:
                report.sent_perf_ns.append(time.perf_counter_ns())
        return report
