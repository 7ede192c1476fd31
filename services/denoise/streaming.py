"""Streaming form of the ``robust`` smoother: per-track, bounded lag, bounded memory, cheap.

``StreamSmoother.update(t, x)`` runs one constant-acceleration Kalman step (the model and
re-initialisation of ``core.denoise_robust``, with a Huber weight on large innovations and a
wider hard gate, see HUBER) written out in scalar arithmetic,
because per-track updates are tiny and numpy's per-call overhead would dominate them. Every
``block_s`` it runs one RTS backward pass over the samples it still holds and emits the samples
that are at least ``lag_s`` old.

Why blocks and a blend. An exact fixed-lag smoother (``core.FixedLagSmoother``) re-smooths on
every sample, so each emitted sample comes from a different pass over different data;
acceleration then jumps by a little at every sample and its jerk changes sign almost every
frame (most 1-s windows fail Punzo's test). Here the samples of one block come from one pass,
and the block is cross-faded (raised-cosine weights, zero slope at both ends) from the previous
pass's estimate, which continues the previous block exactly, into the new pass's estimate. The
emitted curve is then as smooth as one smoothing pass, and each sample is emitted between
``lag_s`` and ``lag_s + block_s`` after it was measured.

``current()`` is the filter's estimate at the newest sample (no lag): the best causal estimate
of the present state, which is what guidance needs; the emitted lagged samples are the better
estimate of the past, for the recorded trajectory.

Pure: no clock, no I/O; times in seconds, positions in metres along a path.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from services.denoise.core import ROBUST_Q, DenoiseInputError, SampleEstimate

__all__ = ["StreamSmoother"]

# Outliers: an innovation beyond HUBER sigmas counts as HUBER sigmas (bounded influence); one
# beyond sqrt(GATE) sigmas is skipped, and reinit_after skips in a row start a new segment.
# A hard 4-sigma gate alone (gate 16, huber 0: core.denoise_robust's rule) diverges on sparse
# samples: an outlier that passes the gate kicks the speed, the true positions that follow then
# fail the gate, and the track is dead-reckoned on the wrong speed until re-initialised (at a
# 2 Hz camera, 2.5 s and errors of 10-20 m; docs/DENOISE.md).
HUBER = 3.0
GATE = 64.0


class _N:
    """One sample: filtered mean/cov, the prediction into it, and the blend memory."""

    __slots__ = ("t", "dt", "seg", "inlier", "mf", "pf", "mp", "pp", "prev")

    def __init__(self, t, dt, seg, inlier, mf, pf, mp, pp):
        self.t = t
        self.dt = dt  # from the previous sample of the same segment (0 at a segment start)
        self.seg = seg
        self.inlier = inlier
        self.mf = mf  # (x, v, a)
        self.pf = pf  # symmetric 3x3 as (p00, p01, p02, p11, p12, p22)
        self.mp = mp
        self.pp = pp
        self.prev: tuple | None = None  # the previous pass's (mean, std) of this sample


def _predict(m, p, dt: float, q: float):
    x, v, a = m
    p00, p01, p02, p11, p12, p22 = p
    h = 0.5 * dt * dt
    # A = F P
    a00 = p00 + dt * p01 + h * p02
    a01 = p01 + dt * p11 + h * p12
    a02 = p02 + dt * p12 + h * p22
    a11 = p11 + dt * p12
    a12 = p12 + dt * p22
    d2 = dt * dt
    d3 = d2 * dt
    mp = (x + dt * v + h * a, v + dt * a, a)
    pp = (a00 + dt * a01 + h * a02 + q * d3 * d2 / 20.0,
          a01 + dt * a02 + q * d2 * d2 / 8.0,
          a02 + q * d3 / 6.0,
          a11 + dt * a12 + q * d3 / 3.0,
          a12 + q * d2 / 2.0,
          p22 + q * dt)
    return mp, pp


def _rts_step(nd: _N, nxt: _N, ms, ps):
    """Smoothed (mean, cov) of nd from the smoothed (ms, ps) of the next sample."""
    dt = nxt.dt
    h = 0.5 * dt * dt
    p00, p01, p02, p11, p12, p22 = nd.pf
    # B = P_f F^T (row i of B = P_f row i times F^T)
    b00 = p00 + dt * p01 + h * p02
    b01 = p01 + dt * p02
    b02 = p02
    b10 = p01 + dt * p11 + h * p12
    b11 = p11 + dt * p12
    b12 = p12
    b20 = p02 + dt * p12 + h * p22
    b21 = p12 + dt * p22
    b22 = p22
    # inverse of the symmetric predicted covariance of the next sample
    s00, s01, s02, s11, s12, s22 = nxt.pp
    c00 = s11 * s22 - s12 * s12
    c01 = s02 * s12 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    c11 = s00 * s22 - s02 * s02
    c12 = s01 * s02 - s00 * s12
    c22 = s00 * s11 - s01 * s01
    det = s00 * c00 + s01 * c01 + s02 * c02
    inv = 1.0 / det
    i00, i01, i02, i11, i12, i22 = (c00 * inv, c01 * inv, c02 * inv, c11 * inv, c12 * inv,
                                    c22 * inv)
    g00 = b00 * i00 + b01 * i01 + b02 * i02
    g01 = b00 * i01 + b01 * i11 + b02 * i12
    g02 = b00 * i02 + b01 * i12 + b02 * i22
    g10 = b10 * i00 + b11 * i01 + b12 * i02
    g11 = b10 * i01 + b11 * i11 + b12 * i12
    g12 = b10 * i02 + b11 * i12 + b12 * i22
    g20 = b20 * i00 + b21 * i01 + b22 * i02
    g21 = b20 * i01 + b21 * i11 + b22 * i12
    g22 = b20 * i02 + b21 * i12 + b22 * i22
    e0, e1, e2 = ms[0] - nxt.mp[0], ms[1] - nxt.mp[1], ms[2] - nxt.mp[2]
    mf = nd.mf
    m_out = (mf[0] + g00 * e0 + g01 * e1 + g02 * e2,
             mf[1] + g10 * e0 + g11 * e1 + g12 * e2,
             mf[2] + g20 * e0 + g21 * e1 + g22 * e2)
    d00, d01, d02, d11, d12, d22 = (ps[i] - nxt.pp[i] for i in range(6))
    # E = G D, then P_s = P_f + E G^T
    e00 = g00 * d00 + g01 * d01 + g02 * d02
    e01 = g00 * d01 + g01 * d11 + g02 * d12
    e02 = g00 * d02 + g01 * d12 + g02 * d22
    e10 = g10 * d00 + g11 * d01 + g12 * d02
    e11 = g10 * d01 + g11 * d11 + g12 * d12
    e12 = g10 * d02 + g11 * d12 + g12 * d22
    e20 = g20 * d00 + g21 * d01 + g22 * d02
    e21 = g20 * d01 + g21 * d11 + g22 * d12
    e22 = g20 * d02 + g21 * d12 + g22 * d22
    p_out = (p00 + e00 * g00 + e01 * g01 + e02 * g02,
             p01 + e00 * g10 + e01 * g11 + e02 * g12,
             p02 + e00 * g20 + e01 * g21 + e02 * g22,
             p11 + e10 * g10 + e11 * g11 + e12 * g12,
             p12 + e10 * g20 + e11 * g21 + e12 * g22,
             p22 + e20 * g20 + e21 * g21 + e22 * g22)
    return m_out, p_out


def _correct(mp, pp, innov: float, s: float, huber: float):
    """The measurement update of a predicted (mean, cov) by a position innovation of variance
    s. With huber > 0 an innovation beyond huber sigmas moves the state only as far as one of
    huber sigmas would (its measurement variance is inflated to make it so)."""
    i2 = innov * innov
    if huber > 0 and i2 > huber * huber * s:
        s = i2 / (huber * huber)
    k0, k1, k2 = pp[0] / s, pp[1] / s, pp[2] / s
    mf = (mp[0] + k0 * innov, mp[1] + k1 * innov, mp[2] + k2 * innov)
    pf = (pp[0] - k0 * pp[0], pp[1] - k0 * pp[1], pp[2] - k0 * pp[2],
          pp[3] - k1 * pp[1], pp[4] - k1 * pp[2], pp[5] - k2 * pp[2])
    return mf, pf


def _std(p) -> tuple[float, float, float]:
    return (math.sqrt(max(p[0], 0.0)), math.sqrt(max(p[3], 0.0)), math.sqrt(max(p[5], 0.0)))


@dataclass
class StreamCounters:
    updates: int = 0
    rejected: int = 0  # measurements gated out as outliers
    reinits: int = 0  # real jumps: a new segment started
    passes: int = 0  # backward passes run
    emitted: int = 0


class StreamSmoother:
    """One track's streaming robust smoother (see the module docstring).

    lag_s (s, default 0.5): a sample is emitted once it is at least this old; keep it at least
    reinit_after samples long, so that a re-initialisation only revises samples not yet
    emitted. block_s (s, default 0.4): how often a backward pass runs; the emitted lag is at
    most lag_s + block_s. huber (sigmas, default HUBER; 0 turns it off): innovations beyond it
    are down-weighted to count as that many sigmas; gate (squared sigmas, default GATE): beyond
    it a sample is skipped. gate 16 with huber 0 is ``core.denoise_robust``'s rule. Other
    parameters as ``core.denoise_robust``.
    """

    def __init__(self, lag_s: float = 0.5, block_s: float = 0.4, *, q: float = ROBUST_Q,
                 meas_std_m: float = 0.3, gate: float = GATE, reinit_after: int = 5,
                 init_speed_std_mps: float = 30.0, init_accel_std_mps2: float = 3.0,
                 huber: float = HUBER):
        for name, v in (("lag_s", lag_s), ("block_s", block_s)):
            if not (math.isfinite(v) and v >= 0):
                raise DenoiseInputError(f"{name} must be finite and >= 0, got {v}")
        if not (q > 0 and meas_std_m > 0):
            raise DenoiseInputError(f"q and meas_std_m must be positive, got {q}, {meas_std_m}")
        if reinit_after < 1:
            raise DenoiseInputError(f"reinit_after must be >= 1, got {reinit_after}")
        self.lag_s = float(lag_s)
        self.block_s = float(block_s)
        self.q = float(q)
        self.r = float(meas_std_m) ** 2
        self.gate = float(gate)
        self.huber = float(huber)
        self.reinit_after = int(reinit_after)
        self.p0 = (self.r, 0.0, 0.0, init_speed_std_mps ** 2, 0.0, init_accel_std_mps2 ** 2)
        self.nodes: deque[_N] = deque()
        self.seg = -1
        self._rejected: list[tuple[float, float]] = []
        self._last_t = -math.inf
        self._last_pass_t = -math.inf
        self._emitted_t = -math.inf
        self.counters = StreamCounters()

    # ---------------------------------------------------------------- forward filter
    def _start(self, t: float, z: float) -> None:
        self.seg += 1
        m = (z, 0.0, 0.0)
        self.nodes.append(_N(t, 0.0, self.seg, True, m, self.p0, m, self.p0))

    def _step(self, t: float, z: float) -> None:
        nodes = self.nodes
        if not nodes or nodes[-1].seg != self.seg:
            self._start(t, z)
            return
        prev = nodes[-1]
        dt = t - prev.t
        mp, pp = _predict(prev.mf, prev.pf, dt, self.q)
        s = pp[0] + self.r
        innov = z - mp[0]
        if innov * innov > self.gate * s:
            self.counters.rejected += 1
            self._rejected.append((t, z))
            if len(self._rejected) >= self.reinit_after:
                replay, self._rejected = self._rejected, []
                for _ in range(len(replay) - 1):
                    nodes.pop()
                self.counters.reinits += 1
                self._start(*replay[0])
                for tr, zr in replay[1:]:
                    self._step(tr, zr)
                return
            nodes.append(_N(t, dt, self.seg, False, mp, pp, mp, pp))
            return
        self._rejected = []
        mf, pf = _correct(mp, pp, innov, s, self.huber)
        nodes.append(_N(t, dt, self.seg, True, mf, pf, mp, pp))

    # ---------------------------------------------------------------- public
    def update(self, t_s: float, x_m: float, meas_std_m: float | None = None
               ) -> list[SampleEstimate]:
        """Add a measurement; return the samples this update emits (oldest first, often none).

        meas_std_m overrides the measurement noise for this sample (e.g. the mean of two
        cameras' observations). Raises DenoiseInputError for a non-finite value or a time not
        after the previous one; the smoother's state is unchanged then.
        """
        t, x = float(t_s), float(x_m)
        if not (math.isfinite(t) and math.isfinite(x)):
            raise DenoiseInputError(f"update: t_s={t_s}, x_m={x_m} must be finite")
        if t <= self._last_t:
            raise DenoiseInputError(f"update: t_s={t} is not after the previous t_s="
                                    f"{self._last_t}")
        r = self.r
        if meas_std_m is not None:
            if not (math.isfinite(meas_std_m) and meas_std_m > 0):
                raise DenoiseInputError(f"update: meas_std_m={meas_std_m} must be positive")
            r = float(meas_std_m) ** 2
        self._last_t = t
        self.counters.updates += 1
        saved, self.r = self.r, r
        try:
            self._step(t, x)
        finally:
            self.r = saved
        if t - self._last_pass_t < self.block_s:
            return []
        return self._pass(t)

    def peek(self, t_s: float, obs: tuple[float, float, float | None] | None = None
             ) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
        """Filter estimate at t_s, without changing the smoother: (mean, std) of (x, v, a).

        obs = (t_obs_s, x_m, meas_std_m or None), with t_obs_s after the newest sample and at
        most t_s, is applied first as if it had been added (unless the gate would reject it),
        then the state is predicted to t_s. None before any sample.
        """
        if not self.nodes:
            return None
        nd = self.nodes[-1]
        m, p = nd.mf, nd.pf
        t = nd.t
        if obs is not None:
            t_obs, x_obs, std = obs
            m, p = _predict(m, p, max(0.0, float(t_obs) - t), self.q)
            t = max(t, float(t_obs))
            r = self.r if std is None else float(std) ** 2
            s = p[0] + r
            innov = float(x_obs) - m[0]
            if innov * innov <= self.gate * s:
                m, p = _correct(m, p, innov, s, self.huber)
        m, p = _predict(m, p, max(0.0, float(t_s) - t), self.q)
        return m, _std(p)

    def flush(self) -> list[SampleEstimate]:
        """The track ended: emit everything not yet emitted (the last samples unlagged)."""
        if not self.nodes:
            return []
        return self._pass(self._last_t, final=True)

    def current(self) -> SampleEstimate | None:
        """The filter's estimate at the newest sample (no lag), or None before any sample."""
        if not self.nodes:
            return None
        nd = self.nodes[-1]
        return SampleEstimate(nd.t, *nd.mf, *_std(nd.pf), nd.inlier)

    @property
    def last_t(self) -> float:
        return self._last_t

    # ---------------------------------------------------------------- backward pass + blend
    def _pass(self, t_now: float, final: bool = False) -> list[SampleEstimate]:
        self._last_pass_t = t_now
        self.counters.passes += 1
        nodes = self.nodes
        n = len(nodes)
        # the newest samples can still be replaced by a re-initialisation's replay
        last_emit = n - 1 if final else n - 1 - max(len(self._rejected), 0)
        horizon = math.inf if final else t_now - self.lag_s
        smoothed: list = [None] * n
        ms = ps = None
        for k in range(n - 1, -1, -1):
            nd = nodes[k]
            if nd.t <= self._emitted_t:
                break
            if k == n - 1 or nodes[k + 1].seg != nd.seg:
                ms, ps = nd.mf, nd.pf
            else:
                ms, ps = _rts_step(nd, nodes[k + 1], ms, ps)
            smoothed[k] = (ms, ps)
        emit = [k for k in range(n) if smoothed[k] is not None and k <= last_emit
                and nodes[k].t <= horizon]
        out: list[SampleEstimate] = []
        if emit:
            # the first block continues nothing, so it is not blended
            blend = math.isfinite(self._emitted_t)
            t0 = self._emitted_t
            t1 = nodes[emit[-1]].t
            span = t1 - t0 if blend else 0.0
            for k in emit:
                nd = nodes[k]
                m, p = smoothed[k]
                sd = _std(p)
                if blend and nd.prev is not None and span > 0:
                    w = 0.5 - 0.5 * math.cos(math.pi * (nd.t - t0) / span)
                    pm, psd = nd.prev
                    m = tuple((1 - w) * a + w * b for a, b in zip(pm, m, strict=True))
                    sd = tuple((1 - w) * a + w * b for a, b in zip(psd, sd, strict=True))
                out.append(SampleEstimate(nd.t, *m, *sd, nd.inlier))
            self._emitted_t = t1
            self.counters.emitted += len(out)
        # remember this pass for the next block's blend (same segment only: a re-initialised
        # segment has no earlier estimate to continue)
        for k in range(n):
            nd = nodes[k]
            if smoothed[k] is not None and nd.t > self._emitted_t:
                nd.prev = (smoothed[k][0], _std(smoothed[k][1]))
        # keep one emitted sample (the anchor of the next backward pass is the newest node, so
        # older ones are not needed) plus everything not yet emitted
        while len(nodes) > 1 and nodes[1].t <= self._emitted_t:
            nodes.popleft()
        return out
