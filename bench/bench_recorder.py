"""Recorder load: every recorded topic at 10x its nominal rate, into a real recorder process on
loopback, for a fixed time; then the MCAP file is read back.

    .venv/bin/python -m bench.bench_recorder [--seconds 10] [--factor 10] [--cameras 2]

Loss is detected two ways: per key, the messages in the finished file against the messages the
publisher sent (the publisher counts them), and the recorder's own count of gaps in each
publisher's `seq` numbers. The anchor is the required message rate: the ratio printed is
the rate written over the rate offered.
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader

from bench.bench_bus import scene
from rampguide import bus as busmod
from rampguide import config
from schemas import messages as m
from schemas import topics

SITE = config.load().site.name


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--factor", type=float, default=10.0)
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--vehicles", type=int, default=20, help="OBU instruction keys")
    args = ap.parse_args()
    out = Path(tempfile.mkdtemp(prefix="rampguide-bench-rec-"))
    hub = free_port()
    rec = subprocess.Popen([sys.executable, "-m", "services.recorder.main", "--site", SITE,
                            "--out", str(out), "--listen", f"tcp/127.0.0.1:{free_port()}",
                            "--connect", f"tcp/127.0.0.1:{hub}"], cwd=config.ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bus = busmod.Bus.open(busmod.loopback_config(hub), "bench", "load", SITE,
                          heartbeat_period_s=None)
    deadline = time.monotonic() + 30
    while ("recorder", "1") not in set(bus.alive(timeout_s=0.3)):
        if time.monotonic() > deadline:
            raise SystemExit("the recorder did not come up")
    time.sleep(1.0)

    traj = scene(100, 0)
    tracks = [m.Track(track_id=i, x1_px=10.0, y1_px=10.0, x2_px=50.0, y2_px=40.0,
                      class_name="car", score=0.9, part="mainline", distance_m=10.0 * i,
                      lane=0, x_m=1.0, y_m=2.0) for i in range(30)]
    dets = [m.Detection(x1_px=10.0, y1_px=10.0, x2_px=50.0, y2_px=40.0, class_name="car",
                        score=0.9) for _ in range(30)]
    advice = [m.AdviceMsg(vehicle_id=f"v{i}", accel_mps2=0.2, speed_mps=20.0, leader_id=None,
                          gap_m=None, state="free", reason="R2", valid_until_ns=1)
              for i in range(args.vehicles)]
    # (topic, fields, rate_hz, message factory)
    streams = []
    for c in range(args.cameras):
        cam = f"c{c}"
        streams += [
            ("cam.frame", {"camera": cam}, topics.TOPICS["cam.frame"].rate_hz,
             lambda k, cam=cam: m.CameraFrameMeta(camera_id=cam, frame_index=k, width_px=640,
                                                  height_px=360)),
            ("cam.detections", {"camera": cam}, topics.TOPICS["cam.detections"].rate_hz,
             lambda k, cam=cam: m.Detections(camera_id=cam, frame_index=k, detections=dets)),
            ("cam.tracks", {"camera": cam}, topics.TOPICS["cam.tracks"].rate_hz,
             lambda k, cam=cam: m.CameraTracks(camera_id=cam, frame_index=k, tracks=tracks)),
        ]
    streams += [
        ("trajectories", {}, topics.TOPICS["trajectories"].rate_hz,
         lambda k: m.Trajectories(site=SITE, trajectories=traj)),
        ("guidance", {}, topics.TOPICS["guidance"].rate_hz,
         lambda k: m.Guidance(site=SITE, cycle=k, target_id=None, advice=advice,
                              inputs_stale=False)),
        ("sim.clock", {}, topics.TOPICS["sim.clock"].rate_hz,
         lambda k: m.SimClock(sim_time_s=float(k), real_time_factor=1.0)),
    ]
    for i in range(args.vehicles):
        streams.append(("obu.instruction", {"vehicle": f"v{i}"},
                        topics.TOPICS["obu.instruction"].rate_hz,
                        lambda k, i=i: m.ObuInstruction(vehicle_id=f"v{i}", obu_id=f"v{i}",
                                                        speed_mps=20.0, accel_mps2=0.0,
                                                        reason="R2", valid_until_ns=1)))
    offered_hz = sum(r * args.factor for _, _, r, _ in streams)
    sent: Counter[str] = Counter()
    next_t = [0.0] * len(streams)
    k_of = [0] * len(streams)
    t0 = time.monotonic()
    while (now := time.monotonic() - t0) < args.seconds:
        for j, (topic, fields, rate, make) in enumerate(streams):
            while next_t[j] <= now:
                k_of[j] += 1
                bus.publish(topic, make(k_of[j]), block=True, **fields)
                sent[topics.key(topic, site=SITE, **fields)] += 1
                next_t[j] += 1.0 / (rate * args.factor)
        time.sleep(0.001)
    elapsed = time.monotonic() - t0
    time.sleep(1.5)
    rec.send_signal(signal.SIGINT)
    log, _ = rec.communicate(timeout=60)
    bus.close()
    got: Counter[str] = Counter()
    for f in sorted(out.glob("*.mcap")):
        with open(f, "rb") as fh:
            for _s, ch, _msg in make_reader(fh).iter_messages():
                if not ch.topic.split("/")[2] == "health":
                    got[ch.topic] += 1
    lost = {k: sent[k] - got.get(k, 0) for k in sent if sent[k] != got.get(k, 0)}
    total_sent = sum(sent.values())
    total_got = sum(got[k] for k in sent)
    print(f"recorder at {args.factor:g}x nominal: {len(sent)} keys, offered "
          f"{offered_hz:.0f} msg/s for {elapsed:.1f} s: sent {total_sent}, in the file "
          f"{total_got}, lost {total_sent - total_got} ({len(lost)} keys with loss)")
    print(f"ratio written/offered: x{total_got / total_sent:.4f} "
          f"(achieved {total_got / elapsed:.0f} msg/s)")
    print("recorder's own report: " + (log.strip().splitlines()[-1] if log.strip() else "-"))


if __name__ == "__main__":
    main()
