"""`rampguide eval tracking`: the camera pipeline against the twin's ground truth.

Held-out rendered sequences (seeds, camera poses and weather unlike training: the training
seeds are 1-8 and 1001, its camera jitter at most 6 degrees of yaw; here seeds from 2001, a pole
moved further and turned more, and a dull, noisier, blurrier day) are rendered by sim/render.py
with their MOTChallenge ground truth. The trained detector runs once per frame (with
--second-scale, also on the frame at half the size, as perception.second_scale runs it:
services/perception/scales.py); each tracker variant then runs on the same detections:

* ``paper``: the paper's association (cosine + Hungarian, new ids for the unmatched), the box
  centre as the vehicle's point;
* ``default``: the default tracker, ground contact point;
* ``default-centre``: the default tracker with the paper's centre point (the position-point
  comparison the issue asks for);
* ``default-unstabilised``: the default tracker without undoing the pole's sway
  (services/perception/stabilize.py) before the homography; ``paper`` has none either. The
  stabiliser sees the minute of frames before each sequence first (LEAD_IN_S, at 5 frames/s), as
  a camera that has been running does.

Scored: MOTA, IDF1, HOTA (trackeval, services/perception/mot.py, checked against the known
answer) on the vehicles a detector can be asked to see (within ``RANGE_M`` of the camera, at
least ``MIN_VISIBILITY`` visible, ``MIN_SIDE_PX`` on their shorter side); a tracker box on a
vehicle outside that set (IoU >= 0.3), or whose road point is beyond the range, is neither a hit
nor a false positive (MOTChallenge's distractor rule, and an evaluation region on the road).
Road position: for every tracker box matched to a ground-truth box (IoU >= 0.5), the distance
along the road of its point plus the point offset against the vehicle's true front bumper
(SUMO's position) on the same part; median and 90th percentile within ``RANGE_M``. The offset
(a camera's ``camera.point_offset_m`` in the live service) is measured here on a separate
calibration sequence and reported. Timing: CPU per frame of detection + embedding +
association on one thread, median.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from services.perception.core import Detections, Tracker, TrackerParams, iou_xyxy
from services.perception.mot import evaluate as mot_evaluate
from services.perception.scales import add_second_scale_arg

RANGE_M = 150.0
RANGE_MARGIN_M = 10.0  # a tracker box is outside the evaluated range beyond RANGE_M + this
IGNORE_IOU = 0.3  # a box this much on a vehicle not asked for is not a false positive
MIN_VISIBILITY = 0.3
MIN_SIDE_PX = 6.0
HELDOUT_SEEDS = (2001, 2002, 2003)
CALIBRATION_SEED = 2101
VARIANTS = {
    "paper": dict(mode="paper", position_point="centre", stabilize=False),
    "default": dict(mode="default", position_point="contact", stabilize=True),
    "default-centre": dict(mode="default", position_point="centre", stabilize=True),
    "default-unstabilised": dict(mode="default", position_point="contact", stabilize=False),
    "default-every-birth": dict(mode="default", position_point="contact", stabilize=True,
                                birth_max_iou=1.0),
}
LEAD_IN_S = 60.0
LEAD_IN_HZ = 5.0


def _tracker_params(variant: dict) -> tuple[TrackerParams, bool]:
    """A variant's tracker parameters and whether it undoes the sway (its one key that is not
    a TrackerParams field)."""
    params = dict(variant)
    stabilize = bool(params.pop("stabilize", False))
    return TrackerParams(**params), stabilize


def variant_settings(paper_threshold: float | None = None,
                     default_params: dict[str, float] | None = None) -> dict[str, dict]:
    """Each variant's TrackerParams fields (low_score is its detector threshold). By default
    every variant sees the same detections (TrackerParams' low_score); --tune replaces the
    paper mode's threshold and the default tracker's settings with the tuning's choice."""
    out = {}
    for name, v in VARIANTS.items():
        if v["mode"] == "paper":
            out[name] = dict(v) if paper_threshold is None else {**v,
                                                                 "low_score": paper_threshold}
        else:
            out[name] = {**v, **(default_params or {})}
    return out


def heldout_camera(base: Any, k: int) -> Any:
    """Poses unlike training's: the k-th held-out pole."""
    poses = [dict(dx=18.0, dy=-5.0, dh=3.0, dyaw=-9.0, dpitch=2.5),
             dict(dx=-16.0, dy=-2.0, dh=-3.0, dyaw=8.0, dpitch=-2.0),
             dict(dx=0.0, dy=-6.0, dh=5.0, dyaw=-4.0, dpitch=4.5)]
    p = poses[k % len(poses)]
    return dataclasses.replace(base, x_m=base.x_m + p["dx"], y_m=base.y_m + p["dy"],
                               mount_height_m=base.mount_height_m + p["dh"],
                               yaw_deg=base.yaw_deg + p["dyaw"],
                               pitch_deg=base.pitch_deg + p["dpitch"])


def heldout_effects() -> Any:
    """A dull, windy day with a noisier sensor than training's range."""
    from sim.render import Effects

    return Effects(shake_std_deg=0.07, shake_roll_std_deg=0.02, gain_std=0.12,
                   offset_std_dn=7.0, shadows=False, sun_azimuth_deg=200.0,
                   sun_elevation_deg=25.0, exposure_s=0.014, lens_blur_px=1.1,
                   noise_std_dn=5.0)


def render_sequence(cfg: Any, seed: int, camera: Any, effects: Any, frames: int,
                    start_s: float = 110.0, frame_rate_hz: float = 25.0) -> list[Any]:
    """sim.render.Frame objects of one sequence (ground truth included)."""
    from sim.render import twin_frames

    return twin_frames(cfg, seed, camera, (start_s + i / frame_rate_hz for i in range(frames)),
                       effects=effects, frame_rate_hz=frame_rate_hz)


def sway_of(cfg: Any, seed: int, camera: Any, effects: Any, seq: list[Any],
            start_s: float = 110.0) -> np.ndarray:
    """(n, 2) px: the stabiliser's sway estimate for each frame of seq, after it has seen the
    LEAD_IN_S before the sequence (rendered at LEAD_IN_HZ) as a running camera would have."""
    from services.perception.stabilize import Stabilizer
    from sim.render import twin_frames

    st = Stabilizer()
    n = int(LEAD_IN_S * LEAD_IN_HZ)
    for fr in twin_frames(cfg, seed, camera, (start_s - LEAD_IN_S + i / LEAD_IN_HZ
                                              for i in range(n)),
                          effects=effects, frame_rate_hz=LEAD_IN_HZ):
        st.shift(fr.image, fr.t_s)
    return np.array([st.shift(fr.image, fr.t_s) for fr in seq]).reshape(-1, 2)


def _required(t: Any) -> bool:
    x1, y1, x2, y2 = t.box_px
    return (t.range_m <= RANGE_M and t.visibility >= MIN_VISIBILITY
            and min(x2 - x1, y2 - y1) >= MIN_SIDE_PX)


def _match(a: np.ndarray, b: np.ndarray, thr: float = 0.5) -> list[tuple[int, int]]:
    if len(a) == 0 or len(b) == 0:
        return []
    iou = iou_xyxy(a, b)
    rows, cols = linear_sum_assignment(-iou)
    return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if iou[r, c] >= thr]


def score_sequence(frames: list[Any], dets: list[Detections], variant: dict, pipeline_bits,
                   point_offset_m: float, sway: np.ndarray | None = None) -> dict[str, Any]:
    """MOT metrics and road-position errors of one tracker variant on one sequence; sway
    (n, 2) px is subtracted from the image points before the homography when the variant
    stabilises."""
    from services.perception.camera import apply_homography

    road_from_image, roadmap, camera_xy = pipeline_bits
    params, stabilize = _tracker_params(variant)
    if not stabilize or sway is None:
        sway = np.zeros((len(frames), 2))
    tracker = Tracker(params)
    gt_rows: dict[int, list] = {}
    tr_rows: dict[int, list] = {}
    pos_err: list[float] = []
    cpu = []
    mot_ids: dict[str, int] = {}
    for k, (fr, det) in enumerate(zip(frames, dets, strict=True)):
        c0 = time.process_time()
        outs = tracker.update(det, fr.t_s)
        cpu.append(time.process_time() - c0)
        truth = fr.truth
        req = [t for t in truth if _required(t)]
        ign = [t for t in truth if not _required(t)]
        gt_rows[k + 1] = [(mot_ids.setdefault(t.vehicle_id, len(mot_ids) + 1), t.box_px[0],
                           t.box_px[1], t.box_px[2] - t.box_px[0], t.box_px[3] - t.box_px[1])
                          for t in req]
        boxes = np.array([o.box for o in outs]).reshape(-1, 4)
        gt_req = np.array([t.box_px for t in req]).reshape(-1, 4)
        gt_ign = np.array([t.box_px for t in ign]).reshape(-1, 4)
        on_req = dict(_match(boxes, gt_req))  # tracker box index -> required gt index
        rest = [i for i in range(len(outs)) if i not in on_req]
        # a box on a vehicle nobody asked for (too hidden, too small) is neither hit nor miss,
        # and neither is a box whose road point lies outside the evaluated range
        drop = {rest[i] for i, _ in _match(boxes[rest], gt_ign, IGNORE_IOU)} if rest else set()
        if rest:
            pts = apply_homography(road_from_image, np.array(
                [outs[i].point_px for i in rest]).reshape(-1, 2) - sway[k])
            far = np.linalg.norm(pts - camera_xy, axis=1) > RANGE_M + RANGE_MARGIN_M
            drop |= {i for i, f in zip(rest, far, strict=True) if f}
        tr_rows[k + 1] = [(o.track_id, o.box[0], o.box[1], o.box[2] - o.box[0],
                           o.box[3] - o.box[1]) for i, o in enumerate(outs) if i not in drop]
        if on_req:
            idx = list(on_req)
            pts = np.array([outs[i].point_px for i in idx]) - sway[k]
            located = roadmap.locate(apply_homography(road_from_image, pts))
            for i, rp in zip(idx, located, strict=True):
                t = req[on_req[i]]
                if rp is None or rp.part.value != t.part:
                    continue
                pos_err.append(rp.distance_m + point_offset_m - t.distance_m)
    m = mot_evaluate(gt_rows, tr_rows, range(1, len(frames) + 1))
    m["pos_err_m"] = pos_err
    m["track_cpu_ms_median"] = float(np.median(cpu) * 1e3) if cpu else math.nan
    return m


# The tuning grid: detector threshold and the default tracker's score split and cost gate.
TUNE_GRID = {
    "score_threshold": (0.1, 0.2, 0.3, 0.4),
    "high_score": (0.3, 0.4, 0.5, 0.6),
    "max_cost": (0.6, 0.7, 0.8),
}
TUNING_SEEDS = (9, 10, 11)  # not training's (1-8, 1001), nor the held-out ones (2001+, 2101)


def tune(weights: str | None, frames: int, log=print, heavy_share: float = 0.0
         ) -> dict[str, Any]:
    """Choose the detector threshold and the default tracker's high_score and max_cost by HOTA
    on tuning sequences of their own (seeds TUNING_SEEDS, each through a camera and weather
    drawn the way training draws them: services/perception/train.py's jitter_camera and
    jitter_effects); the paper mode's best detector threshold likewise. Returns the choice and
    every score. The site's own camera in its default weather was tried first and chose a
    threshold (0.4) that held-out poses punish: it is the detector's easiest case."""
    from rampguide import config
    from services.perception.camera import CameraSetup
    from services.perception.model import Detector
    from services.perception.roadmap import RoadMap
    from services.perception.train import jitter_camera, jitter_effects
    from sim.arm import geometry

    cfg = config.load().with_overrides({"sim.heavy.share": heavy_share})
    base = CameraSetup.from_site_values(cfg.site_values).camera
    detector = Detector(weights, score_threshold=min(TUNE_GRID["score_threshold"]))
    roadmap = RoadMap.from_site(cfg.site, geometry(cfg))
    seqs = []
    for seed in TUNING_SEEDS:
        rng = np.random.default_rng([seed, 4242])
        cam = jitter_camera(base, rng)
        seq = render_sequence(cfg, seed, cam, jitter_effects(rng), frames)
        dets = [detector.detect(fr.image) for fr in seq]
        bits = (np.linalg.inv(cam.homography()), roadmap, np.array([cam.x_m, cam.y_m]))
        seqs.append((seq, [Detections.of(d) for d in dets], bits))
    scores: list[dict[str, Any]] = []
    for thr in TUNE_GRID["score_threshold"]:
        for mode, grid in (("paper", [(None, None)]),
                           ("default", [(h, c) for h in TUNE_GRID["high_score"]
                                        for c in TUNE_GRID["max_cost"]])):
            for high, cost in grid:
                if high is not None and high < thr:
                    continue
                v = dict(mode=mode, position_point="contact", low_score=thr)
                if high is not None:
                    v.update(high_score=high, max_cost=cost)
                hota = float(np.mean([score_sequence(seq, d, v, bits, 0.0)["HOTA"]
                                      for seq, d, bits in seqs]))
                scores.append({"mode": mode, "score_threshold": thr, "high_score": high,
                               "max_cost": cost, "HOTA": hota})
    best = {m: max((r for r in scores if r["mode"] == m), key=lambda r: r["HOTA"])
            for m in ("paper", "default")}
    log("tuning on seeds " + ", ".join(map(str, TUNING_SEEDS)) + ": "
        + "; ".join(f"{m} HOTA {b['HOTA']:.3f} at threshold {b['score_threshold']:g}"
                    + (f", high_score {b['high_score']:g}, max_cost {b['max_cost']:g}"
                       if m == "default" else "") for m, b in best.items()))
    return {"seeds": list(TUNING_SEEDS), "frames": frames, "best": best, "grid": scores}


def run(weights: str | None, out: Path, frames: int, seeds=HELDOUT_SEEDS,
        log=print, *, paper_threshold: float | None = None,
        default_params: dict[str, float] | None = None,
        heavy_share: float = 0.0, second_scale: float | None = None) -> dict[str, Any]:
    import torch

    from rampguide import config
    from services.perception.camera import CameraSetup
    from services.perception.model import Detector
    from services.perception.roadmap import RoadMap
    from sim.arm import geometry

    torch.set_num_threads(1)
    cfg = config.load().with_overrides({"sim.heavy.share": heavy_share})
    base = CameraSetup.from_site_values(cfg.site_values).camera
    variants = variant_settings(paper_threshold, default_params)
    thresholds = {name: _tracker_params(v)[0].low_score for name, v in variants.items()}
    # the detector runs once at the lowest threshold; each variant's tracker drops what scores
    # below its own low_score
    detector = Detector(weights, score_threshold=min(thresholds.values()))
    if second_scale is not None:
        from services.perception.scales import ScaledDetector

        # as the perception service runs it with perception.second_scale
        detector = ScaledDetector(detector, width_px=None, second_scale_min_height=second_scale)
    geo = geometry(cfg)
    roadmap = RoadMap.from_site(cfg.site, geo)
    fx = heldout_effects()

    def detect_all(seq):
        dets, cpu = [], []
        for fr in seq:
            c0 = time.process_time()
            d = detector.detect(fr.image)
            cpu.append(time.process_time() - c0)
            dets.append(Detections.of(d))
        return dets, cpu

    # the point offset, on a calibration sequence of its own
    cam0 = heldout_camera(base, 0)
    cal = render_sequence(cfg, CALIBRATION_SEED, cam0, fx, frames)
    cal_dets, _ = detect_all(cal)
    cal_sway = sway_of(cfg, CALIBRATION_SEED, cam0, fx, cal)
    bits0 = (np.linalg.inv(cam0.homography()), roadmap, np.array([cam0.x_m, cam0.y_m]))
    offsets = {}
    for name, v in variants.items():
        e = score_sequence(cal, cal_dets, v, bits0, 0.0, cal_sway)["pos_err_m"]
        offsets[name] = -float(np.median(e)) if e else 0.0
    log(f"point offsets measured on seed {CALIBRATION_SEED}: "
        + ", ".join(f"{k} {v:+.2f} m" for k, v in offsets.items()))
    per_variant: dict[str, list] = {k: [] for k in variants}
    det_cpu: list[float] = []
    for k, seed in enumerate(seeds):
        cam = heldout_camera(base, k)
        seq = render_sequence(cfg, seed, cam, fx, frames)
        dets, cpu = detect_all(seq)
        det_cpu += cpu
        sway = sway_of(cfg, seed, cam, fx, seq)
        bits = (np.linalg.inv(cam.homography()), roadmap, np.array([cam.x_m, cam.y_m]))
        for name, v in variants.items():
            per_variant[name].append(score_sequence(seq, dets, v, bits, offsets[name], sway))
        log(f"sequence seed {seed}: {len(seq)} frames, "
            + ", ".join(f"{n} HOTA {r[-1]['HOTA']:.3f}" for n, r in per_variant.items()))
    summary = {}
    for name, res in per_variant.items():
        errs = np.abs(np.concatenate([r["pos_err_m"] for r in res])) if res else np.zeros(0)
        summary[name] = {
            **{key: float(np.mean([r[key] for r in res])) for key in
               ("HOTA", "MOTA", "IDF1", "DetA", "AssA", "recall", "precision")},
            "IDSW": int(sum(r["IDSW"] for r in res)),
            "pos_err_median_m": float(np.median(errs)) if errs.size else math.nan,
            "pos_err_p90_m": float(np.percentile(errs, 90)) if errs.size else math.nan,
            "point_offset_m": offsets[name],
            "score_threshold": thresholds[name],
            "track_cpu_ms_median": float(np.median([r["track_cpu_ms_median"] for r in res])),
        }
    det_ms = float(np.median(det_cpu) * 1e3)
    payload = {"variants": summary, "seeds": list(seeds), "frames_per_sequence": frames,
               "detect_cpu_ms_median": det_ms, "range_m": RANGE_M,
               "min_visibility": MIN_VISIBILITY, "calibration_seed": CALIBRATION_SEED,
               "heavy_share": heavy_share, "second_scale": second_scale}
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(payload, indent=2))
    table = markdown(payload)
    (out / "table.md").write_text(table)
    return {**payload, "table": table}


def markdown(payload: dict) -> str:
    cols = [("HOTA", "HOTA"), ("IDF1", "IDF1"), ("MOTA", "MOTA"), ("DetA", "DetA"),
            ("AssA", "AssA"), ("IDSW", "ID switches"), ("recall", "recall"),
            ("precision", "precision"), ("pos_err_median_m", "road pos. error median m"),
            ("pos_err_p90_m", "p90 m"), ("point_offset_m", "point offset m"),
            ("track_cpu_ms_median", "association ms/frame")]
    lines = [f"Held-out seeds {payload['seeds']}, {payload['frames_per_sequence']} frames each "
             f"(25 fps); vehicles within {payload['range_m']:g} m and at least "
             f"{payload['min_visibility']:g} visible"
             + (f"; lorries {payload['heavy_share']:.0%} of the mainline"
                if payload.get("heavy_share") else "")
             + (f"; the detector at two sizes (second scale {payload['second_scale']:g})"
                if payload.get("second_scale") is not None else "")
             + ". Detection + embedding "
             f"{payload['detect_cpu_ms_median']:.1f} ms CPU per frame (median, one thread).",
             "", "| tracker | " + " | ".join(c[1] for c in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for name, s in payload["variants"].items():
        cells = []
        for key, _ in cols:
            v = s[key]
            cells.append(str(v) if isinstance(v, int) else f"{v:.3f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rampguide eval tracking",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="model weights (default: the committed)")
    ap.add_argument("--frames", type=int, default=250, help="frames per sequence (default 250)")
    ap.add_argument("--seeds", type=int, default=len(HELDOUT_SEEDS),
                    help=f"held-out sequences (default {len(HELDOUT_SEEDS)})")
    ap.add_argument("--out", type=Path, default=Path("out/eval/tracking"))
    ap.add_argument("--tune", action="store_true",
                    help="first choose the detector threshold and tracker gates on tuning "
                         f"sequences of their own (seeds {TUNING_SEEDS}, cameras drawn as in "
                         "training) and score the held-out ones with that choice")
    ap.add_argument("--heavy-share", type=float, default=0.0, metavar="S",
                    help="share of mainline vehicles that are lorries in the held-out "
                         "sequences (sim.heavy.share; default 0: the site's fleet, cars only)")
    add_second_scale_arg(ap)
    args = ap.parse_args(argv)
    from services.perception.train import heavy_share_problem

    if (why := heavy_share_problem(args.heavy_share)) is not None:
        print(f"error: {why}", file=sys.stderr)
        return 2
    seeds = tuple(HELDOUT_SEEDS[0] + i for i in range(max(1, args.seeds)))
    t0 = time.perf_counter()

    def log(s: str) -> None:
        print(s, file=sys.stderr)

    try:
        paper_thr = default_params = None
        tuned = None
        if args.tune:
            tuned = tune(args.weights, args.frames, log=log, heavy_share=args.heavy_share)
            paper_thr = tuned["best"]["paper"]["score_threshold"]
            b = tuned["best"]["default"]
            default_params = {"low_score": b["score_threshold"],
                              "high_score": b["high_score"], "max_cost": b["max_cost"]}
        res = run(args.weights, args.out, args.frames, seeds, log=log,
                  paper_threshold=paper_thr, default_params=default_params,
                  heavy_share=args.heavy_share, second_scale=args.second_scale)
        if tuned is not None:
            (args.out / "tuning.json").write_text(json.dumps(tuned, indent=1))
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(res["table"])
    print(f"wrote {args.out}/table.md, metrics.json in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
