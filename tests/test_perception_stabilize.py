"""The camera's sway estimate (services/perception/stabilize.py): on a synthetic scene moved by
known sub-pixel shifts, on the rendered twin against the renderer's own shaken poses, and what
it refuses."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.perception.stabilize import Stabilizer, StabilizerParams


def _scene(h: int = 180, w: int = 320, seed: int = 0, lines: bool = True) -> np.ndarray:
    """A textured still scene: smooth random ground and a few bright lane lines."""
    rng = np.random.default_rng(seed)
    ground = cv2.GaussianBlur(rng.normal(110.0, 60.0, (h, w)).astype(np.float32), (0, 0), 2.0)
    for x0 in (60, 140, 220) if lines else ():
        cv2.line(ground, (x0, h - 1), (x0 + 40, 0), 230.0, 2)
    return ground


def _frame(scene: np.ndarray, dx: float, dy: float, rng: np.random.Generator,
           car_x: float | None = None) -> np.ndarray:
    """scene moved by (dx, dy) px, a dark 'car' at car_x, sensor noise, as uint8 BGR."""
    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]], dtype=np.float32)
    img = cv2.warpAffine(scene, m, (scene.shape[1], scene.shape[0]), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)
    if car_x is not None:
        x = int(car_x) % (scene.shape[1] - 30)
        img[100:118, x:x + 30] = 40.0
    img = img + rng.normal(0.0, 4.0, img.shape)
    gray = np.clip(img, 0, 255).astype(np.uint8)
    return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)


def test_known_subpixel_sway_is_recovered_about_the_rest_position():
    scene = _scene()
    rng = np.random.default_rng(1)
    st = Stabilizer(StabilizerParams(warmup=10, mean_s=1e6))
    # the pole at rest while the reference forms, a car driving through
    for k in range(10):
        assert st.shift(_frame(scene, 0.0, 0.0, rng, car_x=5.0 * k), 0.04 * k) == (0.0, 0.0)
    assert st.settled
    # then sway about rest; the running mean of a zero-mean sway stays near zero
    true = rng.normal(0.0, 1.0, (120, 2))
    true -= true.mean(axis=0)
    est = np.array([st.shift(_frame(scene, dx, dy, rng, car_x=50.0 + 5.0 * k), 0.4 + 0.04 * k)
                    for k, (dx, dy) in enumerate(true)])
    err = est - true
    assert float(np.sqrt(np.mean(err ** 2))) < 0.15, err
    # and without the correction the error would have been the sway itself
    assert float(np.sqrt(np.mean(true ** 2))) > 0.8
    assert st.counters.registered == 120 and st.counters.unregistered == 0


def test_the_reference_own_offset_is_taken_out_by_the_running_mean():
    """A reference formed while the pole leant 2 px to one side: the shifts measured against it
    are all 2 px off, and their running mean removes that."""
    scene = _scene(seed=3)
    rng = np.random.default_rng(2)
    st = Stabilizer(StabilizerParams(warmup=5))
    for k in range(5):
        st.shift(_frame(scene, 2.0, -1.0, rng), 0.04 * k)
    true = rng.normal(0.0, 0.5, (200, 2))
    true -= true.mean(axis=0)
    est = np.array([st.shift(_frame(scene, dx, dy, rng), 0.2 + 0.04 * k)
                    for k, (dx, dy) in enumerate(true)])
    late = slice(100, None)
    assert float(np.sqrt(np.mean((est[late] - true[late]) ** 2))) < 0.2


def test_the_reference_is_rebuilt_in_the_same_coordinates_as_the_light_changes():
    scene = _scene(seed=4)
    rng = np.random.default_rng(3)
    p = StabilizerParams(warmup=5, refresh_s=2.0, refresh_frames=5, mean_s=1e6)
    st = Stabilizer(p)
    for k in range(5):
        st.shift(_frame(scene, 0.0, 0.0, rng), 0.1 * k)
    true = rng.normal(0.0, 0.7, (120, 2))
    true -= true.mean(axis=0)
    est = []
    for k, (dx, dy) in enumerate(true):  # 12 s: the scene darkens by half, the reference follows
        dim = scene * (1.0 - 0.5 * k / 120)
        est.append(st.shift(_frame(dim, dx, dy, rng), 0.5 + 0.1 * k))
    assert st.counters.refreshes >= 4
    err = np.array(est) - true
    assert float(np.sqrt(np.mean(err ** 2))) < 0.15, err


def test_a_blank_frame_or_a_turned_camera_gets_no_correction_and_is_counted():
    scene = _scene(seed=5)
    rng = np.random.default_rng(4)
    st = Stabilizer(StabilizerParams(warmup=3))
    for k in range(3):
        st.shift(_frame(scene, 0.0, 0.0, rng), 0.04 * k)
    blank = np.full((180, 320, 3), 128, np.uint8)
    assert st.shift(blank, 1.0) == (0.0, 0.0)
    other = _frame(_scene(seed=99, lines=False), 0.0, 0.0, rng)  # another view altogether
    assert st.shift(other, 1.04) == (0.0, 0.0)
    assert st.counters.unregistered == 2 and st.counters.registered == 0


def test_a_frame_of_another_size_starts_the_reference_again():
    scene = _scene()
    rng = np.random.default_rng(5)
    st = Stabilizer(StabilizerParams(warmup=2))
    for k in range(3):
        st.shift(_frame(scene, 0.0, 0.0, rng), 0.04 * k)
    assert st.settled
    small = cv2.resize(_frame(scene, 0.0, 0.0, rng), (160, 90))
    assert st.shift(small, 1.0) == (0.0, 0.0)
    assert not st.settled and st.counters.resized == 1


@pytest.mark.parametrize("bad", [dict(warmup=0), dict(blur_px=0.0), dict(min_response=1.0),
                                 dict(mean_s=math.inf), dict(refresh_frames=0)])
def test_bad_parameters_are_refused_by_name(bad):
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        StabilizerParams(**bad)


@pytest.mark.sumo
def test_on_the_rendered_twin_the_estimate_follows_the_renderer_shaken_pose():
    """The held-out evaluation's windy day: the stabiliser's shift against the shift the
    renderer's own shaken camera gives a road point near the image centre."""
    from rampguide import config
    from services.perception import evaluate as ev
    from services.perception.camera import CameraSetup, apply_homography
    from sim.render import twin_frames

    cfg = config.load()
    cam = ev.heldout_camera(CameraSetup.from_site_values(cfg.site_values).camera, 1)
    fx = ev.heldout_effects()
    lead = twin_frames(cfg, 7, cam, (60.0 + 0.2 * i for i in range(200)), effects=fx,
                       frame_rate_hz=5.0)
    st = Stabilizer()
    for fr in lead:
        st.shift(fr.image, fr.t_s)
    seq = twin_frames(cfg, 7, cam, (100.0 + 0.04 * i for i in range(60)), effects=fx,
                      frame_rate_hz=25.0)
    u0, v0 = cam.principal_px
    ref_px = np.array([[u0, v0 + 60.0]])
    road = apply_homography(np.linalg.inv(cam.homography()), ref_px)
    true = np.array([apply_homography(fr.camera.homography(), road)[0] - ref_px[0]
                     for fr in seq])
    est = np.array([st.shift(fr.image, fr.t_s) for fr in seq])
    rms_true = float(np.sqrt(np.mean(true ** 2)))
    rms_err = float(np.sqrt(np.mean((est - true) ** 2)))
    assert rms_true > 0.4, "the windy day should sway the image"
    assert rms_err < 0.4 * rms_true, (rms_err, rms_true)


@pytest.mark.sumo
@pytest.mark.slow
def test_the_pipeline_moves_far_vehicles_back_by_the_sway_before_the_homography():
    """The site camera on a gusty day through the live pipeline (services/perception/main.py:
    build_pipeline), stabilised and not: far vehicles' road positions are nearer the truth
    with the stabiliser, which has watched the scene for a minute first."""
    from rampguide import config
    from services.perception.main import build_pipeline
    from sim.render import Effects, twin_frames

    windy = Effects(shake_std_deg=0.1, shake_roll_std_deg=0.0)
    errors = {}
    for stabilize in (True, False):
        cfg = config.load(overrides=[f"perception.stabilize={str(stabilize).lower()}"])
        setup, _fit, pipe = build_pipeline(cfg, None)
        assert (pipe.stabilizer is not None) == stabilize
        if stabilize:
            for fr in twin_frames(cfg, 4, setup.camera, (40.0 + 0.2 * i for i in range(300)),
                                  effects=windy, frame_rate_hz=5.0):
                pipe.stabilizer.shift(fr.image, fr.t_s)
        errs = []
        for k, fr in enumerate(twin_frames(cfg, 4, setup.camera,
                                           (100.0 + 0.04 * i for i in range(100)),
                                           effects=windy, frame_rate_hz=25.0)):
            res = pipe.process(fr.image, int(fr.t_s * 1e9), k)
            for tr in res.tracks.tracks:
                near = [t for t in fr.truth if t.part == tr.part and t.range_m > 70.0
                        and abs(t.distance_m - tr.distance_m) < 6.0]
                if near and k >= 5:
                    errs.append(min(abs(t.distance_m - tr.distance_m) for t in near))
        assert len(errs) > 100
        errors[stabilize] = float(np.median(errs))
    assert errors[True] < 0.75 * errors[False], errors


def test_a_frame_that_is_no_image_is_refused_by_shape():
    st = Stabilizer()
    with pytest.raises(ValueError, match=r"shape \(4, 5, 2\) is no image"):
        st.shift(np.zeros((4, 5, 2), np.uint8), 0.0)
    assert st.counters.frames == 1 and not st.settled
