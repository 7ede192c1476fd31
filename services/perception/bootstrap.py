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

With ``carry_frames`` (and ``max_gap_frames``) set, kept tracks are carried through merges
(carry_through_merges): where two vehicles' blobs touch, the labeller's tracker follows the
joined blob as one of them; each track is carried on from its own last steady box (and back
from its first, and across short gaps) while it stays inside the foreground, and a label that
holds another vehicle's carried box is a group, 'don't care' in training, with the carried
boxes as labels in its place. Off by default: cross-fitted on the CCTV clip's hand count
(carry_frames=25, max_gap_frames=50), it found more crossings than the plain labels in every
training seed, but kept no more vehicles on one track beyond the seeds' noise, and doubled
more (docs/PERCEPTION.md).

What this cannot do, and the fine-tuned detector then inherits: vehicles that stand still
(they melt into the background), two vehicles whose blobs touch for longer than a carry (one
box for both, until they separate) or that were never apart in the clip, and the first frames
(the background model needs ``warmup_frames`` to settle).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable

import cv2
import numpy as np

from services.perception.core import Detections, Tracker, TrackerParams, iou_xyxy

__all__ = ["BootstrapParams", "PseudoLabels", "SizeModel", "carry_through_merges",
           "colour_embedding", "pseudo_label", "size_model"]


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
    # carrying kept tracks through merges (carry_through_merges): a track's box is carried at
    # most carry_frames on from its steady boxes and interpolated across gaps of at most
    # max_gap_frames, wherever it stays inside a foreground blob; 0 and 0 (the default) turn it
    # off. 25 and 50 were measured on the CCTV clip: more crossings found in every training
    # seed, but as many vehicles on one track and more doubled (docs/PERCEPTION.md)
    carry_frames: int = 0
    max_gap_frames: int = 0
    # carry in the site's perspective (size_model's horizon) instead of each box edge in a
    # straight line; on rendered video with truth the straight lines were the closer
    perspective_carry: bool = False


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
    """frame index -> [(track id, x1, y1, x2, y2)] of the kept tracks (with the boxes carried
    through merges); frame index -> [(x1, y1, x2, y2)] of the unsure foreground (blobs that are
    not a kept box); frame index -> the group boxes taken out of the labels; and counts."""

    boxes: dict[int, list[tuple[int, float, float, float, float]]]
    frames: int
    tracks_kept: int
    tracks_dropped: int
    blobs: int
    unsure: dict[int, list[tuple[float, float, float, float]]] = dataclasses.field(
        default_factory=dict)
    # frame -> boxes (x1, y1, x2, y2) taken out of the labels as groups (carry_through_merges
    # and max_size_ratio)
    groups: dict[int, list[tuple[float, float, float, float]]] = dataclasses.field(
        default_factory=dict)
    carried: int = 0  # boxes added by carry_through_merges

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
    # blobs merge and split (touching vehicles), so a blob track's box may grow or shrink many
    # times over in a frame: no area gate here (the pseudo-labels are those of before it)
    tracker = Tracker(TrackerParams(appearance_weight=0.3, max_cost=0.8, min_hits=1,
                                    max_lost_s=0.4, min_similarity=0.3, birth_max_iou=1.0,
                                    max_area_ratio=math.inf))
    seen: dict[int, list[tuple[int, np.ndarray]]] = {}
    blobs_of: dict[int, np.ndarray] = {}
    n_frames = blobs_total = 0
    image_hw = None
    for k, image in enumerate(frames):
        n_frames += 1
        image_hw = image.shape[:2]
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
    good_of: dict[int, list[tuple[int, np.ndarray]]] = {}
    for tid, obs in seen.items():
        good = _steady(obs, p)
        if _vehicle_like(good, p):
            kept += 1
            good_of[tid] = good
        else:
            dropped += 1
    groups: dict[int, list[tuple[float, float, float, float]]] = {}
    carried = 0
    if (p.carry_frames > 0 or p.max_gap_frames > 0) and image_hw is not None:
        horizon = None
        if p.perspective_carry:
            whole = [b for g in good_of.values() for _, b in g if b[3] < image_hw[0] - 1]
            model = size_model(whole)
            horizon = model.horizon() if model is not None else None
        good_of, extra, flagged = carry_through_merges(good_of, blobs_of, image_hw, p,
                                                       horizon=horizon)
        carried = sum(len(v) for v in extra.values())
        for k, rows in flagged.items():
            groups.setdefault(k, []).extend(tuple(map(float, b)) for _, b in rows)
    for tid, good in good_of.items():
        for k, b in good:
            out.setdefault(k, []).append((tid, *map(float, b)))
    unsure: dict[int, list[tuple[float, float, float, float]]] = {}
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
    return PseudoLabels(out, n_frames, kept, dropped, blobs_total, unsure, groups, carried)


UNSURE_IOU = 0.5  # a blob overlapping a kept box this much is that box, not unsure foreground


@dataclasses.dataclass(frozen=True)
class SizeModel:
    """A vehicle's box size against the image row of its bottom edge: on a flat road seen by
    a camera without roll, both grow linearly with the row's distance below the horizon. w(y)
    = a_w y + b_w, h(y) = a_h y + b_h."""

    width: tuple[float, float]
    height: tuple[float, float]

    def horizon(self) -> float:
        """The image row where a vehicle's box height would shrink to nothing."""
        return -self.height[1] / self.height[0]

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


CARRY_INSIDE = 0.8  # a carried box lies this much (of its area) inside one foreground blob box
GROUP_AREA = 1.5  # a label holding another track's carried box, and this much larger, is a group
FIT_OBS = 8  # steady boxes a track's motion is fitted to at either end (linear in time)
MIN_FIT_OBS = 4
CARRY_DUPLICATE_IOU = 0.3  # a carried box overlapping another label this much is that label
GROUP_COPY_IOU = 0.7  # a carried box overlapping a group this much is the group, not a vehicle


def _area(b) -> float:
    return float(max(b[2] - b[0], 0.0) * max(b[3] - b[1], 0.0))


def _inside(box: np.ndarray, others: np.ndarray) -> float:
    """The largest share of box's area that lies inside one of others (n, 4)."""
    if not len(others):
        return 0.0
    ix = np.clip(np.minimum(box[2], others[:, 2]) - np.maximum(box[0], others[:, 0]), 0, None)
    iy = np.clip(np.minimum(box[3], others[:, 3]) - np.maximum(box[1], others[:, 1]), 0, None)
    return float((ix * iy).max() / max(_area(box), 1e-6))


PERSPECTIVE_MIN_DEPTH_PX = 3.0  # boxes standing this near the horizon row say too little


def _motion(fit: list[tuple[int, np.ndarray]], horizon: float | None, image_h: int):
    """frame -> box for a track's motion fitted to the boxes of fit. With the site's horizon
    row (a flat road, as size_model sees it) the fit is in perspective: a vehicle at constant
    speed has 1 / (bottom row - horizon) linear in time, its box size proportional to (bottom
    row - horizon), and its centre column linear in it (linear in time instead when the depth
    hardly changes over the fit, less than 10 %). Boxes cut by the image's bottom edge cannot
    say where the vehicle stands, nor can boxes within PERSPECTIVE_MIN_DEPTH_PX of the horizon;
    with fewer than MIN_FIT_OBS other boxes, or no horizon, each edge is a straight line in
    time."""
    kk = np.array([k for k, _ in fit], dtype=float)
    bb = np.array([b for _, b in fit], dtype=float)
    if horizon is not None:
        whole = bb[:, 3] < image_h - 1
        s = bb[:, 3] - horizon
        ok = whole & (s > PERSPECTIVE_MIN_DEPTH_PX)
        if ok.sum() >= MIN_FIT_OBS:
            k, b, s = kk[ok], bb[ok], s[ok]
            one = np.ones_like(k)
            a_inv = np.linalg.lstsq(np.column_stack([k, one]), 1.0 / s, rcond=None)[0]
            xc = (b[:, 0] + b[:, 2]) / 2
            by_depth = np.ptp(s) >= 0.1 * s.mean()
            a_x = np.linalg.lstsq(np.column_stack([s if by_depth else k, one]), xc,
                                  rcond=None)[0]
            rw = float(np.median((b[:, 2] - b[:, 0]) / s))
            rh = float(np.median((b[:, 3] - b[:, 1]) / s))

            def at(frame: int) -> np.ndarray | None:
                inv = a_inv[0] * frame + a_inv[1]
                if inv <= 1e-4:
                    return None  # at the camera, or past it
                d = 1.0 / inv
                x = a_x[0] * (d if by_depth else frame) + a_x[1]
                y2 = horizon + d
                return np.array([x - rw * d / 2, y2 - rh * d, x + rw * d / 2, y2])

            return at
    coef = np.linalg.lstsq(np.column_stack([kk, np.ones_like(kk)]), bb, rcond=None)[0]
    return lambda frame: coef[0] * frame + coef[1]


def _extrapolated(fit: list[tuple[int, np.ndarray]], start: int, step: int,
                  own: dict[int, np.ndarray], blobs_of: dict[int, np.ndarray],
                  image_hw: tuple[int, int], p: BootstrapParams, horizon: float | None = None
                  ) -> tuple[dict[int, np.ndarray], list[int]]:
    """A track's box carried from frame start in direction step (+1 on, -1 back) by its motion
    fitted to the boxes of fit (_motion), at most carry_frames, ending at the first frame it
    leaves the foreground or the image. Where the track has a box of its own (own: frame ->
    box), that box is a group if it holds the carried one and is GROUP_AREA times larger (the
    labeller's tracker jumped onto a blob of two vehicles): the carry goes on through it; any
    other box of its own ends the carry. Returns (frame -> carried box, the frames whose own
    box is a group)."""
    h, w = image_hw
    motion = _motion(fit, horizon, h)
    out: dict[int, np.ndarray] = {}
    groups: list[int] = []
    k = start
    for _ in range(p.carry_frames):
        k += step
        if k not in blobs_of:
            break
        b = motion(k)
        if b is None:
            break
        c = np.array([max(b[0], 0.0), max(b[1], 0.0), min(b[2], w), min(b[3], h)])
        if (b[2] - b[0] < 2 or b[3] - b[1] < 2 or _area(c) < 0.5 * _area(b)
                or _inside(c, blobs_of[k]) < CARRY_INSIDE):
            break
        if k in own:
            if not _holds(own[k], c):
                break
            groups.append(k)
        out[k] = c
    return out, groups


def _holds(group: np.ndarray, box: np.ndarray) -> bool:
    """group holds box: box lies inside it and it is GROUP_AREA times larger."""
    return _inside(box, group[None]) >= CARRY_INSIDE and _area(group) >= GROUP_AREA * _area(box)


def _alike(a: np.ndarray, b: np.ndarray, ratio: float) -> bool:
    r = _area(a) / max(_area(b), 1e-6)
    return 1.0 / ratio <= r <= ratio


def _predicted(good: list[tuple[int, np.ndarray]], blobs_of: dict[int, np.ndarray],
               image_hw: tuple[int, int], p: BootstrapParams, horizon: float | None = None
               ) -> tuple[dict[int, np.ndarray], set[int]]:
    """A track's boxes where it has none, or only a group's: (frame -> box, the frames where
    its own box is a group). Across a gap of at most max_gap_frames between two boxes of like
    size (within max_size_jump) the box is interpolated; elsewhere it is carried
    (_extrapolated, fitted to FIT_OBS boxes on that side) from either side of a gap, back from
    the first box and on from the last. Where two carries reach a frame, the smaller box is
    taken: the larger guess is the more likely a group's. Only boxes inside a foreground blob
    are kept."""
    pred: dict[int, np.ndarray] = {}
    self_groups: set[int] = set()
    if not good:
        return pred, self_groups
    own = dict(good)
    guesses: dict[int, list[np.ndarray]] = {}
    interpolate = []
    sides = [(good[:FIT_OBS], good[0][0], -1)]
    for i in range(len(good) - 1):
        (ka, ba), (kb, bb) = good[i], good[i + 1]
        if kb - ka <= 1:
            continue
        if kb - ka <= p.max_gap_frames + 1 and _alike(ba, bb, p.max_size_jump):
            interpolate.append(i)
        else:
            sides.append((good[max(0, i + 1 - FIT_OBS):i + 1], ka, 1))
            sides.append((good[i + 1:i + 1 + FIT_OBS], kb, -1))
    sides.append((good[-FIT_OBS:], good[-1][0], 1))
    if p.carry_frames > 0:
        for fit, start, step in sides:
            if len(fit) < MIN_FIT_OBS:
                continue
            carried, groups = _extrapolated(fit, start, step, own, blobs_of, image_hw, p,
                                            horizon)
            for k, b in carried.items():
                guesses.setdefault(k, []).append(b)
            self_groups.update(groups)
    for k, bs in guesses.items():
        if k not in own or k in self_groups:
            pred[k] = min(bs, key=_area)
    for i in interpolate:
        (ka, ba), (kb, bb) = good[i], good[i + 1]
        for k in range(ka + 1, kb):
            t = (k - ka) / (kb - ka)
            b = (1 - t) * ba + t * bb
            if k in blobs_of and _inside(b, blobs_of[k]) >= CARRY_INSIDE:
                pred[k] = b
    return pred, self_groups


def carry_through_merges(good_of: dict[int, list[tuple[int, np.ndarray]]],
                         blobs_of: dict[int, np.ndarray], image_hw: tuple[int, int],
                         p: BootstrapParams, rounds: int = 3, horizon: float | None = None):
    """Keep two vehicles apart while their blobs touch. Background subtraction gives one blob
    for two vehicles that touch in the image (side by side, or one hiding part of another);
    the labeller's tracker then follows the blob as one track and its box becomes a label of
    both. Each kept track is carried where it has no steady box (_predicted: across short
    gaps, and a little way past its ends, while it stays inside a foreground blob); a label
    that holds another track's carried box and is GROUP_AREA times larger is a group. Groups
    leave the labels (they become 'don't care' in training, and the group's own track is then
    carried through them too), and the carried boxes become labels. Pure.

    good_of: track id -> [(frame, box)] of its steady boxes, frames ascending; blobs_of: frame
    -> (n, 4) foreground blob boxes. Returns (good_of with the carried boxes in, {frame:
    [(track id, box)]} of the carried boxes, {frame: [(track id, box)]} of the groups)."""
    good_of = {t: list(g) for t, g in good_of.items()}
    flagged: dict[int, list[tuple[int, np.ndarray]]] = {}
    preds: dict[int, dict[int, np.ndarray]] = {}
    for _ in range(rounds):
        preds, selfs = {}, {}
        for t, g in good_of.items():
            preds[t], selfs[t] = _predicted(g, blobs_of, image_hw, p, horizon)
        at: dict[int, list[tuple[int, np.ndarray]]] = {}
        for t, pr in preds.items():
            for k, b in pr.items():
                at.setdefault(k, []).append((t, b))
        found = False
        for t, g in good_of.items():
            keep = []
            for k, b in g:
                if k in selfs[t] or any(u != t and _holds(b, c) for u, c in at.get(k, [])):
                    flagged.setdefault(k, []).append((t, b))
                    found = True
                else:
                    keep.append((k, b))
            good_of[t] = keep
        if not found:
            break
    else:
        # the rounds ran out: carry only where a track has no box of its own (the groups this
        # last pass would find stay labels)
        preds = {}
        for t, g in good_of.items():
            own = {k for k, _ in g}
            preds[t] = {k: b for k, b in _predicted(g, blobs_of, image_hw, p, horizon)[0].items()
                        if k not in own}
    at_k: dict[int, list[tuple[int, np.ndarray]]] = {}  # frame -> [(track, label box)]
    for t, g in good_of.items():
        for k, b in g:
            at_k.setdefault(k, []).append((t, b))
    groups_at = {k: np.array([b for _, b in rows]) for k, rows in flagged.items()}
    # carried boxes smallest first: a carried box that is another's double, holds another
    # label (a carry fitted to a group's boxes) or copies a group is not a label
    extra: dict[int, list[tuple[int, np.ndarray]]] = {}
    for _, t, k, b in sorted((_area(b), t, k, b) for t, pr in preds.items()
                             for k, b in pr.items()):
        others = [o for _, o in at_k.get(k, [])]
        if others and (iou_xyxy(b[None], np.array(others)).max() >= CARRY_DUPLICATE_IOU
                       or any(_holds(b, o) for o in others)):
            continue
        if k in groups_at and iou_xyxy(b[None], groups_at[k]).max() >= GROUP_COPY_IOU:
            continue
        extra.setdefault(k, []).append((t, b))
        at_k.setdefault(k, []).append((t, b))
    for k, rows in extra.items():
        for t, b in rows:
            good_of[t].append((k, b))
    # a group none of whose vehicles ended up labelled inside it (its carried box was another
    # label's double, or a later round carried it elsewhere) stays the label it was, in place
    # of any box carried for its track there; repeated, as a restore can empty another group
    changed = True
    while changed:
        changed = False
        for k in list(flagged):
            still = []
            for t, b in flagged[k]:
                if any(_inside(c, b[None]) >= CARRY_INSIDE for _, c in at_k.get(k, [])):
                    still.append((t, b))
                    continue
                changed = True
                good_of[t] = [o for o in good_of[t] if o[0] != k] + [(k, b)]
                extra[k] = [r for r in extra.get(k, []) if r[0] != t]
                at_k[k] = [r for r in at_k.get(k, []) if r[0] != t] + [(t, b)]
            if still:
                flagged[k] = still
            else:
                del flagged[k]
    for t in good_of:
        good_of[t].sort(key=lambda o: o[0])
    return good_of, {k: v for k, v in extra.items() if v}, flagged
