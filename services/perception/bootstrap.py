"""Pseudo-labels for a new fixed camera from its own unlabelled video (site bootstrapping).

A fixed roadside camera sees a fixed background, so moving vehicles stand out by background
subtraction (OpenCV's MOG2, shadows marked and dropped). Foreground blobs become candidate
boxes; the tracker then links them over frames (overlap and a colour-histogram appearance), and
only what behaves like a vehicle is kept: a track seen for at least ``min_track_frames``, whose
box moved at least ``min_travel_px`` overall; and of its boxes only those near the track's
running median size (a blob merged with a neighbour's is not a label). The surviving boxes,
frame by frame, are the pseudo-labels the detector is fine-tuned on for that site
(services/perception/train.py).

What this cannot do, and the fine-tuned detector then inherits: vehicles that stand still
(they melt into the background), two vehicles whose blobs touch (one box for both, until they
separate), and the first frames (the background model needs ``warmup_frames`` to settle).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import cv2
import numpy as np

from services.perception.core import Detections, Tracker, TrackerParams

__all__ = ["BootstrapParams", "PseudoLabels", "colour_embedding", "pseudo_label"]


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
    """frame index -> [(track id, x1, y1, x2, y2)] of the kept tracks; and what was dropped."""

    boxes: dict[int, list[tuple[int, float, float, float, float]]]
    frames: int
    tracks_kept: int
    tracks_dropped: int
    blobs: int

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
                                    max_lost_s=0.4, min_similarity=0.3))
    seen: dict[int, list[tuple[int, np.ndarray]]] = {}
    n_frames = blobs_total = 0
    for k, image in enumerate(frames):
        n_frames += 1
        fg = sub.apply(image)
        if k < p.warmup_frames:
            continue
        boxes = _blobs(fg, p)
        blobs_total += len(boxes)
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
    return PseudoLabels(out, n_frames, kept, dropped, blobs_total)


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
