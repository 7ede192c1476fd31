"""The image sizes the detector sees a frame at, and the detector at two of them.

The detector was trained on frames 640 px wide: a real clip of another width is resized to
that first (upscale_frame; boxes mapped with to_detector_px, the pixel-centre convention of
services/perception/camera.py). A vehicle that fills much of a low pole's view is bigger than
the detector's cells see whole; ScaledDetector can also run it on the frame at half the size
and take in the tall boxes of that run (core.merge_second_scale; docs/PERCEPTION.md).
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from services.perception.core import Detections, merge_second_scale

__all__ = ["SECOND_SCALE_MIN_HEIGHT", "SITE_WIDTH_PX", "ScaledDetector", "add_second_scale_arg",
           "to_detector_px", "upscale_frame"]

# Width the detector sees a real clip at (services/perception/footage.py upscales to this).
SITE_WIDTH_PX = 640


def upscale_frame(image: np.ndarray, width_px: int = SITE_WIDTH_PX) -> np.ndarray:
    """A frame resized to width_px wide, aspect kept (bilinear), as footage.py feeds the
    detector."""
    h, w = image.shape[:2]
    if w == width_px:
        return np.ascontiguousarray(image)
    size = (width_px, int(round(h * width_px / w)))
    return cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)


def to_detector_px(boxes: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]
                   ) -> np.ndarray:
    """x1, y1, x2, y2 boxes from a frame of src_hw pixels to the same frame resized to dst_hw
    (pixel-centre convention of camera.py, as cv2.resize maps pixels: u' + 0.5 = (u + 0.5) s)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    sx, sy = dst_hw[1] / src_hw[1], dst_hw[0] / src_hw[0]
    scale = np.array([sx, sy, sx, sy])
    return (b + 0.5) * scale - 0.5


# --second-scale: the detector also sees the frame at half the first run's width, and its boxes
# at least this share of the frame's height tall are taken in (core.merge_second_scale). On the
# CCTV clip (240 px tall) a quarter is 60 px: the lorry and the nearest cars, which at the first
# run's 640 px width are bigger than the detector's cells see whole (docs/PERCEPTION.md).
SECOND_SCALE_MIN_HEIGHT = 0.25


class ScaledDetector:
    """Runs a detector on a frame upscaled to the training width (width_px None: the frame as
    it comes, as the perception service runs it); boxes back in frame pixels. With
    second_scale_min_height (a share of the frame's height), also on the frame at half that
    width, for the vehicles at least that tall (core.merge_second_scale)."""

    def __init__(self, detector, width_px: int | None = SITE_WIDTH_PX,
                 second_scale_min_height: float | None = None) -> None:
        if second_scale_min_height is not None and not 0.0 <= second_scale_min_height <= 1.0:
            raise ValueError(f"second-scale minimum height {second_scale_min_height}: a share "
                             f"of the frame's height, 0 to 1")
        self.detector = detector
        self.width_px = width_px
        self.second_scale_min_height = second_scale_min_height

    def _at(self, image: np.ndarray, width: int) -> Detections:
        """The detector on the frame resized to width px wide, its boxes back in the frame's
        pixels by the inverse of the mapping the training boxes went through (the detector
        decodes boxes in the pixel-centre convention; at the frame's own width the identity,
        exactly, for the detector's float32 boxes)."""
        sized = upscale_frame(image, width)
        d = Detections.of(self.detector.detect(sized))
        return Detections(to_detector_px(d.boxes, sized.shape[:2], image.shape[:2]), d.scores,
                          d.classes, d.embeddings)

    def detect(self, image: np.ndarray):
        width = image.shape[1] if self.width_px is None else self.width_px
        first = self._at(image, width)
        if self.second_scale_min_height is None:
            return first
        return merge_second_scale(first, self._at(image, width // 2),
                                  self.second_scale_min_height * image.shape[0])


def _share_arg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: a share of the frame's height, 0 to 1")
    return v


def add_second_scale_arg(ap: argparse.ArgumentParser) -> None:
    """--second-scale [SHARE], as eval footage, eval site-folds and eval tracking take it."""
    ap.add_argument("--second-scale", type=_share_arg, nargs="?", default=None,
                    const=SECOND_SCALE_MIN_HEIGHT, metavar="SHARE",
                    help="also run the detector on the frame at half the width it sees it at, "
                         "and take in its boxes at least SHARE of the frame's height tall "
                         f"(default {SECOND_SCALE_MIN_HEIGHT:g}): for vehicles that fill much "
                         "of the frame; off by default")
