"""The pinhole camera model, the road-plane homography and its fit, and the camera keys of the
site file (services/perception/camera.py, rampguide/config.py)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from rampguide import config
from rampguide.config import ConfigError
from services.perception.camera import (
    CalibrationError,
    CameraError,
    CameraSetup,
    PinholeCamera,
    apply_homography,
    fit_homography,
)


def pole_camera(**change) -> PinholeCamera:
    pose = dict(x_m=-128.0, y_m=-17.0, mount_height_m=14.0, yaw_deg=4.0, pitch_deg=11.0,
                roll_deg=0.0)
    pose.update(change)
    return PinholeCamera.from_hfov(50.0, width_px=640, height_px=360, **pose)


def pixels_below_horizon(cam: PinholeCamera, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    top = max(cam.horizon_v_px(0), cam.horizon_v_px(cam.width_px - 1)) + 5
    return np.column_stack([rng.uniform(0, cam.width_px - 1, n),
                            rng.uniform(top, cam.height_px - 1, n)])


# -- geometry of the pose -------------------------------------------------------------------------


def test_principal_ray_meets_the_road_where_pitch_and_height_say():
    cam = pole_camera()
    cx, cy = cam.principal_px
    (xy,), ok = cam.pixel_to_road(np.array([[cx, cy]]))
    reach_m = 14.0 / math.tan(math.radians(11.0))
    expect = np.array([-128.0, -17.0]) + reach_m * np.array([math.cos(math.radians(4.0)),
                                                             math.sin(math.radians(4.0))])
    assert ok[0]
    assert np.allclose(xy, expect, atol=1e-9)


def test_horizon_row_and_points_behind_the_camera():
    cam = pole_camera()
    cx, cy = cam.principal_px
    assert cam.horizon_v_px(cx) == pytest.approx(cy - cam.focal_px * math.tan(math.radians(11)))
    # A far point ahead at the camera's height lies on the horizon; one behind is not seen.
    far = np.array([[-128.0 + 1e6 * math.cos(math.radians(4)),
                     -17.0 + 1e6 * math.sin(math.radians(4)), 14.0]])
    uv, ok = cam.project(far)
    assert uv[0, 1] == pytest.approx(cam.horizon_v_px(uv[0, 0]), abs=1e-3)
    uv, ok = cam.project(np.array([[-200.0, -17.0, 0.0]]))
    assert not ok[0] and np.isnan(uv).all()
    # Rays above the horizon never reach the road.
    _, ok = cam.pixel_to_road(np.array([[cx, cam.horizon_v_px(cx) - 1.0]]))
    assert not ok[0]


def test_road_to_the_right_of_the_axis_appears_right_and_roll_tilts_the_horizon():
    cam = pole_camera()
    (u_axis, _), (u_right, _) = cam.project_road(np.array([[0.0, -17.0 + 128 * 0.07],
                                                           [0.0, -40.0]]))[0]
    assert u_right > u_axis  # -y is to the right when looking along +x
    rolled = pole_camera(roll_deg=5.0)
    # Turned clockwise (right side down) the camera sees the horizon rise on the right.
    left, right = rolled.horizon_v_px(0), rolled.horizon_v_px(639)
    assert right < left
    assert (left - right) / 639 == pytest.approx(math.tan(math.radians(5.0)), rel=0.02)


def test_projection_and_back_projection_round_trip():
    cam = pole_camera(roll_deg=1.5)
    uv = pixels_below_horizon(cam, 500)
    road, ok = cam.pixel_to_road(uv)
    assert ok.all()
    back, inside = cam.project_road(road)
    assert inside.all()
    assert np.abs(back - uv).max() < 1e-7
    # And the other way round, from road points in view.
    again, ok2 = cam.pixel_to_road(back)
    assert ok2.all() and np.abs(again - road).max() < 1e-6


def test_pose_homography_is_the_projection_of_the_road_plane():
    cam = pole_camera(roll_deg=-2.0)
    road, _ = cam.pixel_to_road(pixels_below_horizon(cam, 200, seed=1))
    via_h = apply_homography(cam.homography(), road)
    via_projection, _ = cam.project_road(road)
    assert np.abs(via_h - via_projection).max() < 1e-7
    # The inverse maps pixels back onto the road.
    assert np.abs(apply_homography(np.linalg.inv(cam.homography()), via_h) - road).max() < 1e-6


def test_shake_and_canvas_keep_the_rays():
    cam = pole_camera()
    turned = cam.with_pose_offset(d_yaw_deg=0.1, d_pitch_deg=-0.05)
    assert turned.yaw_deg == pytest.approx(4.1) and turned.pitch_deg == pytest.approx(10.95)
    # A canvas of the same pose (margin, supersampled) sees a road point at the same place
    # once its pixel is mapped back to the base image.
    canvas = cam.with_canvas(24, 3)
    pt = np.array([[-40.0, -5.0]])
    uv, _ = cam.project_road(pt)
    uvc, _ = canvas.project_road(pt)
    assert np.allclose((uvc + 0.5) / 3 - 0.5 - 24, uv, atol=1e-9)


@pytest.mark.parametrize("change, needle", [
    (dict(mount_height_m=0.0), "mount_height_m"),
    (dict(pitch_deg=95.0), "pitch_deg"),
    (dict(x_m=float("nan")), "x_m"),
])
def test_bad_camera_parameters_raise_clear_errors(change, needle):
    with pytest.raises(CameraError, match=needle):
        pole_camera(**change)
    with pytest.raises(CameraError, match="focal_px"):
        PinholeCamera(0.0, 0.0, 10.0, 0.0, 10.0, focal_px=-5.0)
    with pytest.raises(CameraError, match="hfov_deg"):
        PinholeCamera.from_hfov(180.0, x_m=0.0, y_m=0.0, mount_height_m=10.0, yaw_deg=0.0,
                                pitch_deg=10.0)
    assert issubclass(CameraError, ValueError)


# -- fitting a homography -------------------------------------------------------------------------


def test_fit_on_exact_pairs_recovers_the_pose_homography():
    cam = pole_camera()
    img = pixels_below_horizon(cam, 6, seed=2)
    road, _ = cam.pixel_to_road(img)
    fit = fit_homography(img, road)
    assert fit.max_px < 1e-6 and fit.max_m < 1e-6
    assert np.allclose(fit.image_from_road, cam.homography(), rtol=1e-6, atol=1e-9)
    # Minimal case: four pairs in general position.
    fit4 = fit_homography(img[:4], road[:4])
    assert fit4.max_px < 1e-6
    probe, _ = cam.pixel_to_road(pixels_below_horizon(cam, 50, seed=3))
    assert np.abs(fit4.to_image(probe) - cam.project_road(probe)[0]).max() < 1e-5


def test_fit_on_noisy_pairs_reports_its_errors():
    cam = pole_camera()
    rng = np.random.default_rng(4)
    true_px = pixels_below_horizon(cam, 40, seed=5)
    road, _ = cam.pixel_to_road(true_px)
    sigma_px = 1.0
    noisy_px = true_px + rng.normal(0.0, sigma_px, true_px.shape)
    fit = fit_homography(noisy_px, road)
    # The reported errors are what the fitted homography does with the pairs.
    by_hand_px = np.linalg.norm(apply_homography(fit.image_from_road, road) - noisy_px, axis=1)
    by_hand_m = np.linalg.norm(apply_homography(fit.road_from_image, noisy_px) - road, axis=1)
    assert np.allclose(fit.error_px, by_hand_px) and np.allclose(fit.error_m, by_hand_m)
    assert fit.rms_px == pytest.approx(float(np.sqrt(np.mean(by_hand_px ** 2))))
    # 2-D noise of 1 px per axis, 8 parameters fitted from 80 numbers: rms near sqrt(2*(1-8/80)).
    assert 0.9 < fit.rms_px < 1.8
    assert fit.max_px >= fit.rms_px
    # On the road a pixel is worth more far away: the metre errors are not the pixel errors.
    assert fit.rms_m > 0.01
    # The fit averages the noise: the fitted homography is closer to the truth than the noise.
    assert np.sqrt(np.mean(np.sum((fit.to_image(road) - true_px) ** 2, axis=1))) < 0.8


def test_degenerate_pairs_raise_clear_errors():
    cam = pole_camera()
    img = pixels_below_horizon(cam, 6, seed=6)
    road, _ = cam.pixel_to_road(img)
    with pytest.raises(CalibrationError, match="at least 4 point pairs, got 3"):
        fit_homography(img[:3], road[:3])
    with pytest.raises(CalibrationError, match="5 image points but 6 road points"):
        fit_homography(img[:5], road)
    bad = img.copy()
    bad[2, 1] = np.nan
    with pytest.raises(CalibrationError, match="image points: point 2 is not finite"):
        fit_homography(bad, road)
    line = np.column_stack([np.linspace(-90, 0, 6), np.full(6, -5.25)])
    with pytest.raises(CalibrationError, match="road points: the 6 points lie on one line"):
        fit_homography(img, line)
    three_on_line = road[:4].copy()
    three_on_line[2] = (three_on_line[0] + three_on_line[1]) / 2
    with pytest.raises(CalibrationError, match="no three points may lie on one line"):
        fit_homography(img[:4], three_on_line)
    dup = img.copy()
    dup[4] = dup[1]
    with pytest.raises(CalibrationError, match="points 1 and 4 are the same point"):
        fit_homography(dup, road)
    with pytest.raises(CalibrationError, match="shape"):
        fit_homography(img[:, :1], road)
    assert issubclass(CalibrationError, ValueError)


def test_a_pair_behind_the_camera_is_rejected():
    cam = pole_camera()
    img = pixels_below_horizon(cam, 6, seed=7)
    road, _ = cam.pixel_to_road(img)
    # A point mirrored behind the camera, paired with a pixel in front: no camera does that.
    road[5] = 2 * np.array([cam.x_m, cam.y_m]) - road[5]
    with pytest.raises(CalibrationError, match="behind"):
        fit_homography(img, road)


# -- the site file's camera -----------------------------------------------------------------------


def test_default_site_camera_sees_the_merge_area_and_its_pairs_fit_its_pose():
    cfg = config.load()
    setup = CameraSetup.from_site_values(cfg.site_values)
    cam = setup.camera
    assert (cam.width_px, cam.height_px, setup.frame_rate_hz) == (640, 360, 25.0)
    site = cfg.site
    # R2 from its start, the gore, R3 and the outer mainline lane beside them are in view.
    r2_start = (-site.r2_length_m + 1.0, -12.2)
    spots = np.array([r2_start, (-50.0, -8.7), (0.0, -3.5), (site.r3_length_m - 10.0, -5.25),
                      (-90.0, -1.75), (100.0, -1.75)])
    _, seen = cam.project_road(spots)
    assert seen.all()
    fit = setup.fit()
    assert len(setup.calibration_road_m) >= 4
    assert fit.max_px < 0.02 and fit.max_m < 0.02
    pose_px = apply_homography(cam.homography(), setup.calibration_road_m)
    assert np.abs(pose_px - setup.calibration_image_px).max() < 0.01


def site_text_with(old: str, new: str) -> str:
    text = config.DEFAULT_SITE.read_text()
    assert old in text
    return text.replace(old, new)


def test_camera_keys_validate(tmp_path):
    ok = config.load()
    pairs = ok.site_values["camera.calibration.image_px"]
    text = config.DEFAULT_SITE.read_text()
    head, _, _ = text.partition("[camera.calibration]")
    cases = [
        (head + "[camera.calibration]\nimage_px = [[1, 2], [3, 4], [5, 6]]\n"
         "road_m = [[1, 2], [3, 4], [5, 6]]\n", "needs at least 4 pairs"),
        (head + f"[camera.calibration]\nimage_px = {pairs}\nroad_m = {pairs[:5]}\n",
         "they are pairs"),
        (head + "[camera.calibration]\nimage_px = [[1, 2], [3, 4], [5, 6], [700, 6]]\n"
         "road_m = [[1, 2], [3, 4], [5, 6], [7, 8]]\n", r"point 3 = \[700, 6\] is outside"),
        (head + "[camera.calibration]\nimage_px = [[1, 2, 3], [3, 4], [5, 6], [7, 6]]\n"
         "road_m = [[1, 2], [3, 4], [5, 6], [7, 8]]\n", "list of \\[a, b\\] number pairs"),
        (site_text_with("mount_height_m = 14.0", "mount_height_m = 0.5"),
         "'camera.mount_height_m' = 0.5 is not allowed"),
        (site_text_with("frame_rate_hz = 25.0", ""), "missing key 'camera.frame_rate_hz'"),
    ]
    for i, (body, needle) in enumerate(cases):
        path = tmp_path / f"site{i}.toml"
        path.write_text(body)
        with pytest.raises(ConfigError, match=needle):
            config.load(path)


def test_camera_keys_override_and_save():
    cfg = config.load(overrides=["site.camera.pitch_deg=12.5",
                                 "site.camera.calibration.road_m=[[0, 0], [10, 0], [10, 5], "
                                 "[0, 5], [5, 2], [2, 1], [1, 1], [3, 4]]"])
    assert cfg.site_values["camera.pitch_deg"] == 12.5
    assert cfg.site_values["camera.calibration.road_m"][1] == [10.0, 0.0]
    with pytest.raises(ConfigError, match="'camera.calibration.road_m'"):
        config.load(overrides=["site.camera.calibration.road_m=[[0, 0], [1]]"])
    with pytest.raises(ConfigError, match="'camera.calibration.image_px' = 'junk'"):
        config.load(overrides=["site.camera.calibration.image_px=junk"])
    saved = tomllib.loads(config.load().to_toml())
    assert (saved["site"]["camera.calibration.image_px"]
            == config.load().site_values["camera.calibration.image_px"])
