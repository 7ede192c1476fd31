"""Bus latency and throughput between processes on loopback, this project's Bus (typed, validated
msgpack) against raw Zenoh put/subscribe of the same bytes (the anchor), in the same run; and the
closed-loop latency twin-state -> guidance -> gateway -> instructions with 100 vehicles.

    .venv/bin/python -m bench.bench_bus [--messages 2000]

One-way latency is measured with the publisher's time.time_ns() carried in the message (both
processes share the machine clock). Every number is a median or percentile over the run.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from rampguide import bus as busmod
from rampguide import config
from schemas import topics
from schemas.messages import AdviceMsg, Guidance, ObuInstruction, Trajectories, Trajectory

SITE = config.load().site


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scene(n: int, k: int) -> list[Trajectory]:
    """n vehicles: a fifth equipped on R2/R3, the rest on the mainline."""
    out = []
    for i in range(n):
        if i % 5 == 0:
            part, dist, eq = ("r2", 10.0 + (i * 7 + k) % 80, True) if i % 10 == 0 else (
                "r3", 5.0 + (i * 3 + k) % 120, True)
        else:
            part, dist, eq = "mainline", 20.0 * i + k % 20, False
        out.append(Trajectory(vehicle_id=f"v{i}", part=part, distance_m=dist, lane=0,
                              speed_mps=20.0 + i % 7, accel_mps2=0.1, length_m=5.0, equipped=eq,
                              pos_std_m=0.2, speed_std_mps=0.1))
    return out


def guidance_msg(n: int) -> Guidance:
    return Guidance(site=SITE.name, cycle=1, target_id="v0", inputs_stale=False, advice=[
        AdviceMsg(vehicle_id=f"v{i}", accel_mps2=0.5, speed_mps=22.0, leader_id="m1",
                  gap_m=30.0, state="slot", reason="R2: gap behind m1", valid_until_ns=1)
        for i in range(n)])


# -- the receiving process ---------------------------------------------------------------

def receiver(port: int, hub: int, kind: str, count: int) -> None:
    """Collect one-way latencies (ns) of `count` messages and print them as JSON."""
    cfg = busmod.loopback_config(port, [hub])
    lat: list[int] = []
    done = threading.Event()
    if kind.startswith("raw"):
        session = zenoh.open(cfg)

        def on_raw(sample: zenoh.Sample) -> None:
            now = time.time_ns()
            t_ns = int.from_bytes(sample.payload.to_bytes()[:8], "little")
            lat.append(now - t_ns)
            if len(lat) >= count:
                done.set()

        session.declare_subscriber(topics.wildcard("trajectories", site=SITE.name), on_raw)
        print("ready", flush=True)
        done.wait(120)
        session.close()
    else:
        bus = busmod.Bus.open(cfg, "bench", "rx", SITE.name, heartbeat_period_s=None)
        topic = "trajectories" if kind == "bus-trajectories" else "guidance"

        def on_msg(msg, _key) -> None:
            lat.append(time.time_ns() - msg.t_ns)
            if len(lat) >= count:
                done.set()

        bus.subscribe(topic, on_msg)
        print("ready", flush=True)
        done.wait(120)
        bus.close()
    print(json.dumps(lat), flush=True)


def one_way(kind: str, n_msgs: int, rate_hz: float, payload_vehicles: int) -> dict[str, float]:
    hub = free_port()
    rx_port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "bench.bench_bus", "--receiver", kind,
                             "--port", str(rx_port), "--hub", str(hub), "--messages",
                             str(n_msgs)], stdout=subprocess.PIPE, text=True, cwd=config.ROOT)
    cfg = busmod.loopback_config(hub)
    traj = scene(payload_vehicles, 0)
    g = guidance_msg(payload_vehicles // 5)
    if kind.startswith("raw"):
        session = zenoh.open(cfg)
        pub = session.declare_publisher(topics.key("trajectories", site=SITE.name))
        body = Trajectories(site=SITE.name, trajectories=traj)
        from schemas.messages import encode
        raw = encode(body)

        def send() -> None:
            pub.put(time.time_ns().to_bytes(8, "little") + raw)
    else:
        bus = busmod.Bus.open(cfg, "bench", "tx", SITE.name, heartbeat_period_s=None)

        def send() -> None:
            if kind == "bus-trajectories":
                bus.publish("trajectories", Trajectories(t_ns=time.time_ns(), site=SITE.name,
                                                         trajectories=traj))
            else:
                bus.publish("guidance", Guidance(t_ns=time.time_ns(), site=g.site, cycle=1,
                                                 target_id=g.target_id, advice=g.advice,
                                                 inputs_stale=False))
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.5)  # let the sessions finish meeting each other
    t0 = time.perf_counter()
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    for i in range(n_msgs + 20):
        send()
        if period:
            delay = t0 + (i + 1) * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
    sent_s = time.perf_counter() - t0
    lat = json.loads(proc.stdout.readline())
    proc.wait(timeout=30)
    if kind.startswith("raw"):
        session.close()
    else:
        bus.close()
    arr = np.array(lat[: n_msgs]) / 1e6
    return {"p50_ms": float(np.percentile(arr, 50)), "p99_ms": float(np.percentile(arr, 99)),
            "received": len(lat), "msgs_per_s": (n_msgs + 20) / sent_s}


# -- closed loop -------------------------------------------------------------------------

def closed_loop(n_vehicles: int, cycles: int) -> dict[str, float]:
    """Trajectories of n vehicles at 10 Hz -> guidance process -> gateway process -> all the
    instructions of that snapshot back: time from publication to the last instruction."""
    hub = free_port()
    sets = ["--set", "guidance.cycle_s=0.1", "--set", "guidance.mode=gap"]
    procs = [subprocess.Popen([sys.executable, "-m", mod, "--listen",
                               f"tcp/127.0.0.1:{free_port()}", "--connect",
                               f"tcp/127.0.0.1:{hub}", *sets], cwd=config.ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for mod in ("services.guidance.main", "services.rsu_gateway.main")]
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "twin", "bench", SITE.name,
                          heartbeat_period_s=None)
    expected: dict[int, int] = {}
    got: dict[int, int] = {}
    sent: dict[int, float] = {}
    finished: dict[int, float] = {}
    lock = threading.Lock()

    def on_guidance(g: Guidance, _k: str) -> None:
        with lock:
            expected[g.t_ns] = sum(1 for a in g.advice if a.valid)

    def on_instr(m: ObuInstruction, _k: str) -> None:
        now = time.perf_counter()
        with lock:
            if m.withdraw:
                return
            got[m.t_ns] = got.get(m.t_ns, 0) + 1
            if m.t_ns in expected and got[m.t_ns] >= expected[m.t_ns] \
                    and m.t_ns not in finished:
                finished[m.t_ns] = now

    bus.subscribe("guidance", on_guidance)
    bus.subscribe("obu.instruction", on_instr, vehicle=None)
    try:
        deadline = time.monotonic() + 30
        while len(bus.alive(timeout_s=0.3)) < 3 and time.monotonic() < deadline:
            time.sleep(0.2)
        base = time.time_ns() // 100_000_000 * 100_000_000
        for k in range(1, cycles + 1):
            t_ns = base + k * 100_000_000
            with lock:
                sent[t_ns] = time.perf_counter()
            bus.publish("trajectories", Trajectories(t_ns=t_ns, site=SITE.name,
                                                     trajectories=scene(n_vehicles, k)))
            time.sleep(0.1)
        time.sleep(1.0)
    finally:
        bus.close()
        for p in procs:
            p.terminate()
            p.wait(timeout=10)
    with lock:
        lat = [1000 * (finished[t] - sent[t]) for t in sent if t in finished]
    arr = np.array(lat)
    return {"p50_ms": float(np.percentile(arr, 50)), "p99_ms": float(np.percentile(arr, 99)),
            "cycles": len(lat), "of": cycles,
            "advised_per_cycle": statistics.median(expected.values()) if expected else 0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=2000)
    ap.add_argument("--receiver", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--hub", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.receiver:
        receiver(args.port, args.hub, args.receiver, args.messages)
        return
    n = args.messages
    print(f"one-way latency between two processes on loopback, {n} messages at 200 Hz, "
          "trajectories of 100 vehicles")
    raw = one_way("raw", n, 200.0, 100)
    ours = one_way("bus-trajectories", n, 200.0, 100)
    adv = one_way("bus-guidance", n, 200.0, 100)
    print(f"{'':26}{'p50 ms':>10}{'p99 ms':>10}")
    print(f"{'raw zenoh (anchor)':26}{raw['p50_ms']:>10.3f}{raw['p99_ms']:>10.3f}")
    print(f"{'Bus: trajectories':26}{ours['p50_ms']:>10.3f}{ours['p99_ms']:>10.3f}")
    print(f"{'Bus: guidance (20 adv.)':26}{adv['p50_ms']:>10.3f}{adv['p99_ms']:>10.3f}")
    print(f"ratio Bus/raw: p50 x{ours['p50_ms'] / raw['p50_ms']:.2f}, "
          f"p99 x{ours['p99_ms'] / raw['p99_ms']:.2f}")
    print("\nthroughput, flat out:")
    raw_t = one_way("raw", n, 0.0, 100)
    ours_t = one_way("bus-trajectories", n, 0.0, 100)
    print(f"raw zenoh {raw_t['msgs_per_s']:.0f} msg/s, Bus {ours_t['msgs_per_s']:.0f} msg/s "
          f"(ratio x{ours_t['msgs_per_s'] / raw_t['msgs_per_s']:.2f}); received "
          f"{raw_t['received']} and {ours_t['received']} of {n}")
    loop = closed_loop(100, 100)
    print(f"\nclosed loop, 100 vehicles at 10 Hz: trajectories -> guidance -> gateway -> "
          f"instructions: p50 {loop['p50_ms']:.1f} ms, p99 {loop['p99_ms']:.1f} ms over "
          f"{loop['cycles']}/{loop['of']} cycles ({loop['advised_per_cycle']:.0f} vehicles "
          f"advised per cycle; target p99 < 50 ms)")


if __name__ == "__main__":
    main()
