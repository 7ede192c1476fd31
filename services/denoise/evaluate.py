"""Evaluation of the denoising modes on synthetic, drone and raw pixel-box tracks (issue 4.3).

The question is which mode guidance should consume: the paper's wavelet denoiser reproduces
positions well but its differentiated speed and acceleration are noise, so every mode is scored
on speed and acceleration (against truth where it exists) and on physical plausibility where it
does not (jerk sign changes per Punzo et al., accelerations beyond +5 / -6 m/s^2, agreement of
integrated speed with travelled distance). The streaming smoother is timed because it runs per
camera frame in the live service.

Run: ``python -m services.denoise.evaluate --seeds 20`` (writes out/eval/denoise/).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.denoise.core import (
    ROBUST_CAMERA_Q,
    ROBUST_Q,
    DenoiseInputError,
    FixedLagSmoother,
    denoise,
    denoise_camera,
)
from services.denoise.streaming import GATE as STREAM_GATE
from services.denoise.streaming import HUBER as STREAM_HUBER
from services.denoise.streaming import StreamSmoother

REPO = Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data" / "trajectories"
DRONE_CSV = DATA / "interaction_DR_USA_Intersection_EP0_tracks_000.csv"
HIGHSIM_CSV = DATA / "highsim_raw_pixel_boxes.csv"

MODES = ("paper", "savgol", "wavelet", "kalman_rts", "robust", "robust_camera",
         "robust-fixedlag",
         "robust-streaming", "robust-filter")
CAMERA_MODES = ("robust_camera",)  # modes that take all tracks of one camera at once
STREAM_LAG_S = 0.5  # robust-streaming and robust-fixedlag
STREAM_BLOCK_S = 0.5  # robust-streaming: emitted lag is 0.5 to 1.0 s
LAG_S = {"robust-fixedlag": "0.5", "robust-streaming": "0.5-1.0", "robust-filter": "0"}
RATES_HZ = (10.0, 25.0, 30.0)
ACC_MAX, DEC_MAX = 5.0, -6.0  # m/s^2, plausibility bounds
JERK_DEADBAND = 1e-3  # m/s^3: smaller jerk has no sign (float noise on a constant acceleration)
HIGHSIM_FPS = 30.0
CAR_LENGTH_M = 4.5  # assumed typical box length, for the pixel-to-metre scale
TUNE_SEED0 = 10_000  # tuning seeds start here; evaluation seeds are 0..N-1
SAVGOL_WINDOWS_S = (0.6, 1.0, 1.4, 2.0, 3.0, 4.0)
KALMAN_QS = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
CAMERA_QS = (0.2, 0.5, 1.0)  # robust_camera: three passes per track, so a smaller grid


class EvalDataError(RuntimeError):
    """A data file that is missing or unreadable; the message names the file."""


@dataclass
class Track:
    """One 1-D track; truth arrays are None where the data have no truth (raw pixel boxes)."""

    name: str
    t: np.ndarray
    z: np.ndarray  # measured position (m)
    pos: np.ndarray | None = None
    speed: np.ndarray | None = None
    accel: np.ndarray | None = None


@dataclass
class Result:
    """Per-track metric inputs of one mode, pooled later so RMSEs weight samples, not tracks."""

    sq: dict = field(default_factory=lambda: {"pos": [], "speed": [], "accel": []})
    max_jerk: list = field(default_factory=list)
    windows: list = field(default_factory=lambda: [0, 0])  # [flagged, total]
    acc_hi: list = field(default_factory=lambda: [0, 0])  # [above +5, total]
    acc_lo: list = field(default_factory=lambda: [0, 0])
    consistency: list = field(default_factory=list)
    cpu_us: list = field(default_factory=list)


# --------------------------------------------------------------------------------------------
# synthetic tracks


def _truth_profile(rng: np.random.Generator, duration_s: float):
    """Smooth speed profile: raised-cosine acceleration pulses (C1 acceleration, finite jerk).

    Drawn until the speed stays above 3 m/s, so braking never reverses the vehicle.
    """
    fine = np.arange(0.0, duration_s + 1e-9, 1e-3)
    while True:
        v0 = rng.uniform(15.0, 28.0)
        acc = np.zeros_like(fine)
        jerk = np.zeros_like(fine)
        start = rng.uniform(1.0, 4.0)
        while start < duration_s - 2.0:
            d = rng.uniform(2.0, 6.0)
            amp = rng.uniform(0.8, 2.5) if rng.random() < 0.5 else -rng.uniform(1.0, 4.5)
            m = (fine >= start) & (fine <= start + d)
            ph = 2 * math.pi * (fine[m] - start) / d
            acc[m] += amp * 0.5 * (1 - np.cos(ph))
            jerk[m] += amp * 0.5 * np.sin(ph) * 2 * math.pi / d
            start += d + rng.uniform(0.5, 4.0)
        v = v0 + np.concatenate([[0.0], np.cumsum(0.5 * (acc[1:] + acc[:-1]) * 1e-3)])
        if v.min() > 3.0:
            x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 1e-3)])
            return fine, x, v, acc, jerk


def camera_shake(rng: np.random.Generator, n: int, rate_hz: float, std_m: float = 0.2,
                 tau_s: float = 0.3) -> np.ndarray:
    """AR(1) pole sway, one series per camera, added to every track of that camera."""
    phi = math.exp(-1.0 / (rate_hz * tau_s))
    e = rng.normal(0.0, std_m * math.sqrt(1 - phi * phi), n)
    out = np.empty(n)
    out[0] = rng.normal(0.0, std_m)
    for k in range(1, n):
        out[k] = phi * out[k - 1] + e[k]
    return out


def synthetic_camera(seed: int, rate_hz: float, n_tracks: int = 3, duration_s: float = 40.0,
                     shake_std_m: float = 0.2) -> list[Track]:
    """Tracks of one camera: truth + 0.3 m noise + shared shake + 2-4 m outliers + dropouts.

    shake_std_m = 0 leaves the per-track noise only (the same random draws otherwise).
    """
    rng = np.random.default_rng([seed, int(rate_hz)])
    n = int(duration_s * rate_hz) + 1
    t = np.arange(n) / rate_hz
    shake = camera_shake(rng, n, rate_hz, std_m=shake_std_m)
    tracks = []
    for i in range(n_tracks):
        fine, x, v, a, _ = _truth_profile(rng, duration_s)
        pos, spd, acc = (np.interp(t, fine, y) for y in (x, v, a))
        z = pos + rng.normal(0.0, 0.3, n) + shake
        k_out = rng.choice(np.arange(5, n), size=int(rng.integers(2, 5)), replace=False)
        z[k_out] += rng.uniform(2.0, 4.0, len(k_out)) * rng.choice([-1.0, 1.0], len(k_out))
        keep = np.ones(n, dtype=bool)
        for _ in range(int(rng.integers(1, 3))):
            t0 = rng.uniform(2.0, duration_s - 3.0)
            keep &= ~((t >= t0) & (t < t0 + rng.uniform(0.5, 1.0)))
        tracks.append(Track(f"synth{rate_hz:g}Hz-s{seed}-c{i}", t[keep], z[keep], pos[keep],
                            spd[keep], acc[keep]))
    return tracks


# --------------------------------------------------------------------------------------------
# real data


def _read_rows(path: Path, required: list[str]) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise EvalDataError(f"data file not found: {path}")
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in required if c not in (reader.fieldnames or [])]
            if missing:
                raise EvalDataError(f"{path}: missing column(s) {missing}")
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise EvalDataError(f"{path}: cannot read: {e}") from None
    if not rows:
        raise EvalDataError(f"{path}: no data rows")
    return rows


def _float(path: Path, row_no: int, row: dict, col: str) -> float:
    try:
        v = float(row[col])
    except (TypeError, ValueError):
        raise EvalDataError(f"{path}: row {row_no}: column {col!r} is not a number: "
                            f"{row[col]!r}") from None
    if not math.isfinite(v):
        raise EvalDataError(f"{path}: row {row_no}: column {col!r} is not finite")
    return v


def load_drone(path: Path = DRONE_CSV, min_samples: int = 50) -> list[Track]:
    """Drone tracks as truth: arc length of the x/y path and the recorded |(vx, vy)|.

    Acceleration truth is the central difference of that speed: the dataset is itself smoothed,
    so this is a reference, not ground truth. Tracks shorter than min_samples are skipped
    because the paper and savgol modes need that many samples.
    """
    cols = ["track_id", "timestamp_ms", "x", "y", "vx", "vy"]
    rows = _read_rows(path, cols)
    by_id: dict[str, list] = {}
    for i, r in enumerate(rows, start=2):
        by_id.setdefault(r["track_id"], []).append([_float(path, i, r, c) for c in cols[1:]])
    tracks = []
    for tid, recs in by_id.items():
        a = np.array(sorted(recs))
        if len(a) < min_samples:
            continue
        t = (a[:, 0] - a[0, 0]) / 1000.0
        if np.any(np.diff(t) <= 0):
            raise EvalDataError(f"{path}: track {tid}: timestamps not strictly increasing")
        s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(a[:, 1]), np.diff(a[:, 2])))])
        v = np.hypot(a[:, 3], a[:, 4])
        tracks.append(Track(f"drone-{tid}", t, s.copy(), s, v, np.gradient(v, t)))
    if not tracks:
        raise EvalDataError(f"{path}: no track with at least {min_samples} samples")
    return tracks


def segment_frames(ids: list[str]) -> np.ndarray:
    """Frame index per row: a new frame starts when a vehicle ID repeats within the frame."""
    frames = np.empty(len(ids), dtype=int)
    seen: set[str] = set()
    frame = 0
    for i, vid in enumerate(ids):
        if vid in seen:
            frame += 1
            seen = set()
        seen.add(vid)
        frames[i] = frame
    return frames


def load_highsim(path: Path = HIGHSIM_CSV, fps: float = HIGHSIM_FPS,
                 min_samples: int = 60) -> tuple[list[Track], dict]:
    """Raw helicopter boxes as 1-D tracks in metres under an assumed perspective scale.

    Box length shrinks with image y (oblique view), so one constant m/px would fake a steady
    deceleration; the scale is CAR_LENGTH_M over a line of box length against pixel y, fitted
    to the median box length of ten y bins (medians, so trucks do not inflate the car scale).
    Position is the path length of the pixel centres times that scale; lateral pixel noise
    makes a path length grow, so distances are biased slightly high.
    """
    cols = ["vehicle ID", "pixel location x", "pixel location y", "Pixel length"]
    rows = _read_rows(path, cols)
    ids = [r["vehicle ID"].strip() for r in rows]
    frames = segment_frames(ids)
    xy = np.array([[_float(path, i, r, c) for c in cols[1:]] for i, r in
                   enumerate(rows, start=2)])
    lo, hi = xy[:, 1].min(), xy[:, 1].max()
    edges = np.linspace(lo, hi, 11)
    centres, medians = [], []
    for e0, e1 in zip(edges[:-1], edges[1:], strict=True):
        m = (xy[:, 1] >= e0) & (xy[:, 1] <= e1)
        if np.count_nonzero(m) >= 20:
            centres.append(0.5 * (e0 + e1))
            medians.append(float(np.median(xy[m, 2])))
    if len(centres) >= 2:
        b, a0 = np.polyfit(centres, medians, 1)
    else:
        b, a0 = 0.0, float(np.median(xy[:, 2]))
    if min(a0 + b * lo, a0 + b * hi) <= 0:
        b, a0 = 0.0, float(np.median(xy[:, 2]))
    info = {"n_rows": len(rows), "n_frames": int(frames[-1]) + 1, "fps": fps,
            "box_length_px_fit": [float(a0), float(b)], "car_length_m": CAR_LENGTH_M}
    tracks = []
    order = np.argsort(np.array(ids), kind="stable")
    ids_arr = np.array(ids)[order]
    splits = np.flatnonzero(ids_arr[1:] != ids_arr[:-1]) + 1
    for grp in np.split(order, splits):
        if len(grp) < min_samples:
            continue
        f = frames[grp]
        p = xy[grp]
        ymid = 0.5 * (p[1:, 1] + p[:-1, 1])
        scale = CAR_LENGTH_M / (a0 + b * ymid)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))
                                             * scale)])
        tracks.append(Track(f"highsim-{ids[grp[0]]}", f / fps, s))
    if not tracks:
        raise EvalDataError(f"{path}: no vehicle with at least {min_samples} boxes")
    steps = np.concatenate([np.diff(tr.z) for tr in tracks])
    info["zero_step_share"] = float(np.mean(steps == 0.0))  # repeated boxes: frozen frames
    return tracks, info


def add_camera_noise(tracks: list[Track], seed: int, rate_hz: float) -> list[Track]:
    """Noise on the drone tracks as one camera: shake indexed by the shared time base."""
    rng = np.random.default_rng([seed, 7])
    t_max = max(float(tr.t[-1]) for tr in tracks)
    n = int(round(t_max * rate_hz)) + 1
    out = []
    for tr in tracks:
        shake = camera_shake(rng, n, rate_hz)
        k = np.clip(np.round(tr.t * rate_hz).astype(int), 0, n - 1)
        z = tr.pos + rng.normal(0.0, 0.3, len(tr.t)) + shake[k]
        k_out = rng.choice(np.arange(5, len(z)), size=int(rng.integers(2, 5)), replace=False)
        z[k_out] += rng.uniform(2.0, 4.0, len(k_out)) * rng.choice([-1.0, 1.0], len(k_out))
        keep = np.ones(len(z), dtype=bool)
        if tr.t[-1] > 6.0:
            t0 = rng.uniform(2.0, tr.t[-1] - 3.0)
            keep &= ~((tr.t >= t0) & (tr.t < t0 + rng.uniform(0.5, 1.0)))
        out.append(Track(tr.name, tr.t[keep], z[keep], tr.pos[keep], tr.speed[keep],
                         tr.accel[keep]))
    return out


# --------------------------------------------------------------------------------------------
# running and scoring


def run_mode(track: Track, mode: str, params: dict):
    """(index into the track's samples, pos, speed, accel, CPU µs per sample or update)."""
    if mode in LAG_S:
        outs = []
        c0 = time.process_time()
        if mode == "robust-fixedlag":
            fl = FixedLagSmoother(lag_s=STREAM_LAG_S)
            for ti, zi in zip(track.t, track.z, strict=True):
                o = fl.update(float(ti), float(zi))
                if o is not None:
                    outs.append((o.t_s, o.pos_m, o.speed_mps, o.accel_mps2))
        else:
            sm = StreamSmoother(STREAM_LAG_S, STREAM_BLOCK_S)
            for ti, zi in zip(track.t, track.z, strict=True):
                emitted = sm.update(float(ti), float(zi))
                if mode == "robust-filter":
                    o = sm.current()
                    outs.append((o.t_s, o.pos_m, o.speed_mps, o.accel_mps2))
                else:
                    outs.extend((o.t_s, o.pos_m, o.speed_mps, o.accel_mps2) for o in emitted)
        cpu = (time.process_time() - c0) / len(track.t) * 1e6
        a = np.array(outs).reshape(-1, 4)
        idx = np.searchsorted(track.t, a[:, 0])
        return idx, a[:, 1], a[:, 2], a[:, 3], cpu
    c0 = time.process_time()
    est = denoise(track.t, track.z, mode, **params.get(mode, {}))
    cpu = (time.process_time() - c0) / len(track.t) * 1e6
    return np.arange(len(track.t)), est.pos_m, est.speed_mps, est.accel_mps2, cpu


def jerk_windows(t: np.ndarray, jerk: np.ndarray) -> tuple[int, int]:
    """(windows with more than one jerk sign change, windows) over consecutive 1-s windows.

    Only whole windows count: the track's last partial second is dropped, since a fraction
    of a window is not Punzo et al.'s 1-s test (a window with a dropout still counts).
    """
    flagged = total = 0
    w = np.floor(t - t[0]).astype(int)
    for k in np.unique(w):
        if t[0] + k + 1.0 > t[-1] + 1e-9:
            continue
        j = jerk[w == k]
        if len(j) < 3:
            continue
        s = np.sign(j[np.abs(j) > JERK_DEADBAND])
        total += 1
        flagged += int(np.count_nonzero(s[1:] != s[:-1]) > 1)
    return flagged, total


def score(res: Result, track: Track, idx, pos, speed, accel, cpu: float) -> None:
    t = track.t[idx]
    if len(t) < 3:
        return
    if track.pos is not None:
        res.sq["pos"].append((pos - track.pos[idx]) ** 2)
        res.sq["speed"].append((speed - track.speed[idx]) ** 2)
        res.sq["accel"].append((accel - track.accel[idx]) ** 2)
    jerk = np.gradient(accel, t)
    res.max_jerk.append(float(np.max(np.abs(jerk))))
    f, n = jerk_windows(t, jerk)
    res.windows[0] += f
    res.windows[1] += n
    res.acc_hi[0] += int(np.count_nonzero(accel > ACC_MAX))
    res.acc_lo[0] += int(np.count_nonzero(accel < DEC_MAX))
    res.acc_hi[1] += len(accel)
    res.acc_lo[1] += len(accel)
    dist = float(pos[-1] - pos[0])
    if abs(dist) >= 10.0:
        dv = float(np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t)))
        res.consistency.append(abs(dv - dist) / abs(dist))
    res.cpu_us.append(cpu)


def summarise(res: Result, mode: str) -> dict:
    def rmse(k):
        return float(np.sqrt(np.mean(np.concatenate(res.sq[k])))) if res.sq[k] else None

    def share(p):
        return 100.0 * p[0] / p[1] if p[1] else None

    return {
        "pos_rmse_m": rmse("pos"), "speed_rmse_mps": rmse("speed"),
        "accel_rmse_mps2": rmse("accel"),
        "max_jerk_mps3_median": float(np.median(res.max_jerk)) if res.max_jerk else None,
        "jerk_windows_pct": share(res.windows), "acc_above_5_pct": share(res.acc_hi),
        "acc_below_-6_pct": share(res.acc_lo),
        "consistency_rel_median": (float(np.median(res.consistency)) if res.consistency
                                   else None),
        "lag_s": LAG_S.get(mode, "offline"),
        "cpu_us_median": float(np.median(res.cpu_us)) if res.cpu_us else None,
        "n_tracks": len(res.max_jerk),
    }


def run_camera_mode(tracks: list[Track], mode: str, params: dict):
    """A camera mode over all tracks of one camera: [(idx, pos, speed, accel)], CPU µs/sample."""
    c0 = time.process_time()
    ests, _ = denoise_camera([(tr.t, tr.z) for tr in tracks], **params.get(mode, {}))
    cpu = (time.process_time() - c0) / sum(len(tr.t) for tr in tracks) * 1e6
    return [(np.arange(len(tr.t)), e.pos_m, e.speed_mps, e.accel_mps2)
            for tr, e in zip(tracks, ests, strict=True)], cpu


def evaluate_tracks(cameras: list[list[Track]], params: dict, modes=MODES,
                    truth_row: bool = True):
    """Metrics per mode over the tracks of each camera (camera modes see a camera's tracks
    together); with truth, a 'truth' row shows the plausibility floor."""
    need = max(40, params.get("savgol", {}).get("window", 25))  # paper needs 40 (db3, J=3)
    results = {m: Result() for m in modes}
    tr_res = Result()
    for cam in cameras:
        tracks = [tr for tr in cam if len(tr.t) >= need]
        if not tracks:
            continue
        for m in modes:
            if m in CAMERA_MODES:
                outs, cpu = run_camera_mode(tracks, m, params)
                for tr, o in zip(tracks, outs, strict=True):
                    score(results[m], tr, *o, cpu)
            else:
                for tr in tracks:
                    score(results[m], tr, *run_mode(tr, m, params))
        for tr in tracks:
            if truth_row and tr.pos is not None:
                score(tr_res, tr, np.arange(len(tr.t)), tr.pos, tr.speed, tr.accel,
                      float("nan"))
    out = {m: summarise(r, m) for m, r in results.items()}
    if truth_row and tr_res.max_jerk:
        s = summarise(tr_res, "truth")
        s["lag_s"], s["cpu_us_median"] = "-", None
        out = {"truth": s, **out}
    return out


def tune(rate_hz: float, seeds: list[int], n_tracks: int) -> dict:
    """Anchor and robust_camera parameters with the best pooled speed RMSE on tuning seeds
    (never the evaluation seeds)."""
    cams = [synthetic_camera(TUNE_SEED0 + s, rate_hz, n_tracks) for s in seeds]
    tracks = [tr for cam in cams for tr in cam]

    def speed_rmse(mode, p):
        sq = [(denoise(tr.t, tr.z, mode, **p).speed_mps - tr.speed) ** 2 for tr in tracks]
        return float(np.sqrt(np.mean(np.concatenate(sq))))

    def camera_speed_rmse(q):
        sq = []
        for cam in cams:
            ests, _ = denoise_camera([(tr.t, tr.z) for tr in cam], q=q)
            sq += [(e.speed_mps - tr.speed) ** 2 for tr, e in zip(cam, ests, strict=True)]
        return float(np.sqrt(np.mean(np.concatenate(sq))))

    sg = [dict(window=max(5, int(round(w * rate_hz)) | 1), order=o)
          for w in SAVGOL_WINDOWS_S for o in (2, 3)]
    best_sg = min(sg, key=lambda p: speed_rmse("savgol", p))
    best_q = min(KALMAN_QS, key=lambda q: speed_rmse("kalman_rts", {"q": q}))
    best_cam_q = min(CAMERA_QS, key=camera_speed_rmse)
    return {"savgol": best_sg, "kalman_rts": {"q": best_q}, "robust_camera": {"q": best_cam_q}}


# --------------------------------------------------------------------------------------------
# output


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, str):
        return v
    if v == 0:
        return "0"
    if abs(v) >= 1000:
        return f"{v:.0f}"
    return f"{v:.3g}"


COLUMNS = [("pos_rmse_m", "pos RMSE m"), ("speed_rmse_mps", "speed RMSE m/s"),
           ("accel_rmse_mps2", "acc RMSE m/s²"), ("max_jerk_mps3_median", "max abs jerk m/s³"),
           ("jerk_windows_pct", "1-s windows >1 jerk sign change %"),
           ("acc_above_5_pct", "a > +5 %"), ("acc_below_-6_pct", "a < -6 %"),
           ("consistency_rel_median", "∫v vs Δx rel. err"), ("lag_s", "lag s"),
           ("cpu_us_median", "CPU µs/update"), ("n_tracks", "tracks")]


def markdown_table(metrics: dict, header: str) -> str:
    lines = [header, "", "| data | mode | " + " | ".join(c[1] for c in COLUMNS) + " |",
             "|" + "---|" * (len(COLUMNS) + 2)]
    for ds, modes in metrics.items():
        for m, s in modes.items():
            lines.append(f"| {ds} | {m} | " + " | ".join(_fmt(s[k]) for k, _ in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


PLOT_MODES = ("paper", "savgol", "kalman_rts", "robust_camera", "robust-streaming")


def plot_track(camera: list[Track], params: dict, path: Path) -> None:
    """The camera's first track, raw against the anchors and the proposed offline and streaming
    estimators, like the paper's figures 7-8; position as residual to truth."""
    track = camera[0]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    t = track.t
    raw_v = np.gradient(track.z, t)
    raw_a = np.gradient(raw_v, t)
    ax[0].plot(t, track.z - track.pos, ".", color="0.6", ms=2, label="raw")
    ax[1].plot(t, raw_v, color="0.8", lw=0.6, label="raw (differenced)")
    ax[2].plot(t, raw_a, color="0.8", lw=0.6, label="raw (differenced)")
    for m in PLOT_MODES:
        if m in CAMERA_MODES:
            (idx, pos, v, a), _ = run_camera_mode(camera, m, params)[0][0], None
        else:
            idx, pos, v, a, _ = run_mode(track, m, params)
        tt = t[idx]
        ax[0].plot(tt, pos - track.pos[idx], lw=1, label=m)
        ax[1].plot(tt, v, lw=1, label=m)
        ax[2].plot(tt, a, lw=1, label=m)
    ax[1].plot(t, track.speed, "k--", lw=1.2, label="truth")
    ax[2].plot(t, track.accel, "k--", lw=1.2, label="truth")
    ax[0].set_ylim(-4.5, 4.5)
    ax[1].set_ylim(track.speed.min() - 5, track.speed.max() + 5)
    ax[2].set_ylim(-10, 10)
    ax[0].set_ylabel("position − truth (m)")
    ax[1].set_ylabel("speed (m/s)")
    ax[2].set_ylabel("acceleration (m/s²)")
    ax[2].set_xlabel("time (s)")
    ax[0].set_title(f"{track.name}: raw against each mode")
    ax[0].legend(ncol=6, fontsize=7, loc="upper right")
    ax[1].legend(ncol=4, fontsize=7, loc="upper right")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(n_seeds: int = 20, out: Path = Path("out/eval/denoise"), quick: bool = False,
        drone_csv: Path = DRONE_CSV, highsim_csv: Path = HIGHSIM_CSV,
        log=print) -> dict:
    """The whole evaluation; returns {'metrics', 'params', 'table', ...} and writes out/."""
    out = Path(out)
    n_tracks = 1 if quick else 3
    n_tune = 1 if quick else 3
    duration = 15.0 if quick else 40.0
    # read the real data first, so a bad file fails before minutes of synthetic work
    drone = load_drone(drone_csv)
    highsim, hs_info = load_highsim(highsim_csv)
    if quick:
        drone, highsim = drone[:3], highsim[:3]
    params = {}
    metrics: dict = {}
    for rate in RATES_HZ:
        params[rate] = tune(rate, list(range(n_tune)), n_tracks)
        cams = [synthetic_camera(s, rate, n_tracks, duration) for s in range(n_seeds)]
        metrics[f"synthetic {rate:g} Hz"] = evaluate_tracks(cams, params[rate])
        log(f"synthetic {rate:g} Hz done ({n_seeds * n_tracks} tracks, params {params[rate]})")
    noisy = add_camera_noise(drone, 0, 10.0)
    metrics["drone 10 Hz + noise"] = evaluate_tracks([noisy], params[10.0])
    log(f"drone done ({len(noisy)} tracks)")
    metrics["HIGH-SIM raw boxes 30 fps"] = evaluate_tracks([highsim], params[30.0],
                                                          truth_row=False)
    log(f"HIGH-SIM done ({len(highsim)} tracks, {hs_info['n_frames']} frames)")
    header = (f"Seeds 0..{n_seeds - 1} (evaluation), {n_tracks} tracks per camera. Anchors "
              f"tuned on separate synthetic seeds {TUNE_SEED0}..{TUNE_SEED0 + n_tune - 1} "
              "(best speed RMSE on a small grid, per rate): "
              + "; ".join(f"{r:g} Hz savgol window {p['savgol']['window']} order "
                          f"{p['savgol']['order']}, kalman_rts q {p['kalman_rts']['q']}, "
                          f"robust_camera q {p['robust_camera']['q']}"
                          for r, p in params.items())
              + f". robust and the streaming rows use their defaults (q {ROBUST_Q:g}; robust "
              f"and robust-fixedlag gate 16, the two streaming-smoother rows Huber "
              f"{STREAM_HUBER:g} sigma and gate {STREAM_GATE:g}; robust_camera's own default is "
              f"q {ROBUST_CAMERA_Q:g}). "
              "Drone runs "
              "with the 10 Hz parameters, HIGH-SIM with the 30 Hz ones (positions in m under "
              f"an assumed scale: {CAR_LENGTH_M} m per fitted box length). RMSEs pooled over "
              "samples; max |jerk|, consistency and CPU are medians over tracks.")
    table = markdown_table(metrics, header)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table)
    payload = {"metrics": metrics, "params": {f"{r:g}": p for r, p in params.items()},
               "highsim": hs_info, "seeds": n_seeds, "quick": quick}
    (out / "metrics.json").write_text(json.dumps(payload, indent=2))
    plot_path = out / "track_25hz.png"
    plot_track(synthetic_camera(0, 25.0, n_tracks, duration), params[25.0], plot_path)
    return {**payload, "table": table, "plot": str(plot_path)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rampguide eval denoise",
                                 description="Evaluate the denoising modes (issue 4.3).")
    ap.add_argument("--seeds", type=int, default=20, help="evaluation seeds (default 20)")
    ap.add_argument("--out", type=Path, default=Path("out/eval/denoise"))
    ap.add_argument("--quick", action="store_true", help="few seeds and tracks (tests)")
    ap.add_argument("--drone-csv", type=Path, default=DRONE_CSV)
    ap.add_argument("--highsim-csv", type=Path, default=HIGHSIM_CSV)
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    seeds = min(args.seeds, 2) if args.quick else args.seeds
    t0 = time.perf_counter()
    try:
        res = run(seeds, args.out, args.quick, args.drone_csv, args.highsim_csv,
                  log=lambda s: print(s, file=sys.stderr))
    except (EvalDataError, DenoiseInputError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(res["table"])
    print(f"wrote {args.out}/table.md, metrics.json, {Path(res['plot']).name} "
          f"in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
