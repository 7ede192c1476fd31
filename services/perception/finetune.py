"""`rampguide train site`: fine-tune the detector for a new fixed camera on its own video.

    python -m services.perception.finetune --clip VIDEO [--out DIR] [--init WEIGHTS]
        [--steps N] [--minutes M] [--seed S] [--heldout FIRST:LAST] [--buffer-frames B]
        [--unsure] [--max-size-ratio R] [--carry-frames C] [--max-gap-frames G]
        [--carry-perspective] [--boxes FILE] [--boxes-repeat R] [--mask X1,Y1,X2,Y2]
        [--fps F] [--max-frames N] [--rehearse-pairs N [--rehearse-heavy-share S]
        [--rehearse-reversed-cameras R] [--rehearse-near-cameras C]] [--crop WxH]
        [--scale-range LO:HI] [--other-clip VIDEO ...]

The clip is split in time: a held-out part (--heldout FIRST:LAST, by default the last
1 - TRAIN_SHARE of the frames) and, --buffer-frames on either side of it, a gap; the rest is
pseudo-labelled (background subtraction and the tracker's temporal consistency,
services/perception/bootstrap.py; each part on its own) and the detector is fine-tuned on it
from --init (by default the committed weights). With --unsure, foreground the labeller could
not box vehicle by vehicle is 'don't care' in training rather than background; with
--max-size-ratio R, so are labels R times a vehicle's size where they stand (groups). With
--carry-frames C (and --max-gap-frames G), the labeller carries each vehicle's track through
the frames where its blob touches another's (bootstrap.carry_through_merges): the joined
blob's label becomes 'don't care' and the carried boxes are the labels (off by default; 25
and 50 were measured, docs/PERCEPTION.md). With --boxes FILE (services/perception/handboxes.py),
frames boxed by hand replace the pseudo-labels where they lie in the training part (each paired
with itself --boxes-repeat times) and are the ground truth the detector is scored against where
they lie in the held-out part. With --other-clip VIDEO (repeatable), the hand-boxed frames of
another camera's clip (its committed <stem>.boxes.toml in services/perception/reference/) are
trained on as well, each paired with itself --boxes-repeat times: real vehicles of a kind the
site's own video has too few of (the CCTV clip has one lorry). With --rehearse-pairs N, N
pairs of rendered training data (train.py's; by default with lorries and cameras facing the
traffic, REHEARSAL) are mixed into the pairs trained on, so that the fine-tune keeps what they
teach and the site's video cannot (rehearsal). On the held-out frames, before and after
fine-tuning, are reported:

* the detector's precision and recall at IoU 0.5 against the pseudo-labels of those frames.
  Pseudo-labels are NOT ground truth: they miss vehicles that stand still or whose blobs
  touch, and their boxes are blob boxes (shadows, loose edges). A detector can be right and
  still be counted wrong. The held-out pseudo-labels come from one run over the whole clip (so
  the background model has settled when the held-out part starts); the training labels from a
  run over the training part alone, so nothing of the held-out part is trained on.
* the tracker on the detector (as services/perception/footage.py runs it, frames upscaled to
  the width the detector was trained at): tracks, and tracks of at least MIN_CROSSING_FRAMES
  frames, with the pseudo-labels' own track count for comparison.

Written to --out: perception.pt and perception.ts (the fine-tuned weights, as train.py writes
them) and site.json (the report).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.perception.bootstrap import BootstrapParams, pseudo_label
from services.perception.crossings import REFERENCE_DIR
from services.perception.footage import CLIPS, MIN_CROSSING_FRAMES, TRAIN_WIDTH_PX
from services.perception.handboxes import HandBoxError, HandBoxes, load_hand_boxes
from services.perception.model import (
    SCORE_THRESHOLD,
    SIZE_MULTIPLE_PX,
    TORCHSCRIPT_FILE,
    WEIGHTS_DIR,
    WEIGHTS_FILE,
    Detector,
    export_torchscript,
    load_model,
    save_model,
)
from services.perception.scales import ScaledDetector
from services.perception.train import (
    DATA_CACHE,
    ROOT,
    DataConfig,
    Dataset,
    TrainConfig,
    heavy_share_problem,
    match_detections,
    near_cameras_problem,
    pseudo_label_table,
    rehearsal_dataset,
    reversed_cameras_problem,
    train,
)

__all__ = ["FINETUNE", "TRAIN_SHARE", "heldout_scores", "main", "read_clip", "split_index"]

TRAIN_SHARE = 0.7
REPORT_FILE = "site.json"
# From trained weights: a short warm-up and fewer steps than training from scratch
# (train.TrainConfig), the rest alike. The synthetic-trained weights barely fire on real
# footage, so the peak rate stays that of training from scratch (on the CCTV clip, 200 steps
# at 2e-3 gave held-out precision / recall 0.70 / 0.36 against the pseudo-labels, at 1e-3
# 0.69 / 0.32). Crops 320 px tall and zoom 0.5-2, not training's 192 px and 0.67-1.5: a
# site's camera may stand low and near, where a vehicle is taller than a 192-px crop (the CCTV
# clip's lorry, 150-300 px) and seldom a whole positive; cross-fitted on that clip, 34 / 33 /
# 34 of 36 vehicles on one track against 33 / 33 / 33 for the smaller crop (three seeds), and
# 81-83 count-line crossings found against 79-82 (docs/PERCEPTION.md). A step takes 1.9 times
# as long.
FINETUNE = TrainConfig(steps=600, lr=2e-3, warmup_steps=30, crop_h_px=320,
                       scale_range=(0.5, 2.0))
DEFAULT_MINUTES = 15.0
SWEEP_THRESHOLDS = (0.2, 0.3, 0.4, 0.5)
IOUS = (0.5, 0.3)
MIN_FRAMES = 100  # the background model's warm-up and a few tracks on either side of the split
# A hand-boxed frame is paired with itself this many times among the ~1 pseudo-labelled pair
# per 2 frames of the training part (train.Dataset.from_pseudo_labels).
HAND_REPEAT = 4
# Rehearsal (--rehearse-pairs N): N pairs of this rendered training data (lorries among the
# mainline vehicles, two of each seed's cameras facing the traffic) mixed into the fine-tune's
# pairs, so that it keeps what rendered frames teach and the site's video cannot (the CCTV clip
# has one lorry).
REHEARSAL = DataConfig(heavy_share=0.12, reversed_cameras=2)
MAX_CROP_PX = 1280            # --crop: twice the upscaled frame's width
MIN_ZOOM, MAX_ZOOM = 0.1, 10.0  # --scale-range


class ClipError(Exception):
    pass


def read_clip(path: Path, fps: float | None = None, max_frames: int | None = None
              ) -> tuple[list[np.ndarray], float]:
    """The frames of a video file as read (BGR) and its frame rate."""
    from services.perception.sources import SourceError, open_source

    try:
        src = open_source(str(path), fps=fps)
    except SourceError as err:
        raise ClipError(f"{path}: cannot read the video ({err})") from err
    frames = []
    try:
        for f in src:
            frames.append(f.image)
            if max_frames is not None and len(frames) >= max_frames:
                break
    finally:
        src.close()
    return frames, src.fps


def split_index(n_frames: int, share: float = TRAIN_SHARE) -> int:
    return int(round(n_frames * share))


def training_segments(n_frames: int, heldout: tuple[int, int], buffer_frames: int = 0
                      ) -> list[tuple[int, int]]:
    """The parts of a clip trained on (half-open frame ranges): all but the held-out frames
    (first, last) and buffer_frames on either side of them (a vehicle seen in training frames
    just before the held-out part would otherwise be half trained on)."""
    first, last = heldout
    if not 0 <= first <= last < n_frames or buffer_frames < 0:
        raise ValueError(f"held-out frames {first}-{last} (buffer {buffer_frames}) do not fit "
                         f"a clip of {n_frames} frames")
    segs = [(0, max(first - buffer_frames, 0)), (min(last + 1 + buffer_frames, n_frames),
                                                 n_frames)]
    return [(a, b) for a, b in segs if b > a]


def pseudo_label_segments(frames: Sequence[np.ndarray], segments: Sequence[tuple[int, int]],
                          params: BootstrapParams, fps: float):
    """Pseudo-labels of each segment on its own (its own background model), in clip frame
    numbers, track ids kept apart by segment: (boxes, unsure, groups, kept, dropped,
    carried)."""
    boxes: dict[int, list] = {}
    unsure: dict[int, list] = {}
    groups: dict[int, list] = {}
    kept = dropped = carried = 0
    for i, (a, b) in enumerate(segments):
        pl = pseudo_label(iter(frames[a:b]), params, fps=fps)
        for k, rows in pl.boxes.items():
            boxes[k + a] = [(tid + SEGMENT_ID_STRIDE * i, *box) for tid, *box in rows]
        for k, rows in pl.unsure.items():
            unsure[k + a] = list(rows)
        for k, rows in pl.groups.items():
            groups[k + a] = list(rows)
        kept += pl.tracks_kept
        dropped += pl.tracks_dropped
        carried += pl.carried
    return boxes, unsure, groups, kept, dropped, carried


SEGMENT_ID_STRIDE = 1_000_000


def _window_arg(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected FIRST:LAST (frames)") from err
    return a, b


def heldout_scores(weights: Path, frames: Sequence[np.ndarray],
                   table: Mapping[int, np.ndarray], first: int, fps: float,
                   last: int | None = None) -> dict[str, Any]:
    """Scores of one weights file on frames[first:last + 1] (last: by default the clip's
    last frame) against the pseudo-label table (frame ->
    rows of pseudo_label_table: id, x1, y1, x2, y2, visibility; visibility 0 is 'don't care');
    and the tracker run on those frames alone."""
    from services.perception.core import Detections, Tracker, TrackerParams

    lowest = min(SWEEP_THRESHOLDS)
    detector = ScaledDetector(Detector(weights, score_threshold=lowest), TRAIN_WIDTH_PX)
    tracker = Tracker(TrackerParams())
    counts = {(iou, thr): [0, 0, 0] for iou in IOUS for thr in SWEEP_THRESHOLDS}
    lengths: dict[int, int] = {}
    boxes_seen = 0
    cpu = []
    end = len(frames) if last is None else last + 1
    for k in range(first, end):
        # in the frame's own pixels, as eval footage runs it (so the CPU time holds the
        # upscaling too, as there; before session 15 it was the detector's alone)
        c0 = time.process_time()
        d = detector.detect(frames[k])
        cpu.append(time.process_time() - c0)
        rows = table.get(k, np.zeros((0, 6)))
        _count(counts, d, rows[:, 1:5], rows[:, 5] > 0.5)
        # the tracker as `rampguide eval footage` and the perception service feed it: the
        # detections at the tracker's low_score
        keep = d.scores >= tracker.params.low_score
        det = Detections(d.boxes[keep], d.scores[keep], d.classes[keep], d.embeddings[keep])
        outs = tracker.update(det, k / fps)
        boxes_seen += len(outs)
        for o in outs:
            lengths[o.track_id] = lengths.get(o.track_id, 0) + 1

    n = end - first
    return {
        "weights": str(weights),
        "frames": n,
        "detector": {
            "score_threshold": SCORE_THRESHOLD,
            **_scores(counts),
            "cpu_ms_per_frame_median": float(np.median(cpu) * 1e3) if cpu else 0.0,
        },
        "tracker": {
            "score_threshold": tracker.params.low_score,
            "tracks": len(lengths),
            "tracks_crossing": sum(1 for v in lengths.values() if v >= MIN_CROSSING_FRAMES),
            "min_crossing_frames": MIN_CROSSING_FRAMES,
            "track_length_median_frames": float(np.median(list(lengths.values())))
            if lengths else 0.0,
            "boxes_per_frame": boxes_seen / max(n, 1),
        },
    }


def hand_box_scores(weights: Path, frames: Sequence[np.ndarray], hand: HandBoxes,
                    indices: Sequence[int], second_scale_min_height: float | None = None
                    ) -> dict[str, Any]:
    """The detector against the hand boxes of the given frames (ground truth; their ignore
    areas 'don't care'): hits, false alarms and misses per IoU and score threshold, in the
    frame's own pixels, the detector run as `eval footage` runs it (scales.ScaledDetector;
    with second_scale_min_height at two sizes, as `--second-scale`)."""
    detector = ScaledDetector(Detector(weights, score_threshold=min(SWEEP_THRESHOLDS)),
                              TRAIN_WIDTH_PX, second_scale_min_height)
    counts = {(iou, thr): [0, 0, 0] for iou in IOUS for thr in SWEEP_THRESHOLDS}
    for k in indices:
        fb = hand.frames[k]
        truth = np.vstack([fb.boxes, fb.ignore]).reshape(-1, 4)
        _count(counts, detector.detect(frames[k]), truth, np.arange(len(truth)) < len(fb.boxes))
    return {"frames": list(indices), "boxes": int(sum(len(hand.frames[k].boxes)
                                                     for k in indices)),
            **_scores(counts)}


def _count(counts: dict[tuple[float, float], list[int]], d: Any, gt: np.ndarray,
           required: np.ndarray) -> None:
    """Adds one frame's hits, false alarms and misses per (IoU, score threshold)."""
    for (iou, thr), c in counts.items():
        keep = d.scores >= thr
        matched, counted = match_detections(d.boxes[keep], d.scores[keep], gt, required, iou)
        hits = (matched >= 0) & counted
        c[0] += int(hits.sum())
        c[1] += int((counted & (matched < 0)).sum())
        c[2] += int(required.sum()) - int(hits.sum())


def _scores(counts: dict[tuple[float, float], list[int]]) -> dict[str, Any]:
    """Precision and recall per IoU at SCORE_THRESHOLD, and per score threshold at IoU 0.5."""
    return {**{f"iou_{iou:g}": precision_recall(*counts[(iou, SCORE_THRESHOLD)])
               for iou in IOUS},
            "by_score_threshold_iou_0.5": {f"{thr:g}": precision_recall(*counts[(0.5, thr)])
                                           for thr in SWEEP_THRESHOLDS}}


def precision_recall(tp: int, fp: int, fn: int) -> dict[str, Any]:
    """Hits, false alarms and misses as precision and recall (0 where nothing was counted)."""
    return {"precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn, 1),
            "true_positives": tp, "false_positives": fp, "false_negatives": fn}


def _reference_counts(table: Mapping[int, np.ndarray], first: int, n_frames: int
                      ) -> dict[str, Any]:
    lengths: dict[int, int] = {}
    boxes = 0
    for k in range(first, n_frames):
        rows = table.get(k)
        if rows is None:
            continue
        for r in rows[rows[:, 5] > 0.5]:
            lengths[int(r[0])] = lengths.get(int(r[0]), 0) + 1
            boxes += 1
    return {"tracks": len(lengths),
            "tracks_crossing": sum(1 for v in lengths.values() if v >= MIN_CROSSING_FRAMES),
            "boxes": boxes,
            "frames_with_labels": sum(1 for k in range(first, n_frames)
                                      if k in table and (table[k][:, 5] > 0.5).any())}


def clip_hand_boxes(clip_name: str) -> Path | None:
    """The hand boxes committed for a clip (services/perception/reference/<stem>.boxes.toml),
    or None."""
    path = REFERENCE_DIR / f"{Path(clip_name).stem}.boxes.toml"
    return path if path.is_file() else None


def _crop_arg(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected WxH (pixels)") from err
    if not (SIZE_MULTIPLE_PX <= w <= MAX_CROP_PX and SIZE_MULTIPLE_PX <= h <= MAX_CROP_PX) \
            or w % SIZE_MULTIPLE_PX or h % SIZE_MULTIPLE_PX:
        raise argparse.ArgumentTypeError(f"{text!r}: width and height must be multiples of "
                                         f"{SIZE_MULTIPLE_PX} px, at most {MAX_CROP_PX}")
    return w, h


def _scale_arg(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LO:HI") from err
    if not MIN_ZOOM <= lo <= hi <= MAX_ZOOM:
        raise argparse.ArgumentTypeError(f"{text!r}: need {MIN_ZOOM:g} <= LO <= HI <= "
                                         f"{MAX_ZOOM:g}")
    return lo, hi


def _kept_arg(text: str) -> float:
    try:
        share = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a share, e.g. 0.6") from err
    if not 0.0 < share <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 < SHARE <= 1")
    return share


def _mask_arg(text: str) -> tuple[int, int, int, int]:
    try:
        x1, y1, x2, y2 = (int(v) for v in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X1,Y1,X2,Y2 (pixels)") from err
    return x1, y1, x2, y2


def other_clip_problem(clip: Path, site_clip: Path) -> str | None:
    """Why --other-clip clip cannot be trained on beside site_clip's own frames (missing, the
    site's clip itself, no committed hand boxes), or None."""
    if not clip.is_file():
        return f"--other-clip {clip}: no such clip"
    if clip.resolve() == site_clip.resolve():
        return f"--other-clip {clip}: the site's own clip (its hand boxes are --boxes)"
    if clip_hand_boxes(clip.name) is None:
        return (f"--other-clip {clip}: no hand boxes for it "
                f"({REFERENCE_DIR / (clip.stem + '.boxes.toml')})")
    return None


def other_clip_boxes(clip: Path) -> tuple[HandBoxes, list[np.ndarray]]:
    """The committed hand boxes of another camera's clip (other_clip_problem has passed) and its
    frames up to the last one boxed; HandBoxError or ClipError, naming the clip, if either
    cannot be used."""
    file = clip_hand_boxes(clip.name)
    if file is None:
        raise HandBoxError(f"--other-clip {clip}: no hand boxes for it")
    last = max(load_hand_boxes(file, clip_name=clip.name).frames)
    frames, _ = read_clip(clip, None, last + 1)
    if len(frames) <= last:
        raise ClipError(f"--other-clip {clip}: {len(frames)} readable frames, but {file} "
                        f"boxes frame {last}")
    return load_hand_boxes(file, frames[0].shape[:2], len(frames), clip.name), frames


def _error(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rampguide train site",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--clip", type=Path, required=True, help="the site camera's video file")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default out/perception-site/<clip stem>)")
    ap.add_argument("--init", type=Path, default=WEIGHTS_DIR / WEIGHTS_FILE,
                    help="weights to start from (default the committed ones)")
    ap.add_argument("--steps", type=int, default=FINETUNE.steps)
    ap.add_argument("--minutes", type=float, default=DEFAULT_MINUTES,
                    help="wall-time cap of the training steps")
    ap.add_argument("--seed", type=int, default=0, help="training seed (batches)")
    ap.add_argument("--fps", type=float, default=None,
                    help="frame rate (default: known clips' own, else the container's)")
    ap.add_argument("--mask", type=_mask_arg, action="append", default=None,
                    help="X1,Y1,X2,Y2 region the pseudo-labeller ignores (text overlay); "
                         "repeatable (default: known clips' own, else none)")
    ap.add_argument("--heldout", type=_window_arg, default=None, metavar="FIRST:LAST",
                    help="frames held out of training and scored (default: the last "
                         f"{round((1 - TRAIN_SHARE) * 100)} %% of the clip)")
    ap.add_argument("--buffer-frames", type=int, default=0,
                    help="frames on either side of the held-out part also left out of "
                         "training (default 0)")
    ap.add_argument("--max-size-ratio", type=float, default=BootstrapParams.max_size_ratio,
                    help="a pseudo-label this many times a vehicle's size where it stands is a "
                         "group and 'don't care' (e.g. 1.6; default "
                         f"{BootstrapParams.max_size_ratio:g}: keep all)")
    ap.add_argument("--carry-frames", type=int, default=BootstrapParams.carry_frames,
                    help="carry each pseudo-label track this many frames past its ends while "
                         "it stays in a foreground blob, so a label that holds another track is "
                         f"a group (e.g. 25; default {BootstrapParams.carry_frames}: off)")
    ap.add_argument("--max-gap-frames", type=int, default=BootstrapParams.max_gap_frames,
                    help="interpolate a pseudo-label track across gaps of at most this many "
                         f"frames (e.g. 50; default {BootstrapParams.max_gap_frames}: off)")
    ap.add_argument("--carry-perspective", action="store_true",
                    help="carry tracks in the site's perspective rather than in straight lines")
    ap.add_argument("--unsure", action="store_true",
                    help="the foreground the labeller could not box is 'don't care' in "
                         "training (default: background)")
    ap.add_argument("--boxes", type=Path, default=None, metavar="FILE",
                    help="frames of the clip boxed by hand (services/perception/handboxes.py): "
                         "in training frames they replace the pseudo-labels, in held-out "
                         "frames the detector is scored against them (ground truth); default "
                         "the clip's <stem>.boxes.toml in services/perception/reference/ if "
                         "there is one")
    ap.add_argument("--no-boxes", action="store_true",
                    help="use no hand boxes, not even the clip's own (pseudo-labels alone)")
    ap.add_argument("--boxes-repeat", type=int, default=HAND_REPEAT,
                    help="times each hand-boxed frame is in the training pairs (default "
                         f"{HAND_REPEAT})")
    ap.add_argument("--other-clip", type=Path, action="append", default=[], metavar="VIDEO",
                    help="also train on the hand-boxed frames of another camera's clip (its "
                         "<stem>.boxes.toml in services/perception/reference/), each paired "
                         "with itself --boxes-repeat times; repeatable (default none)")
    ap.add_argument("--max-frames", type=int, default=None,
                    help="use only the first N frames of the clip (quick checks)")
    ap.add_argument("--crop", type=_crop_arg, default=(FINETUNE.crop_w_px, FINETUNE.crop_h_px),
                    metavar="WxH", help="training crop, pixels of the upscaled frame "
                    f"(default {FINETUNE.crop_w_px}x{FINETUNE.crop_h_px}; a vehicle taller "
                    "than the crop is seldom a whole positive)")
    ap.add_argument("--scale-range", type=_scale_arg, default=FINETUNE.scale_range,
                    metavar="LO:HI", help="zoom of half the crops, drawn log-uniform in this "
                    "range (default {:g}:{:g}; below 1 the crop shows more of the frame)"
                    .format(*FINETUNE.scale_range))
    ap.add_argument("--min-kept", type=_kept_arg, default=FINETUNE.positive_min_kept,
                    metavar="SHARE", help="a vehicle cut by a training crop is taught as one "
                    "(boxed where inside) when at least this share of its box is inside, "
                    f"'don't care' below (default {FINETUNE.positive_min_kept:g})")
    ap.add_argument("--rehearse-pairs", type=int, default=0, metavar="N",
                    help="mix N rendered training pairs (drawn by --seed) into the site's "
                         "pairs, so the fine-tune keeps what they teach (default 0: none)")
    ap.add_argument("--rehearse-heavy-share", type=float, default=REHEARSAL.heavy_share,
                    metavar="S", help="lorries' share of the mainline in those rendered "
                    f"pairs (default {REHEARSAL.heavy_share:g})")
    ap.add_argument("--rehearse-reversed-cameras", type=int,
                    default=REHEARSAL.reversed_cameras, metavar="R",
                    help="of each seed's rendered cameras, this many face the traffic "
                         f"(default {REHEARSAL.reversed_cameras})")
    ap.add_argument("--rehearse-near-cameras", type=int,
                    default=REHEARSAL.near_cameras, metavar="C",
                    help="of each seed's rendered cameras, this many are low poles a few "
                         "metres from the road, where near vehicles fill the frame "
                         f"(default {REHEARSAL.near_cameras})")
    return ap


def rehearsal_config(args: argparse.Namespace) -> DataConfig:
    """The rendered data the --rehearse-* options name; ValueError if they are out of range."""
    if args.rehearse_pairs < 0:
        raise ValueError("--rehearse-pairs must be >= 0")
    if (why := heavy_share_problem(args.rehearse_heavy_share,
                                   "--rehearse-heavy-share")) is not None:
        raise ValueError(why)
    if (why := reversed_cameras_problem(args.rehearse_reversed_cameras,
                                        REHEARSAL.cameras_per_seed,
                                        "--rehearse-reversed-cameras")) is not None:
        raise ValueError(why)
    if (why := near_cameras_problem(args.rehearse_near_cameras, args.rehearse_reversed_cameras,
                                    REHEARSAL.cameras_per_seed,
                                    "--rehearse-near-cameras")) is not None:
        raise ValueError(why)
    return dataclasses.replace(REHEARSAL, heavy_share=args.rehearse_heavy_share,
                               reversed_cameras=args.rehearse_reversed_cameras,
                               near_cameras=args.rehearse_near_cameras)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.steps < 1 or args.minutes <= 0:
        return _error("--steps must be >= 1 and --minutes > 0")
    if args.max_size_ratio < 0:
        return _error("--max-size-ratio must be >= 0")
    if args.carry_frames < 0 or args.max_gap_frames < 0:
        return _error("--carry-frames and --max-gap-frames must be >= 0")
    if args.carry_perspective and args.carry_frames == 0:
        return _error("--carry-perspective needs --carry-frames > 0")
    if args.boxes_repeat < 1:
        return _error("--boxes-repeat must be >= 1")
    if args.boxes is not None and args.no_boxes:
        return _error("--boxes and --no-boxes exclude each other")
    if args.boxes is not None and not args.boxes.is_file():
        return _error(f"{args.boxes}: no such hand-box file")
    try:
        rehearse = rehearsal_config(args)
    except ValueError as err:
        return _error(str(err))
    clip: Path = args.clip
    if not clip.is_file():
        return _error(f"{clip}: no such clip")
    init: Path = args.init
    if not init.is_file():
        return _error(f"{init}: no such weights file")
    try:
        init_cfg = load_model(init).cfg
    except (OSError, RuntimeError, ValueError, KeyError, TypeError, EOFError,
            pickle.UnpicklingError) as err:
        return _error(f"{init}: cannot load weights ({type(err).__name__}: {err})")
    known = CLIPS.get(clip.name, {})
    fps = args.fps if args.fps is not None else known.get("fps")
    mask = tuple(args.mask) if args.mask is not None else tuple(known.get("mask", ()))
    out: Path = args.out or ROOT / "out" / "perception-site" / clip.stem

    def log(msg: str) -> None:
        print(msg, flush=True)

    torch.set_num_threads(FINETUNE.threads)
    t_start = time.perf_counter()
    mixed: Dataset | None = None
    if args.rehearse_pairs:  # before the clip's minutes of work: its size is checked here
        try:
            mixed = rehearsal_dataset(rehearse, args.rehearse_pairs, args.seed, DATA_CACHE, log)
        except ValueError as err:
            return _error(str(err))
    try:
        frames, fps = read_clip(clip, fps, args.max_frames)
    except ClipError as err:
        return _error(str(err))
    others: list[tuple[Path, HandBoxes, Dataset]] = []
    for other in args.other_clip:
        if (why := other_clip_problem(other, clip)) is not None:
            return _error(why)
        try:
            ob, oframes = other_clip_boxes(other)
        except (ClipError, HandBoxError) as err:
            return _error(str(err))
        others.append((other, ob, Dataset.from_pseudo_labels(
            oframes, {}, width_px=TRAIN_WIDTH_PX, hand=ob.frames,
            hand_repeat=args.boxes_repeat)))
        del oframes
    params = BootstrapParams(mask_boxes=mask, max_size_ratio=args.max_size_ratio,
                             carry_frames=args.carry_frames, max_gap_frames=args.max_gap_frames,
                             perspective_carry=args.carry_perspective)
    if len(frames) < MIN_FRAMES:
        return _error(f"{clip}: {len(frames)} readable frames, at least {MIN_FRAMES} needed")
    n = len(frames)
    hand: HandBoxes | None = None
    boxes_file = None if args.no_boxes else (args.boxes or clip_hand_boxes(clip.name))
    if boxes_file is not None:
        try:
            # with --max-frames, frames past the part read are left out rather than wrong
            hand = load_hand_boxes(boxes_file, frames[0].shape[:2],
                                   None if args.max_frames is not None else n, clip.name)
            hand = dataclasses.replace(hand, frames={k: v for k, v in hand.frames.items()
                                                     if k < n})
        except HandBoxError as err:
            return _error(str(err))
    h0, h1 = args.heldout if args.heldout is not None else (split_index(n), n - 1)
    try:
        segments = training_segments(n, (h0, h1), args.buffer_frames)
    except ValueError as err:
        return _error(f"{clip}: {err}")
    allowed = [any(a <= k < b for a, b in segments) for k in range(n)]
    log(f"{clip}: {n} frames at {fps:g} fps; frames "
        + ", ".join(f"{a}-{b - 1}" for a, b in segments)
        + f" for pseudo-labels and training, {h0}-{h1} ({h1 - h0 + 1} frames) held out")
    boxes, unsure, groups, kept, dropped, carried = pseudo_label_segments(frames, segments,
                                                                          params, fps)
    # 'don't care' in training: the groups taken out of the labels, and with --unsure all the
    # foreground that is not a label
    dont_care = {k: list(v) for k, v in groups.items()}
    if args.unsure:
        for k, v in unsure.items():
            dont_care.setdefault(k, []).extend(v)
    pl_all = pseudo_label(iter(frames), params, fps=fps)
    reference = pseudo_label_table(pl_all.boxes, n)  # only the held-out frames are scored
    ds = Dataset.from_pseudo_labels(frames, boxes, width_px=TRAIN_WIDTH_PX,
                                    unsure=dont_care, allowed=allowed,
                                    hand=hand.frames if hand else None,
                                    hand_repeat=args.boxes_repeat)
    hand_train = sorted(k for k in (hand.frames if hand else {}) if allowed[k])
    hand_heldout = sorted(k for k in (hand.frames if hand else {}) if h0 <= k <= h1)
    if hand is not None:
        log(f"hand boxes ({hand.source}): {len(hand.frames)} frames, {hand.boxes_total()} "
            f"boxes; {len(hand_train)} frames trained on, {len(hand_heldout)} held out and "
            f"scored, {len(hand.frames) - len(hand_train) - len(hand_heldout)} in the buffer")
    n_pos = int((ds.labels[:, 6] > 0.5).sum())
    log(f"pseudo-labels (training part): {kept} tracks kept, "
        f"{dropped} dropped, {carried} boxes carried through merges, "
        f"{sum(len(v) for v in groups.values())} group boxes made 'don't care'; "
        f"dataset {len(ds.frames)} frames "
        f"({ds.frames.shape[2]}x{ds.frames.shape[1]}), {len(ds.pairs)} pairs, {n_pos} boxes, "
        f"{len(ds.labels) - n_pos} don't-care; {time.perf_counter() - t_start:.0f} s")
    if len(ds.pairs) == 0 or n_pos == 0:
        return _error(f"{clip}: no pseudo-labels in the training part (no moving vehicles?)")
    train_ds = ds
    for other, ob, ods in others:
        log(f"other clip {other.name}: {len(ob.frames)} hand-boxed frames, "
            f"{ob.boxes_total()} boxes ({ob.source}), {len(ods.pairs)} pairs")
    if others or mixed is not None:
        train_ds = Dataset.concat([ds, *(o[2] for o in others),
                                   *([mixed] if mixed is not None else [])])
    if mixed is not None:
        log(f"rehearsal: {len(mixed.pairs)} rendered pairs (lorries "
            f"{rehearse.heavy_share:.0%}, {rehearse.reversed_cameras} cameras per seed facing "
            f"the traffic, {rehearse.near_cameras} near the road) mixed into the "
            f"{len(ds.pairs)} site pairs: "
            f"{len(mixed.pairs) / len(train_ds.pairs):.0%} of the pairs")
    ref_counts = _reference_counts(reference, h0, h1 + 1)

    log("scoring the initial weights on the held-out part")
    before = heldout_scores(init, frames, reference, h0, fps, h1)
    if hand_heldout:
        before["hand_boxes"] = hand_box_scores(init, frames, hand, hand_heldout)
    tcfg = dataclasses.replace(FINETUNE, steps=args.steps, seed=args.seed,
                               crop_w_px=args.crop[0], crop_h_px=args.crop[1],
                               scale_range=args.scale_range,
                               positive_min_kept=args.min_kept)
    log(f"fine-tuning {tcfg.steps} steps of {tcfg.pairs_per_batch} frame pairs from {init} "
        f"({tcfg.crop_w_px}x{tcfg.crop_h_px} crops, zoom {tcfg.scale_range[0]:g}-"
        f"{tcfg.scale_range[1]:g}, cut vehicles kept from {tcfg.positive_min_kept:g}; "
        f"lr {tcfg.lr:g}), at most {args.minutes:g} min, "
        f"{tcfg.threads} thread")
    res = train(train_ds, tcfg, init_cfg, max_seconds=args.minutes * 60.0, log=log, init=init)
    log(f"trained {res.steps_done} steps in {res.seconds:.0f} s"
        + (" (stopped by --minutes)" if res.capped else ""))
    out.mkdir(parents=True, exist_ok=True)
    weights = out / WEIGHTS_FILE
    save_model(res.model, weights)
    export_torchscript(res.model, out / TORCHSCRIPT_FILE)
    log("scoring the fine-tuned weights on the held-out part")
    after = heldout_scores(weights, frames, reference, h0, fps, h1)
    if hand_heldout:
        after["hand_boxes"] = hand_box_scores(weights, frames, hand, hand_heldout)

    last = res.history[-50:]
    report = {
        "command": "rampguide train site " + " ".join(argv if argv is not None
                                                     else sys.argv[1:]),
        "torch": torch.__version__,
        "clip": str(clip), "fps": fps, "frames": n, "mask_boxes": [list(m) for m in mask],
        "train_frames": [[a, b - 1] for a, b in segments], "heldout_frames": [h0, h1],
        "heldout_frame_count": h1 - h0 + 1, "buffer_frames": args.buffer_frames,
        "note": "precision and recall are against pseudo-labels (background subtraction and "
                "tracking), not ground truth: vehicles they miss count as false alarms, their "
                "loose blob boxes as misses; the held-out ones come from the same labeller "
                "(with --carry-frames, boxes carried through merges and group boxes left out)",
        "init": str(init),
        "bootstrap_params": dataclasses.asdict(params),
        "pseudo_labels_train": {"tracks_kept": kept, "tracks_dropped": dropped,
                                "labelled_frames": len(boxes),
                                "unsure_boxes": sum(len(v) for v in unsure.values()),
                                "unsure_dont_care": args.unsure,
                                "group_boxes": sum(len(v) for v in groups.values()),
                                "carried_boxes": carried},
        "hand_boxes": None if hand is None else {
            "file": hand.source, "frames": len(hand.frames), "boxes": hand.boxes_total(),
            "trained_on": hand_train, "held_out": hand_heldout, "repeat": args.boxes_repeat},
        "other_clips": [{"clip": o.name, "file": ob.source, "frames": sorted(ob.frames),
                         "boxes": ob.boxes_total(), "pairs": len(ods.pairs)}
                        for o, ob, ods in others],
        "pseudo_labels_heldout": ref_counts,
        "dataset": {"frames": len(ds.frames), "pairs": len(ds.pairs), "boxes": n_pos,
                    "dont_care": len(ds.labels) - n_pos,
                    "frame_hw": list(ds.frames.shape[1:3])},
        "rehearsal": None if mixed is None else {
            "pairs": len(mixed.pairs), "site_pairs": len(ds.pairs),
            "data_config": dataclasses.asdict(rehearse), "data_key": rehearse.key()},
        "train_config": dataclasses.asdict(tcfg),
        "steps_done": res.steps_done, "capped_by_minutes": res.capped,
        "train_s": round(res.seconds, 1),
        "total_s": round(time.perf_counter() - t_start, 1),
        "final_losses_last_50_steps": {k: float(np.mean([h[k] for h in last]))
                                       for k in (last[0] if last else {}) if k != "lr"},
        "before": before, "after": after,
        "files": {WEIGHTS_FILE: weights.stat().st_size,
                  TORCHSCRIPT_FILE: (out / TORCHSCRIPT_FILE).stat().st_size},
    }
    (out / REPORT_FILE).write_text(json.dumps(report, indent=1) + "\n")

    log(f"held-out part: frames {h0}-{h1} ({h1 - h0 + 1} frames; pseudo-labels there: "
        f"{ref_counts['boxes']} boxes, {ref_counts['tracks']} tracks, "
        f"{ref_counts['tracks_crossing']} of >= {MIN_CROSSING_FRAMES} frames)")
    log("detector vs pseudo-labels (NOT ground truth), IoU 0.5, score >= "
        f"{SCORE_THRESHOLD:g}:")
    for name, r in (("before", before), ("after", after)):
        d = r["detector"]["iou_0.5"]
        t = r["tracker"]
        log(f"  {name:6s} precision {d['precision']:.3f} recall {d['recall']:.3f} "
            f"({d['true_positives']} hits, {d['false_positives']} false alarms, "
            f"{d['false_negatives']} misses); tracker {t['tracks']} tracks, "
            f"{t['tracks_crossing']} of >= {MIN_CROSSING_FRAMES} frames")
    if hand_heldout:
        log(f"detector vs the hand boxes of {len(hand_heldout)} held-out frames (ground "
            f"truth), IoU 0.5, score >= {SCORE_THRESHOLD:g}:")
        for name, r in (("before", before), ("after", after)):
            d = r["hand_boxes"]["iou_0.5"]
            log(f"  {name:6s} precision {d['precision']:.3f} recall {d['recall']:.3f} "
                f"({d['true_positives']} hits, {d['false_positives']} false alarms, "
                f"{d['false_negatives']} misses)")
    log(f"wrote {weights}, {out / TORCHSCRIPT_FILE}, {out / REPORT_FILE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
