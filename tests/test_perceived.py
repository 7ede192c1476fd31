"""Perceived trajectories (sim/perceived.py): truth + camera noise + a denoiser feeds guidance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rampguide import config
from services.guidance.core import Part, VehicleState
from sim.perceived import Perception

SHORT = ["sim.warmup_s=30", "sim.window_s=60", "sim.drain_max_s=200"]
STEP_S = 0.5


def _cfg(noise: float = 0.0, outliers: float = 0.0, mode: str = "robust") -> config.Config:
    return config.load(overrides=[f"sim.perception.pos_noise_m={noise}",
                                  f"sim.perception.outlier_rate={outliers}",
                                  f"sim.perception.denoise={mode}"])


def _straight_line(perception: Perception, cfg: config.Config, speed: float = 20.0,
                   duration_s: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """Observe one mainline vehicle at constant speed; return (position, speed) errors."""
    start = 50.0
    pos_err, speed_err = [], []
    for k in range(1, int(duration_s / STEP_S) + 1):
        t = k * STEP_S
        truth = VehicleState("m1", Part.MAINLINE, start + speed * t, speed, 0.0, 0, False, 5.0)
        (seen,) = perception.observe([truth], t)
        assert seen.part is Part.MAINLINE and seen.vehicle_id == "m1"
        pos_err.append(seen.distance_m - truth.distance_m)
        speed_err.append(seen.speed_mps - truth.speed_mps)
    return np.array(pos_err), np.array(speed_err)


def test_no_noise_leaves_snapshots_identical():
    cfg = config.load()
    assert cfg.params["sim.perception.pos_noise_m"] == 0.0
    assert cfg.params["sim.perception.outlier_rate"] == 0.0
    perception = Perception(cfg, seed=3)
    snap = [VehicleState("a", Part.R2, 40.0, 12.3, 0.4, 0, True, 4.5),
            VehicleState("b", Part.MAINLINE, 812.5, 27.1, -0.2, 0, False, 5.0)]
    for k in range(5):
        out = perception.observe(snap, k * STEP_S)
        assert out == snap
        assert all(o is s for o, s in zip(out, snap, strict=True))
    assert not perception.history


def test_default_run_unchanged_by_the_feature():
    from sim.runner import run_arm

    plain = config.load(overrides=SHORT)
    zero = config.load(overrides=SHORT + ["sim.perception.pos_noise_m=0",
                                          "sim.perception.outlier_rate=0",
                                          "sim.perception.denoise=none"])
    a = run_arm(plain, 2, True).as_dict()
    b = run_arm(zero, 2, True).as_dict()
    assert a == b


def test_observed_positions_differ_from_truth_by_the_noise():
    cfg = _cfg(noise=0.5, mode="none")
    pos_err, _ = _straight_line(Perception(cfg, seed=1), cfg)
    assert abs(float(np.std(pos_err)) - 0.5) < 0.1
    assert abs(float(np.mean(pos_err))) < 0.15


def test_same_seed_same_noise_other_seed_other_noise():
    cfg = _cfg(noise=0.5, mode="none")
    a, _ = _straight_line(Perception(cfg, seed=1), cfg, duration_s=5)
    b, _ = _straight_line(Perception(cfg, seed=1), cfg, duration_s=5)
    c, _ = _straight_line(Perception(cfg, seed=2), cfg, duration_s=5)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_robust_speed_far_better_than_raw_differencing():
    raw_cfg = _cfg(noise=0.5, outliers=0.02, mode="none")
    rob_cfg = _cfg(noise=0.5, outliers=0.02, mode="robust")
    _, raw = _straight_line(Perception(raw_cfg, seed=5), raw_cfg)
    _, rob = _straight_line(Perception(rob_cfg, seed=5), rob_cfg)
    settle = int(5.0 / STEP_S)  # after the filter has converged
    rms_raw = math.sqrt(float(np.mean(raw[settle:] ** 2)))
    rms_rob = math.sqrt(float(np.mean(rob[settle:] ** 2)))
    assert rms_raw > 1.0  # sqrt(2) * 0.5 m / 0.5 s, plus outliers
    assert rms_rob < 0.3 * rms_raw


@pytest.mark.parametrize("mode", ["paper", "kalman_rts"])
def test_other_modes_run_and_stay_finite(mode):
    cfg = _cfg(noise=0.5, outliers=0.02, mode=mode)
    pos, speed = _straight_line(Perception(cfg, seed=4), cfg, duration_s=20)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(speed))
    assert float(np.sqrt(np.mean(pos[10:] ** 2))) < 2.0


def test_vehicle_stays_on_its_part_clamped_inside():
    cfg = _cfg(noise=3.0, mode="none")
    perception = Perception(cfg, seed=0)
    r3 = perception.geo.r3_length_m
    for k in range(40):
        snap = [VehicleState("r", Part.R3, r3 - 0.1, 10.0, 0.0, 0, True, 5.0),
                VehicleState("s", Part.R1, 0.1, 10.0, 0.0, 0, True, 5.0)]
        end, start = perception.observe(snap, k * STEP_S)
        assert end.part is Part.R3 and 0.0 <= end.distance_m <= r3
        assert start.part is Part.R1 and 0.0 <= start.distance_m <= perception.geo.r1_length_m
        assert end.speed_mps >= 0.0 and start.speed_mps >= 0.0


def test_history_bounded_and_forgets_departed_vehicles():
    cfg = _cfg(noise=0.5, mode="robust")
    perception = Perception(cfg, seed=0)
    _straight_line(perception, cfg, duration_s=30)
    hist = perception.history["m1"]
    assert hist[-1][0] - hist[0][0] <= 10.0
    assert len(hist) <= int(10.0 / STEP_S) + 1
    perception.observe([], 31.0)
    assert not perception.history


def test_short_guided_run_with_noise_and_robust_has_no_collision():
    from sim.runner import run_arm

    cfg = config.load(overrides=SHORT + ["sim.perception.pos_noise_m=0.5",
                                         "sim.perception.denoise=robust"])
    res = run_arm(cfg, 1, True)
    assert res.collisions == 0
    assert res.advice_count > 0
    assert res.unfinished == 0


def _rated(rate_hz: float, corr_s: float = 0.0, mode: str = "stream") -> config.Config:
    return config.load(overrides=["sim.perception.pos_noise_m=0.5",
                                  "sim.perception.outlier_rate=0.02",
                                  f"sim.perception.denoise={mode}",
                                  f"sim.perception.rate_hz={rate_hz}",
                                  f"sim.perception.noise_corr_s={corr_s}"])


def test_camera_rate_samples_on_its_own_clock_along_the_interpolated_truth():
    cfg = _rated(25.0, mode="none").with_overrides({"sim.perception.pos_noise_m": 0.0,
                                                    "sim.perception.outlier_rate": 1e-6})
    p = Perception(cfg, seed=1)
    for k in range(1, 5):
        t = k * STEP_S
        p.observe([VehicleState("m1", Part.MAINLINE, 100.0 + 20.0 * t, 20.0, 0.0, 0, False,
                                5.0)], t)
    hist = list(p.history["m1"])
    # the first step is one sample; then frames k / 25 s in (t_prev, t]: 12 or 13 per step
    assert len(hist) == 1 + 13 + 12 + 13
    times = np.array([h[0] for h in hist])
    assert np.allclose(np.diff(times[1:]), 0.04)
    assert times[1] == pytest.approx(0.52) and times[-1] == pytest.approx(2.0)
    # the interpolated truth moves at the vehicle's speed (outliers aside)
    xs = np.array([h[1] for h in hist])
    slope = np.diff(xs[1:]) / 0.04
    assert float(np.median(slope)) == pytest.approx(20.0, abs=1e-6)


def test_a_faster_camera_gives_the_stream_smoother_a_better_speed():
    errs = {}
    for rate in (0.0, 25.0):
        cfg = _rated(rate)
        _, speed = _straight_line(Perception(cfg, seed=5), cfg)
        errs[rate] = math.sqrt(float(np.mean(speed[20:] ** 2)))
    assert errs[25.0] < 0.8 * errs[0.0]  # measured 0.38 against 0.53 m/s


def test_correlated_noise_keeps_its_spread_and_correlates_frame_to_frame():
    cfg = _rated(25.0, corr_s=0.5, mode="none").with_overrides(
        {"sim.perception.outlier_rate": 0.0, "sim.perception.pos_noise_m": 0.5})
    p = Perception(cfg, seed=2)
    truth_at = {}
    for k in range(1, 241):
        t = k * STEP_S
        truth_at[t] = 100.0 + 20.0 * t
        p.observe([VehicleState("m1", Part.MAINLINE, truth_at[t], 20.0, 0.0, 0, False, 5.0)], t)
    hist = list(p.history["m1"])
    t0 = hist[0][0]
    e = np.array([x - (p.geo.station(VehicleState("m1", Part.MAINLINE, 100.0 + 20.0 * t,
                                                  20.0, 0.0, 0, False, 5.0)))
                  for t, x in hist if t > t0])
    assert abs(float(np.std(e)) - 0.5) < 0.12
    lag1 = float(np.corrcoef(e[:-1], e[1:])[0, 1])
    assert lag1 == pytest.approx(math.exp(-0.04 / 0.5), abs=0.05)


def test_apply_to_ramp_leaves_mainline_vehicles_as_they_are():
    cfg = config.load(overrides=["sim.perception.pos_noise_m=0.5", "sim.perception.denoise=none",
                                 "sim.perception.apply_to=ramp"])
    p = Perception(cfg, seed=1)
    main = VehicleState("m1", Part.MAINLINE, 812.5, 27.1, -0.2, 0, False, 5.0)
    ramp = VehicleState("r1", Part.R2, 40.0, 12.3, 0.4, 0, True, 4.5)
    for k in range(1, 6):
        out = p.observe([main, ramp], k * STEP_S)
        assert out[0] is main  # untouched
        assert out[1].vehicle_id == "r1" and out[1].distance_m != ramp.distance_m
    assert set(p.history) == {"r1"}
    assert p.observe([main, ramp], 3.5, estimate=False) == []


def test_mainline_vehicles_get_their_own_process_noise_when_asked():
    cfg = config.load(overrides=["sim.perception.pos_noise_m=0.5", "sim.perception.denoise=stream",
                                 "sim.perception.q=0.5", "sim.perception.q_mainline=0.05"])
    p = Perception(cfg, seed=1)
    p.observe([VehicleState("m1", Part.MAINLINE, 812.5, 27.1, 0.0, 0, False, 5.0),
               VehicleState("r1", Part.R2, 40.0, 12.3, 0.0, 0, True, 4.5)], 0.5)
    assert p.smoothers["m1"].q == pytest.approx(0.05)
    assert p.smoothers["r1"].q == pytest.approx(0.5)
    same = Perception(_cfg(noise=0.5, mode="stream"), seed=1)  # default 0: the same q
    same.observe([VehicleState("m1", Part.MAINLINE, 812.5, 27.1, 0.0, 0, False, 5.0)], 0.5)
    assert same.smoothers["m1"].q == pytest.approx(cfg.params["sim.perception.q"])


def test_estimates_carry_the_smoothers_standard_deviations():
    # Guidance's gap margins read these: the stream smoother's own position and speed sd.
    cfg = _cfg(noise=0.5, outliers=0.02, mode="stream")
    p = Perception(cfg, seed=3)
    sds = []
    for k in range(1, 61):
        t = k * STEP_S
        truth = VehicleState("m1", Part.MAINLINE, 50.0 + 20.0 * t, 20.0, 0.0, 0, False, 5.0)
        (seen,) = p.observe([truth], t)
        sds.append((seen.pos_sd_m, seen.speed_sd_mps))
    pos_sd, speed_sd = sds[-1]
    assert 0.1 < pos_sd < 0.5   # below one sample's 0.5 m, above nothing
    assert 0.1 < speed_sd < 2.0
    exact = Perception(config.load(), seed=3)
    truth = VehicleState("m1", Part.MAINLINE, 50.0, 20.0, 0.0, 0, False, 5.0)
    (seen,) = exact.observe([truth], 0.5)
    assert (seen.pos_sd_m, seen.speed_sd_mps) == (0.0, 0.0)  # no noise: known exactly
