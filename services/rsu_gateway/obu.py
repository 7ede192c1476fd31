"""The OBU client: what runs in the vehicle. It registers with the RSU, sends a heartbeat (1 Hz),
receives instructions, verifies and acknowledges them, and says what the driver may be shown.

    python -m services.rsu_gateway.obu --obu ID --key FILE --rsu 127.0.0.1:PORT
                                       [--once | --seconds N]

The rule the display rests on: advice is shown as fresh only while it is valid (before its
valid_until) and young (younger than staleness_s, counted from the time it refers to and never
less than the time since it arrived). Past either, it is "no advice", whatever else happens or
fails to happen: a silent RSU, a lost withdrawal, a radio that went away. A withdrawal clears it
at once. Sequence numbers order the RSU's messages: an older one that arrives late (reordered)
never replaces a newer one, and a duplicate is refused by the replay window before it is seen.
"""

from __future__ import annotations

import argparse
import dataclasses
import select
import socket
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

from services.rsu_gateway import protocol as p
from services.rsu_gateway.keys import KeyStoreError, ObuKey, load_obu_key
from services.rsu_gateway.security import ObuSecurity, Received, SecurityConfig

__all__ = ["AdviceBoard", "AdviceView", "ObuClient", "ObuConfig", "ObuCounters", "main",
           "render"]

_RECV_BYTES = 2048
DEAD_BAND_MPS2 = 0.3  # |acceleration| below this is "hold": a driver cannot follow finer steps


@dataclasses.dataclass(frozen=True)
class ObuConfig:
    """heartbeat_s: the heartbeat period. staleness_s: advice older than this is not shown
    (the RSU advises every second: two missed in a row make it stale). reregister_s: with
    nothing heard from the RSU for this long the OBU registers again instead of a heartbeat,
    which the RSU answers (the RSU may have restarted or dropped it)."""

    heartbeat_s: float = 1.0
    staleness_s: float = 2.5
    reregister_s: float = 5.0
    security: SecurityConfig = dataclasses.field(default_factory=SecurityConfig)


@dataclasses.dataclass(frozen=True)
class AdviceView:
    """What may be shown now. state 'fresh': speed_mps etc. are the advice to show; 'stale':
    there was advice but it is past its validity or too old (its values are kept for logs, never
    for the driver); 'none': none received, or withdrawn. note says why it is not fresh."""

    state: Literal["fresh", "stale", "none"]
    speed_mps: float | None = None
    accel_mps2: float | None = None
    distance_to_merge_m: float | None = None
    reason: str = ""
    vehicle_id: str = ""
    age_s: float | None = None
    seq: int | None = None
    note: str = ""

    @property
    def fresh(self) -> bool:
        return self.state == "fresh"


class AdviceBoard:
    """The advice state of one OBU, pure (time passed in): applies the RSU's instructions and
    withdrawals in sequence order and answers what may be shown."""

    def __init__(self, staleness_s: float = 2.5) -> None:
        self.staleness_ns = int(staleness_s * 1e9)
        self.last_seq: int | None = None
        self.current: p.Instruction | None = None
        self.received_ns = 0
        self.withdrawn: p.NoAdvice | None = None

    def _newer(self, seq: int) -> bool:
        if self.last_seq is not None and seq <= self.last_seq:
            return False
        self.last_seq = seq
        return True

    def on_instruction(self, seq: int, body: p.Instruction, now_ns: int) -> p.AckStatus:
        if not self._newer(seq):
            return "superseded"
        # kept even when expired on arrival: it is newer than what was shown, and it will show
        # as stale, so an older advice cannot come back in its place
        self.current, self.received_ns, self.withdrawn = body, now_ns, None
        return "expired" if now_ns >= body.valid_until_ns else "applied"

    def on_no_advice(self, seq: int, body: p.NoAdvice, now_ns: int) -> p.AckStatus:
        if not self._newer(seq):
            return "superseded"
        self.current, self.received_ns, self.withdrawn = None, now_ns, body
        return "applied"

    def view(self, now_ns: int) -> AdviceView:
        cur = self.current
        if cur is None:
            note = self.withdrawn.reason if self.withdrawn else "no advice received"
            return AdviceView(state="none", note=note or "withdrawn", seq=self.last_seq)
        age_ns = max(now_ns - cur.issued_ns, now_ns - self.received_ns, 0)
        if now_ns >= cur.valid_until_ns:
            state, note = "stale", "advice expired"
        elif age_ns > self.staleness_ns:
            state, note = "stale", "advice too old"
        else:
            state, note = "fresh", ""
        return AdviceView(state=state, speed_mps=cur.speed_mps, accel_mps2=cur.accel_mps2,
                          distance_to_merge_m=cur.distance_to_merge_m, reason=cur.reason,
                          vehicle_id=cur.vehicle_id, age_s=age_ns / 1e9, seq=self.last_seq,
                          note=note)


@dataclasses.dataclass
class ObuCounters:
    datagrams_in: int = 0
    instructions: int = 0
    withdrawals: int = 0
    applied: int = 0
    superseded: int = 0
    expired_on_arrival: int = 0
    acks_sent: int = 0
    heartbeats_sent: int = 0
    registrations_sent: int = 0
    send_errors: int = 0
    rejects: dict[str, int] = dataclasses.field(default_factory=dict)

    def reject(self, reason: p.Reason) -> None:
        self.rejects[reason.value] = self.rejects.get(reason.value, 0) + 1


class ObuClient:
    """The OBU's radio end on a UDP socket (non-blocking). Drive it with poll(), or with
    on_readable() when a selector says its socket is readable and maybe_heartbeat() on a timer.
    status() supplies what the vehicle can report of itself (position, speed) for heartbeats."""

    def __init__(self, key: ObuKey, rsu_addr: tuple[str, int], *,
                 bind: tuple[str, int] = ("127.0.0.1", 0), config: ObuConfig | None = None,
                 clock: Callable[[], int] = time.time_ns,
                 status: Callable[[], p.ObuStatus] | None = None) -> None:
        self.config = config or ObuConfig()
        self.obu_id = key.obu_id
        self.rsu_addr = rsu_addr
        self.security = ObuSecurity(key, self.config.security)
        self.board = AdviceBoard(self.config.staleness_s)
        self.counters = ObuCounters()
        self.clock = clock
        self.status = status or p.ObuStatus
        self.last_heard_ns: int | None = None
        # called with every accepted downlink message and what became of it (a display may
        # chime on new advice; tests check nothing is applied twice)
        self.on_message: Callable[[Received, p.AckStatus], None] | None = None
        self._next_beat_ns: int | None = None
        self._last_registration_ns = 0
        self._heartbeat_ns = int(self.config.heartbeat_s * 1e9)
        self._reregister_ns = int(self.config.reregister_s * 1e9)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(bind)
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> ObuClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _send(self, mtype: p.MsgType, body: p.ObuStatus | p.Ack, now_ns: int) -> bool:
        _, data = self.security.seal(mtype, body, now_ns)
        try:
            self.sock.sendto(data, self.rsu_addr)
        except OSError:
            self.counters.send_errors += 1
            return False
        return True

    def register(self, now_ns: int | None = None) -> None:
        """Announce the OBU to the RSU (the first thing it does, and again when not heard)."""
        now_ns = self.clock() if now_ns is None else now_ns
        if self._send(p.MsgType.REGISTRATION, self.status(), now_ns):
            self.counters.registrations_sent += 1
        self._last_registration_ns = now_ns
        self._next_beat_ns = now_ns + self._heartbeat_ns

    def maybe_heartbeat(self, now_ns: int | None = None) -> bool:
        """Send the heartbeat if it is due (registering again if the RSU has been silent too
        long); True if something was sent."""
        now_ns = self.clock() if now_ns is None else now_ns
        if self._next_beat_ns is None:
            self.register(now_ns)
            return True
        if now_ns < self._next_beat_ns:
            return False
        silent = self.last_heard_ns is None or now_ns - self.last_heard_ns > self._reregister_ns
        if silent and now_ns - self._last_registration_ns > self._reregister_ns:
            self.register(now_ns)
            return True
        if self._send(p.MsgType.HEARTBEAT, self.status(), now_ns):
            self.counters.heartbeats_sent += 1
        self._next_beat_ns = now_ns + self._heartbeat_ns
        return True

    def on_readable(self, max_datagrams: int = 64) -> int:
        """Read, verify, apply and acknowledge what has arrived (at most max_datagrams)."""
        n = 0
        for _ in range(max_datagrams):
            try:
                data, _addr = self.sock.recvfrom(_RECV_BYTES)
            except BlockingIOError:
                break
            except OSError:
                continue  # e.g. an ICMP port-unreachable from an RSU that is not up yet
            n += 1
            self._on_datagram(data, self.clock())
        return n

    def _on_datagram(self, data: bytes, now_ns: int) -> None:
        c = self.counters
        c.datagrams_in += 1
        try:
            rec = self.security.open(data, now_ns)
        except p.ProtocolError as e:
            c.reject(e.reason)
            return
        self.last_heard_ns = now_ns
        seq = rec.header.seq
        if rec.header.msg_type is p.MsgType.INSTRUCTION:
            c.instructions += 1
            status = self.board.on_instruction(seq, rec.body, now_ns)  # type: ignore[arg-type]
        else:
            c.withdrawals += 1
            status = self.board.on_no_advice(seq, rec.body, now_ns)  # type: ignore[arg-type]
        if status == "superseded":
            c.superseded += 1
        else:
            c.applied += 1
            if status == "expired":
                c.expired_on_arrival += 1
        if self._send(p.MsgType.ACK, p.Ack(acked_seq=seq, status=status), now_ns):
            c.acks_sent += 1
        if self.on_message is not None:
            self.on_message(rec, status)

    def poll(self, max_datagrams: int = 64) -> int:
        n = self.on_readable(max_datagrams)
        self.maybe_heartbeat()
        return n

    def advice(self, now_ns: int | None = None) -> AdviceView:
        return self.board.view(self.clock() if now_ns is None else now_ns)

    def link_age_s(self, now_ns: int | None = None) -> float | None:
        """Seconds since the RSU was last heard (an authentic datagram), None if never."""
        if self.last_heard_ns is None:
            return None
        now_ns = self.clock() if now_ns is None else now_ns
        return max(0.0, (now_ns - self.last_heard_ns) / 1e9)


# ---------------------------------------------------------------------------------------------
# What the driver sees


def action(accel_mps2: float, dead_band_mps2: float = DEAD_BAND_MPS2) -> str:
    if accel_mps2 > dead_band_mps2:
        return "ACCELERATE"
    if accel_mps2 < -dead_band_mps2:
        return "BRAKE"
    return "HOLD SPEED"


def render(view: AdviceView, *, obu_id: str = "", link_age_s: float | None = None,
           dead_band_mps2: float = DEAD_BAND_MPS2, link_lost_s: float = 10.0) -> list[str]:
    """The OBU screen as text lines. Only fresh advice shows a speed: stale advice is shown as
    no advice, with why, so the driver is never given a number nobody stands behind.

    The header names the vehicle the advice was computed for (the roadside's id of this car:
    a wrong one means a wrong binding) and when the RSU was last heard; an RSU that gives no
    advice stays silent for up to reregister_s (5 s) between registrations, so only a silence
    beyond link_lost_s is called out as a lost link."""
    if link_age_s is None:
        link = "RSU not heard"
    elif link_age_s > link_lost_s:
        link = f"RSU not heard for {link_age_s:.0f} s: out of range?"
    else:
        link = f"RSU heard {link_age_s:.1f} s ago"
    who = f"OBU {obu_id}" + (f" (vehicle {view.vehicle_id})"
                             if view.fresh and view.vehicle_id else "")
    lines = [f"{who}  |  {link}".strip()]
    if view.fresh:
        assert view.speed_mps is not None and view.accel_mps2 is not None
        lines.append(f"  ADVISED SPEED  {view.speed_mps * 3.6:5.0f} km/h")
        lines.append(f"  {action(view.accel_mps2, dead_band_mps2):<12}({view.accel_mps2:+.1f} "
                     "m/s2)")
        if view.distance_to_merge_m is not None:
            # the distance to where the merge lane ends: the merge must be done before it
            lines.append(f"  must merge in {view.distance_to_merge_m:.0f} m (lane ends)")
        else:
            lines.append("  merge distance unknown")
        age = f"{view.age_s:.1f} s" if view.age_s is not None else "?"
        lines.append(f"  advice {age} old" + (f": {view.reason}" if view.reason else ""))
    else:
        lines.append("  NO ADVICE  drive on your own")
        why = view.note
        if view.state == "stale" and view.age_s is not None:
            why = f"{why}, {view.age_s:.1f} s old"
        lines.append(f"  ({why})")
    return lines


# ---------------------------------------------------------------------------------------------
# Command line


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rampguide obu",
                                 description="an OBU client with a text display (also: python -m "
                                             "services.rsu_gateway.obu)",
                                 epilog="operator commands to the RSU gateway: rampguide obu "
                                        "bind OBU VEHICLE, rampguide obu unbind OBU (each "
                                        "--help)")
    ap.add_argument("--obu", required=True, help="this OBU's id (must match the key file)")
    ap.add_argument("--key", type=Path, required=True, help="this OBU's key file")
    ap.add_argument("--rsu", type=_host_port, required=True, metavar="HOST:PORT",
                    help="the RSU's radio address")
    ap.add_argument("--bind", type=_host_port, default=("127.0.0.1", 0), metavar="HOST:PORT",
                    help="local address (default 127.0.0.1, any port)")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--once", action="store_true",
                     help="register, wait up to --wait-s for the RSU, show the display once")
    how.add_argument("--seconds", type=float, default=None, help="run this long, then stop")
    ap.add_argument("--wait-s", type=float, default=2.0, help="with --once: how long to wait")
    ap.add_argument("--redraw-s", type=float, default=0.5, help="display refresh period")
    args = ap.parse_args(argv)
    try:
        key = load_obu_key(args.key)
    except KeyStoreError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if key.obu_id != args.obu:
        print(f"error: {args.key} is the key of OBU {key.obu_id!r}, not {args.obu!r}",
              file=sys.stderr)
        return 2
    tty = sys.stdout.isatty()
    with ObuClient(key, args.rsu, bind=args.bind) as client:
        client.register()
        if args.once:
            deadline = time.monotonic() + args.wait_s
            # wait for the RSU's answer, and a little more for advice that follows it
            while time.monotonic() < deadline and client.board.current is None:
                if client.last_heard_ns is not None and client.link_age_s() > 0.3:
                    break
                select.select([client.sock], [], [], 0.05)
                client.poll()
            print("\n".join(render(client.advice(), obu_id=key.obu_id,
                                   link_age_s=client.link_age_s())))
            return 0 if client.last_heard_ns is not None else 1
        end = None if args.seconds is None else time.monotonic() + args.seconds
        next_draw = 0.0
        try:
            while end is None or time.monotonic() < end:
                select.select([client.sock], [], [], 0.05)
                client.poll()
                now = time.monotonic()
                if now >= next_draw:
                    lines = render(client.advice(), obu_id=key.obu_id,
                                   link_age_s=client.link_age_s())
                    # a terminal is redrawn in place; a pipe or a file gets one frame a redraw
                    print(("\x1b[H\x1b[2J" if tty else "") + "\n".join(lines)
                          + ("" if tty else "\n"), flush=True)
                    next_draw = now + args.redraw_s
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
