"""Perceived trajectories for the guided arm: ground truth seen through a camera noise model and
then a denoising mode, so the evaluation can measure what denoising is worth to guidance.

Noise model, per vehicle and per sample: the station (m, 0 at the gore) plus Gaussian noise of
std ``sim.perception.pos_noise_m``, and with probability ``sim.perception.outlier_rate`` an
outlier of 2-4 m (either sign) on top, as when a detection box jumps to a neighbour. The random
stream is seeded with the run's seed.

Samples: by default one per simulation step. With ``sim.perception.rate_hz`` > 0 the camera's
frames fall on their own clock (frame k at k / rate_hz): the frames between two simulation steps
see the truth interpolated linearly along the step (SUMO moves a vehicle at constant speed
within a step in its default Euler update), so a 25 Hz camera gives the denoiser the 12 or 13
samples per 0.5-s step it would give the live service. ``sim.perception.noise_corr_s`` > 0
makes the Gaussian part AR(1) from frame to frame with that correlation time (a box that sits
off the car for a few frames, camera shake), which independent samples would understate.
``sim.perception.apply_to`` 'ramp' or 'mainline' puts only those vehicles through the model
(the others are seen as they are), to find where a loss of saving arises.

Estimate at the current time, mode ``sim.perception.denoise``:
  none        the raw noisy position; speed by differencing the last two noisy samples and
              acceleration by differencing the last two such speeds;
  paper, kalman_rts, robust
              the offline denoiser (services/denoise/core.py) run on the vehicle's noisy
              history so far (at most the last HISTORY_S); its last sample is the estimate.
              The Kalman modes are told the camera's noise (meas_std_m = pos_noise_m). The
              paper's wavelet needs 5 * 2**level samples; its level is lowered to what the
              history holds (at most the paper's 3).
  stream      what the live denoise service gives guidance: one streaming robust smoother per
              vehicle (services/denoise/streaming.py, fed every step), its filter estimate at
              the newest sample; its process noise is sim.perception.q.
While a track is too short for the mode (a vehicle just detected), the none estimate is used, and
with a single sample the speed is the detector's (true) speed and acceleration 0.

A vehicle stays on its true road part and lane: the estimated station is converted back to a
distance along that part and clamped inside it. With no noise at all observe() returns the
snapshot unchanged (the same objects), so default runs are bit-identical to runs without it.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from rampguide.config import Config
from services.denoise.core import DenoiseInputError, denoise
from services.denoise.streaming import StreamSmoother
from services.guidance.core import Geometry, Part, VehicleState
from sim.arm import geometry

HISTORY_S = 10.0
OUTLIER_MIN_M = 2.0
OUTLIER_MAX_M = 4.0
MODES = ("none", "paper", "kalman_rts", "robust", "stream")
_PAPER_MAX_LEVEL = 3
_PAPER_DEC_LEN = 6  # db3


def _part_offset(geo: Geometry, part: Part) -> float:
    """distance_m - station on `part` (the inverse of Geometry.station)."""
    if part is Part.MAINLINE:
        return geo.upstream_length_m
    if part is Part.R1:
        return geo.r1_length_m + geo.r2_length_m
    if part is Part.R2:
        return geo.r2_length_m
    return 0.0


class Perception:
    """Per-vehicle noisy station history and its denoised estimate (see the module doc)."""

    def __init__(self, cfg: Config, seed: int) -> None:
        p = cfg.params
        self.pos_noise_m = float(p["sim.perception.pos_noise_m"])
        self.outlier_rate = float(p["sim.perception.outlier_rate"])
        self.mode = p["sim.perception.denoise"]
        if self.mode not in MODES:
            raise ValueError(f"unknown perception denoise mode {self.mode!r}; one of {MODES}")
        self.geo = geometry(cfg)
        self.active = self.pos_noise_m > 0 or self.outlier_rate > 0
        self.rng = np.random.default_rng(seed)
        self.q = float(p["sim.perception.q"])
        self.q_mainline = float(p["sim.perception.q_mainline"]) or self.q
        self.apply_to = p["sim.perception.apply_to"]
        self.rate_hz = float(p["sim.perception.rate_hz"])
        self.corr_s = float(p["sim.perception.noise_corr_s"])
        self.history: dict[str, deque[tuple[float, float]]] = {}
        self.smoothers: dict[str, StreamSmoother] = {}
        self.last_truth: dict[str, tuple[float, float]] = {}  # vehicle -> (t, true station)
        self.noise: dict[str, tuple[float, float]] = {}  # vehicle -> (t, Gaussian part) AR(1)

    def _gauss(self, vehicle_id: str, t_s: float) -> float:
        e = float(self.rng.normal(0.0, self.pos_noise_m))
        if self.corr_s > 0:
            prev = self.noise.get(vehicle_id)
            if prev is not None:
                rho = math.exp(-max(t_s - prev[0], 0.0) / self.corr_s)
                e = rho * prev[1] + math.sqrt(1.0 - rho * rho) * e
            self.noise[vehicle_id] = (t_s, e)
        return e

    def _sample_times(self, vehicle_id: str, t_s: float, station: float
                      ) -> list[tuple[float, float]]:
        """(time, true station) of the samples taken of one vehicle up to t_s."""
        prev = self.last_truth.get(vehicle_id)
        self.last_truth[vehicle_id] = (t_s, station)
        if self.rate_hz <= 0 or prev is None or t_s <= prev[0]:
            return [(t_s, station)]
        t0, s0 = prev
        k0 = math.floor(t0 * self.rate_hz + 1e-9) + 1
        k1 = math.floor(t_s * self.rate_hz + 1e-9)
        out = []
        for k in range(k0, k1 + 1):
            tk = k / self.rate_hz
            out.append((tk, s0 + (station - s0) * (tk - t0) / (t_s - t0)))
        return out

    def _noisy(self, station: float, vehicle_id: str = "", t_s: float = 0.0) -> float:
        z = station
        if self.pos_noise_m > 0:
            z += self._gauss(vehicle_id, t_s)
        if self.outlier_rate > 0 and self.rng.random() < self.outlier_rate:
            size = float(self.rng.uniform(OUTLIER_MIN_M, OUTLIER_MAX_M))
            z += size if self.rng.random() < 0.5 else -size
        return z

    def observe(self, snapshot: Sequence[VehicleState], t_s: float, *,
                estimate: bool = True) -> list[VehicleState]:
        """Add one noisy sample per vehicle at time t_s and return the snapshot with position,
        speed and acceleration replaced by the current estimate (estimate=False: only record
        the samples and return an empty list, for steps where nobody reads the estimate)."""
        if not self.active:
            return list(snapshot)
        seen: set[str] = set()
        out: list[VehicleState] = []
        for v in snapshot:
            if self.apply_to != "all" and (v.part is Part.MAINLINE) != (self.apply_to
                                                                         == "mainline"):
                if estimate:
                    out.append(v)  # this kind of vehicle is seen as it is
                continue
            seen.add(v.vehicle_id)
            hist = self.history.setdefault(v.vehicle_id, deque())
            sm = None
            if self.mode == "stream":
                sm = self.smoothers.get(v.vehicle_id)
                if sm is None:
                    sm = self.smoothers[v.vehicle_id] = StreamSmoother(
                        q=self.q_mainline if v.part is Part.MAINLINE else self.q,
                        meas_std_m=max(self.pos_noise_m, 0.05))
            for tk, station in self._sample_times(v.vehicle_id, t_s, self.geo.station(v)):
                z = self._noisy(station, v.vehicle_id, tk)
                hist.append((tk, z))
                if sm is not None:
                    sm.update(tk, z)
            while hist and hist[0][0] < t_s - HISTORY_S:
                hist.popleft()
            if not estimate:
                continue
            if sm is not None and len(hist) >= 3:
                cur = sm.current()
                x, speed, accel = cur.pos_m, cur.speed_mps, cur.accel_mps2
                x_sd, v_sd = cur.pos_std_m, cur.speed_std_mps
            else:
                x, speed, accel, x_sd, v_sd = self._estimate(hist, v)
            offset = _part_offset(self.geo, v.part)
            dist = max(0.0, min(x + offset, self.geo.part_length(v.part)))
            out.append(dataclasses.replace(v, distance_m=dist, speed_mps=max(speed, 0.0),
                                           accel_mps2=accel, pos_sd_m=x_sd,
                                           speed_sd_mps=v_sd))
        for vid in [vid for vid in self.history if vid not in seen]:
            del self.history[vid]
            self.smoothers.pop(vid, None)
            self.last_truth.pop(vid, None)
            self.noise.pop(vid, None)
        return out

    def _estimate(self, hist: deque[tuple[float, float]],
                  truth: VehicleState) -> tuple[float, float, float, float, float]:
        """(position, speed, acceleration, position sd, speed sd) at the newest sample."""
        n = len(hist)
        if self.mode != "none" and n >= 3:
            t = np.fromiter((s[0] for s in hist), float, n)
            x = np.fromiter((s[1] for s in hist), float, n)
            est = self._denoise(t, x)
            if est is not None:
                return (float(est.pos_m[-1]), float(est.speed_mps[-1]),
                        float(est.accel_mps2[-1]), float(est.pos_std_m[-1]),
                        float(est.speed_std_mps[-1]))
        x, speed, accel = self._raw(hist, truth)
        # Raw samples: the camera's noise; a differenced speed has sqrt(2) of it per interval.
        dt = hist[-1][0] - hist[-2][0] if n >= 2 else 0.0
        return (x, speed, accel, self.pos_noise_m,
                math.sqrt(2.0) * self.pos_noise_m / dt if dt > 0 else 0.0)

    def _denoise(self, t: np.ndarray, x: np.ndarray) -> Any:
        params: dict[str, Any] = {}
        if self.mode == "paper":
            level = min(_PAPER_MAX_LEVEL, int(math.floor(math.log2(len(x) / (_PAPER_DEC_LEN - 1)))))
            if level < 1:
                return None
            params["level"] = level
        elif self.pos_noise_m > 0:
            params["meas_std_m"] = self.pos_noise_m
        try:
            return denoise(t, x, self.mode, **params)
        except DenoiseInputError:
            return None

    @staticmethod
    def _raw(hist: deque[tuple[float, float]], truth: VehicleState) -> tuple[float, float, float]:
        n = len(hist)
        t2, x2 = hist[-1]
        if n < 2:
            return x2, truth.speed_mps, 0.0
        t1, x1 = hist[-2]
        v2 = (x2 - x1) / (t2 - t1)
        if n < 3:
            return x2, v2, 0.0
        t0, x0 = hist[-3]
        v1 = (x1 - x0) / (t1 - t0)
        return x2, v2, (v2 - v1) / (t2 - t1)
