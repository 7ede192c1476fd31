"""`rampguide eval footage`: the camera pipeline on the real highway videos (no labels).

For each clip in ../shared/data/video/ (read in place): the detector and the tracker run on
every frame; reported are the number of tracks, their lengths, how many are long enough to be a
vehicle crossing the view, and the same for the background-subtraction pseudo-labels of the
site-bootstrapping path (services/perception/bootstrap.py) as an independent count. A contact
sheet PNG shows frames with boxes and ids, so identity switches can be counted by eye.

Where services/perception/reference/ has hand-counted crossings of a clip (the CCTV clip has
them), the tracks are scored on its count lines (services/perception/crossings.py): how many
of the vehicles that cross both lines of their carriageway are carried by one track from line
to line, split between tracks, or missed; and per line, crossings matched, missed, doubled and
false. --heldout-from F scores the frames from F on as well (a site fine-tune's held-out part).
--line-scans DIR draws each line's scan (the image the counts were read from) with the counted
crossings marked on the left and the tracks' on the right.

The clips are 320x240; the detector was trained on 640x360 renders, so frames are upscaled to
the training width first (boxes are mapped back). --second-scale also runs it on the frame at
half that width, the clip's own, and takes in its tall boxes (services/perception/scales.py):
the CCTV clip's lorry is boxed whole there, not at 640. The CCTV clip's text overlay (top
left) is masked for the pseudo-labels.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from services.perception import crossings as xing
from services.perception.bootstrap import BootstrapParams, pseudo_label
from services.perception.contact_sheet import colour_of, contact_sheet
from services.perception.core import Tracker, TrackerParams
from services.perception.scales import SITE_WIDTH_PX, ScaledDetector, add_second_scale_arg
from services.perception.sources import open_source

VIDEO = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "video"
CLIPS = {
    "highway_cctv_320x240_25fps.avi": dict(mask=((0, 0, 130, 25),), fps=25.0),
    "highway_overpass_320x240.avi": dict(mask=(), fps=None),
}
TRAIN_WIDTH_PX = SITE_WIDTH_PX  # the width the detector sees a real clip at
MIN_CROSSING_FRAMES = 15  # a track this long is a vehicle seen crossing (0.6 s at 25 fps)


def _track_lengths(rows: dict[int, list]) -> Counter:
    """Track id -> frames it is in, from frame -> [(track id, ...)] rows."""
    return Counter(r[0] for rs in rows.values() for r in rs)


def run_clip(path: Path, detector, mask=(), fps: float | None = None,
             sheet: Path | None = None, sheet_frames: int = 12,
             reference: xing.Reference | None = None, heldout_from: int | None = None,
             scans: Path | None = None, pseudo_labels: bool = True,
             second_scale_min_height: float | None = None) -> dict:
    """The tracker over a clip: track counts and lengths; with pseudo_labels, the
    pseudo-labeller's own count beside them (an independent count); the count-line scores where
    a reference is given; the contact sheet and the line scans where asked for. With
    second_scale_min_height, the detector runs at two sizes (ScaledDetector)."""
    det = ScaledDetector(detector, second_scale_min_height=second_scale_min_height)
    src = open_source(str(path), fps=fps)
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
    lengths = _track_lengths(rows)
    out = {
        "clip": path.name, "frames": len(frames), "fps": src.fps,
        "tracks": len(lengths),
        "tracks_crossing": sum(1 for n in lengths.values() if n >= MIN_CROSSING_FRAMES),
        "track_length_median_frames": float(np.median(list(lengths.values()))) if lengths
        else 0.0,
        "track_length_p90_frames": float(np.percentile(list(lengths.values()), 90)) if lengths
        else 0.0,
        "boxes_per_frame": float(np.mean([len(v) for v in rows.values()])) if rows else 0.0,
        "cpu_ms_per_frame_median": float(np.median(cpu) * 1e3) if cpu else 0.0,
        "source_counters": src.counters.__dict__,
        "second_scale_min_height": second_scale_min_height,
    }
    if pseudo_labels:
        pl = pseudo_label(iter(frames), BootstrapParams(mask_boxes=tuple(mask)), fps=src.fps)
        pl_len = _track_lengths(pl.boxes)
        out["pseudo_label_tracks"] = pl.tracks_kept
        out["pseudo_label_length_median_frames"] = (
            float(np.median(list(pl_len.values()))) if pl_len else 0.0)
    if reference is not None:
        got = xing.track_crossings(rows, reference.lines)
        out["count_lines"] = {"reference": reference.source,
                              "whole_clip": xing.score(reference, got, frames=len(frames)),
                              "crossings": got}
        if heldout_from is not None:
            if not 0 <= heldout_from < len(frames):
                raise ValueError(f"{path}: --heldout-from {heldout_from} is outside the clip's "
                                 f"{len(frames)} frames")
            out["count_lines"]["heldout"] = xing.score(
                reference, got, frames=len(frames), window=(heldout_from, len(frames) - 1))
        if scans is not None and frames:
            out["line_scans"] = draw_line_scans(frames, reference, got, scans)
    if sheet is not None and frames:
        picks = np.linspace(len(frames) * 0.1, len(frames) - 1, sheet_frames).astype(int)
        # consecutive pairs, so an id switch shows as a changed number on the same car
        chosen = sorted({int(k) for p in picks[::2] for k in (p, min(p + 5, len(frames) - 1))})
        contact_sheet({k: frames[k] for k in chosen}, {k: rows.get(k, []) for k in chosen},
                      sheet, columns=4,
                      title=f"{path.name}: tracker ids (pairs of frames 5 apart)")
        out["contact_sheet"] = str(sheet)
    return out


def draw_line_scans(frames, reference: xing.Reference, got, folder: Path,
                    chunk: int = 250) -> list[str]:
    """A frame with the count lines drawn (the red dot: where the lane marking crosses), then
    one PNG per count line: its scan (time down, 2 px per frame, 3 px per pixel of the line)
    in columns of `chunk` frames; counted crossings ticked in black on the left with their
    vehicle id, the tracks' crossings in their track colour on the right."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    stem = Path(reference.clip).stem
    # where the lines are: drawn on a frame from the middle of the clip, twice the size
    view = cv2.resize(frames[len(frames) // 2], None, fx=2, fy=2,
                      interpolation=cv2.INTER_CUBIC)
    for name, line in reference.lines.items():
        a = tuple(int(round(2 * v)) for v in line.p0)
        b = tuple(int(round(2 * v)) for v in line.p1)
        cv2.line(view, a, b, (0, 255, 255), 2)
        split = tuple(int(round(2 * (p + line.split * (q - p))))
                      for p, q in zip(line.p0, line.p1, strict=True))
        cv2.circle(view, split, 4, (0, 0, 255), -1)
        cv2.putText(view, name, (a[0] + 4, a[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 255, 255), 1)
    path = folder / f"{stem}_count_lines.png"
    cv2.imwrite(str(path), view)
    written = [str(path)]
    for name, line in reference.lines.items():
        scan = xing.line_scan(frames, line)
        n = scan.shape[1]
        sx, sy, left, right = 3, 2, 64, 44
        cols = []
        for c0 in range(0, len(frames), chunk):
            part = scan[c0:c0 + chunk]
            img = cv2.resize(part, (n * sx, len(part) * sy), interpolation=cv2.INTER_NEAREST)
            panel = np.full((chunk * sy, left + n * sx + right, 3), 255, np.uint8)
            panel[:img.shape[0], left:left + img.shape[1]] = img
            for t in range(c0, c0 + chunk, 50):
                cv2.putText(panel, str(t), (2, (t - c0) * sy + 4), cv2.FONT_HERSHEY_PLAIN, 0.7,
                            (120, 120, 120), 1)
            for c in reference.crossings():
                if c.line == name and c0 <= c.frame < c0 + chunk:
                    y = int(round((c.frame - c0) * sy))
                    cv2.line(panel, (left - 8, y), (left - 1, y), (0, 0, 0), 2)
                    cv2.putText(panel, c.who, (left - 30, y + 4), cv2.FONT_HERSHEY_PLAIN, 0.7,
                                (0, 0, 0), 1)
            for g in got:
                if g.line == name and c0 <= g.frame < c0 + chunk:
                    y = int(round((g.frame - c0) * sy))
                    x = left + n * sx
                    colour = colour_of(int(g.who))
                    cv2.line(panel, (x + 1, y), (x + 8, y), colour, 2)
                    cv2.putText(panel, g.who, (x + 10, y + 4), cv2.FONT_HERSHEY_PLAIN, 0.7,
                                colour, 1)
            cols.append(panel)
            cols.append(np.full((chunk * sy, 6, 3), 160, np.uint8))
        path = folder / f"{stem}_{name}.png"
        cv2.imwrite(str(path), np.hstack(cols[:-1]))
        written.append(str(path))
    return written


def _plain(obj):
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON")


def _count_summary(s: dict) -> str:
    t, v = s["totals"], s["through"]
    return (f"{v['vehicles']} vehicles cross both count lines of their carriageway: "
            f"{v['one_track']} carried by one track, {v['split']} split between tracks, "
            f"{v['missed']} missed at a line; line crossings {t['matched']} of {t['counted']} "
            f"found, {t['doubles']} doubled, {t['false']} false; "
            f"{t['tracks_on_two_vehicles']} track(s) jumped from one vehicle to another")


def main(argv: list[str] | None = None) -> int:
    import torch

    from services.perception.model import Detector

    ap = argparse.ArgumentParser(
        prog="rampguide eval footage",
        description="The camera pipeline on the real highway videos: tracks, track lengths, "
                    "a contact sheet per clip, and, where a clip has hand-counted count "
                    "lines (the CCTV clip), how many of the vehicles crossing them get one "
                    "track.")
    ap.add_argument("--weights", default=None,
                    help="detector weights (default the committed, rendered-only ones; a site "
                         "fine-tune's perception.pt for that site)")
    ap.add_argument("--video-dir", type=Path, default=VIDEO,
                    help=f"where the clips are (default {VIDEO})")
    ap.add_argument("--out", type=Path, default=Path("out/eval/footage"),
                    help="footage.json and the contact sheets (default out/eval/footage)")
    ap.add_argument("--heldout-from", type=int, default=None, metavar="FRAME",
                    help="also score the count lines from this frame on (a site fine-tune's "
                         "held-out part: its site.json says heldout_frames)")
    ap.add_argument("--line-scans", type=Path, default=None, metavar="DIR",
                    help="draw each count line's scan with the counted and tracked crossings")
    ap.add_argument("--clip", action="append", default=None, choices=sorted(CLIPS),
                    help="run only this clip (repeatable; default all)")
    add_second_scale_arg(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        # the detector runs where the perception service runs it: at the tracker's low score
        detector = Detector(args.weights, score_threshold=TrackerParams().low_score)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.weights is None:
        print("weights: the committed ones, trained on rendered frames only. A real camera is "
              "brought up with its own fine-tune first (`rampguide train site --clip VIDEO`, "
              "then --weights DIR/perception.pt; docs/PERCEPTION.md, 'Real highway video', "
              "says what it gains on the CCTV clip).")
    results = []
    bad_references: list[str] = []
    for name in args.clip or CLIPS:
        spec = CLIPS[name]
        path = args.video_dir / name
        if not path.is_file():
            print(f"error: {path}: no such clip", file=sys.stderr)
            return 2
        try:
            ref = xing.reference_for(name)
        except xing.ReferenceError as err:
            # the clip is still run and reported, without its count lines
            print(f"error: {err}; {name} runs without count lines", file=sys.stderr)
            bad_references.append(str(err))
            ref = None
        try:
            r = run_clip(path, detector, spec["mask"], spec["fps"],
                         sheet=args.out / f"{path.stem}_sheet.png", reference=ref,
                         heldout_from=args.heldout_from, scans=args.line_scans,
                         second_scale_min_height=args.second_scale)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        results.append(r)
        print(f"{name}: {r['frames']} frames, {r['tracks']} tracks ({r['tracks_crossing']} of "
              f"at least {MIN_CROSSING_FRAMES} frames), median length "
              f"{r['track_length_median_frames']:.0f} frames, {r['boxes_per_frame']:.1f} boxes "
              f"per frame; pseudo-labels {r['pseudo_label_tracks']} tracks; "
              f"{r['cpu_ms_per_frame_median']:.1f} ms CPU per frame"
              f"{' (two sizes)' if args.second_scale is not None else ''}; "
              f"sheet {r['contact_sheet']}")
        if "count_lines" in r:
            c = r["count_lines"]
            print(f"  count lines, whole clip (hand-counted, {c['reference']}): "
                  f"{_count_summary(c['whole_clip'])}")
            if "heldout" in c:
                print(f"  count lines, frames {args.heldout_from} on: "
                      f"{_count_summary(c['heldout'])}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "footage.json").write_text(json.dumps(
        {"clips": results, "bad_references": bad_references}, indent=2, default=_plain))
    return 2 if bad_references else 0


if __name__ == "__main__":
    sys.exit(main())
