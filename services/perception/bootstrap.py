"""Pseudo-labels for a new fixed camera from its own unlabelled video (site bootstrapping).

A fixed roadside camera sees a fixed background, so moving vehicles stand out by background
subtraction (OpenCV's MOG2, shadows marked and dropped). Foreground blobs become candidate
boxes; the tracker then links them over frames (overlap and a colour-histogram appearance), and
only what behaves like a vehicle is kept: a track seen for at least ``min_track_frames``, whose
box moved at least ``min_travel_px`` overall; and of its boxes only those near the track's
running median size (a blob merged with a neighbour's is not a label). The surviving boxes,
frame by frame, are the pseudo-labels the detector is fine-tuned on for that site
(services/perception/train.py). Every other foreground blob (a group of touching vehicles, a
track too short or too still to keep, a box dropped for its size) is returned as *unsure*: the
fine-tune treats it as 'don't care', neither a vehicle nor background, so that vehicles the
labeller could not box one by one are not taught as background (an option of the fine-tune:
`rampguide train site --unsure`). With ``max_size_ratio`` set, a kept box much larger than a
vehicle where it stands (the site's perspective, fitted to the kept boxes themselves) is a group
of touching vehicles that the tracker followed as one, and is unsure too. Neither counted the
CCTV clip's vehicles better than the plain labels (docs/PERCEPTION.md), so both are off by
default.

What this cannot do, and the fine-tuned detector then inherits: vehicles that stand still
(they melt into the background), two vehicles whose blobs touch (one box for both, until they
separate), and the first frames (the background model needs ``warmup_frames`` to settle).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import cv2
import numpy as np

from services.perception.core import Detections, Tracker, TrackerParams, iou_xyxy

__all__ = ["BootstrapParams", "PseudoLabels", "SizeModel", "colour_embedding", "pseudo_label",
           "size_model"]


@dataclasses.dataclass(frozen=True)
class BootstrapParams:
    """Pixel sizes are for the frame as read; mask_boxes are (x1, y1, x2, y2) regions to ignore
    (a text overlay, a tree that moves in the wind)."""

    warmup_frames: int = 50
    history: int = 300
    var_threshold: float = 25.0
    min_area_px: int = 30
    max_area_frac: float = 0.25
    min_track_frames: int = 10
    min_travel_px: float = 15.0
    max_size_jump: float = 1.8  # a box's area may differ from its track's running median by this
    close_px: int = 7  # gaps inside one vehicle's blob closed up to this size
    mask_boxes: tuple[tuple[int, int, int, int], ...] = ()
    # a kept box wider or taller than this many times a vehicle's size where it stands (the
    # site's perspective, fitted to the kept boxes: size_model) is a group of touching vehicles
    # and becomes unsure; 0 (the default) keeps every box. 1.6 was tried on the CCTV clip and
    # did not count its vehicles better (docs/PERCEPTION.md)
    max_size_ratio: float = 0.0


def colour_embedding(image: np.ndarray, boxes: np.ndarray, bins: int = 8) -> np.ndarray:
    """One L2-normalised hue-saturation histogram per box: a cheap appearance descriptor."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    h, w = image.shape[:2]
    out = np.zeros((len(boxes), bins * bins), dtype=np.float32)
    for i, (x1, y1, x2, y2) in enumerate(boxes):
        xa, ya = max(int(x1), 0), max(int(y1), 0)
        xb, yb = min(int(np.ceil(x2)), w), min(int(np.ceil(y2)), h)
        if xb <= xa or yb <= ya:
            continue
        hist = cv2.calcHist([hsv[ya:yb, xa:xb]], [0, 1], None, [bins, bins], [0, 180, 0, 256])
        v = hist.ravel().astype(np.float32)
        n = float(np.linalg.norm(v))
        out[i] = v / n if n > 0 else v
    return out


@dataclasses.dataclass
class PseudoLabels:
    """frame index -> [(track id, x1, y1, x2, y2)] of the kept tracks; frame index ->
    [(x1, y1, x2, y2)] of the unsure foreground (blobs that are not a kept box); and counts."""

    boxes: dict[int, list[tuple[int, float, float, float, float]]]
    frames: int
    tracks_kept: int
    tracks_dropped: int
    blobs: int
    unsure: dict[int, list[tuple[float, float, float, float]]] = dataclasses.field(
        default_factory=dict)
    # frame -> boxes (x1, y1, x2, y2) taken out of the labels as groups (max_size_ratio)
    groups: dict[int, list[tuple[float, float, float, float]]] = dataclasses.field(
        default_factory=dict)

    def mot_rows(self) -> list[str]:
        """MOTChallenge lines (1-based frames, left, top, width, height, conf 1)."""
        rows = []
        for f in sorted(self.boxes):
            for tid, x1, y1, x2, y2 in self.boxes[f]:
                rows.append(f"{f + 1},{tid},{x1:.1f},{y1:.1f},{x2 - x1:.1f},{y2 - y1:.1f},1,3,1")
        return rows


def _blobs(fg: np.ndarray, p: BootstrapParams) -> np.ndarray:
    h, w = fg.shape
    # MOG2 marks what it takes for shadow 127; on a car's dark or grey body that is often the
    # car itself, so shadows count only where they touch sure foreground (a reconstruction)
    sure = (fg == 255).astype(np.uint8)
    maybe = (fg >= 127).astype(np.uint8)
    for x1, y1, x2, y2 in p.mask_boxes:
        sure[max(y1, 0):max(y2, 0), max(x1, 0):max(x2, 0)] = 0
        maybe[max(y1, 0):max(y2, 0), max(x1, 0):max(x2, 0)] = 0
    sure = cv2.morphologyEx(sure, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    mask = cv2.dilate(sure, np.ones((p.close_px, p.close_px), np.uint8)) & maybe
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((p.close_px, p.close_px), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    boxes = []
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        if area < p.min_area_px or area > p.max_area_frac * h * w:
            continue
        boxes.append((x, y, x + bw, y + bh))
    return np.array(boxes, dtype=float).reshape(-1, 4)


def pseudo_label(frames: Iterable[np.ndarray], params: BootstrapParams | None = None,
                 fps: float = 25.0) -> PseudoLabels:
    p = params or BootstrapParams()
    sub = cv2.createBackgroundSubtractorMOG2(history=p.history, varThreshold=p.var_threshold,
                                             detectShadows=True)
    tracker = Tracker(TrackerParams(appearance_weight=0.3, max_cost=0.8, min_hits=1,
                                    max_lost_s=0.4, min_similarity=0.3, birth_max_iou=1.0))
    seen: dict[int, list[tuple[int, np.ndarray]]] = {}
    blobs_of: dict[int, np.ndarray] = {}
    n_frames = blobs_total = 0
    for k, image in enumerate(frames):
        n_frames += 1
        fg = sub.apply(image)
        if k < p.warmup_frames:
            continue
        boxes = _blobs(fg, p)
        blobs_total += len(boxes)
        blobs_of[k] = boxes
        det = Detections(boxes, np.ones(len(boxes)), np.zeros(len(boxes), dtype=int),
                         colour_embedding(image, boxes))
        for tr in tracker.update(det, k / fps):
            seen.setdefault(tr.track_id, []).append((k, np.array(tr.box)))
    out: dict[int, list[tuple[int, float, float, float, float]]] = {}
    kept = dropped = 0
    for tid, obs in seen.items():
        good = _steady(obs, p)
        if _vehicle_like(good, p):
            kept += 1
            for k, b in good:
                out.setdefault(k, []).append((tid, *map(float, b)))
        else:
            dropped += 1
    unsure: dict[int, list[tuple[float, float, float, float]]] = {}
    groups: dict[int, list[tuple[float, float, float, float]]] = {}
    if p.max_size_ratio > 0:
        model = size_model([r[1:] for rows in out.values() for r in rows])
        if model is not None:
            for k in list(out):
                rows = out[k]
                ratio = model.ratio(np.array([r[1:] for r in rows], dtype=float))
                big = ratio.max(axis=1) > p.max_size_ratio
                out[k] = [r for r, b in zip(rows, big, strict=True) if not b]
                if not out[k]:
                    del out[k]
                taken = [tuple(r[1:]) for r, b in zip(rows, big, strict=True) if b]
                if taken:
                    groups.setdefault(k, []).extend(taken)
    for k, blobs in blobs_of.items():
        labels = np.array([r[1:] for r in out.get(k, [])], dtype=float).reshape(-1, 4)
        for b in blobs:
            if not len(labels) or iou_xyxy(b[None], labels).max() < UNSURE_IOU:
                unsure.setdefault(k, []).append(tuple(map(float, b)))
    return PseudoLabels(out, n_frames, kept, dropped, blobs_total, unsure, groups)


UNSURE_IOU = 0.5  # a blob overlapping a kept box this much is that box, not unsure foreground


@dataclasses.dataclass(frozen=True)
class SizeModel:
    """A vehicle's box size against the image row of its bottom edge: on a flat road seen by
    a camera without roll, both grow linearly with the row's distance below the horizon. w(y)
    = a_w y + b_w, h(y) = a_h y + b_h."""

    width: tuple[float, float]
    height: tuple[float, float]

    def ratio(self, boxes: np.ndarray) -> np.ndarray:
        """(n, 2): each box's width and height over the model's at its bottom row."""
        y = boxes[:, 3]
        w = np.maximum(self.width[0] * y + self.width[1], 1.0)
        h = np.maximum(self.height[0] * y + self.height[1], 1.0)
        return np.column_stack([(boxes[:, 2] - boxes[:, 0]) / w, (boxes[:, 3] - boxes[:, 1]) / h])


def size_model(boxes, min_boxes: int = 50, rounds: int = 5, band: float = 0.3
               ) -> SizeModel | None:
    """Fit SizeModel to boxes (x1, y1, x2, y2), most of them single vehicles: a line fitted by
    least squares, refitted on the boxes within +-band of it, rounds times (groups and
    fragments fall out). None when there are too few boxes or the fit is not a perspective
    (sizes must grow down the image)."""
    b = np.asarray(list(boxes), dtype=float).reshape(-1, 4)
    if len(b) < min_boxes:
        return None
    a = np.column_stack([b[:, 3], np.ones(len(b))])
    fits = []
    for v in (b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]):
        keep = np.ones(len(b), dtype=bool)
        c = np.zeros(2)
        for _ in range(rounds):
            if keep.sum() < min_boxes // 2:
                return None
            c = np.linalg.lstsq(a[keep], v[keep], rcond=None)[0]
            r = v / np.maximum(a @ c, 1e-6)
            keep = (r > 1 - band) & (r < 1 + band)
        if c[0] <= 0:
            return None
        fits.append((float(c[0]), float(c[1])))
    return SizeModel(fits[0], fits[1])



def _steady(obs: list[tuple[int, np.ndarray]], p: BootstrapParams
            ) -> list[tuple[int, np.ndarray]]:
    """The observations whose box area is near the track's running median: a blob that merged
    with a neighbour or lost half of itself for a few frames is not a label."""
    if not obs:
        return obs
    areas = np.array([(b[2] - b[0]) * (b[3] - b[1]) for _, b in obs])
    half = 4
    med = np.array([np.median(areas[max(0, i - half):i + half + 1]) for i in range(len(areas))])
    ratio = areas / np.maximum(med, 1.0)
    keep = (ratio <= p.max_size_jump) & (ratio >= 1.0 / p.max_size_jump)
    return [o for o, k in zip(obs, keep, strict=True) if k]


def _vehicle_like(obs: list[tuple[int, np.ndarray]], p: BootstrapParams) -> bool:
    if len(obs) < p.min_track_frames:
        return False
    centres = np.array([[(b[0] + b[2]) / 2, (b[1] + b[3]) / 2] for _, b in obs])
    return bool(np.linalg.norm(centres[-1] - centres[0]) >= p.min_travel_px)
