"""One camera's perception: frame -> detections -> tracks -> road coordinates -> messages.

The detector is any object with ``detect(image_bgr) -> detections`` whose result has the
arrays ``boxes`` (n, 4: x1, y1, x2, y2 px), ``scores``, ``classes`` and ``embeddings``
(services/perception/model.py's Detector). Everything else is pure: the tracker
(services/perception/core.py), the image-to-road homography of the site calibration
(services/perception/camera.py) and the road map (services/perception/roadmap.py). The live
service (main.py), the tracking evaluation and the camera-fed simulation all run this class.

Where a vehicle is: the tracker's image point (the box's ground contact point by default, its
centre in the paper's mode) is mapped to the road plane by the homography, and shifted along
the lane by ``point_offset_m`` so that it stands for the vehicle's front bumper, the point the
rest of the system (SUMO, guidance) calls the vehicle's position: for a camera that sees the
traffic from behind, the contact point of the box is the car's rear, about a car length behind
its front. The offset belongs to the camera's pose (the site or camera file's
``camera.point_offset_m``), measured by ``rampguide eval tracking``. Tracks farther from the
pole than ``max_range_m`` (the site's ``camera.max_range_m``) are counted and not published.
With a stabiliser (services/perception/stabilize.py, ``perception.stabilize``), the point is
first moved back by the frame's sway, since the homography is the pole's at rest.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from schemas import messages as m
from services.perception.camera import apply_homography
from services.perception.core import Detections, Tracker
from services.perception.roadmap import RoadMap
from services.perception.stabilize import Stabilizer

__all__ = ["CameraPipeline", "PipelineCounters", "PipelineResult"]

CLASS_NAMES = ("car",)


@dataclasses.dataclass
class PipelineCounters:
    frames: int = 0
    detections: int = 0
    tracks: int = 0
    off_road: int = 0  # tracks whose point maps to no lane of the site (not published)
    beyond_range: int = 0  # tracks farther from the pole than max_range_m (not published)
    bad_frames: int = 0  # frames the detector or tracker refused


@dataclasses.dataclass(frozen=True)
class PipelineResult:
    detections: m.Detections
    tracks: m.CameraTracks
    road_xy_m: dict[int, tuple[float, float]]  # track id -> road-plane point (before offset)


class CameraPipeline:
    def __init__(self, camera_id: str, detector, tracker: Tracker,
                 road_from_image: np.ndarray, roadmap: RoadMap, *, site: str = "site",
                 point_offset_m: float = 0.0, class_names: tuple[str, ...] = CLASS_NAMES,
                 stabilizer: Stabilizer | None = None,
                 camera_xy_m: tuple[float, float] | None = None,
                 max_range_m: float = math.inf):
        self.camera_id = camera_id
        self.detector = detector
        self.tracker = tracker
        self.road_from_image = np.asarray(road_from_image, dtype=float)
        self.roadmap = roadmap
        self.site = site
        self.point_offset_m = float(point_offset_m)
        self.class_names = class_names
        self.stabilizer = stabilizer
        if math.isfinite(max_range_m) and camera_xy_m is None:
            raise ValueError("a finite max_range_m needs the camera's position camera_xy_m")
        self.camera_xy_m = np.asarray(camera_xy_m if camera_xy_m is not None else (0.0, 0.0),
                                      dtype=float)
        self.max_range_m = float(max_range_m)
        self.counters = PipelineCounters()

    def _name(self, c: int) -> str:
        return self.class_names[c] if 0 <= c < len(self.class_names) else f"class{c}"

    def process(self, image: np.ndarray, t_ns: int, frame_index: int) -> PipelineResult:
        # the sway first: a frame it refuses (ValueError) leaves the tracker as it was
        sway = (self.stabilizer.shift(image, t_ns / 1e9) if self.stabilizer is not None
                else (0.0, 0.0))
        det = Detections.of(self.detector.detect(image))
        tracks = self.tracker.update(det, t_ns / 1e9)
        self.counters.frames += 1
        self.counters.detections += len(det)
        dets = [m.Detection(x1_px=float(b[0]), y1_px=float(b[1]), x2_px=float(b[2]),
                            y2_px=float(b[3]), class_name=self._name(int(c)),
                            score=float(min(max(s, 0.0), 1.0)))
                for b, s, c in zip(det.boxes, det.scores, det.classes, strict=True)
                if b[2] > b[0] and b[3] > b[1]]
        pts = np.array([t.point_px for t in tracks], dtype=float).reshape(-1, 2) \
            - np.asarray(sway)
        road = apply_homography(self.road_from_image, pts) if len(pts) else pts
        located = self.roadmap.locate(road) if len(pts) else []
        out, xy = [], {}
        for tr, p, rp in zip(tracks, road, located, strict=True):
            if rp is None or not all(math.isfinite(v) for v in p):
                self.counters.off_road += 1
                continue
            if float(np.hypot(*(p - self.camera_xy_m))) > self.max_range_m:
                self.counters.beyond_range += 1
                continue
            x1, y1, x2, y2 = tr.box
            if not (x2 > x1 and y2 > y1):
                continue
            xy[tr.track_id] = (float(p[0]), float(p[1]))
            out.append(m.Track(track_id=tr.track_id, x1_px=x1, y1_px=y1, x2_px=x2, y2_px=y2,
                               class_name=self._name(tr.class_id),
                               score=float(min(max(tr.score, 0.0), 1.0)),
                               part=rp.part.value, distance_m=rp.distance_m + self.point_offset_m,
                               lane=rp.lane, x_m=float(p[0]), y_m=float(p[1])))
        self.counters.tracks += len(out)
        return PipelineResult(
            m.Detections(t_ns=t_ns, camera_id=self.camera_id, frame_index=frame_index,
                         detections=dets),
            m.CameraTracks(t_ns=t_ns, camera_id=self.camera_id, frame_index=frame_index,
                           tracks=out),
            xy)
