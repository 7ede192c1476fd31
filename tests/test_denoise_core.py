"""The per-track denoising modes on seeded synthetic tracks with known truth.

The track is a 25 Hz vehicle at 20 m/s with a smooth +-3 m/s speed swing (peak acceleration
about 0.94 m/s^2), 0.3 m Gaussian position noise and a few 2-4 m outliers (a detection box
jumping), i.e. the roadside camera's situation the paper's section 2.2 addresses.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import pywt

from services.denoise.core import (
    DenoiseInputError,
    FixedLagSmoother,
    denoise,
)

RATE_HZ = 25.0
PERIOD_S = 20.0


def truth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = 2 * math.pi / PERIOD_S
    x = 20.0 * t - 3.0 / w * np.cos(w * t)
    v = 20.0 + 3.0 * np.sin(w * t)
    a = 3.0 * w * np.cos(w * t)
    return x, v, a


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


def make_track(seed: int = 7, duration_s: float = 40.0, n_outliers: int = 8):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / RATE_HZ)
    x, v, a = truth(t)
    z = x + rng.normal(0.0, 0.3, len(t))
    idx = rng.choice(np.arange(50, len(t) - 50), n_outliers, replace=False)
    z[idx] += rng.choice([-1.0, 1.0], n_outliers) * rng.uniform(2.0, 4.0, n_outliers)
    return t, z, x, v, a


def errors(est, x, v, a) -> tuple[float, float, float]:
    return rms(est.pos_m - x), rms(est.speed_mps - v), rms(est.accel_mps2 - a)


# ---------------------------------------------------------------- paper mode


def hand_paper(z: np.ndarray, a: float = 0.5) -> np.ndarray:
    """Independent transcription of eq. 1-4 with J = 3, db3."""
    n, big_j = len(z), 3
    ca3, cd3, cd2, cd1 = pywt.wavedec(z, "db3", level=big_j)
    sigma = np.median(np.abs(cd1)) / 0.6745
    base = sigma * np.sqrt(2 * np.log(n))
    thr = {3: base / np.sqrt(big_j), 2: base / np.log(3), 1: base / np.log(2)}

    def shrink(c, th):
        out = []
        for w in c:
            if w >= th:
                out.append(w - a * th)
            elif w <= -th:
                out.append(w + a * th)
            else:
                out.append(0.0)
        return np.array(out)

    rec = pywt.waverec([ca3, shrink(cd3, thr[3]), shrink(cd2, thr[2]), shrink(cd1, thr[1])], "db3")
    return rec[:n]


@pytest.mark.parametrize("n", [64, 101])
def test_paper_matches_hand_computation(n):
    rng = np.random.default_rng(n)
    t = np.arange(n) / RATE_HZ
    z = truth(t)[0] + rng.normal(0, 0.3, n)
    est = denoise(t, z, "paper")
    np.testing.assert_allclose(est.pos_m, hand_paper(z), rtol=0, atol=1e-9)
    assert len(est.speed_mps) == n and np.all(np.isfinite(est.accel_std_mps2))


def test_paper_reduces_noise_on_smooth_signal():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 20.0, 1.0 / RATE_HZ)
    x = truth(t)[0]
    z = x + rng.normal(0, 0.3, len(t))
    est = denoise(t, z, "paper")
    assert rms(est.pos_m - x) < 0.8 * rms(z - x)


# ---------------------------------------------------------------- accuracy on the track


def test_modes_on_track_with_outliers():
    t, z, x, v, a = make_track()
    res = {m: errors(denoise(t, z, m), x, v, a) for m in ("paper", "savgol", "kalman_rts",
                                                          "robust")}
    for m in ("kalman_rts", "robust"):
        _, ev, ea = res[m]
        assert ev < 0.5, (m, res[m])
        assert ea < 1.0, (m, res[m])
    assert res["robust"][0] < res["kalman_rts"][0], res
    # the observation: the wavelet denoiser's acceleration is unusable
    assert res["paper"][2] >= 5 * res["robust"][2], res


def test_wavelet_mode_rejects_outliers_first_and_derives_speed_by_a_local_fit():
    t, z, x, v, a = make_track()
    est = denoise(t, z, "wavelet")
    ep, ev, ea = errors(est, x, v, a)
    _, pv, pa = errors(denoise(t, z, "paper"), x, v, a)
    big = np.abs(z - x) > 2.0
    assert np.all(~est.inlier[big])  # every 2-4 m outlier caught by the Hampel filter
    assert ev < 0.5 * pv and ea < 0.1 * pa  # far from the paper's differencing
    assert np.all(np.isfinite(est.speed_std_mps)) and np.all(est.speed_std_mps > 0)


def test_robust_is_no_worse_without_outliers():
    t, z, x, v, a = make_track(seed=11, n_outliers=0)
    er = errors(denoise(t, z, "robust"), x, v, a)
    ek = errors(denoise(t, z, "kalman_rts"), x, v, a)
    assert er[1] < 0.5 and er[2] < 1.0
    assert er[0] <= 1.05 * ek[0]


def test_robust_flags_outliers_and_follows_real_jump():
    t, z, x, v, a = make_track(seed=5)
    est = denoise(t, z, "robust")
    big = np.abs(z - x) > 2.0
    assert np.all(~est.inlier[big])
    assert np.mean(est.inlier[~big]) > 0.98
    # a persistent 10 m offset (identity switch) from sample 500 on
    zj = z.copy()
    zj[500:] += 10.0
    ej = denoise(t, zj, "robust", reinit_after=5)
    assert rms(ej.pos_m[520:] - (x[520:] + 10.0)) < 0.3
    assert rms(ej.pos_m[:495] - x[:495]) < 0.3


def test_savgol_is_exact_on_polynomial():
    t = np.arange(60) / RATE_HZ
    x = 3.0 + 20.0 * t + 0.4 * t**2 - 0.1 * t**3
    est = denoise(t, x, "savgol", window=11, order=3)
    np.testing.assert_allclose(est.pos_m, x, atol=1e-8)
    np.testing.assert_allclose(est.speed_mps, 20.0 + 0.8 * t - 0.3 * t**2, atol=1e-6)
    np.testing.assert_allclose(est.accel_mps2, 0.8 - 0.6 * t, atol=1e-4)


def test_estimate_is_frozen_and_read_only():
    t, z, *_ = make_track(duration_s=4.0, n_outliers=0)
    est = denoise(t, z, "kalman_rts")
    with pytest.raises(dataclasses.FrozenInstanceError):
        est.pos_m = est.pos_m  # type: ignore[misc]
    with pytest.raises(ValueError):
        est.pos_m[0] = 0.0


# ---------------------------------------------------------------- timing


@pytest.mark.parametrize("mode", ["kalman_rts", "robust"])
def test_non_uniform_time_and_dropout_gap(mode):
    rng = np.random.default_rng(21)
    t = np.arange(0.0, 30.0, 1.0 / RATE_HZ) + rng.uniform(-0.008, 0.008, 750)
    keep = ~((t > 12.0) & (t < 13.0))  # 1 s dropout
    t = t[keep]
    x, v, a = truth(t)
    z = x + rng.normal(0, 0.3, len(t))
    est = denoise(t, z, mode)
    for arr in dataclasses.astuple(est):
        assert np.all(np.isfinite(arr))
    _, ev, ea = errors(est, x, v, a)
    assert ev < 0.5 and ea < 1.0
    edge = np.flatnonzero(np.diff(t) > 0.5)[0]
    assert est.pos_std_m[edge] > np.median(est.pos_std_m)
    assert est.pos_std_m[edge + 1] > np.median(est.pos_std_m)
    # inside the gap: estimates stay finite and near truth, the std grows towards its middle
    tg = np.linspace(t[edge], t[edge + 1], 11)
    eg = denoise(t, z, mode, t_eval_s=tg)
    np.testing.assert_allclose(eg.t_s, tg)
    np.testing.assert_allclose(eg.pos_m[[0, -1]], est.pos_m[[edge, edge + 1]], atol=1e-9)
    np.testing.assert_allclose(eg.speed_std_mps[[0, -1]], est.speed_std_mps[[edge, edge + 1]],
                               atol=1e-9)
    assert np.all(np.isfinite(eg.pos_std_m))
    # (with q = 0.5 m^2/s^5 one second of white jerk is a small uncertainty: a modest growth)
    assert eg.pos_std_m[5] > 1.1 * max(eg.pos_std_m[0], eg.pos_std_m[-1])
    # speed is best fixed mid-gap by the chord across it, so it need not peak there
    assert np.all(eg.speed_std_mps > np.median(est.speed_std_mps))
    assert np.all(np.diff(eg.pos_std_m[:6]) > 0) and np.all(np.diff(eg.pos_std_m[5:]) < 0)
    xg, vg, _ = truth(tg)
    assert np.max(np.abs(eg.pos_m - xg)) < 4 * np.max(eg.pos_std_m)
    assert rms(eg.speed_mps - vg) < 0.5
    assert not eg.inlier[5] and eg.inlier[0]


def reference_rts(t, z, q=0.5, r=0.3, sv=30.0, sa=3.0):
    """Textbook CA Kalman + RTS written out again; NaN in z is a predict-only step."""
    n = len(t)
    mf, pf = np.zeros((n, 3)), np.zeros((n, 3, 3))
    mp, pp, fs = np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros((n, 3, 3))
    for k in range(n):
        if k == 0:
            m, p, f = np.array([z[0], 0.0, 0.0]), np.diag([r * r, sv * sv, sa * sa]), np.eye(3)
            mp[0], pp[0] = m, p
        else:
            d = t[k] - t[k - 1]
            f = np.array([[1, d, d * d / 2], [0, 1, d], [0, 0, 1]])
            qm = q * np.array([[d**5 / 20, d**4 / 8, d**3 / 6], [d**4 / 8, d**3 / 3, d**2 / 2],
                               [d**3 / 6, d**2 / 2, d]])
            m, p = f @ mf[k - 1], f @ pf[k - 1] @ f.T + qm
            mp[k], pp[k] = m, p
            if not np.isnan(z[k]):
                gain = p[:, 0] / (p[0, 0] + r * r)
                m, p = m + gain * (z[k] - m[0]), p - np.outer(gain, p[0])
        mf[k], pf[k], fs[k] = m, p, f
    ms, ps = mf.copy(), pf.copy()
    for k in range(n - 2, -1, -1):
        g = pf[k] @ fs[k + 1].T @ np.linalg.inv(pp[k + 1])
        ms[k] = mf[k] + g @ (ms[k + 1] - mp[k + 1])
        ps[k] = pf[k] + g @ (ps[k + 1] - pp[k + 1]) @ g.T
    return ms, np.sqrt(np.einsum("kii->ki", ps))


def test_kalman_rts_and_t_eval_match_reference():
    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.02, 0.06, 200))
    t[100:] += 1.0  # a dropout
    z = truth(t)[0] + rng.normal(0, 0.3, len(t))
    tg = np.linspace(t[99], t[100], 7)[1:-1]
    ta = np.sort(np.r_[t, tg])
    za = np.full(len(ta), np.nan)
    za[np.isin(ta, t)] = z
    ms, sd = reference_rts(ta, za)
    on = np.isin(ta, t)
    est = denoise(t, z, "kalman_rts")
    got = np.c_[est.pos_m, est.speed_mps, est.accel_mps2]
    np.testing.assert_allclose(got, ms[on], atol=1e-8)
    np.testing.assert_allclose(est.speed_std_mps, sd[on, 1], atol=1e-10)
    eg = denoise(t, z, "kalman_rts", t_eval_s=tg)
    np.testing.assert_allclose(np.c_[eg.pos_m, eg.speed_mps], ms[~on, :2], atol=1e-8)
    np.testing.assert_allclose(np.c_[eg.pos_std_m, eg.accel_std_mps2], sd[~on][:, [0, 2]],
                               atol=1e-10)


def test_t_eval_on_samples_equals_default_output():
    t, z, *_ = make_track(seed=2, duration_s=6.0)
    a = denoise(t, z, "robust")
    b = denoise(t, z, "robust", t_eval_s=t)
    for f in ("pos_m", "speed_mps", "accel_mps2", "pos_std_m", "speed_std_mps", "inlier"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-12)
    with pytest.raises(DenoiseInputError, match=r"t_eval_s\[0\]"):
        denoise(t, z, "robust", t_eval_s=[t[0] - 1.0])


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("t", "x", "mode", "match"),
    [
        ([0.0, 0.04, 0.08, 0.12], [0.0, np.nan, 1.0, 2.0], "robust", r"x_m\[1\]"),
        ([0.0, 0.04, np.inf, 0.12], [0.0, 1.0, 1.0, 2.0], "kalman_rts", r"t_s\[2\]"),
        ([0.0, 0.04, 0.03, 0.12], [0.0, 1.0, 1.0, 2.0], "robust", r"t_s\[2\]"),
        ([0.0, 0.04, 0.04, 0.12], [0.0, 1.0, 1.0, 2.0], "robust", r"t_s\[2\]"),
        ([0.0, 0.04, 0.08], [0.0, 1.0], "robust", "length mismatch"),
        (list(np.arange(30) * 0.04), list(np.arange(30.0)), "paper", "at least 40"),
        (list(np.arange(10) * 0.04), list(np.arange(10.0)), "savgol", "at least 25"),
        ([0.0, 0.04], [0.0, 1.0], "kalman_rts", "at least 3"),
        ([0.0, 0.04, 0.08], [0.0, 1.0, 2.0], "nope", "unknown mode"),
    ],
)
def test_bad_input(t, x, mode, match):
    with pytest.raises(DenoiseInputError, match=match):
        denoise(np.array(t), np.array(x), mode)


def test_denoise_input_error_is_value_error():
    assert issubclass(DenoiseInputError, ValueError)


# ---------------------------------------------------------------- streaming


def test_fixed_lag_matches_offline_robust():
    t, z, x, v, a = make_track(seed=9)
    offline = denoise(t, z, "robust")
    fl = FixedLagSmoother(0.5)
    out = []
    for ti, zi in zip(t, z, strict=True):
        s = fl.update(ti, zi)
        if s is not None:
            out.append(s)
            assert ti - 0.5 - 1.01 / RATE_HZ < s.t_s <= ti - 0.5 + 1e-9
    ts = np.array([s.t_s for s in out])
    assert np.all(np.diff(ts) > 0) and len(out) > len(t) - 0.6 * RATE_HZ - 2
    i = np.searchsorted(t, ts)
    warm = ts > 2.0
    sp = np.array([s.speed_mps for s in out])
    pos = np.array([s.pos_m for s in out])
    assert rms(sp[warm] - offline.speed_mps[i][warm]) < 0.3
    assert rms(pos[warm] - offline.pos_m[i][warm]) < 0.2
    assert rms(sp[warm] - v[i][warm]) < 0.5
    assert len(fl._nodes) <= 0.5 * RATE_HZ + 3  # bounded memory


def test_fixed_lag_rejects_bad_updates():
    fl = FixedLagSmoother(0.5)
    fl.update(1.0, 0.0)
    with pytest.raises(DenoiseInputError, match="previous"):
        fl.update(1.0, 1.0)
    with pytest.raises(DenoiseInputError, match="finite"):
        fl.update(2.0, float("nan"))
