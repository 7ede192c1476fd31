"""`rampguide eval footage`: the camera pipeline on the real highway videos (no labels).

For each clip in ../shared/data/video/ (read in place): the detector and the tracker run on
every frame; reported are the number of tracks, their lengths, how many are long enough to be a
vehicle crossing the view, and the same for the background-subtraction pseudo-labels of the
site-bootstrapping path (services/perception/bootstrap.py) as an independent count. A contact
sheet PNG shows frames with boxes and ids, so identity switches can be counted by eye.

The clips are 320x240; the detector was trained on 640x360 renders, so frames are upscaled to
the training width first (boxes are mapped back). The CCTV clip's text overlay (top left) is
masked for the pseudo-labels.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from services.perception.bootstrap import BootstrapParams, pseudo_label
from services.perception.contact_sheet import contact_sheet
from services.perception.core import Detections, Tracker, TrackerParams
from services.perception.sources import open_source
from services.perception.train import SITE_WIDTH_PX, upscale_frame

VIDEO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "video"
CLIPS = {
    "highway_cctv_320x240_25fps.avi": dict(mask=((0, 0, 130, 25),), fps=25.0),
    "highway_overpass_320x240.avi": dict(mask=(), fps=None),
}
TRAIN_WIDTH_PX = SITE_WIDTH_PX  # the width the detector sees a real clip at
MIN_CROSSING_FRAMES = 15  # a track this long is a vehicle seen crossing (0.6 s at 25 fps)


class _Scaled:
    """Runs a detector on a frame upscaled to the training width; boxes back in frame pixels."""

    def __init__(self, detector, width_px: int = TRAIN_WIDTH_PX) -> None:
        self.detector = detector
        self.width_px = width_px

    def detect(self, image: np.ndarray):
        s = self.width_px / image.shape[1]
        d = self.detector.detect(upscale_frame(image, self.width_px))
        return Detections(np.asarray(d.boxes, dtype=float) / s, np.asarray(d.scores, float),
                          np.asarray(d.classes, int), np.asarray(d.embeddings, np.float32))


def run_clip(path: Path, detector, mask=(), fps: float | None = None,
             sheet: Path | None = None, sheet_frames: int = 12) -> dict:
    src = open_source(str(path), fps=fps)
    det = _Scaled(detector)
    tracker = Tracker(TrackerParams())
    frames: list[np.ndarray] = []
    rows: dict[int, list] = {}
    cpu = []
    for f in src:
        frames.append(f.image)
        c0 = time.process_time()
        d = det.detect(f.image)
        outs = tracker.update(d, f.t_ns / 1e9)
        cpu.append(time.process_time() - c0)
        rows[f.index] = [(o.track_id, *o.box) for o in outs]
    lengths: dict[int, int] = {}
    for rs in rows.values():
        for r in rs:
            lengths[r[0]] = lengths.get(r[0], 0) + 1
    pl = pseudo_label(iter(frames), BootstrapParams(mask_boxes=tuple(mask)), fps=src.fps)
    pl_len: dict[int, int] = {}
    for rs in pl.boxes.values():
        for r in rs:
            pl_len[r[0]] = pl_len.get(r[0], 0) + 1
    out = {
        "clip": path.name, "frames": len(frames), "fps": src.fps,
        "tracks": len(lengths),
        "tracks_crossing": sum(1 for n in lengths.values() if n >= MIN_CROSSING_FRAMES),
        "track_length_median_frames": float(np.median(list(lengths.values()))) if lengths
        else 0.0,
        "track_length_p90_frames": float(np.percentile(list(lengths.values()), 90)) if lengths
        else 0.0,
        "boxes_per_frame": float(np.mean([len(v) for v in rows.values()])) if rows else 0.0,
        "pseudo_label_tracks": pl.tracks_kept,
        "pseudo_label_length_median_frames": float(np.median(list(pl_len.values())))
        if pl_len else 0.0,
        "cpu_ms_per_frame_median": float(np.median(cpu) * 1e3) if cpu else 0.0,
        "source_counters": src.counters.__dict__,
    }
    if sheet is not None and frames:
        picks = np.linspace(len(frames) * 0.1, len(frames) - 1, sheet_frames).astype(int)
        # consecutive pairs, so an id switch shows as a changed number on the same car
        chosen = sorted({int(k) for p in picks[::2] for k in (p, min(p + 5, len(frames) - 1))})
        contact_sheet({k: frames[k] for k in chosen}, {k: rows.get(k, []) for k in chosen},
                      sheet, columns=4,
                      title=f"{path.name}: tracker ids (pairs of frames 5 apart)")
        out["contact_sheet"] = str(sheet)
    return out


def main(argv: list[str] | None = None) -> int:
    import torch

    from services.perception.model import Detector

    ap = argparse.ArgumentParser(prog="rampguide eval footage",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--video-dir", type=Path, default=VIDEO)
    ap.add_argument("--out", type=Path, default=Path("out/eval/footage"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        # the detector runs where the perception service runs it: at the tracker's low score
        detector = Detector(args.weights, score_threshold=TrackerParams().low_score)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    results = []
    for name, spec in CLIPS.items():
        path = args.video_dir / name
        if not path.is_file():
            print(f"error: {path}: no such clip", file=sys.stderr)
            return 2
        r = run_clip(path, detector, spec["mask"], spec["fps"],
                     sheet=args.out / f"{path.stem}_sheet.png")
        results.append(r)
        print(f"{name}: {r['frames']} frames, {r['tracks']} tracks ({r['tracks_crossing']} of "
              f"at least {MIN_CROSSING_FRAMES} frames), median length "
              f"{r['track_length_median_frames']:.0f} frames, {r['boxes_per_frame']:.1f} boxes "
              f"per frame; pseudo-labels {r['pseudo_label_tracks']} tracks; "
              f"{r['cpu_ms_per_frame_median']:.1f} ms CPU per frame; sheet {r['contact_sheet']}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "footage.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
