"""Frames per second of the perception model (DNN1 + DNN2, services/perception/model.py) on one
CPU core at 640x360, for the ways it can be run, against plain fp32 eager PyTorch.

    .venv/bin/python -m bench.bench_perception [--frames 40] [--repeats 3] [--seed 1003]

The issue's target: detection + embedding + association at >= 25 frames/s per camera on one
core. Frames are rendered by the synthetic camera (sim/render.py) from a seed the weights were
not trained on, so the detection count per frame is realistic (it sets DNN2's work). Variants:

- fp32 eager: the trained model as loaded, batch norm unfolded (the anchor);
- fp32 eager, folded: batch norm folded into the convolutions (what Detector runs by default);
- TorchScript: the scripted, frozen file that train.py exports;
- channels_last: eager, folded, NHWC tensors;
- bf16 autocast: eager, folded, convolutions in bfloat16 (oneDNN; fast only on CPUs with
  AVX-512 BF16 or AMX, and it changes the scores a little: reported as the largest score
  difference and the detection count against the anchor);
- two sizes: the default path also run on the frame at half the size, its tall boxes taken in
  (services/perception/scales.py, the perception.second_scale option; slower by design);
- the second size alone: the default path on the frame resized to half its width (the extra
  run of two sizes, resizing included, without the merge: its share of the two-size cost).

Each variant's time is the median over all frames of all repeats of the wall time of detect(),
after a warm-up; 'assoc' adds the cosine-similarity Hungarian assignment to the previous frame
(what the tracker does per frame). torch runs on one thread throughout. The pipeline's image
stabiliser (services/perception/stabilize.py: the sway estimate, OpenCV) is timed on the same
frames and added to the default path's figure.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from services.perception.core import TrackerParams
from services.perception.model import (
    WEIGHTS_DIR,
    Detections,
    Detector,
    PerceptionModel,
    load_model,
)
from services.perception.scales import SECOND_SCALE_MIN_HEIGHT, ScaledDetector, upscale_frame


class _EagerUnfolded:
    """detect() of the model exactly as trained (no folding), the anchor."""

    def __init__(self, model: PerceptionModel, score_threshold: float) -> None:
        self.model = model
        self.score_threshold = score_threshold

    @torch.inference_mode()
    def detect(self, frame_bgr: np.ndarray) -> Detections:
        boxes, scores, classes, emb = self.model(torch.from_numpy(frame_bgr),
                                                 self.score_threshold)
        return Detections(boxes.numpy(), scores.numpy(), classes.numpy(), emb.numpy())


class _HalfSize:
    """detect() on the frame resized to half its width: the second size's run alone."""

    def __init__(self, detector: Detector) -> None:
        self.detector = detector

    def detect(self, frame_bgr: np.ndarray) -> Detections:
        return self.detector.detect(upscale_frame(frame_bgr, frame_bgr.shape[1] // 2))


def associate(prev: np.ndarray, cur: np.ndarray) -> int:
    """Hungarian assignment on cosine similarity, as the tracker makes it; returns the pairs."""
    if len(prev) == 0 or len(cur) == 0:
        return 0
    rows, _ = linear_sum_assignment(-(prev @ cur.T))
    return len(rows)


def time_variant(make: Callable[[], object], frames: list[np.ndarray], repeats: int
                 ) -> tuple[list[float], list[float], list[float], list[Detections]]:
    det = make()
    for fr in frames[:3]:
        det.detect(fr)  # warm-up: oneDNN picks and caches its kernels on the first calls
    detect_ms: list[float] = []
    chain_ms: list[float] = []
    chain_cpu_ms: list[float] = []
    outputs: list[Detections] = []
    for r in range(repeats):
        prev = np.zeros((0, 1), np.float32)
        for fr in frames:
            c0 = time.process_time()
            t0 = time.perf_counter()
            d = det.detect(fr)
            t1 = time.perf_counter()
            associate(prev, d.embeddings)
            t2 = time.perf_counter()
            c2 = time.process_time()
            prev = d.embeddings
            detect_ms.append((t1 - t0) * 1e3)
            chain_ms.append((t2 - t0) * 1e3)
            chain_cpu_ms.append((c2 - c0) * 1e3)
            if r == 0:
                outputs.append(d)
    return detect_ms, chain_ms, chain_cpu_ms, outputs


def time_stabilizer(frames: list[np.ndarray], repeats: int) -> float:
    """Median CPU ms of Stabilizer.shift per frame, its reference formed on the first five."""
    from services.perception.stabilize import Stabilizer, StabilizerParams

    st = Stabilizer(StabilizerParams(warmup=5))
    for k, fr in enumerate(frames[:5]):
        st.shift(fr, 0.04 * k)
    ms = []
    t = 1.0
    for _ in range(repeats):
        for fr in frames:
            t += 0.04
            c0 = time.process_time()
            st.shift(fr, t)
            ms.append((time.process_time() - c0) * 1e3)
    return statistics.median(ms)


def render(seed: int, n: int) -> list[np.ndarray]:
    from rampguide import config
    from services.perception.camera import CameraSetup
    from sim.render import twin_frames

    cfg = config.load()
    setup = CameraSetup.from_site_values(cfg.site_values)
    # A frame every 0.5 s over the run: the traffic changes from frame to frame.
    return [f.image for f in twin_frames(cfg, seed, setup.camera,
                                         (100.0 + 0.5 * i for i in range(n)),
                                         frame_rate_hz=setup.frame_rate_hz)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_perception", description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1003)
    ap.add_argument("--score-threshold", type=float, default=TrackerParams().low_score,
                    help="the detector's threshold (default: the tracker's low_score, what the "
                         "perception service runs)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    frames = render(args.seed, args.frames)
    thr = args.score_threshold
    ts_file = WEIGHTS_DIR / "perception.ts"
    bf16_ok = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn,
                                                               "_is_mkldnn_bf16_supported")
    bf16_native = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()) if bf16_ok else False
    variants: dict[str, Callable[[], object]] = {
        "fp32 eager (anchor)": lambda: _EagerUnfolded(load_model(), thr),
        "fp32 eager, bn folded": lambda: Detector(score_threshold=thr),
        "TorchScript (frozen)": lambda: Detector(score_threshold=thr, backend="torchscript",
                                                 torchscript_file=ts_file),
        "channels_last": lambda: Detector(score_threshold=thr, channels_last=True),
        "bf16 autocast": lambda: Detector(score_threshold=thr, bf16=True),
        "bf16 + channels_last": lambda: Detector(score_threshold=thr, bf16=True,
                                                 channels_last=True),
        "fp32 folded, two sizes (second_scale 0.25)": lambda: ScaledDetector(
            Detector(score_threshold=thr), width_px=None,
            second_scale_min_height=SECOND_SCALE_MIN_HEIGHT),
        "fp32 folded, the second size alone (half the width)": lambda: _HalfSize(
            Detector(score_threshold=thr)),
    }
    print(f"{len(frames)} frames 640x360 (seed {args.seed}), {args.repeats} repeats, 1 thread, "
          f"torch {torch.__version__}, CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}, oneDNN bf16 native: {bf16_native}")
    results = {}
    for name, make in variants.items():
        try:
            results[name] = time_variant(make, frames, args.repeats)
        except (RuntimeError, ValueError) as err:  # a variant this CPU or build cannot run
            print(f"{name}: not available ({err})")
    anchor_name = "fp32 eager (anchor)"
    anchor_ms = statistics.median(results[anchor_name][0])
    anchor_out = results[anchor_name][3]
    print()
    print("| variant | detect ms (median) | p90 ms | frames/s | x anchor | detect + assoc "
          "frames/s | detect + assoc CPU ms (median) | frames/s by CPU | detections/frame | "
          "max score diff |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, (det_ms, chain_ms, cpu_ms, outs) in results.items():
        med = statistics.median(det_ms)
        p90 = float(np.percentile(det_ms, 90))
        chain = statistics.median(chain_ms)
        n_det = np.mean([len(o) for o in outs])
        diffs = [float(np.max(np.abs(np.sort(a.scores) - np.sort(o.scores))))
                 for a, o in zip(anchor_out, outs, strict=True)
                 if len(a) == len(o) and len(a)]
        same_count = sum(len(a) == len(o) for a, o in zip(anchor_out, outs, strict=True))
        diff = (f"{max(diffs):.1e}" if diffs else "-") + (
            "" if same_count == len(outs) else f" ({len(outs) - same_count} frames differ in "
                                               "count)")
        cpu = statistics.median(cpu_ms)
        print(f"| {name} | {med:.1f} | {p90:.1f} | {1000 / med:.0f} | x{anchor_ms / med:.2f} | "
              f"{1000 / chain:.0f} | {cpu:.1f} | {1000 / cpu:.0f} | {n_det:.1f} | {diff} |")
    st_ms = time_stabilizer(frames, args.repeats)
    default_cpu = statistics.median(results["fp32 eager, bn folded"][2])
    print(f"\nstabiliser (sway estimate): {st_ms:.1f} ms CPU per frame (median); the default "
          f"path with it: {default_cpu + st_ms:.1f} ms, {1000 / (default_cpu + st_ms):.0f} "
          "frames/s by CPU")
    print(f"\nload average while it ran: {os.getloadavg()[0]:.2f} (2 cores); wall time includes "
          "waiting for a core, CPU time does not")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
