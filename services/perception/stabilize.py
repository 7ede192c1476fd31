"""Image stabilisation of a pole-mounted camera: how far this frame's view has moved.

A pole sways in the wind. A pan or tilt of a few hundredths of a degree moves the whole image
by a pixel or so, and the homography of the site calibration (fitted for the pole at rest) then
puts a vehicle 150 m away one to two metres off along the road: on the held-out rendered
sequences of `rampguide eval tracking`, with the true boxes, the sway alone makes most of the
road-position error beyond 100 m. The fix is the camera's own image: the road, its markings and
the verge do not move, so the shift of a frame against a reference view of the scene is the
sway, and subtracting it from a box's image point before the homography undoes it.

How (all pure: numpy and OpenCV on the frame):

* the reference is the per-pixel median of the first ``warmup`` frames (moving vehicles and
  sensor noise drop out; the pole's sway during them averages to about its rest position);
* each frame's shift against it is the peak of the phase correlation (``cv2.phaseCorrelate``,
  a Hanning window) of both, lightly blurred first: phase correlation weighs every spatial
  frequency alike, and on a noisy sensor the finest ones are only noise (unblurred, its error on
  the held-out sequences is 4-6 px; blurred by 1.5 px, 0.1 px);
* the shift reported is that minus its running mean (over ``mean_s``, starting from zero), so
  it is the sway about the pole's rest position and not the reference's own momentary sway;
* every ``refresh_s`` the reference is rebuilt, in the same image coordinates, as the median of
  frames sampled since, each moved back by its shift: the light of a day changes the scene.

A frame the correlation cannot register (its peak's response below ``min_response``: a dark,
blank or blocked view, a camera that has been turned) gets no correction and is counted, and
``settled`` stays false until the reference exists. Only translation is estimated: the roll of
a swaying pole (a few thousandths of a degree) turns the image corners by a tenth of a pixel.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

__all__ = ["Stabilizer", "StabilizerCounters", "StabilizerParams"]


@dataclasses.dataclass(frozen=True)
class StabilizerParams:
    warmup: int = 25            # frames whose median is the first reference
    blur_px: float = 1.5        # Gaussian sigma of the blur before the correlation
    min_response: float = 0.05  # phase-correlation peak below this: frame not registered
    max_shift_px: float = 12.0  # a shift beyond this is no sway: frame not registered
    refine: int = 1             # correlations again on the frame moved back by the estimate
    mean_s: float = 60.0        # the running mean of shifts (the pole's rest) spans this, s
    refresh_s: float = 60.0     # the reference is rebuilt this often, s
    refresh_frames: int = 15    # from this many frames sampled evenly over refresh_s

    def __post_init__(self) -> None:
        if self.warmup < 1 or self.refresh_frames < 1:
            raise ValueError("warmup and refresh_frames must be >= 1")
        if not 0 <= self.refine <= 5:
            raise ValueError(f"refine must be in 0..5, not {self.refine}")
        for name in ("blur_px", "max_shift_px", "mean_s", "refresh_s"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be finite and > 0, not {v}")
        if not 0.0 <= self.min_response < 1.0:
            raise ValueError(f"min_response must be in [0, 1), not {self.min_response}")


@dataclasses.dataclass
class StabilizerCounters:
    frames: int = 0
    registered: int = 0
    unregistered: int = 0  # peak too weak or shift too large: no correction
    resized: int = 0       # a frame of another size than the reference: started again
    refreshes: int = 0


class Stabilizer:
    """One camera's sway estimate; feed its frames in time order with ``shift``."""

    def __init__(self, params: StabilizerParams | None = None) -> None:
        self.params = params or StabilizerParams()
        self.counters = StabilizerCounters()
        self._reset()

    def _reset(self) -> None:
        self._ref: np.ndarray | None = None
        self._window: np.ndarray | None = None
        self._warm: list[np.ndarray] = []
        self._mean = np.zeros(2)
        self._mean_weight = 0.0
        self._last_t: float | None = None
        self._samples: list[np.ndarray] = []
        self._next_sample_t = -math.inf
        self._refresh_start_t: float | None = None

    @property
    def settled(self) -> bool:
        return self._ref is not None

    def _prepare(self, image: np.ndarray) -> np.ndarray:
        img = np.asarray(image)
        if img.ndim == 2 and img.size:
            gray = img
        elif img.ndim == 3 and img.shape[2] in (3, 4) and img.size:
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3
                                else cv2.COLOR_BGRA2GRAY)
        else:
            raise ValueError(f"stabiliser: a frame of shape {img.shape} is no image (expected "
                             "H x W gray or H x W x 3 BGR)")
        return cv2.GaussianBlur(gray.astype(np.float32), (0, 0), self.params.blur_px)

    def shift(self, image: np.ndarray, t_s: float) -> tuple[float, float]:
        """(dx, dy) px: where a point of the scene at rest appears in this frame, less where it
        appears with the pole at rest; subtract it from an image point before the homography.
        (0, 0) until the reference exists and for a frame that cannot be registered."""
        p = self.params
        self.counters.frames += 1
        g = self._prepare(image)
        if self._ref is not None and g.shape != self._ref.shape:
            self.counters.resized += 1
            self._reset()
        if self._ref is None:
            self._warm.append(g)
            if len(self._warm) >= p.warmup:
                self._ref = np.median(np.stack(self._warm), axis=0).astype(np.float32)
                self._window = cv2.createHanningWindow((g.shape[1], g.shape[0]), cv2.CV_32F)
                self._warm = []
                self._mean_weight = float(p.warmup)
                self._refresh_start_t = t_s
                self._next_sample_t = t_s
            return (0.0, 0.0)
        (dx, dy), response = cv2.phaseCorrelate(self._ref, g, self._window)
        raw = np.array([dx, dy])
        if not self._plausible(raw, response):
            self.counters.unregistered += 1
            return (0.0, 0.0)
        for _ in range(p.refine):
            # the peak's sub-pixel centroid falls short of a fractional shift (by 5-20 % on a
            # noisy sensor); measured again on the frame moved back by the estimate, the
            # residual is small and its shortfall smaller still
            (rx, ry), _ = cv2.phaseCorrelate(self._ref, _moved(g, -raw), self._window)
            raw = raw + np.array([rx, ry])
        if not self._plausible(raw, response):
            self.counters.unregistered += 1
            return (0.0, 0.0)
        self.counters.registered += 1
        # running mean of the raw shifts, exponential over mean_s; it starts at zero with the
        # weight of the warm-up's frames (the reference's own sway is a mean over them: about
        # as uncertain as a mean of that many shifts), so the first corrections are not
        # cancelled by a mean of one or two shifts
        dt = 0.0 if self._last_t is None else max(t_s - self._last_t, 0.0)
        self._last_t = t_s
        decay = math.exp(-dt / p.mean_s)
        self._mean_weight = self._mean_weight * decay + 1.0
        self._mean += (raw - self._mean) / self._mean_weight
        self._sample(g, raw, t_s)
        out = raw - self._mean
        return (float(out[0]), float(out[1]))

    def _plausible(self, raw: np.ndarray, response: float) -> bool:
        return bool(response >= self.params.min_response and np.all(np.isfinite(raw))
                    and float(np.hypot(raw[0], raw[1])) <= self.params.max_shift_px)

    def _sample(self, g: np.ndarray, raw: np.ndarray, t_s: float) -> None:
        """Collect frames moved back onto the reference; rebuild it every refresh_s."""
        p = self.params
        if t_s >= self._next_sample_t:
            self._samples.append(_moved(g, -raw))
            self._next_sample_t = t_s + p.refresh_s / p.refresh_frames
        assert self._refresh_start_t is not None
        if t_s - self._refresh_start_t >= p.refresh_s and len(self._samples) >= 3:
            self._ref = np.median(np.stack(self._samples), axis=0).astype(np.float32)
            self._samples = []
            self._refresh_start_t = t_s
            self.counters.refreshes += 1


def _moved(g: np.ndarray, d: np.ndarray) -> np.ndarray:
    """g moved by d (dx, dy) px, bilinear, the edge repeated."""
    m = np.array([[1.0, 0.0, d[0]], [0.0, 1.0, d[1]]], dtype=np.float32)
    return cv2.warpAffine(g, m, (g.shape[1], g.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
