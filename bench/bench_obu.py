"""The RSU radio under load: N OBUs on loopback, each advised at 10 Hz, and the gateway's latency
from "advice in" (the call that hands the radio a cycle's instructions) to each datagram sent,
beside an anchor measured in the same run: a bare sendto loop of as many datagrams of the same
size to the same OBU sockets, without msgpack, HMAC or bookkeeping.

    .venv/bin/python -m bench.bench_obu [--obus 500] [--seconds 6] [--rate-hz 10]

The OBUs run in one client process (one socket each, driven by one selector), so the RSU
process measures only its own work. Radio and anchor batches alternate within each cycle (the
anchor half a cycle after the radio), so both see the same machine load. The OBUs verify every
instruction and acknowledge it; the anchor's datagrams are refused by them as bad_magic, which
costs them one comparison. Latency is time.perf_counter_ns() after each sendto minus before the
call, over every datagram of every cycle; "batch" is the last datagram of a cycle.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import selectors
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from schemas.messages import ObuInstruction
from services.rsu_gateway import keys
from services.rsu_gateway import protocol as p
from services.rsu_gateway.obu import ObuClient, ObuConfig
from services.rsu_gateway.radio import RadioConfig, RsuRadio

S = 1_000_000_000


def obu_ids(n: int) -> list[str]:
    return [f"obu{i:04d}" for i in range(n)]


# -- the client process ------------------------------------------------------------------


def client_main(store: Path, rsu_port: int, n: int, seconds: float) -> int:
    clients = [ObuClient(keys.load_obu_key(keys.obu_key_path(store, oid)),
                         ("127.0.0.1", rsu_port), config=ObuConfig(heartbeat_s=1.0))
               for oid in obu_ids(n)]
    sel = selectors.DefaultSelector()
    for c in clients:
        sel.register(c.sock, selectors.EVENT_READ, c)
    sel.register(sys.stdin, selectors.EVENT_READ, None)  # EOF: the RSU side is done
    for c in clients:
        c.register()
    print(json.dumps({"ready": n}), flush=True)
    end = time.monotonic() + seconds
    next_beat = next_sample = time.monotonic()
    fresh_samples: list[int] = []  # OBUs showing fresh advice, once a second
    cpu0 = time.process_time()
    done = False
    while time.monotonic() < end and not done:
        for sk, _ in sel.select(timeout=0.01):
            if sk.data is None:
                done = not sys.stdin.readline()
                continue
            sk.data.on_readable()
        if time.monotonic() >= next_beat:
            now_ns = time.time_ns()
            for c in clients:
                c.maybe_heartbeat(now_ns)
            next_beat += 0.1
        if time.monotonic() >= next_sample:
            now_ns = time.time_ns()
            fresh_samples.append(sum(c.advice(now_ns).fresh for c in clients))
            next_sample += 1.0
    cpu_s = time.process_time() - cpu0
    total: dict[str, int] = {}
    for c in clients:
        for k, v in vars(c.counters).items():
            if k == "rejects":
                for r, m in v.items():
                    total[f"reject.{r}"] = total.get(f"reject.{r}", 0) + m
            else:
                total[k] = total.get(k, 0) + v
        c.close()
    print(json.dumps({"counters": total, "fresh_samples": fresh_samples, "cpu_s": cpu_s}),
          flush=True)
    return 0


# -- the RSU process ---------------------------------------------------------------------


def pct(values: list[int], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.int64), q)) / 1e6


def wait_and_poll(radio: RsuRadio, until: float) -> None:
    """Serve acknowledgements and heartbeats until the monotonic time `until`."""
    while True:
        left = until - time.monotonic()
        if left <= 0:
            return
        select.select([radio.sock], [], [], min(left, 0.005))
        radio.poll()


def run(n: int, seconds: float, rate_hz: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_obu_") as tmp:
        store_dir = Path(tmp) / "keys"
        keys.provision(store_dir, obu_ids(n))
        radio = RsuRadio(keys.load_store(store_dir), config=RadioConfig())
        anchor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client = subprocess.Popen(
            [sys.executable, "-m", "bench.bench_obu", "--client", "--store", str(store_dir),
             "--rsu-port", str(radio.address[1]), "--obus", str(n),
             "--seconds", str(seconds + 15)],  # a bound only: it stops when told
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            cwd=Path(__file__).resolve().parent.parent)
        try:
            assert client.stdout is not None
            json.loads(client.stdout.readline())  # ready
            deadline = time.monotonic() + 10
            while len(radio.obus) < n and time.monotonic() < deadline:
                wait_and_poll(radio, time.monotonic() + 0.05)
            if len(radio.obus) < n:
                raise RuntimeError(f"only {len(radio.obus)} of {n} OBUs registered")
            vids = [f"r.{i}" for i in range(n)]
            binding = dict(zip(vids, obu_ids(n), strict=True))
            addrs = [radio.obus[o].addr for o in obu_ids(n)]
            period_s = 1.0 / rate_hz
            radio_lat: list[int] = []
            radio_batch: list[int] = []
            anchor_lat: list[int] = []
            anchor_batch: list[int] = []
            size_bytes = 0
            cpu0 = time.process_time()
            t_next = time.monotonic() + period_s
            cycles = int(seconds * rate_hz)
            warmup = 2  # first calls pay for imports, caches and socket buffers: not measured
            for k in range(-warmup, cycles):
                wait_and_poll(radio, t_next)
                now = time.time_ns()
                # the input of the call: a cycle's instructions, as the gateway core makes them
                insts = [ObuInstruction(t_ns=now, vehicle_id=v, obu_id=v,
                                        speed_mps=20.0 + (i + k) % 10, accel_mps2=0.5,
                                        reason="R2: gap behind m0.4",
                                        valid_until_ns=now + 3 * S // 2)
                         for i, v in enumerate(vids)]
                dists = {v: 100.0 + i % 50 for i, v in enumerate(vids)}
                t0 = time.perf_counter_ns()
                rep = radio.send(insts, binding, dists, trace=True)
                assert rep.sent_perf_ns is not None
                if k >= 0:
                    radio_lat.extend(t - t0 for t in rep.sent_perf_ns)
                    radio_batch.append(rep.sent_perf_ns[-1] - t0)
                if not size_bytes:
                    entry = radio.obus[obu_ids(n)[0]]
                    size_bytes = len(radio.security.seal(
                        p.MsgType.INSTRUCTION, entry.last_advice(), entry.obu_id, now)[1])
                    payload = b"AN" + bytes(size_bytes - 2)
                wait_and_poll(radio, t_next + period_s / 2)
                t0 = time.perf_counter_ns()
                sent_at = []
                for a in addrs:
                    anchor.sendto(payload, a)
                    sent_at.append(time.perf_counter_ns())
                if k >= 0:
                    anchor_lat.extend(t - t0 for t in sent_at)
                    anchor_batch.append(sent_at[-1] - t0)
                t_next += period_s
            wait_and_poll(radio, time.monotonic() + 0.5)  # the last acks
            rsu_cpu_s = time.process_time() - cpu0
            assert client.stdin is not None
            client.stdin.close()
            out = json.loads(client.stdout.readline())
        finally:
            client.wait(timeout=30)
            anchor.close()
            radio.close()
    c = radio.counters
    return {
        "obus": n, "rate_hz": rate_hz, "cycles": cycles, "datagram_bytes": size_bytes,
        "radio_p50_ms": pct(radio_lat, 50), "radio_p99_ms": pct(radio_lat, 99),
        "anchor_p50_ms": pct(anchor_lat, 50), "anchor_p99_ms": pct(anchor_lat, 99),
        "radio_batch_p50_ms": pct(radio_batch, 50), "radio_batch_p99_ms": pct(radio_batch, 99),
        "anchor_batch_p50_ms": pct(anchor_batch, 50),
        "anchor_batch_p99_ms": pct(anchor_batch, 99),
        "sent": c.sent, "acks": c.acks, "losses": c.losses,
        "send_errors": c.send_errors, "rsu_rejects": c.rejects,
        "ack_rtt_p50_ms": pct(list(radio.ack_rtt_ns), 50),
        "ack_rtt_p99_ms": pct(list(radio.ack_rtt_ns), 99),
        "rsu_cpu_s": rsu_cpu_s, "client": out,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obus", type=int, default=500)
    ap.add_argument("--seconds", type=float, default=6.0, help="measured time (default 6)")
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--client", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--store", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--rsu-port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.client:
        return client_main(args.store, args.rsu_port, args.obus, args.seconds)
    r = run(args.obus, args.seconds, args.rate_hz)
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    cl = r["client"]["counters"]
    print(f"{r['obus']} OBUs at {r['rate_hz']:g} Hz, {r['cycles']} cycles, "
          f"{r['datagram_bytes']}-byte instruction datagrams (pid {os.getpid()})")
    print("latency advice in -> datagram sent, every datagram of every cycle:")
    print(f"  radio (msgpack + HMAC + bookkeeping)  p50 {r['radio_p50_ms']:.3f} ms  "
          f"p99 {r['radio_p99_ms']:.3f} ms")
    print(f"  anchor (bare sendto, same bytes/dest)  p50 {r['anchor_p50_ms']:.3f} ms  "
          f"p99 {r['anchor_p99_ms']:.3f} ms")
    print(f"  ratio radio / anchor                   "
          f"p50 x{r['radio_p50_ms'] / r['anchor_p50_ms']:.2f}  "
          f"p99 x{r['radio_p99_ms'] / r['anchor_p99_ms']:.2f}")
    print(f"whole batch of {r['obus']}: radio p50 {r['radio_batch_p50_ms']:.2f} ms p99 "
          f"{r['radio_batch_p99_ms']:.2f} ms; anchor p50 {r['anchor_batch_p50_ms']:.2f} ms p99 "
          f"{r['anchor_batch_p99_ms']:.2f} ms")
    print(f"per datagram: radio {r['radio_batch_p50_ms'] * 1e3 / r['obus']:.1f} us, anchor "
          f"{r['anchor_batch_p50_ms'] * 1e3 / r['obus']:.1f} us (batch p50 / N)")
    print(f"delivery: sent {r['sent']}, acked {r['acks']} ({r['acks'] / max(r['sent'], 1):.1%})"
          f", lost {r['losses']}, send errors {r['send_errors']}; ack round trip p50 "
          f"{r['ack_rtt_p50_ms']:.2f} ms p99 {r['ack_rtt_p99_ms']:.2f} ms; RSU rejects "
          f"{r['rsu_rejects'] or 'none'}")
    print(f"OBUs: applied {cl.get('applied', 0)}, superseded {cl.get('superseded', 0)}, "
          f"rejects {({k: v for k, v in cl.items() if k.startswith('reject.')})} (the anchor's "
          f"datagrams are the bad_magic), fresh each second {r['client']['fresh_samples']}")
    print(f"CPU: RSU process {r['rsu_cpu_s']:.2f} s, OBU process {r['client']['cpu_s']:.2f} s "
          f"over the run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
