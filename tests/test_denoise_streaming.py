"""The streaming robust smoother: exact against the offline smoother, bounded, robust, smooth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.denoise.core import DenoiseInputError, FixedLagSmoother, denoise_robust
from services.denoise.evaluate import jerk_windows, synthetic_camera
from services.denoise.streaming import StreamSmoother


def _feed(sm: StreamSmoother, t, z, flush: bool = True):
    out = []
    for ti, zi in zip(t, z, strict=True):
        out.extend(sm.update(float(ti), float(zi)))
    if flush:
        out.extend(sm.flush())
    return out


def _track(seed=3, n=400, rate=25.0, outliers=True):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    acc = 1.5 * np.sin(2 * np.pi * t / 8.0)
    v = 20.0 + np.cumsum(acc) / rate
    x = np.cumsum(v) / rate
    z = x + rng.normal(0.0, 0.3, n)
    if outliers:
        z[[50, 160, 161, 300]] += np.array([3.0, -2.5, 3.5, 2.8])
    return t, z, x, v, acc


def test_one_pass_over_the_whole_track_equals_the_offline_robust_smoother():
    # block_s longer than the track: no pass before flush(), then one pass over every sample,
    # which must be the offline smoother exactly (the scalar algebra against numpy's) when the
    # streaming smoother is given the offline rule for outliers (a hard 4-sigma gate only).
    t, z, *_ = _track()
    out = _feed(StreamSmoother(lag_s=0.5, block_s=1e6, gate=16.0, huber=0.0), t, z)
    off = denoise_robust(t, z)
    got = np.array([(o.pos_m, o.speed_mps, o.accel_mps2, o.pos_std_m, o.accel_std_mps2)
                    for o in out])
    want = np.column_stack([off.pos_m, off.speed_mps, off.accel_mps2, off.pos_std_m,
                            off.accel_std_mps2])
    np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)
    assert [o.inlier for o in out] == list(off.inlier)


def test_every_sample_is_emitted_once_in_order_within_the_lag_bound():
    t, z, *_ = _track()
    sm = StreamSmoother(lag_s=0.5, block_s=0.5)
    emitted = []
    for ti, zi in zip(t, z, strict=True):
        for o in sm.update(float(ti), float(zi)):
            lag = ti - o.t_s
            assert 0.5 - 1e-9 <= lag <= 1.0 + 1e-9, lag
            emitted.append(o.t_s)
    emitted += [o.t_s for o in sm.flush()]
    assert emitted == list(t)
    assert len(sm.nodes) <= 2  # flushed: only the anchor sample is kept


def test_memory_is_bounded_on_a_long_track():
    t = np.arange(25 * 600) / 25.0  # ten minutes at 25 Hz
    sm = StreamSmoother(0.5, 0.5)
    longest = 0
    for ti in t:
        sm.update(float(ti), 20.0 * float(ti))
        longest = max(longest, len(sm.nodes))
    assert longest <= 1 + math.ceil(25 * 1.0) + 1


def test_outliers_are_rejected_and_a_real_jump_restarts_the_track():
    t, z, x, v, _ = _track()
    z = z.copy()
    z[250:] += 40.0  # the box jumps to another car 40 m on, for good
    sm = StreamSmoother(0.5, 0.5)
    out = _feed(sm, t, z)
    assert sm.counters.rejected >= 4 + 4  # the outliers, then the first samples of the jump
    assert sm.counters.reinits == 1
    pos = np.array([o.pos_m for o in out])
    # before the jump the outliers do not pull the estimate; after it, it follows the new car
    assert np.max(np.abs(pos[20:240] - x[20:240])) < 0.6
    assert np.max(np.abs(pos[270:] - (x[270:] + 40.0))) < 0.8


def test_bad_updates_raise_and_leave_the_state_unchanged():
    sm = StreamSmoother(0.5, 0.5)
    sm.update(0.0, 1.0)
    sm.update(0.04, 1.8)
    before = sm.current()
    for t, x in ((math.nan, 2.0), (0.08, math.inf), (0.04, 2.0), (0.01, 2.0)):
        with pytest.raises(DenoiseInputError):
            sm.update(t, x)
    with pytest.raises(DenoiseInputError, match="meas_std_m"):
        sm.update(0.08, 2.6, meas_std_m=-1.0)
    assert sm.current() == before
    sm.update(0.08, 2.6)  # still usable
    assert sm.counters.updates == 3
    with pytest.raises(DenoiseInputError):
        StreamSmoother(lag_s=-1.0)


def test_peek_applies_a_pending_measurement_without_changing_the_smoother():
    t, z, *_ = _track(outliers=False)
    sm = StreamSmoother(0.5, 0.5)
    _feed(sm, t[:100], z[:100], flush=False)
    t_new, z_new = float(t[100]), float(z[100])
    peeked, _ = sm.peek(t_new, (t_new, z_new, None))
    nodes = len(sm.nodes)
    sm.update(t_new, z_new)
    cur = sm.current()
    assert peeked == pytest.approx((cur.pos_m, cur.speed_mps, cur.accel_mps2), abs=1e-12)
    assert len(sm.nodes) == nodes + 1


def test_blended_output_is_smoother_than_the_exact_fixed_lag_smoother():
    # the reason for blocks and the blend: the exact fixed-lag output re-smooths at every
    # sample and its jerk changes sign nearly every frame
    flagged = {"blend": [0, 0], "exact": [0, 0]}
    for seed in range(3):
        for tr in synthetic_camera(seed, 25.0, 2, 30.0):
            b = [o for o in _feed(StreamSmoother(0.5, 0.5), tr.t, tr.z, flush=False)]
            fl = FixedLagSmoother(0.5)
            e = [o for o in (fl.update(float(a), float(c)) for a, c in zip(tr.t, tr.z,
                                                                           strict=True)) if o]
            for name, outs in (("blend", b), ("exact", e)):
                ts = np.array([o.t_s for o in outs])
                acc = np.array([o.accel_mps2 for o in outs])
                f, n = jerk_windows(ts, np.gradient(acc, ts))
                flagged[name][0] += f
                flagged[name][1] += n
    share = {k: f / n for k, (f, n) in flagged.items()}
    assert share["exact"] > 0.6
    assert share["blend"] < 0.5 * share["exact"]


def _sparse_track(seed: int, rate: float = 2.0, n: int = 240):
    """A camera seen twice a second, as the SUMO evaluation samples it: 0.5 m noise and 2 %
    outliers of 2-4 m, at a steady 25 m/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    x = 25.0 * t
    z = x + rng.normal(0.0, 0.5, n)
    hit = rng.random(n) < 0.02
    z[hit] += rng.uniform(2.0, 4.0, hit.sum()) * rng.choice([-1.0, 1.0], hit.sum())
    return t, z, x


def test_the_default_outlier_rule_does_not_diverge_on_sparse_samples():
    # With a hard 4-sigma gate alone, an outlier that passes the gate kicks the speed, the true
    # positions after it fail the gate, and the filter dead-reckons on the wrong speed until it
    # re-initialises: metres of error. The default (Huber weight, wider gate) stays close.
    err: dict[str, list[float]] = {"default": [], "gate only": []}
    for seed in range(30):
        t, z, x = _sparse_track(seed)
        for name, kw in (("default", {}), ("gate only", {"gate": 16.0, "huber": 0.0})):
            sm = StreamSmoother(q=0.5, meas_std_m=0.5, **kw)
            for ti, zi, xi in zip(t, z, x, strict=True):
                sm.update(float(ti), float(zi))
                err[name].append(abs(sm.current().pos_m - xi))
    worst = {k: float(np.max(v)) for k, v in err.items()}
    tail = {k: float(np.quantile(v, 0.999)) for k, v in err.items()}
    assert worst["gate only"] > 15.0, worst  # the failure this rule is there for
    assert worst["default"] < 6.0, worst     # one outlier's bounded pull, no run-away
    assert tail["default"] < 0.4 * tail["gate only"], tail
