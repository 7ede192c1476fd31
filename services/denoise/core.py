"""Per-track trajectory denoising as named modes, pure (numpy + pywt; no clock, no I/O).

One call, ``denoise(t_s, x_m, mode, **params)``, so the paper's method and its alternatives can
be compared on the same track and swapped by configuration. Every mode returns position, speed
and acceleration with standard deviations for every input sample, produced by the estimator's
own model, because guidance consumes speed and acceleration and differencing positions
amplifies noise by 1/dt and 1/dt^2.

Modes:

* ``paper``: Ji et al. section 2.2, eq. 1-4 (db3 wavelet, J = 3, level-dependent thresholds,
  the paper's threshold function). Kept to reproduce the paper, not as a default.
* ``savgol``: Savitzky-Golay local polynomial least squares, the classical anchor whose
  derivatives come from the same local fit.
* ``wavelet``: the wavelet route done for the frame rate: Hampel outlier rejection first, a
  decomposition level chosen from the frame rate, sym8 with symmetric edges, soft universal
  threshold, derivatives from a local quadratic fit.
* ``kalman_rts``: constant-acceleration Kalman filter plus Rauch-Tung-Striebel smoother.
* ``robust``: ``kalman_rts`` with innovation gating against outliers and re-initialisation on
  a real jump. ``FixedLagSmoother`` is its exact streaming form (the one-pass-per-block
  ``streaming.StreamSmoother`` is the one the live service runs).
* ``denoise_camera`` (the evaluation's ``robust_camera``): all tracks of one camera together,
  the displacement they share (pole sway) estimated and removed, then ``robust`` per track;
  the proposed default for whole tracks.

Positions are stations along a path in metres, times in seconds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import pywt

__all__ = [
    "MODES",
    "DenoiseInputError",
    "Estimate",
    "FixedLagSmoother",
    "ROBUST_CAMERA_Q",
    "SampleEstimate",
    "ShakeModel",
    "denoise",
    "denoise_camera",
    "denoise_kalman_rts",
    "denoise_paper",
    "denoise_robust",
    "denoise_savgol",
    "denoise_wavelet",
]


class DenoiseInputError(ValueError):
    """A track the estimators cannot use; the message names the array, index or reason."""


@dataclass(frozen=True)
class Estimate:
    """Estimated state at every input sample (arrays of the input's length, read-only).

    ``inlier`` is False where the robust mode rejected the measurement; the state there is the
    smoother's estimate from the neighbouring accepted samples, not the measurement.
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    pos_std_m: np.ndarray
    speed_std_mps: np.ndarray
    accel_std_mps2: np.ndarray
    inlier: np.ndarray


@dataclass(frozen=True)
class SampleEstimate:
    """The fixed-lag smoother's estimate for one past sample at time ``t_s`` (s)."""

    t_s: float
    pos_m: float
    speed_mps: float
    accel_mps2: float
    pos_std_m: float
    speed_std_mps: float
    accel_std_mps2: float
    inlier: bool


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _make_estimate(t, pos, vel, acc, pos_sd, vel_sd, acc_sd, inlier=None) -> Estimate:
    if inlier is None:
        inlier = np.ones(len(t), dtype=bool)
    return Estimate(*(_readonly(np.asarray(a, dtype=float)) for a in
                      (t, pos, vel, acc, pos_sd, vel_sd, acc_sd)),
                    inlier=_readonly(np.asarray(inlier, dtype=bool)))


def _validate(t_s, x_m, min_samples: int, mode: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(x_m, dtype=float)
    if t.ndim != 1 or x.ndim != 1:
        raise DenoiseInputError(f"t_s and x_m must be 1-D, got shapes {t.shape} and {x.shape}")
    if len(t) != len(x):
        raise DenoiseInputError(f"length mismatch: t_s has {len(t)} samples, x_m has {len(x)}")
    for name, a in (("t_s", t), ("x_m", x)):
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            i = int(bad[0])
            raise DenoiseInputError(f"{name}[{i}] is not finite ({a[i]})")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise DenoiseInputError(
            f"timestamps must increase strictly: t_s[{i}]={t[i]} <= t_s[{i - 1}]={t[i - 1]}")
    if len(t) < min_samples:
        raise DenoiseInputError(
            f"mode {mode!r} needs at least {min_samples} samples, got {len(t)}")
    return t, x


# --------------------------------------------------------------------------------------------
# paper: wavelet thresholding, eq. 1-4


def paper_thresholds(detail_finest: np.ndarray, n: int, level: int) -> list[float]:
    """Thresholds t_j for j = 1..J (index 0 is the finest detail d_1), eq. 1 and 2.

    sigma = median(|w|)/0.6745 with w the finest detail coefficients d_1: the paper only says
    "wavelet coefficient of signal"; d_1 is the usual reading (Donoho's MAD estimate), because
    it is dominated by noise, so the estimate is not inflated by the trajectory itself.
    """
    sigma = float(np.median(np.abs(detail_finest))) / 0.6745
    universal = sigma * math.sqrt(2.0 * math.log(n))
    return [universal / math.log(j + 1) for j in range(1, level)] + [universal / math.sqrt(level)]


def paper_threshold_function(w: np.ndarray, t: float, a: float) -> np.ndarray:
    """Eq. 3: shrink by a*t beyond the threshold, zero inside it.

    The paper prints the third case as "omega <= t", a typo for "omega <= -t" (as printed the
    cases overlap and contradict |omega| < t). a = 0 is hard and a = 1 soft thresholding.
    """
    w = np.asarray(w, dtype=float)
    return np.where(w >= t, w - a * t, np.where(w <= -t, w + a * t, 0.0))


def denoise_paper(t_s, x_m, *, wavelet: str = "db3", level: int = 3, a: float = 0.5,
                  extension: str = "symmetric") -> Estimate:
    """The paper's wavelet denoiser (section 2.2), kept exact so its behaviour can be reproduced.

    wavelet 'db3' and level J = 3 are the paper's; a = 0.5 (dimensionless) is our default since
    the paper gives no value (halfway between hard and soft thresholding); extension is pywt's
    signal extension at the track ends (the paper does not say; pywt's default 'symmetric').

    Reconstruction is eq. 4, T^c = a_J + sum_j d_j': the approximation a_J is kept unchanged
    (the paper calls it "fixed"), all J detail levels are thresholded, then waverec, trimmed to
    N (waverec may return one extra sample for odd N).

    Speed and acceleration: the paper defines no derivative, its speed profile (its figure 8)
    comes from the denoised positions, so here they are the second-order finite differences of
    the reconstructed float series on the real timestamps (np.gradient). This is the paper's
    weakness: thresholding leaves the detail coefficients above threshold (and d_J's threshold
    is the lowest) and zeroes others abruptly, the residual is not smooth, and differentiation
    amplifies it by 1/dt and 1/dt^2, so at 25 Hz the acceleration is dominated by noise.

    Standard deviations: conditional on which coefficients survive the threshold, the denoiser
    is linear in x (the a*t shrinkage is a constant offset), so the outputs' noise std is sigma
    times the row norm of that linear map (and of its derivative), computed exactly by
    transforming unit impulses; cost O(N^2) time, chunked to bound memory.
    """
    wav = pywt.Wavelet(wavelet)
    min_n = (wav.dec_len - 1) * 2 ** level
    t, x = _validate(t_s, x_m, min_n, "paper")
    n = len(x)
    coeffs = pywt.wavedec(x, wav, mode=extension, level=level)
    # coeffs = [a_J, d_J, d_(J-1), ..., d_1]
    thr = paper_thresholds(coeffs[-1], n, level)
    sigma = float(np.median(np.abs(coeffs[-1]))) / 0.6745
    new = [coeffs[0]]
    masks = [np.ones_like(coeffs[0], dtype=bool)]
    for k in range(1, level + 1):
        j = level + 1 - k  # coeffs[k] is d_j
        tj = thr[j - 1]
        new.append(paper_threshold_function(coeffs[k], tj, a))
        masks.append(np.abs(coeffs[k]) >= tj)
    pos = pywt.waverec(new, wav, mode=extension)[:n]
    vel = np.gradient(pos, t)
    acc = np.gradient(vel, t)

    var = np.zeros((3, n))
    chunk = max(1, 2_000_000 // n)
    for start in range(0, n, chunk):
        rows = np.eye(n)[start:start + chunk]
        c = pywt.wavedec(rows, wav, mode=extension, level=level, axis=-1)
        c = [ck * m for ck, m in zip(c, masks, strict=True)]
        y = pywt.waverec(c, wav, mode=extension, axis=-1)[:, :n]
        yv = np.gradient(y, t, axis=-1)
        ya = np.gradient(yv, t, axis=-1)
        var += np.stack([np.sum(y * y, 0), np.sum(yv * yv, 0), np.sum(ya * ya, 0)])
    sd = sigma * np.sqrt(var)
    return _make_estimate(t, pos, vel, acc, sd[0], sd[1], sd[2])


# --------------------------------------------------------------------------------------------
# savgol


def savgol_coefficients(window: int, order: int, dt_s: float, at: int) -> np.ndarray:
    """Rows 0, 1, 2: weights giving position, speed and acceleration at sample ``at`` of a window.

    Least-squares polynomial in the time offset u = (k - at)*dt (s), so derivative d of order
    m at u = 0 is m! times coefficient m; ``at`` off the centre serves the track ends with the
    same local fit instead of padding.
    """
    u = (np.arange(window) - at) * dt_s
    vander = np.vander(u, order + 1, increasing=True)
    pinv = np.linalg.pinv(vander)
    out = np.zeros((3, window))
    out[0] = pinv[0]
    out[1] = pinv[1]
    if order >= 2:
        out[2] = 2.0 * pinv[2]
    return out


def denoise_savgol(t_s, x_m, *, window: int = 25, order: int = 3,
                   noise_std_m: float | None = None) -> Estimate:
    """Savitzky-Golay smoothing and differentiation, the anchor (numpy only).

    window (samples, odd, default 25 = 1 s at 25 Hz) and order (2 or 3) set the local fit.
    Sampling is assumed near-uniform: the fit uses the median dt (s), not the real timestamps,
    which keeps one set of weights for the whole track; with jitter or gaps the derivatives are
    biased by the ratio of real to median dt (use kalman_rts for such tracks).
    noise_std_m (m) scales the reported stds; None estimates it from the fit residuals.
    """
    if window % 2 != 1 or window < 3:
        raise DenoiseInputError(f"savgol window must be odd and >= 3, got {window}")
    if order not in (2, 3) or order >= window:
        raise DenoiseInputError(f"savgol order must be 2 or 3 and below window, got {order}")
    t, x = _validate(t_s, x_m, window, "savgol")
    n = len(x)
    dt = float(np.median(np.diff(t)))
    half = window // 2
    centre = savgol_coefficients(window, order, dt, half)
    out = np.empty((3, n))
    gain = np.empty((3, n))
    windows = np.lib.stride_tricks.sliding_window_view(x, window)  # (n - window + 1, window)
    out[:, half:n - half] = centre @ windows.T
    gain[:, half:n - half] = np.linalg.norm(centre, axis=1)[:, None]
    for i in list(range(half)) + list(range(n - half, n)):
        start = 0 if i < half else n - window
        w = savgol_coefficients(window, order, dt, i - start)
        out[:, i] = w @ x[start:start + window]
        gain[:, i] = np.linalg.norm(w, axis=1)
    if noise_std_m is None:
        resid = x - out[0]
        dof_scale = window / max(window - order - 1, 1)
        noise_std_m = float(np.sqrt(np.mean(resid ** 2) * dof_scale))
    sd = noise_std_m * gain
    return _make_estimate(t, out[0], out[1], out[2], sd[0], sd[1], sd[2])


# --------------------------------------------------------------------------------------------
# wavelet: outliers first, a level for the frame rate, symmetric edges, derivatives by local fit

WAVELET_BAND_HZ = 0.4  # vehicle speed changes live below this; the approximation keeps it


def hampel(x: np.ndarray, half_window: int, n_sigmas: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Outliers replaced: (cleaned, outlier mask). A moving vehicle's positions are a ramp, so
    the test runs on the residual from a local trend (the median of the neighbours' positions
    shifted by the median step): a sample is an outlier when that residual is more than
    n_sigmas robust standard deviations (1.4826 MAD of the residuals around it) away."""
    n = len(x)
    k = 2 * half_window + 1
    step = float(np.median(np.diff(x))) if n > 1 else 0.0
    idx = np.arange(n)
    trend = x - step * idx  # the ramp removed: what is left is noise, outliers and manoeuvres
    mode = "reflect" if n > half_window else "edge"
    win = np.lib.stride_tricks.sliding_window_view(np.pad(trend, half_window, mode=mode), k)[:n]
    med = np.median(win, axis=1)
    resid = trend - med
    rwin = np.lib.stride_tricks.sliding_window_view(np.pad(resid, half_window, mode=mode), k)[:n]
    mad = 1.4826 * np.median(np.abs(rwin), axis=1)
    out = np.abs(resid) > n_sigmas * np.maximum(mad, 1e-9)
    return np.where(out, med + step * idx, x), out


def denoise_wavelet(t_s, x_m, *, wavelet: str = "sym8", band_hz: float = WAVELET_BAND_HZ,
                    hampel_s: float = 0.5, deriv_window_s: float = 2.0) -> Estimate:
    """The wavelet approach done for the frame rate: outliers out first, then shrinkage.

    1. Hampel filter over hampel_s (s): a 2-4 m outlier is replaced by the local median before
       any shrinkage can smear it into its neighbours (the paper's soft shrinkage keeps it).
    2. The track is put on a uniform grid at its median dt (gaps bridged linearly, flagged).
    3. Decomposition level J from the frame rate: the approximation keeps [0, fs / 2^(J+1)],
       chosen as close as possible to band_hz (0.4 Hz: speed changes of normal driving), so at
       25 Hz J = 5 (0.39 Hz), at 10 Hz J = 4 (0.31 Hz), not the paper's fixed 3 (1.6 Hz at
       25 Hz). Wavelet sym8 (near symmetric, smooth), symmetric extension at both ends (no
       periodic wrap-around), soft universal threshold with the noise level estimated from
       the finest details (MAD / 0.6745).
    4. Speed and acceleration by a local quadratic least-squares fit (deriv_window_s) to the
       denoised positions, evaluated at each sample (one-sided at the ends), not by
       differencing.
    Stds: the noise level times the local fit's gains (as savgol), an honest lower bound.
    """
    t, x = _validate(t_s, x_m, 16, "wavelet")
    dt = float(np.median(np.diff(t)))
    fs = 1.0 / dt
    x_clean, outliers = hampel(x, max(1, int(round(hampel_s * fs / 2))))
    grid = t[0] + dt * np.arange(int(round((t[-1] - t[0]) / dt)) + 1)
    xg = np.interp(grid, t, x_clean)
    w = pywt.Wavelet(wavelet)
    level = max(1, int(round(math.log2(fs / (2.0 * band_hz)))))
    level = min(level, pywt.dwt_max_level(len(xg), w.dec_len))
    if level < 1:
        raise DenoiseInputError(f"track too short for wavelet {wavelet} ({len(xg)} samples)")
    coeffs = pywt.wavedec(xg, w, mode="symmetric", level=level)
    sigma = float(np.median(np.abs(coeffs[-1]))) / 0.6745
    thr = sigma * math.sqrt(2.0 * math.log(len(xg)))
    coeffs = [coeffs[0]] + [pywt.threshold(c, thr, mode="soft") for c in coeffs[1:]]
    xs = pywt.waverec(coeffs, w, mode="symmetric")[:len(xg)]
    win = max(5, int(round(deriv_window_s * fs)) | 1)
    win = min(win, len(xg) - (1 - len(xg) % 2))
    est = denoise_savgol(grid, xs, window=win, order=2, noise_std_m=max(sigma, 1e-6))
    pos = np.interp(t, grid, xs)
    vel = np.interp(t, grid, est.speed_mps)
    acc = np.interp(t, grid, est.accel_mps2)
    return _make_estimate(t, pos, vel, acc, np.interp(t, grid, est.pos_std_m),
                          np.interp(t, grid, est.speed_std_mps),
                          np.interp(t, grid, est.accel_std_mps2), ~outliers)


# --------------------------------------------------------------------------------------------
# Kalman: constant acceleration, white jerk


def _transition(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    f = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    d2, d3 = dt * dt, dt * dt * dt
    qm = q * np.array([[d3 * d2 / 20, d2 * d2 / 8, d3 / 6],
                       [d2 * d2 / 8, d3 / 3, d2 / 2],
                       [d3 / 6, d2 / 2, dt]])
    return f, qm


@dataclass
class _Node:
    """One forward-filter step: what the RTS backward pass needs about sample k."""

    t: float
    z: float
    seg: int  # segment id: the smoother never crosses a re-initialisation
    inlier: bool
    m_f: np.ndarray
    p_f: np.ndarray
    m_p: np.ndarray  # prediction to t from the previous node of the same segment
    p_p: np.ndarray
    f: np.ndarray  # transition from the previous node


class _Forward:
    """Gated constant-acceleration Kalman filter, shared by the offline and streaming smoothers.

    gate = inf disables gating (plain kalman_rts). A measurement whose squared normalised
    innovation exceeds gate is skipped; after reinit_after consecutive skips the track is taken
    to have really jumped (e.g. an identity switch or a camera offset change), and the filter
    restarts a new segment at the first skipped measurement and replays the skipped ones.
    """

    def __init__(self, nodes, *, q: float, meas_std_m: float, gate: float, reinit_after: int,
                 init_speed_std_mps: float, init_accel_std_mps2: float):
        self.nodes = nodes  # list (offline) or deque (streaming), appended to and popped from
        self.q = q
        self.r = meas_std_m ** 2
        self.gate = gate
        self.reinit_after = reinit_after
        self.p0 = np.diag([meas_std_m ** 2, init_speed_std_mps ** 2, init_accel_std_mps2 ** 2])
        self.seg = -1
        self.rejected: list[tuple[float, float]] = []

    def _start(self, t: float, z: float) -> None:
        self.seg += 1
        m = np.array([z, 0.0, 0.0])
        self.nodes.append(_Node(t, z, self.seg, True, m, self.p0.copy(), m, self.p0.copy(),
                                np.eye(3)))

    def step(self, t: float, z: float) -> None:
        if not self.nodes or self.nodes[-1].seg != self.seg:
            self._start(t, z)
            return
        prev = self.nodes[-1]
        f, qm = _transition(t - prev.t, self.q)
        m_p = f @ prev.m_f
        p_p = f @ prev.p_f @ f.T + qm
        s = p_p[0, 0] + self.r
        innov = z - m_p[0]
        if innov * innov / s > self.gate:
            self.rejected.append((t, z))
            if len(self.rejected) >= self.reinit_after:
                replay, self.rejected = self.rejected, []
                for _ in range(len(replay) - 1):
                    self.nodes.pop()
                self._start(*replay[0])
                for tr, zr in replay[1:]:
                    self.step(tr, zr)
                return
            self.nodes.append(_Node(t, z, self.seg, False, m_p, p_p, m_p, p_p, f))
            return
        self.rejected = []
        k = p_p[:, 0] / s
        m_f = m_p + k * innov
        p_f = p_p - np.outer(k, p_p[0, :])
        p_f = 0.5 * (p_f + p_f.T)
        self.nodes.append(_Node(t, z, self.seg, True, m_f, p_f, m_p, p_p, f))


def _rts(nodes, stop: int = 0, covs: list | None = None) -> tuple[np.ndarray, np.ndarray]:
    """RTS backward pass over nodes[stop:], newest first; returns means (n, 3) and stds (n, 3).

    covs, if given, receives the smoothed covariances in node order.
    """
    n = len(nodes)
    means = np.empty((n - stop, 3))
    stds = np.empty((n - stop, 3))
    m_s = p_s = None
    for k in range(n - 1, stop - 1, -1):
        node = nodes[k]
        if k == n - 1 or nodes[k + 1].seg != node.seg:
            m_s, p_s = node.m_f, node.p_f
        else:
            nxt = nodes[k + 1]
            g = node.p_f @ nxt.f.T @ np.linalg.inv(nxt.p_p)
            m_s = node.m_f + g @ (m_s - nxt.m_p)
            p_s = node.p_f + g @ (p_s - nxt.p_p) @ g.T
            p_s = 0.5 * (p_s + p_s.T)
        means[k - stop] = m_s
        stds[k - stop] = np.sqrt(np.maximum(np.diag(p_s), 0.0))
        if covs is not None:
            covs.append(p_s)
    if covs is not None:
        covs.reverse()
    return means, stds


def _smooth_between(nodes, means, covs, k: int, tau: float, q: float):
    """Smoothed mean and covariance at tau in [t_k, t_k+1) with no measurement at tau.

    Exact, because the white-jerk discretisation composes: predicting t_k -> tau -> t_k+1 gives
    the node's stored prediction, so the RTS step from tau to k+1 can reuse it.
    """
    node = nodes[k]
    f1, q1 = _transition(tau - node.t, q)
    m_t = f1 @ node.m_f
    p_t = f1 @ node.p_f @ f1.T + q1
    if k + 1 >= len(nodes) or nodes[k + 1].seg != node.seg:
        # end of a segment: extrapolate the smoothed state
        return f1 @ means[k], f1 @ covs[k] @ f1.T + q1
    nxt = nodes[k + 1]
    f2, _ = _transition(nxt.t - tau, q)
    g = p_t @ f2.T @ np.linalg.inv(nxt.p_p)
    return m_t + g @ (means[k + 1] - nxt.m_p), p_t + g @ (covs[k + 1] - nxt.p_p) @ g.T


_KALMAN_DEFAULTS = dict(q=0.5, meas_std_m=0.3, init_speed_std_mps=30.0, init_accel_std_mps2=3.0)


def _kalman(t_s, x_m, mode: str, *, gate: float, reinit_after: int, q: float,
            meas_std_m: float, init_speed_std_mps: float, init_accel_std_mps2: float,
            t_eval_s=None) -> Estimate:
    if q <= 0 or meas_std_m <= 0:
        raise DenoiseInputError(f"q and meas_std_m must be positive, got {q}, {meas_std_m}")
    t, x = _validate(t_s, x_m, 3, mode)
    nodes: list[_Node] = []
    fwd = _Forward(nodes, q=q, meas_std_m=meas_std_m, gate=gate, reinit_after=reinit_after,
                   init_speed_std_mps=init_speed_std_mps,
                   init_accel_std_mps2=init_accel_std_mps2)
    for ti, xi in zip(t, x, strict=True):
        fwd.step(float(ti), float(xi))
    inlier = np.array([nd.inlier for nd in nodes])
    if t_eval_s is None:
        means, stds = _rts(nodes)
        return _make_estimate(t, means[:, 0], means[:, 1], means[:, 2], stds[:, 0],
                              stds[:, 1], stds[:, 2], inlier)
    te = np.asarray(t_eval_s, dtype=float)
    if te.ndim != 1 or not np.all(np.isfinite(te)):
        raise DenoiseInputError("t_eval_s must be a 1-D array of finite times")
    outside = np.flatnonzero((te < t[0]) | (te > t[-1]))
    if outside.size:
        i = int(outside[0])
        raise DenoiseInputError(
            f"t_eval_s[{i}]={te[i]} is outside the track [{t[0]}, {t[-1]}]")
    covs: list[np.ndarray] = []
    means, _ = _rts(nodes, covs=covs)
    out = np.empty((len(te), 3))
    sd = np.empty((len(te), 3))
    ks = np.searchsorted(t, te, side="right") - 1
    for j, (k, tau) in enumerate(zip(ks, te, strict=True)):
        if tau == t[k]:
            m, p = means[k], covs[k]
        else:
            m, p = _smooth_between(nodes, means, covs, int(k), float(tau), q)
        out[j] = m
        sd[j] = np.sqrt(np.maximum(np.diag(p), 0.0))
    return _make_estimate(te, out[:, 0], out[:, 1], out[:, 2], sd[:, 0], sd[:, 1], sd[:, 2],
                          inlier[ks] & (te == t[ks]))


def denoise_kalman_rts(t_s, x_m, *, q: float = 0.5, meas_std_m: float = 0.3,
                       init_speed_std_mps: float = 30.0,
                       init_accel_std_mps2: float = 3.0, t_eval_s=None) -> Estimate:
    """Constant-acceleration Kalman filter + RTS smoother over the whole track (offline).

    The state (x m, v m/s, a m/s^2) is driven by white jerk of spectral density q (m^2/s^5,
    default 0.5: accelerations changing by about 1 m/s^2 per second, normal driving);
    meas_std_m (m, default 0.3) is the position noise of one detection. The transition uses
    each sample's own dt, so jitter and dropouts need no resampling, and the reported stds grow
    where data are missing. The first sample initialises position; speed and acceleration start
    at 0 with the wide priors init_speed_std_mps (m/s) and init_accel_std_mps2 (m/s^2), which
    the smoother corrects from the rest of the track.

    t_eval_s (s, optional): report the smoothed state at these times (within the track, e.g.
    inside a dropout or on a common grid) instead of at the input samples; ``inlier`` is then
    True only at times that coincide with an accepted measurement.
    """
    return _kalman(t_s, x_m, "kalman_rts", gate=math.inf, reinit_after=1, q=q,
                   meas_std_m=meas_std_m, init_speed_std_mps=init_speed_std_mps,
                   init_accel_std_mps2=init_accel_std_mps2, t_eval_s=t_eval_s)


# robust's process noise: the value the evaluation's tuning picks for the kalman_rts anchor at
# 25 and 30 Hz on its tuning seeds (services/denoise/evaluate.py); with q 0.5 robust partly
# followed a camera-wide shake (more than 5 % of 1-s windows with two jerk sign changes).
ROBUST_Q = 0.2


def denoise_robust(t_s, x_m, *, gate: float = 16.0, reinit_after: int = 5, q: float = ROBUST_Q,
                   meas_std_m: float = 0.3, init_speed_std_mps: float = 30.0,
                   init_accel_std_mps2: float = 3.0, t_eval_s=None) -> Estimate:
    """kalman_rts with outlier rejection: the proposed default.

    gate (squared normalised innovation, chi-square with 1 dof; default 16.0, i.e. 4 sigma,
    false rejection 0.006 %: at 3 sigma a clean 40 s track loses a few good samples and its
    position error grows by some 7 %, while a 2 m jump at 0.3 m noise is still above 6 sigma)
    skips a measurement the filter's prediction cannot explain, such as a detection box
    jumping to a neighbour; the smoother then fills that sample from its
    neighbours (``inlier`` False). reinit_after (samples, default 5 = 0.2 s at 25 Hz)
    consecutive rejections mean the position really jumped: a new segment starts at the first
    rejected sample and the smoother does not smooth across it. Gating only bites once the
    filter has converged (a few samples), so an outlier in the first samples is not rejected.
    Other parameters as denoise_kalman_rts.
    """
    if reinit_after < 1:
        raise DenoiseInputError(f"reinit_after must be >= 1, got {reinit_after}")
    return _kalman(t_s, x_m, "robust", gate=gate, reinit_after=reinit_after, q=q,
                   meas_std_m=meas_std_m, init_speed_std_mps=init_speed_std_mps,
                   init_accel_std_mps2=init_accel_std_mps2, t_eval_s=t_eval_s)


class FixedLagSmoother:
    """Streaming form of ``robust``: the smoothed state of the sample lag_s (s) in the past.

    update() runs one gated forward step and an RTS pass over the last lag_s of nodes only, so
    its cost is O(lag samples) and memory is bounded. The result equals the offline robust
    smoother applied to the data received so far. Keep lag_s >= reinit_after samples, so that a
    re-initialisation only revises samples not yet emitted. Parameters as denoise_robust.
    """

    def __init__(self, lag_s: float = 0.5, **params):
        if not (lag_s >= 0 and math.isfinite(lag_s)):
            raise DenoiseInputError(f"lag_s must be finite and >= 0, got {lag_s}")
        p = dict(_KALMAN_DEFAULTS, q=ROBUST_Q, gate=16.0, reinit_after=5)
        unknown = set(params) - set(p)
        if unknown:
            raise TypeError(f"unknown FixedLagSmoother parameters: {sorted(unknown)}")
        p.update(params)
        self.lag_s = float(lag_s)
        self._nodes: deque[_Node] = deque()
        self._fwd = _Forward(self._nodes, **p)
        self._last_t = -math.inf
        self._last_out_t = -math.inf

    def update(self, t_s: float, x_m: float) -> SampleEstimate | None:
        """Add a measurement; return the newest sample at least lag_s old, or None (warm-up).

        The returned sample's own t_s is in (t - lag_s - dt, t - lag_s]; None also when that
        sample was already returned by the previous update (a sample is emitted at most once).
        """
        t, x = float(t_s), float(x_m)
        if not (math.isfinite(t) and math.isfinite(x)):
            raise DenoiseInputError(f"update: t_s={t_s}, x_m={x_m} must be finite")
        if t <= self._last_t:
            raise DenoiseInputError(f"update: t_s={t} <= previous t_s={self._last_t}")
        self._last_t = t
        self._fwd.step(t, x)
        nodes = self._nodes
        horizon = t - self.lag_s
        # keep exactly one node at or before the horizon (plus reinit replays in flight)
        keep = self._fwd.reinit_after
        while len(nodes) > keep + 1 and nodes[1].t <= horizon:
            nodes.popleft()
        if nodes[0].t > horizon or nodes[0].t <= self._last_out_t:
            return None
        means, stds = _rts(list(nodes))
        self._last_out_t = nodes[0].t
        m, s = means[0], stds[0]
        return SampleEstimate(nodes[0].t, float(m[0]), float(m[1]), float(m[2]), float(s[0]),
                              float(s[1]), float(s[2]), nodes[0].inlier)


# --------------------------------------------------------------------------------------------
# camera shake: a displacement common to every track of one camera


@dataclass(frozen=True)
class ShakeModel:
    """AR(1) pole sway: stationary std (m) and time constant (s) of the common displacement."""

    std_m: float
    tau_s: float


SHAKE_TAU_BOUNDS_S = (0.05, 5.0)


def _time_keys(t: np.ndarray) -> np.ndarray:
    # tracks of one camera share frame times; a microsecond key joins them despite float error
    return np.round(np.asarray(t, dtype=float) * 1e6).astype(np.int64)


def estimate_shake(times_s: np.ndarray, resid_mean_m: np.ndarray, resid_var_m2: np.ndarray
                   ) -> ShakeModel:
    """Method of moments on the per-frame mean residual: variance minus the noise share it
    carries, and the time constant from the lag-one autocorrelation (frames < 2 dt apart)."""
    if len(times_s) < 10:
        return ShakeModel(0.0, 1.0)
    var = float(np.var(resid_mean_m) - np.mean(resid_var_m2))
    if var <= 0:
        return ShakeModel(0.0, 1.0)
    dt = np.diff(times_s)
    step = float(np.median(dt))
    near = dt < 1.5 * step
    r = resid_mean_m - np.mean(resid_mean_m)
    cov1 = float(np.mean(r[1:][near] * r[:-1][near])) if np.any(near) else 0.0
    rho = cov1 / var
    lo, hi = SHAKE_TAU_BOUNDS_S
    tau = hi if rho >= math.exp(-step / hi) else (
        lo if rho <= math.exp(-step / lo) else -step / math.log(rho))
    return ShakeModel(math.sqrt(var), tau)


def _ar1_smooth(times_s, obs_m, obs_var_m2, model: ShakeModel) -> np.ndarray:
    """RTS smoother of a scalar AR(1) state observed with known per-frame variances."""
    n = len(times_s)
    if model.std_m <= 0 or n == 0:
        return np.zeros(n)
    q0 = model.std_m ** 2
    m_f = np.empty(n)
    p_f = np.empty(n)
    phis = np.empty(n)
    m, p = 0.0, q0
    for k in range(n):
        if k:
            phi = math.exp(-(times_s[k] - times_s[k - 1]) / model.tau_s)
            m, p = phi * m, phi * phi * p + q0 * (1.0 - phi * phi)
            phis[k] = phi
        g = p / (p + obs_var_m2[k])
        m, p = m + g * (obs_m[k] - m), (1.0 - g) * p
        m_f[k], p_f[k] = m, p
    out = np.empty(n)
    out[-1] = m_f[-1]
    for k in range(n - 2, -1, -1):
        phi = phis[k + 1]
        p_pred = phi * phi * p_f[k] + q0 * (1.0 - phi * phi)
        out[k] = m_f[k] + p_f[k] * phi / p_pred * (out[k + 1] - phi * m_f[k])
    return out


def remove_camera_shake(tracks, *, iterations: int = 2, shake: ShakeModel | None = None,
                        **robust_params) -> tuple[list[np.ndarray], ShakeModel]:
    """Estimate and subtract the displacement shared by all tracks of one camera.

    tracks: [(t_s, x_m), ...] of one camera, each in its own along-path metres (only the
    direction of the shake matters, so the tracks must be on roughly parallel paths seen
    along the same image axis, as lanes of one road are). Each round smooths every track
    with ``robust``, takes the mean residual of the inlier samples at each frame time
    (frames are joined by their timestamps), fits an AR(1) model to that mean (or uses
    ``shake``), smooths it and subtracts it from the measurements. A frame with one track
    alone still gets a (shrunk) estimate: the AR(1) prior decides how much of its residual is
    shake. Returns the corrected measurements per track and the shake model used.
    """
    meas_var = robust_params.get("meas_std_m", 0.3) ** 2
    data = [_validate(t, x, 3, "robust") for t, x in tracks]
    corr = [x.copy() for _, x in data]
    model = ShakeModel(0.0, 1.0) if shake is None else shake
    if not data:
        return corr, model
    keys = [_time_keys(t) for t, _ in data]
    uniq, inv = np.unique(np.concatenate(keys), return_inverse=True)
    parts = np.cumsum([0] + [len(k) for k in keys])
    times = uniq / 1e6
    for _ in range(max(iterations, 1)):
        resid = np.zeros(len(uniq))
        count = np.zeros(len(uniq))
        for i, (t, x) in enumerate(data):
            est = denoise_robust(t, corr[i], **robust_params)
            r = x - est.pos_m
            j = inv[parts[i]:parts[i + 1]]
            ok = est.inlier
            np.add.at(resid, j[ok], r[ok])
            np.add.at(count, j[ok], 1.0)
        seen = count > 0
        mean = resid[seen] / count[seen]
        var = meas_var / count[seen]
        if shake is None:
            model = estimate_shake(times[seen], mean, var)
        s_seen = _ar1_smooth(times[seen], mean, var, model)
        s = np.interp(times, times[seen], s_seen) if np.any(seen) else np.zeros(len(times))
        corr = [x - s[inv[parts[i]:parts[i + 1]]] for i, (_, x) in enumerate(data)]
    return corr, model


# robust_camera's process noise: with the shake taken out, the motion model can follow
# manoeuvres faster than robust's 0.2, which has to ignore the shake (the value the
# evaluation's tuning picks on its tuning seeds at 25 and 30 Hz; services/denoise/evaluate.py)
ROBUST_CAMERA_Q = 0.5


def denoise_camera(tracks, mode: str = "robust", *, shake: ShakeModel | None = None,
                   iterations: int = 2, **params) -> tuple[list[Estimate], ShakeModel]:
    """All tracks of one camera: camera shake removed (``remove_camera_shake``), then each
    track denoised with ``mode`` (default ``robust`` with q = ROBUST_CAMERA_Q: the proposed
    default offline estimator, which the evaluation calls ``robust_camera``)."""
    if mode == "robust":
        params.setdefault("q", ROBUST_CAMERA_Q)
    robust_keys = {"meas_std_m", "q", "gate", "reinit_after"}
    rp = {k: v for k, v in params.items() if k in robust_keys}
    corr, model = remove_camera_shake(tracks, iterations=iterations, shake=shake, **rp)
    ests = [denoise(t, z, mode, **params) for (t, _), z in zip(tracks, corr, strict=True)]
    return ests, model


# --------------------------------------------------------------------------------------------

MODES = {
    "paper": denoise_paper,
    "savgol": denoise_savgol,
    "wavelet": denoise_wavelet,
    "kalman_rts": denoise_kalman_rts,
    "robust": denoise_robust,
}


def denoise(t_s: np.ndarray, x_m: np.ndarray, mode: str = "robust", **params) -> Estimate:
    """Denoise one track with the named mode; params are that mode's keywords (see MODES)."""
    try:
        fn = MODES[mode]
    except KeyError:
        raise DenoiseInputError(f"unknown mode {mode!r}; choose one of {sorted(MODES)}") from None
    return fn(t_s, x_m, **params)
