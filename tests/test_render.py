"""The synthetic roadside camera (sim/render.py): geometry of what it draws, occlusion, effects,
determinism, the ground truth files, and the real twin through it."""

from __future__ import annotations

import csv
import dataclasses
import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from rampguide import config
from services.guidance.core import Part, VehicleState
from services.perception.camera import CameraSetup
from sim.render import (
    Effects,
    GroundTruthWriter,
    Renderer,
    RenderVehicle,
    RoadScene,
    TwinFeed,
    look_for,
    main,
    read_gt,
)

R2_HEADING = math.atan2(6.87, 98.14)  # the ramp's direction in the default network


@pytest.fixture(scope="module")
def setup() -> CameraSetup:
    return CameraSetup.from_site_values(config.load().site_values)


@pytest.fixture(scope="module")
def scene() -> RoadScene:
    return RoadScene.from_site(config.load().site)


@pytest.fixture(scope="module")
def background(setup, scene):
    return Renderer(setup.camera, scene, effects=Effects.none(), supersample=1).background


def renderer(setup, scene, background, effects=None, seed=0) -> Renderer:
    return Renderer(setup.camera, scene, effects=effects or Effects.none(), seed=seed,
                    background=background)


def r2_point(x_m: float) -> tuple[float, float]:
    """The centre line of R2 at x (the ramp runs from (-99.64, -12.23) to (-1.5, -5.36))."""
    return x_m, -12.23 + (x_m + 99.64) * (6.87 / 98.14)


def test_vehicle_appears_where_its_road_point_projects(setup, scene, background):
    r = renderer(setup, scene, background)
    empty = r.render([]).image
    x, y = r2_point(-60.0)
    car = RenderVehicle("r.1", x, y, R2_HEADING, 20.0, part="r2", distance_m=39.6)
    frame = r.render([car])
    (truth,) = frame.truth
    u, v = truth.contact_px
    x0, y0, x1, y1 = truth.box_px
    expect, seen = setup.camera.project_road(np.array([[x, y]]))
    assert seen[0] and np.allclose((u, v), expect[0], atol=1e-9)
    assert x0 < u < x1 and y0 < v < y1
    # The car stands on the road: its box ends just below the contact point (the nearest
    # bottom edge), and rises well above it; a 4-5 m car at ~70 m is 10-20 px wide here.
    assert 0 < y1 - v < 8 and v - y0 > 5
    assert 8 < x1 - x0 < 30
    assert truth.visibility == 1.0 and truth.in_image_fraction == pytest.approx(1.0, abs=0.02)
    assert (truth.x_m, truth.y_m, truth.part) == (x, y, "r2")
    # It is drawn there and nowhere else.
    diff = np.abs(frame.image.astype(int) - empty.astype(int)).sum(axis=2) > 0
    rows, cols = np.nonzero(diff)
    assert diff[int(v) - 3:int(v) + 1, int(u) - 2:int(u) + 3].all()
    assert rows.min() >= math.floor(y0) - 1 and rows.max() <= math.ceil(y1) + 1
    assert cols.min() >= math.floor(x0) - 1 and cols.max() <= math.ceil(x1) + 1


def test_nearer_vehicle_hides_part_of_the_one_behind(setup, scene, background):
    r = renderer(setup, scene, background)
    near = RenderVehicle("m.near", -70.0, -1.75, 0.0, 25.0)
    far = RenderVehicle("m.far", -62.0, -1.75, 0.0, 25.0)
    alone = {t.vehicle_id: t for t in r.render([far]).truth}
    both = {t.vehicle_id: t for t in r.render([near, far]).truth}
    assert alone["m.far"].visibility == 1.0
    assert both["m.near"].visibility == 1.0
    assert 0.05 < both["m.far"].visibility < 0.95
    # The boxes overlap the way the occlusion says: the far car's box reaches into the near.
    n0, n1 = both["m.near"].box_px, both["m.far"].box_px
    assert n1[3] > n0[1]
    # The order of the input does not matter: painter's order is by distance.
    swapped = {t.vehicle_id: t for t in r.render([far, near]).truth}
    assert swapped["m.far"].visibility == both["m.far"].visibility


def test_vehicle_looks_are_stable_per_id_and_seed():
    a, b = look_for("m0.17", 3), look_for("m0.17", 3)
    assert a == b
    looks = [look_for(f"m0.{i}", 3) for i in range(60)]
    assert len({lk.colour_bgr for lk in looks}) == 60
    assert len({lk.kind for lk in looks}) >= 3
    assert all(3.8 < lk.length_m <= 5.0 and 1.6 < lk.width_m < 2.1 for lk in looks)
    assert look_for("m0.17", 4) != a


def test_a_long_vehicle_is_a_lorry_a_cab_ahead_of_a_taller_box(setup, scene, background):
    lk = look_for("m1.4", 3, 12.0)
    assert lk.kind == "lorry" and lk.heavy and 11.7 <= lk.length_m <= 12.0
    assert 2.4 < lk.width_m < 2.6 and lk.cab_top_m < lk.height_m
    chassis, box, cab = lk.solids()
    # the box behind the cab, both inside the length; the cab at the front, lower than the box
    assert box[:, 0].min() == pytest.approx(-lk.length_m / 2)
    assert box[:, 0].max() < cab[:, 0].min() and cab[:, 0].max() == pytest.approx(lk.length_m / 2)
    assert box[:, 2].max() == pytest.approx(lk.height_m) and cab[:, 2].max() == lk.cab_top_m
    assert lk.shadow_top_m == lk.height_m
    # cars stay cars, whatever their SUMO length up to a lorry's
    assert all(not look_for(f"m0.{i}", 3, 6.5).heavy for i in range(20))
    assert look_for("m0.3", 3) == look_for("m0.3", 3, 5.0)
    # drawn: a lorry at the same place covers far more of the image than a car
    r = renderer(setup, scene, background)
    car = RenderVehicle("m0.1", -60.0, -1.75, 0.0, 25.0, 5.0)
    lorry = RenderVehicle("m1.4", -60.0, -1.75, 0.0, 25.0, 12.0)
    (tc,), (tl,) = r.render([car]).truth, r.render([lorry]).truth
    assert tl.kind == "lorry" and tc.kind != "lorry"
    area = [(t.box_px[2] - t.box_px[0]) * (t.box_px[3] - t.box_px[1]) for t in (tc, tl)]
    assert area[1] > 2.5 * area[0]


def test_a_lorry_seen_from_behind_hides_its_cab_behind_its_box(setup, scene, background):
    # a white box and a coloured cab: where the cab's rear face lies behind the box, the image
    # shows the box
    def coloured(c):
        return max(c) - min(c) > 60

    vid = next(f"m1.{i}" for i in range(500)
               if min(look_for(f"m1.{i}", 0, 12.0).box_colour_bgr) > 200
               and coloured(look_for(f"m1.{i}", 0, 12.0).colour_bgr))
    lk = look_for(vid, 0, 12.0)
    image = renderer(setup, scene, background).render(
        [RenderVehicle(vid, -80.0, -1.75, 0.0, 25.0, 12.0)]).image
    cam = setup.camera
    behind = np.array([[-80.0 + lk.length_m / 2 - lk.cab_length_m, -1.75, z]
                       for z in (1.0, 1.8, 2.5)])
    for u, v in cam.camera_to_pixels(cam.to_camera(behind)):
        px = image[int(round(v)), int(round(u))].astype(int)
        assert px.min() > 100 and px.max() - px.min() < 20, (u, v, px)


def test_a_lorry_coming_shows_its_head_lights_on_its_cab(setup, scene):
    from services.perception.train import turn_round

    vid = next(f"m1.{i}" for i in range(500)
               if max(c := look_for(f"m1.{i}", 0, 12.0).colour_bgr) - min(c) > 60)
    lk = look_for(vid, 0, 12.0)
    cam = turn_round(setup.camera)
    r = Renderer(cam, scene, effects=Effects.none(), supersample=1)
    image = r.render([RenderVehicle(vid, -60.0, -1.75, 0.0, 25.0, 12.0)]).image
    quads = lk.lights()[3:] + np.array([-60.0, -1.75, 0.0])
    for centre in quads.mean(axis=1):
        u, v = cam.camera_to_pixels(cam.to_camera(centre[None]))[0]
        px = image[int(round(v)), int(round(u))].astype(int)
        assert px.min() > 150 and px.max() - px.min() < 30, (u, v, px)  # a head light


def traffic(t_s: float) -> list[RenderVehicle]:
    cars = [RenderVehicle(f"m0.{i}", -90.0 + 17.0 * i + 27.0 * t_s, -1.75, 0.0, 27.0)
            for i in range(14)]
    for i in range(4):
        x, y = r2_point(-95.0 + 22.0 * i + 18.0 * t_s)
        cars.append(RenderVehicle(f"r.{i}", x, y, R2_HEADING, 18.0))
    return cars


def test_same_seed_same_frames_other_seed_other_frames(setup, scene, background):
    def run(seed):
        r = renderer(setup, scene, background, Effects(), seed)
        return [r.render(traffic(k / 25.0)) for k in range(4)]

    a, b, c = run(7), run(7), run(8)
    for fa, fb in zip(a, b, strict=True):
        assert np.array_equal(fa.image, fb.image)
        assert fa.truth == fb.truth
    assert not np.array_equal(a[3].image, c[3].image)


@pytest.mark.parametrize("name, on", [
    ("shake", dict(shake_std_deg=0.1, shake_roll_std_deg=0.03)),
    ("illumination", dict(gain_std=0.1, offset_std_dn=5.0)),
    ("noise", dict(noise_std_dn=3.0)),
    ("motion blur", dict(exposure_s=0.02)),
    ("lens blur", dict(lens_blur_px=1.0)),
    ("shadows", dict(shadows=True)),
])
def test_each_effect_changes_the_image_only_when_on(setup, scene, background, name, on):
    cars = traffic(0.0)
    plain = [renderer(setup, scene, background).render(cars) for _ in range(2)]
    assert np.array_equal(plain[0].image, plain[1].image)  # nothing changes by itself
    effects = dataclasses.replace(Effects.none(), **on)
    r = renderer(setup, scene, background, effects, seed=1)
    frames = [r.render(cars) for _ in range(3)]
    assert not np.array_equal(frames[0].image, plain[0].image), name
    if name in ("shake", "illumination", "noise"):
        # Processes in time: the same scene looks different from frame to frame.
        assert not np.array_equal(frames[0].image, frames[2].image), name
    else:
        assert np.array_equal(frames[0].image, frames[2].image), name


def test_effects_do_what_they_say(setup, scene, background):
    cars = traffic(0.0)
    plain = renderer(setup, scene, background).render(cars)
    base = plain.image.astype(float)
    noisy = renderer(setup, scene, background, Effects(**{**_off(), "noise_std_dn": 3.0})
                     ).render(cars).image.astype(float)
    unsaturated = (base > 10) & (base < 245)
    assert (noisy - base)[unsaturated].std() == pytest.approx(3.0, rel=0.15)
    # Motion blur smears moving cars along their motion only: parked cars stay sharp, and
    # pixels far from any car are untouched.
    qx, qy = r2_point(-60.0)
    parked = [RenderVehicle("p", -60.0, -1.75, 0.0, 0.0),
              RenderVehicle("q", qx, qy, R2_HEADING, 40.0)]
    still = renderer(setup, scene, background).render(parked)
    blurred = renderer(setup, scene, background, Effects(**{**_off(), "exposure_s": 0.05})
                       ).render(parked)
    changed = np.abs(blurred.image.astype(int) - still.image.astype(int)).sum(axis=2) > 0
    boxes = {t.vehicle_id: t.box_px for t in still.truth}
    px0, py0, px1, py1 = boxes["p"]
    assert not changed[int(py0) - 1:int(py1) + 2, int(px0) - 1:int(px1) + 2].any()
    qx0, qy0, qx1, qy1 = boxes["q"]
    assert changed[int(qy0):int(qy1) + 1, int(qx0):int(qx1) + 1].any()
    rows, cols = np.nonzero(changed)
    assert rows.min() >= qy0 - 4 and rows.max() <= qy1 + 4
    # Shadows darken the road beside the car (the sun is behind-left of the camera, so the
    # shadow falls ahead and to the right) and nothing else.
    shaded = renderer(setup, scene, background, Effects(**{**_off(), "shadows": True})
                      ).render(parked[:1]).image.astype(int)
    lone = renderer(setup, scene, background).render(parked[:1]).image.astype(int)
    delta = (shaded - lone).sum(axis=2)
    assert (delta <= 0).all() and (delta < -30).sum() > 10
    # Lens blur lowers the image's high-frequency energy.
    soft = renderer(setup, scene, background, Effects(**{**_off(), "lens_blur_px": 1.0})
                    ).render(cars).image
    assert _sharpness(soft) < 0.8 * _sharpness(plain.image)
    # Illumination gain changes the brightness of the whole frame.
    lit = renderer(setup, scene, background, Effects(**{**_off(), "gain_std": 0.2}))
    frame = lit.render(cars).image.astype(float)
    both = unsaturated & (frame > 5) & (frame < 250)
    gain = float(np.sum(frame[both] * base[both]) / np.sum(base[both] ** 2))
    assert abs(gain - 1.0) > 0.01
    # One gain for every pixel: what is left is rounding to whole numbers.
    assert np.abs(frame - base * gain)[both].mean() < 0.5


def _off() -> dict:
    return dataclasses.asdict(Effects.none())


def _sharpness(img: np.ndarray) -> float:
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
    return float(np.abs(cv2.Laplacian(gray, cv2.CV_64F)).mean())


def test_shaken_frames_report_the_pose_they_were_taken_with(setup, scene, background):
    r = renderer(setup, scene, background, Effects(**{**_off(), "shake_std_deg": 0.2}), seed=5)
    car = RenderVehicle("m", -40.0, -1.75, 0.0, 0.0)
    frames = [r.render([car]) for _ in range(5)]
    assert len({f.camera.yaw_deg for f in frames}) == 5
    for f in frames:
        (t,) = f.truth
        expect, _ = f.camera.project_road(np.array([[-40.0, -1.75]]))
        assert np.allclose(t.contact_px, expect[0], atol=1e-9)
    # The background is warped by the turn: it matches the road rendered from the shaken pose
    # directly, and not the unshaken view.
    shaken = r.render([])
    direct = Renderer(shaken.camera, scene, effects=Effects.none(), supersample=1).render([])
    unshaken = renderer(setup, scene, background).render([])
    err = np.abs(shaken.image.astype(int) - direct.image.astype(int))[8:-8, 8:-8].mean()
    off = np.abs(unshaken.image.astype(int) - direct.image.astype(int))[8:-8, 8:-8].mean()
    assert err < 2.0 and off > 2 * err


def test_ground_truth_files_parse_and_boxes_lie_in_the_image(setup, scene, background, tmp_path):
    r = renderer(setup, scene, background, Effects(), seed=1)
    writer = GroundTruthWriter(tmp_path / "seq")
    n_truth = 0
    for k in range(5):
        frame = r.render(traffic(k / 25.0 + 2.0))
        writer.add(frame)
        n_truth += len(frame.truth)
    writer.close({"camera_id": setup.camera_id})
    rows = read_gt(tmp_path / "seq" / "gt" / "gt.txt")
    assert len(rows) == n_truth > 20
    w, h = setup.camera.width_px, setup.camera.height_px
    for frame_no, tid, left, top, width, height, conf, cls, vis in rows:
        assert 1 <= frame_no <= 5 and tid >= 1 and conf == 1 and cls == 3
        assert 0 <= vis <= 1 and width > 0 and height > 0
        # MOTChallenge is 1-based: the image spans [1, w + 1) x [1, h + 1).
        assert left >= 1 - 1e-6 and top >= 1 - 1e-6
        assert left + width <= w + 1 + 1e-6 and top + height <= h + 1 + 1e-6
    with open(tmp_path / "seq" / "positions.csv") as fh:
        pos = list(csv.DictReader(fh))
    assert len(pos) == n_truth
    for p in pos:
        ((u, v),), _ = setup.camera.project_road(np.array([[float(p["x_m"]), float(p["y_m"])]]))
        assert abs(float(p["u_px"]) - u) < 3 and abs(float(p["v_px"]) - v) < 3  # shake only
    assert "seqLength=5" in (tmp_path / "seq" / "seqinfo.ini").read_text()


class _FakeVehicles:
    def __init__(self):
        self.front: dict[str, tuple[float, float, float, str]] = {}

    def getPosition(self, vid):  # noqa: N802 - the TraCI name
        return self.front[vid][:2]

    def getAngle(self, vid):  # noqa: N802
        return self.front[vid][2]

    def getLaneID(self, vid):  # noqa: N802
        return self.front[vid][3]


class _FakeLanes:
    def getShape(self, lane_id):  # noqa: N802
        y = {"merge_0": -5.25, "merge_1": -1.75}[lane_id]
        return [(-100.0, y), (500.0, y)]


class _FakeArm:
    """A straight two-lane road; one car at 20 m/s changes lanes between t = 1.0 and 1.5 s."""

    def __init__(self):
        self.t, self.step_s = 0.0, 0.5
        self.traci = SimpleNamespace(vehicle=_FakeVehicles(), lane=_FakeLanes())
        self._put()

    def _lane(self):
        return 0 if self.t < 1.25 else 1

    def _put(self):
        y = -5.25 if self._lane() == 0 else -1.75
        # Right after its jump SUMO's angle is the front-to-rear line across both lanes.
        angle = 90.0 - math.degrees(math.atan2(3.5, 5.0)) if self.t == 1.5 else 90.0
        self.traci.vehicle.front["c"] = (20.0 * self.t + 2.5, y, angle, f"merge_{self._lane()}")

    def step(self):
        self.t += self.step_s
        self._put()

    def done(self):
        return self.t > 100

    def snapshot(self):
        part = Part.R3 if self._lane() == 0 else Part.MAINLINE
        return [VehicleState("c", part, 20.0 * self.t, 20.0, lane=0)]


def test_twin_feed_interpolates_and_draws_lane_changes_out():
    feed = TwinFeed(_FakeArm(), lane_change_s=3.0)
    ys, xs, headings, sumo_ys = [], [], [], []
    for k in range(0, 150):
        t = k * 0.04
        assert feed.advance_to(t)
        (v,) = feed.states_at(t)
        xs.append(v.x_m)
        ys.append(v.y_m)
        sumo_ys.append(v.sumo_y_m)
        headings.append(v.heading_rad)
    xs, ys = np.array(xs), np.array(ys)
    # Between steps the car moves on at its speed: the footprint centre is 2.5 m behind the
    # front bumper SUMO reports (while it drifts sideways, turned by a few degrees).
    t = np.arange(150) * 0.04
    steady = (t <= 1.0) | (t >= 4.0)
    assert np.allclose(xs[steady], 20.0 * t[steady], atol=1e-9)
    assert np.allclose(xs, 20.0 * t, atol=0.02)
    # The lateral move is spread over 3 s from the step before the change, never a jump, and
    # ends in the new lane; SUMO's own position is in the new lane one step later.
    assert np.abs(np.diff(ys)).max() < 0.08
    assert ys[0] == -5.25 and ys[-1] == pytest.approx(-1.75)
    # Half way through (u = 0.5 at t = 2.5 s), the front is half way across and the car points
    # 5 degrees to the left (lateral 1.75 m/s at 20 m/s); the centre trails the front by 2.5 m
    # along that line.
    k = 62
    u = (k * 0.04 - 1.0) / 3.0
    tilt = math.atan2(3.5 * 6 * u * (1 - u) / 3.0, 20.0)
    assert headings[k] == pytest.approx(tilt, abs=1e-9) and tilt > math.radians(4.9)
    front_y = -5.25 + 3.5 * u * u * (3 - 2 * u)
    assert ys[k] == pytest.approx(front_y - 2.5 * math.sin(tilt), abs=1e-9)
    # SUMO's footprint: front in the new lane at 1.5 s, rear still across the old one; one step
    # later all of it is in the new lane. The drawn car has only begun to move over.
    at_step = 38  # t = 1.52 s, 4 % into the step from 1.5 s to 2.0 s
    across = -1.75 - 2.5 * math.sin(math.atan2(3.5, 5.0))
    assert sumo_ys[at_step] == pytest.approx(across + 0.04 * (-1.75 - across))
    assert sumo_ys[50] == pytest.approx(-1.75) and ys[at_step] < -4.5
    assert headings[0] == 0.0 and headings[-1] == 0.0


@pytest.mark.sumo
def test_real_twin_renders_to_a_sequence(tmp_path):
    out = tmp_path / "seq"
    assert main(["--seed", "3", "--frames", "8", "--start-s", "80", "--out", str(out),
                 "--video", str(out / "v.mp4"), "--png"]) == 0
    rows = read_gt(out / "gt" / "gt.txt")
    assert rows and {r[0] for r in rows} <= set(range(1, 9))
    assert len(list((out / "img1").glob("*.png"))) == 8
    assert (out / "v.mp4").stat().st_size > 1000
    img = cv2.imread(str(out / "img1" / "000001.png"))
    assert img.shape == (360, 640, 3)
    with open(out / "positions.csv") as fh:
        pos = list(csv.DictReader(fh))
    # Mainline cars are on the mainline lane's centre line, pointing along it; upstream of the
    # gore the station SUMO gives is the front bumper's, 2.5 m ahead of the footprint centre
    # (the edge is 800 m long to SUMO and 798.5 m drawn: up to 1.5 m of stretch).
    main_rows = [p for p in pos if p["part"] == "mainline"]
    assert main_rows
    for p in main_rows:
        assert float(p["y_m"]) == pytest.approx(-1.75, abs=0.05)
        assert abs(float(p["heading_rad"])) < 1e-3
    upstream = [p for p in main_rows if float(p["distance_m"]) < 800.0]
    assert upstream
    for p in upstream:
        station = float(p["distance_m"]) - 800.0
        assert float(p["x_m"]) == pytest.approx(station - 2.5, abs=1.6)
