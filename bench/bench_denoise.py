"""CPU per track update of the streaming denoiser, against the exact fixed-lag smoother.

    .venv/bin/python -m bench.bench_denoise [--tracks 30] [--seconds 40] [--repeats 3]

The issue's target is at most 50 µs of CPU per track update at 25 Hz with a lag of at most 1 s.
Measured: `StreamSmoother` (what the denoise service runs per vehicle; lag 0.5-1.0 s) and, as
the anchor in the same run, `core.FixedLagSmoother` (the exact fixed-lag smoother: one RTS pass
per update, lag 0.5 s); both on the synthetic 25 Hz tracks of the denoising evaluation, both
fed the same samples. Also the whole service core per camera observation: `Fusion.on_tracks`
on frames of 30 vehicles (association, jump check, smoothing), which is what one camera frame
costs the denoise process. CPU is time.process_time; medians over repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time

from schemas.messages import CameraTracks, Track
from services.denoise.core import FixedLagSmoother
from services.denoise.evaluate import synthetic_camera
from services.denoise.fusion import Fusion
from services.denoise.streaming import StreamSmoother
from services.guidance.core import Geometry


def per_update_us(make, tracks) -> float:
    n = 0
    c0 = time.process_time()
    for tr in tracks:
        sm = make()
        for t, z in zip(tr.t.tolist(), tr.z.tolist(), strict=True):
            sm.update(t, z)
        n += len(tr.t)
    return (time.process_time() - c0) / n * 1e6


def fusion_per_observation_us(n_vehicles: int, frames: int) -> float:
    geo = Geometry(800.0, 150.0, 100.0, 150.0, 100 / 3.6)
    fusion = Fusion(geo)
    dt = 0.04
    msgs = []
    for k in range(frames):
        trs = [Track(track_id=i, x1_px=0.0, y1_px=0.0, x2_px=1.0, y2_px=1.0, class_name="car",
                     score=0.9, part="mainline", distance_m=10.0 + 12.0 * i + 25.0 * k * dt,
                     lane=i % 2, x_m=0.0, y_m=0.0) for i in range(n_vehicles)]
        msgs.append(CameraTracks(t_ns=1_000_000_000 + round(k * dt * 1e9), camera_id="a",
                                 frame_index=k, tracks=trs))
    c0 = time.process_time()
    for m in msgs:
        fusion.on_tracks(m)
    return (time.process_time() - c0) / (frames * n_vehicles) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_denoise", description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=30)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    tracks = [tr for s in range((args.tracks + 2) // 3)
              for tr in synthetic_camera(s, 25.0, 3, args.seconds)][:args.tracks]
    stream, exact, fused = [], [], []
    for _ in range(args.repeats):
        stream.append(per_update_us(lambda: StreamSmoother(0.5, 0.5), tracks))
        exact.append(per_update_us(lambda: FixedLagSmoother(0.5), tracks))
        fused.append(fusion_per_observation_us(30, 250))
    s, e, f = (statistics.median(x) for x in (stream, exact, fused))
    samples = sum(len(tr.t) for tr in tracks)
    print(f"{len(tracks)} synthetic 25 Hz tracks, {samples} samples, {args.repeats} repeats "
          "(medians)")
    print(f"  StreamSmoother (lag 0.5-1.0 s)        {s:8.1f} us CPU per update")
    print(f"  FixedLagSmoother, exact (anchor)      {e:8.1f} us CPU per update")
    print(f"  ratio anchor / stream                 x{e / s:.1f}")
    print(f"  Fusion.on_tracks, 30 vehicles/frame   {f:8.1f} us CPU per observation")
    print("  target: at most 50 us per track update")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
