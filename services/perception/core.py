"""Multi-object tracker over one camera's detections, pure (numpy + scipy; no clock, no I/O).

Input per frame: boxes (x1, y1, x2, y2 px), scores, classes and an L2-normalised identity
embedding per box (DNN1 + DNN2, services/perception/model.py, or any detector). Output: the
tracks of that frame with stable ids. Time comes only from the frame's own timestamp.

Modes (``TrackerParams.mode``):

* ``paper``: Ji et al. section 2.1 as written: the cosine similarity of every detection's
  embedding with every track's last embedding, the Hungarian algorithm on it, a match only above
  a similarity threshold, a new id for every unmatched detection, and a track that finds no
  detection ends (the paper keeps no lost tracks).
* ``default``: what measured better (docs/PERCEPTION.md): a constant-velocity Kalman filter per
  track on the box (centre, width, height) predicts where it is; the cost combines appearance
  (1 - cosine, against an exponential average of the track's embeddings) and overlap
  (1 - IoU with the predicted box), gated by the predicted box (overlap, and an area within
  ``max_area_ratio`` of it: a car's track does not take a lorry's box); a second pass gives
  low-score detections to the tracks left over by IoU alone (occluded cars score low); a
  lost-track buffer keeps an unmatched track alive for ``max_lost_s`` so it can be re-found
  with its id; a new track is shown once it has been matched ``min_hits`` times (one-frame
  false positives never become tracks).

Position on the road: the box's ground contact point (bottom centre: where the car touches the
road, which the road-plane homography maps without the height error of the box centre), or the
centre as the paper does (``position_point``); mapping to road coordinates is the camera
model's job (services/perception/camera.py).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["Detections", "TrackOut", "Tracker", "TrackerParams", "TRACKER_MODES",
           "merge_second_scale"]

TRACKER_MODES = ("paper", "default")
_BIG = 1e6


@dataclasses.dataclass(frozen=True)
class Detections:
    """One frame's detections: boxes (n, 4) x1, y1, x2, y2 px; scores (n,); classes (n,) int;
    embeddings (n, d) L2-normalised."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    embeddings: np.ndarray

    @staticmethod
    def of(result) -> Detections:
        """The tracker's arrays from any detector result with boxes, scores, classes and
        embeddings (services/perception/model.py's Detector gives one)."""
        return Detections(np.asarray(result.boxes, dtype=float).reshape(-1, 4),
                          np.asarray(result.scores, dtype=float).reshape(-1),
                          np.asarray(result.classes, dtype=int).reshape(-1),
                          np.asarray(result.embeddings, dtype=np.float32))

    @staticmethod
    def empty(dim: int = 1) -> Detections:
        return Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=int),
                          np.zeros((0, dim), dtype=np.float32))

    def __len__(self) -> int:
        return len(self.boxes)


@dataclasses.dataclass(frozen=True)
class TrackOut:
    track_id: int
    box: tuple[float, float, float, float]  # x1, y1, x2, y2 px (the matched detection's)
    score: float
    class_id: int
    point_px: tuple[float, float]  # where the vehicle is in the image (see position_point)
    hits: int


@dataclasses.dataclass(frozen=True)
class TrackerParams:
    """Similarity and cost thresholds are unitless in [0, 1]; times in seconds.

    min_similarity: paper mode, the cosine below which a pair is not a match.
    low_score: detections scoring below it are ignored in both modes (the detector's threshold:
        the pipeline runs the detector there).
    high_score: default mode, detections at or above it are matched first and may start
        tracks; those between low_score and high_score only extend existing tracks.
    appearance_weight: share of appearance in the first-pass cost (the rest is 1 - IoU).
    max_cost: first-pass pairs costing more are not matched.
    min_iou_second: second-pass (low-score) matches need at least this IoU.
    max_lost_s: a track unmatched for longer ends.
    min_hits: matches before a track is reported.
    embedding_momentum: weight of the track's old embedding in its running average.
    position_point: "contact" (bottom centre) or "centre".
    birth_max_iou: default mode, a confident detection no track took starts a track only if it
        overlaps no track matched in the same frame by this much or more (a second box on a
        vehicle already tracked is not a new vehicle); 1.0 lets every one start a track.
    max_area_ratio: default mode, first pass: a confident detection whose box is more than this
        many times the area of a track's predicted box, or less than its 1 / max_area_ratio, is
        not that track however alike they look (a car's track beside a lorry that appears);
        inf for no such gate (the tracker before session 14).
    """

    mode: str = "default"
    min_similarity: float = 0.5
    high_score: float = 0.5
    low_score: float = 0.2
    appearance_weight: float = 0.5
    max_cost: float = 0.7
    min_iou_second: float = 0.3
    max_lost_s: float = 1.0
    min_hits: int = 2
    embedding_momentum: float = 0.8
    position_point: str = "contact"
    smooth_point: bool = True
    birth_max_iou: float = 0.5
    max_area_ratio: float = 4.0

    def __post_init__(self) -> None:
        if self.mode not in TRACKER_MODES:
            raise ValueError(f"tracker mode {self.mode!r}: choose one of {TRACKER_MODES}")
        if self.position_point not in ("contact", "centre"):
            raise ValueError(f"position_point {self.position_point!r}: 'contact' or 'centre'")
        if not 0.0 < self.birth_max_iou <= 1.0:
            raise ValueError(f"birth_max_iou must be in (0, 1], not {self.birth_max_iou}")
        for name in ("min_similarity", "high_score", "low_score", "appearance_weight",
                     "max_cost", "min_iou_second", "embedding_momentum"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], not {v}")
        if self.low_score > self.high_score:
            raise ValueError("low_score must not exceed high_score")
        if not (self.max_lost_s >= 0 and math.isfinite(self.max_lost_s)):
            raise ValueError(f"max_lost_s must be finite and >= 0, not {self.max_lost_s}")
        if self.min_hits < 1:
            raise ValueError(f"min_hits must be >= 1, not {self.min_hits}")
        if not self.max_area_ratio >= 1.0:
            raise ValueError(f"max_area_ratio must be >= 1, not {self.max_area_ratio}")


def point_of(box, which: str) -> tuple[float, float]:
    x1, y1, x2, y2 = box
    if which == "centre":
        return (0.5 * (x1 + x2), 0.5 * (y1 + y2))
    return (0.5 * (x1 + x2), float(y2))


def _area(b: np.ndarray) -> np.ndarray:
    return np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)


def iou_xyxy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of a (n, 4) with every box of b (m, 4), boxes as x1, y1, x2, y2."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2])
                 - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3])
                 - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0)


def merge_second_scale(first: Detections, second: Detections, min_height_px: float,
                       min_iou: float = 0.5) -> Detections:
    """One frame's detections from two runs of the detector at different image sizes, both in
    the frame's own pixels: the first run's, with the second run's boxes at least
    min_height_px tall taken in (the second run sees the frame smaller, where a vehicle that
    fills much of it fits the detector's view). A tall second box overlapping no first box by
    min_iou is added; one that does overlap replaces the first box it overlaps most if it
    scores higher (of several second boxes on one first box, the best-scoring). Short second
    boxes are dropped: at their size the first run, seeing the frame larger, is the better."""
    if min_height_px < 0 or not 0.0 < min_iou <= 1.0:
        raise ValueError(f"merge_second_scale: min_height_px {min_height_px} must be >= 0 and "
                         f"min_iou {min_iou} in (0, 1]")
    tall = np.flatnonzero(second.boxes[:, 3] - second.boxes[:, 1] >= min_height_px)
    if not len(tall):
        return first
    if not len(first):
        return Detections(second.boxes[tall].astype(float), second.scores[tall].astype(float),
                          second.classes[tall].astype(int),
                          second.embeddings[tall].astype(np.float32))
    if first.embeddings.shape[1:] != second.embeddings.shape[1:]:
        raise ValueError(f"merge_second_scale: embeddings of {first.embeddings.shape[1:]} "
                         f"and {second.embeddings.shape[1:]} values")
    boxes, scores = first.boxes.astype(float).copy(), first.scores.astype(float).copy()
    classes, emb = first.classes.copy(), first.embeddings.copy()
    added = []
    best: dict[int, int] = {}  # first box -> the best-scoring second box overlapping it
    overlap = iou_xyxy(second.boxes[tall], first.boxes)
    for row, i in enumerate(tall):
        j = int(np.argmax(overlap[row]))
        if overlap[row, j] < min_iou:
            added.append(i)
        elif j not in best or second.scores[i] > second.scores[best[j]]:
            best[j] = i
    for j, i in best.items():
        if second.scores[i] > scores[j]:
            boxes[j], scores[j] = second.boxes[i], second.scores[i]
            classes[j], emb[j] = second.classes[i], second.embeddings[i]
    if added:
        boxes = np.vstack([boxes, second.boxes[added]])
        scores = np.concatenate([scores, second.scores[added]])
        classes = np.concatenate([classes, second.classes[added]])
        emb = np.vstack([emb, second.embeddings[added]])
    return Detections(boxes, scores, classes.astype(int), emb.astype(np.float32))


class _BoxKalman:
    """Constant velocity on (cx, cy, w, h); noise scaled by the box height, because a car near
    the camera moves and grows many pixels per frame and one far away a fraction of one."""

    def __init__(self, box: np.ndarray, t_s: float) -> None:
        cx, cy = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
        w, h = box[2] - box[0], box[3] - box[1]
        self.x = np.array([cx, cy, w, h, 0.0, 0.0, 0.0, 0.0])
        s = max(h, 1.0)
        self.p = np.diag([(0.1 * s) ** 2] * 4 + [(2.0 * s) ** 2] * 4)
        self.t = t_s

    def _f(self, dt: float) -> np.ndarray:
        f = np.eye(8)
        f[:4, 4:] = dt * np.eye(4)
        return f

    def predict(self, t_s: float) -> np.ndarray:
        """Predicted box (x1, y1, x2, y2) at t_s, without changing the state."""
        x = self._f(t_s - self.t) @ self.x
        return _box(x)

    def update(self, box: np.ndarray, t_s: float) -> None:
        dt = max(t_s - self.t, 0.0)
        f = self._f(dt)
        s = max(self.x[3], 1.0)
        q_acc = (1.0 * s) ** 2  # px/s^2 squared: a box's speed changes within a second
        g = np.concatenate([0.5 * dt * dt * np.ones(4), dt * np.ones(4)])
        q = q_acc * np.outer(g, g) * np.kron(np.ones((2, 2)), np.eye(4))
        x = f @ self.x
        p = f @ self.p @ f.T + q
        z = np.array([0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3]), box[2] - box[0],
                      box[3] - box[1]])
        r = np.diag([(0.05 * s) ** 2] * 4)
        h = np.hstack([np.eye(4), np.zeros((4, 4))])
        sm = h @ p @ h.T + r
        k = p @ h.T @ np.linalg.inv(sm)
        self.x = x + k @ (z - h @ x)
        self.p = (np.eye(8) - k @ h) @ p
        self.t = t_s


def _box(x: np.ndarray) -> np.ndarray:
    cx, cy, w, h = x[:4]
    w, h = max(w, 1.0), max(h, 1.0)
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


@dataclasses.dataclass
class _Track:
    track_id: int
    embedding: np.ndarray
    kf: _BoxKalman | None
    box: np.ndarray
    score: float
    class_id: int
    last_t: float
    hits: int = 1


@dataclasses.dataclass
class TrackerCounters:
    frames: int = 0
    detections: int = 0
    new_tracks: int = 0
    ended_tracks: int = 0
    second_pass_matches: int = 0
    duplicate_births: int = 0  # confident boxes on a vehicle already matched, not a new track
    area_gated: int = 0  # first-pass pairs cheap enough to match, refused by max_area_ratio
    rejected_frames: int = 0  # frames going back in time or with malformed arrays


class TrackerInputError(ValueError):
    """A frame the tracker cannot use; the message says what is wrong."""


class Tracker:
    """One camera's tracker; feed frames in time order with ``update``."""

    def __init__(self, params: TrackerParams | None = None) -> None:
        self.params = params or TrackerParams()
        self.tracks: list[_Track] = []
        self._next_id = 1
        self._last_t = -math.inf
        self.counters = TrackerCounters()

    def _check(self, det: Detections, t_s: float) -> None:
        if not math.isfinite(t_s) or t_s <= self._last_t:
            raise TrackerInputError(f"frame time {t_s} is not after the previous {self._last_t}")
        n = len(det.boxes)
        if det.boxes.shape != (n, 4) or det.scores.shape != (n,) or len(det.classes) != n \
                or det.embeddings.ndim != 2 or len(det.embeddings) != n:
            raise TrackerInputError(
                f"detection arrays disagree: boxes {det.boxes.shape}, scores "
                f"{det.scores.shape}, classes {np.shape(det.classes)}, embeddings "
                f"{det.embeddings.shape}")
        if n and not (np.all(np.isfinite(det.boxes)) and np.all(np.isfinite(det.scores))
                      and np.all(np.isfinite(det.embeddings))):
            raise TrackerInputError("detections contain non-finite values")

    def update(self, det: Detections, t_s: float) -> list[TrackOut]:
        """Track one frame at time t_s (s); returns the tracks matched in this frame.

        A bad frame raises TrackerInputError, is counted, and leaves the tracker unchanged.
        """
        try:
            self._check(det, t_s)
        except TrackerInputError:
            self.counters.rejected_frames += 1
            raise
        self._last_t = t_s
        self.counters.frames += 1
        self.counters.detections += len(det)
        weak = det.scores < self.params.low_score
        if np.any(weak):  # below the detector threshold: not a detection in either mode
            keep = ~weak
            det = Detections(det.boxes[keep], det.scores[keep], np.asarray(det.classes)[keep],
                             det.embeddings[keep])
        if self.params.mode == "paper":
            matched = self._paper(det, t_s)
        else:
            matched = self._default(det, t_s)
        out = []
        for tr in matched:
            if tr.hits >= (1 if self.params.mode == "paper" else self.params.min_hits):
                b = tuple(float(v) for v in tr.box)
                # the point comes from the filtered box where there is one: a detection box's
                # bottom edge jitters by a pixel or two, which far away is metres on the road
                pb = (tuple(float(v) for v in _box(tr.kf.x)) if tr.kf is not None
                      and self.params.smooth_point else b)
                out.append(TrackOut(tr.track_id, b, tr.score, tr.class_id,
                                    point_of(pb, self.params.position_point), tr.hits))
        return out

    # ---------------------------------------------------------------- paper
    def _paper(self, det: Detections, t_s: float) -> list[_Track]:
        p = self.params
        matched: list[_Track] = []
        used = set()
        if self.tracks and len(det):
            emb = np.stack([tr.embedding for tr in self.tracks])
            sim = det.embeddings @ emb.T
            rows, cols = linear_sum_assignment(-sim)
            for i, j in zip(rows, cols, strict=True):
                if sim[i, j] >= p.min_similarity:
                    tr = self.tracks[j]
                    self._refresh(tr, det, i, t_s, momentum=0.0)
                    matched.append(tr)
                    used.add(int(i))
        self.counters.ended_tracks += len(self.tracks) - len(matched)
        self.tracks = list(matched)
        for i in range(len(det)):
            if i not in used:
                tr = self._new(det, i, t_s, with_kf=False)
                matched.append(tr)
        return matched

    # ---------------------------------------------------------------- default
    def _default(self, det: Detections, t_s: float) -> list[_Track]:
        p = self.params
        alive = [tr for tr in self.tracks if t_s - tr.last_t <= p.max_lost_s]
        self.counters.ended_tracks += len(self.tracks) - len(alive)
        self.tracks = alive
        high = np.flatnonzero(det.scores >= p.high_score)
        low = np.flatnonzero((det.scores >= p.low_score) & (det.scores < p.high_score))
        pred = np.array([tr.kf.predict(t_s) for tr in self.tracks]).reshape(-1, 4)
        matched: list[_Track] = []
        taken: set[int] = set()  # track indices
        used: set[int] = set()  # detection indices
        # first pass: confident detections, appearance + overlap
        if len(self.tracks) and len(high):
            iou = iou_xyxy(det.boxes[high], pred)
            emb = np.stack([tr.embedding for tr in self.tracks])
            app = 1.0 - det.embeddings[high] @ emb.T
            cost = p.appearance_weight * app + (1.0 - p.appearance_weight) * (1.0 - iou)
            # gate: the detection must overlap the predicted box; and a track not yet shown
            # (fewer than min_hits) must also look like its first detection, so that clutter
            # that happens to overlap an earlier false positive does not confirm it
            tentative = np.array([tr.hits < p.min_hits for tr in self.tracks])
            looks_alike = (1.0 - app) >= p.min_similarity
            gate = (iou > 0.0) & (looks_alike | ~tentative[None, :])
            if math.isfinite(p.max_area_ratio):
                # a box many times the predicted one's area (or a small part of it) is
                # another vehicle, however alike they look
                a_det = _area(det.boxes[high])[:, None]
                a_pred = _area(pred)[None, :]
                sized = (a_det <= p.max_area_ratio * a_pred) & (a_pred <= p.max_area_ratio * a_det)
                self.counters.area_gated += int(np.sum(gate & ~sized & (cost <= p.max_cost)))
                gate &= sized
            cost = np.where(gate, cost, _BIG)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] <= p.max_cost:
                    tr = self.tracks[c]
                    self._refresh(tr, det, int(high[r]), t_s)
                    matched.append(tr)
                    taken.add(int(c))
                    used.add(int(high[r]))
        # second pass: low-score detections to the tracks left, by overlap alone
        rest = [k for k in range(len(self.tracks)) if k not in taken]
        if rest and len(low):
            iou = iou_xyxy(det.boxes[low], pred[rest])
            rows, cols = linear_sum_assignment(-iou)
            for r, c in zip(rows, cols, strict=True):
                if iou[r, c] >= p.min_iou_second:
                    tr = self.tracks[rest[c]]
                    self._refresh(tr, det, int(low[r]), t_s)
                    matched.append(tr)
                    taken.add(rest[c])
                    self.counters.second_pass_matches += 1
        # a confident detection no track took starts a (tentative) track, unless it is a
        # second box on a vehicle matched in this frame or just given a track (the most
        # confident of such boxes first)
        boxes = [tr.box for tr in matched]
        for i in sorted((i for i in high.tolist() if i not in used),
                        key=lambda i: -float(det.scores[i])):
            if boxes and p.birth_max_iou < 1.0 and float(
                    iou_xyxy(det.boxes[i:i + 1], np.array(boxes)).max()) >= p.birth_max_iou:
                self.counters.duplicate_births += 1
                continue
            tr = self._new(det, i, t_s, with_kf=True)
            matched.append(tr)
            boxes.append(tr.box)
        return matched

    # ---------------------------------------------------------------- helpers

    def _refresh(self, tr: _Track, det: Detections, i: int, t_s: float,
                 momentum: float | None = None) -> None:
        m = self.params.embedding_momentum if momentum is None else momentum
        e = m * tr.embedding + (1.0 - m) * det.embeddings[i]
        tr.embedding = e / max(float(np.linalg.norm(e)), 1e-12)
        tr.box = det.boxes[i].astype(float)
        tr.score = float(det.scores[i])
        tr.class_id = int(det.classes[i])
        if tr.kf is not None:
            tr.kf.update(tr.box, t_s)
        tr.last_t = t_s
        tr.hits += 1

    def _new(self, det: Detections, i: int, t_s: float, *, with_kf: bool) -> _Track:
        box = det.boxes[i].astype(float)
        e = det.embeddings[i].astype(float)
        tr = _Track(self._next_id, e / max(float(np.linalg.norm(e)), 1e-12),
                    _BoxKalman(box, t_s) if with_kf else None, box, float(det.scores[i]),
                    int(det.classes[i]), t_s)
        self._next_id += 1
        self.tracks.append(tr)
        self.counters.new_tracks += 1
        return tr
