"""The camera pipeline with the committed model: rendered frames -> tracks in road coordinates,
the perception service as a real process on the bus, the tracking evaluation, the real clips."""

from __future__ import annotations

import csv
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from rampguide import bus as busmod
from rampguide import config
from schemas import messages as m
from tests.procs import free_port, output, processes, service

VIDEO = Path(__file__).resolve().parents[2] / "shared" / "data" / "video"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """40 frames of the site camera on the twin (seed 5), PNGs plus ground truth."""
    from sim.render import main as render_main

    out = tmp_path_factory.mktemp("seq")
    assert render_main(["--seed", "5", "--frames", "40", "--start-s", "120", "--out",
                        str(out), "--png"]) == 0
    with open(out / "positions.csv") as fh:
        pos = list(csv.DictReader(fh))
    return out, pos


def _truth_by_frame(pos):
    by = defaultdict(list)
    for p in pos:
        if float(p["visibility"]) >= 0.5:
            by[int(p["frame"]) - 1].append(p)
    return by


@pytest.mark.sumo
def test_pipeline_tracks_rendered_vehicles_at_their_true_road_position(rendered):
    import cv2

    from services.perception.main import build_pipeline

    out, pos = rendered
    cfg = config.load()
    _setup, _fit, pipe = build_pipeline(cfg, None)
    truth = _truth_by_frame(pos)
    errors, ids_per_vehicle = [], defaultdict(set)
    for k, f in enumerate(sorted((out / "img1").glob("*.png"))):
        img = cv2.imread(str(f))
        res = pipe.process(img, t_ns=int(k * 40e6), frame_index=k)
        # the messages are the schema's and survive the wire
        assert m.decode(m.encode(res.tracks), m.CameraTracks) == res.tracks
        assert m.decode(m.encode(res.detections), m.Detections) == res.detections
        assert res.tracks.frame_index == k and res.tracks.camera_id == pipe.camera_id
        if k < 5:  # tracks need a few frames to be confirmed
            continue
        for tr in res.tracks.tracks:
            near = [p for p in truth[k] if p["part"] == tr.part
                    and abs(float(p["distance_m"]) - tr.distance_m) < 4.0]
            if near:
                best = min(near, key=lambda p: abs(float(p["distance_m"]) - tr.distance_m))
                errors.append(abs(float(best["distance_m"]) - tr.distance_m))
                ids_per_vehicle[best["vehicle_id"]].add(tr.track_id)
    assert pipe.counters.frames == 40 and pipe.counters.detections > 40
    assert len(errors) > 60, f"only {len(errors)} tracks near a true vehicle"
    # the site's point offset turns the box's contact point into the front bumper's station
    assert float(np.median(errors)) < 1.5
    # most vehicles keep one id over the 40 frames
    single = sum(1 for ids in ids_per_vehicle.values() if len(ids) == 1)
    assert single >= 0.7 * len(ids_per_vehicle)


@pytest.mark.sumo
def test_the_service_can_run_the_detector_at_a_second_size(rendered):
    import cv2

    from services.perception.main import build_pipeline
    from services.perception.scales import ScaledDetector

    out, _pos = rendered
    _s, _f, once = build_pipeline(config.load(), None)
    assert not isinstance(once.detector, ScaledDetector)  # off by default
    _s, _f, twice = build_pipeline(config.load(overrides=["perception.second_scale=0.25"]),
                                   None)
    assert isinstance(twice.detector, ScaledDetector)
    assert twice.detector.width_px is None and twice.detector.second_scale_min_height == 0.25
    for k, f in enumerate(sorted((out / "img1").glob("*.png"))[:4]):
        img = cv2.imread(str(f))
        a = once.process(img, t_ns=int(k * 40e6), frame_index=k).detections.detections
        b = twice.process(img, t_ns=int(k * 40e6), frame_index=k).detections.detections
        # the first run's short boxes are all there; the second size only adds tall ones
        short = {(d.x1_px, d.y1_px, d.x2_px, d.y2_px) for d in a if d.y2_px - d.y1_px < 90}
        assert short <= {(d.x1_px, d.y1_px, d.x2_px, d.y2_px) for d in b}
        assert all(d.y2_px - d.y1_px >= 0.25 * img.shape[0] for d in b
                   if (d.x1_px, d.y1_px, d.x2_px, d.y2_px) not in
                   {(e.x1_px, e.y1_px, e.x2_px, e.y2_px) for e in a})
    with pytest.raises(config.ConfigError, match="perception.second_scale"):
        config.load(overrides=["perception.second_scale=1.5"])


def test_the_point_offset_is_the_cameras_own(rendered, tmp_path):
    import cv2

    from services.perception.main import build_pipeline

    out, _pos = rendered
    base = config.load()
    assert base.site_values["camera.point_offset_m"] == 3.5
    _s, _f, pipe = build_pipeline(base, None)
    _s, _f, bare = build_pipeline(config.load(overrides=["site.camera.point_offset_m=0"]), None)
    shifts = []
    for k, f in enumerate(sorted((out / "img1").glob("*.png"))[:12]):
        img = cv2.imread(str(f))
        a = pipe.process(img, t_ns=int(k * 40e6), frame_index=k).tracks.tracks
        b = bare.process(img, t_ns=int(k * 40e6), frame_index=k).tracks.tracks
        assert [t.track_id for t in a] == [t.track_id for t in b]
        shifts += [ta.distance_m - tb.distance_m for ta, tb in zip(a, b, strict=True)]
    assert len(shifts) > 10 and np.allclose(shifts, 3.5)
    # another pole of the site brings its own offset in its camera file
    cam2 = config.ROOT / "deploy" / "sites" / "cameras" / "cam2.toml"
    other = tmp_path / "cam3.toml"
    other.write_text(cam2.read_text().replace('id = "cam2"', 'id = "cam3"').replace(
        "point_offset_m = 3.5", "point_offset_m = 4.25"))
    _s, _f, pipe3 = build_pipeline(config.with_camera(base, other), None)
    assert pipe3.point_offset_m == 4.25 and pipe3.camera_id == "cam3"
    without = tmp_path / "cam4.toml"
    without.write_text("\n".join(ln for ln in other.read_text().splitlines()
                                 if "point_offset_m" not in ln))
    with pytest.raises(config.ConfigError, match="missing key 'camera.point_offset_m'"):
        config.with_camera(base, without)


@pytest.mark.sumo
def test_tracks_beyond_the_camera_range_are_counted_not_published(rendered):
    import cv2

    from services.perception.main import build_pipeline

    out, _pos = rendered
    cfg = config.load(overrides=["site.camera.max_range_m=80"])
    setup, _fit, pipe = build_pipeline(cfg, None)
    pole = np.array([setup.camera.x_m, setup.camera.y_m])
    published = 0
    for k, f in enumerate(sorted((out / "img1").glob("*.png"))[:20]):
        res = pipe.process(cv2.imread(str(f)), t_ns=int(k * 40e6), frame_index=k)
        for tr in res.tracks.tracks:
            assert np.hypot(tr.x_m - pole[0], tr.y_m - pole[1]) <= 80.0
            published += 1
    assert published > 20 and pipe.counters.beyond_range > 20, pipe.counters
    with pytest.raises(ValueError, match="camera_xy_m"):
        type(pipe)("c", None, None, np.eye(3), None, max_range_m=50.0)


@pytest.mark.sumo
def test_perception_service_publishes_tracks_of_its_camera_on_the_bus(rendered, tmp_path):
    out, _pos = rendered
    hub = free_port()
    site = config.load().site.name
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "test", "perception",
                          site, heartbeat_period_s=None)
    got: list[tuple[object, str]] = []
    lock = threading.Lock()

    def on(msg, key):
        with lock:
            got.append((msg, key))

    bus.subscribe("cam.tracks", on)
    bus.subscribe("cam.detections", on)
    try:
        proc = service("services.perception.main", hub, "--source", str(out / "img1"),
                       "--fps", "25", "--max-frames", "40")
        with processes(proc):
            # paced at 25 fps: 40 frames take 1.6 s once the model has loaded
            t_end = time.monotonic() + 90.0
            while proc.poll() is None and time.monotonic() < t_end:
                time.sleep(0.2)
            assert proc.returncode == 0, output(proc)
        log = output(proc)
    finally:
        bus.close()
    with lock:
        tracks = [x for x, _ in got if isinstance(x, m.CameraTracks)]
        dets = [x for x, _ in got if isinstance(x, m.Detections)]
        keys = {k for _, k in got}
    assert len(tracks) >= 30 and len(dets) >= 30, log
    assert all(t.camera_id == "cam1" for t in tracks)
    assert all("/cam/cam1/" in k for k in keys)
    assert sum(len(t.tracks) for t in tracks) > 40
    assert "stopped" in log and "'frames': 40" in log


def test_perception_service_refuses_a_missing_source_clearly(tmp_path):
    hub = free_port()
    proc = service("services.perception.main", hub, "--source", str(tmp_path / "none.mp4"))
    with processes(proc):
        proc.wait(timeout=60)
    assert proc.returncode == 2
    assert "none.mp4" in output(proc)


@pytest.mark.sumo
def test_tracking_evaluation_scores_every_variant(tmp_path):
    from services.perception.evaluate import VARIANTS, run

    res = run(None, tmp_path, frames=30, seeds=(2001,), log=lambda s: None)
    assert set(res["variants"]) == set(VARIANTS)
    for name, s in res["variants"].items():
        assert 0.0 <= s["HOTA"] <= 1.0 and 0.0 <= s["IDF1"] <= 1.0, name
        assert s["recall"] > 0.3, name
        assert np.isfinite(s["pos_err_median_m"]), name
    # the offset that makes the contact point a front bumper is about a car length
    assert 2.0 < res["variants"]["default"]["point_offset_m"] < 6.0
    # default, default-centre, default-unstabilised, default-every-birth
    assert (tmp_path / "table.md").read_text().count("| default") == 4
    assert (tmp_path / "metrics.json").is_file()


def test_tracking_evaluation_refuses_a_lorry_share_out_of_range(tmp_path, capsys):
    from services.perception.evaluate import main

    assert main(["--heavy-share", "0.9", "--out", str(tmp_path / "e")]) == 2
    assert "--heavy-share 0.9" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


@pytest.mark.skipif(not (VIDEO / "highway_cctv_320x240_25fps.avi").is_file(),
                    reason="the shared CCTV clip is not here")
def test_real_cctv_clip_gives_crossing_tracks_and_a_contact_sheet(tmp_path):
    import cv2

    from services.perception.footage import CLIPS, run_clip
    from services.perception.model import Detector

    name = "highway_cctv_320x240_25fps.avi"
    # the first 150 frames only (the whole clip is in `rampguide eval footage`)
    src_path = VIDEO / name
    cap = cv2.VideoCapture(str(src_path))
    short = tmp_path / "short"
    short.mkdir()
    for i in range(150):
        ok, img = cap.read()
        if not ok:
            break
        cv2.imwrite(str(short / f"{i:06d}.png"), img)
    cap.release()
    from services.perception.crossings import reference_for

    r = run_clip(short, Detector(), CLIPS[name]["mask"], 25.0, sheet=tmp_path / "s.png",
                 reference=reference_for(name), heldout_from=75, scans=tmp_path / "scans")
    assert r["frames"] == 150
    assert r["tracks_crossing"] >= 3
    assert r["pseudo_label_tracks"] >= 3
    assert (tmp_path / "s.png").stat().st_size > 10_000
    # the hand-counted crossings of those 150 frames, and the tracks' on the same lines
    whole, late = r["count_lines"]["whole_clip"], r["count_lines"]["heldout"]
    assert whole["totals"]["counted"] == 15 and whole["through"]["vehicles"] == 6, whole
    assert whole["totals"]["matched"] >= 12, whole  # the rendered-only weights find most
    # from frame 75 to the end margin (141): R04, R05 and R06 at the far line, R06 and R07 at
    # the near one, L02 and L03 (twice) on the left
    assert late["totals"]["counted"] == 8, late
    assert len(r["line_scans"]) == 5  # where the lines are, and one scan per line
    assert all(Path(p).stat().st_size > 10_000 for p in r["line_scans"])


@pytest.mark.shared_data
def test_frames_of_another_size_than_the_calibration_give_detections_but_no_tracks():
    clip = VIDEO / "highway_cctv_320x240_25fps.avi"  # 320x240; the site camera is 640x360
    hub = free_port()
    site = config.load().site.name
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "test", "perception",
                          site, heartbeat_period_s=None)
    got: list[object] = []
    lock = threading.Lock()

    def on(msg, _key):
        with lock:
            got.append(msg)

    bus.subscribe("cam.tracks", on)
    bus.subscribe("cam.detections", on)
    try:
        proc = service("services.perception.main", hub, "--source", str(clip), "--fps", "25",
                       "--max-frames", "40")
        with processes(proc):
            proc.wait(timeout=90)
            assert proc.returncode == 0, output(proc)
        log = output(proc)
    finally:
        bus.close()
    with lock:
        dets = [x for x in got if isinstance(x, m.Detections)]
        tracks = [x for x in got if isinstance(x, m.CameraTracks)]
    assert len(dets) >= 30 and not tracks, log
    assert "320x240 but camera cam1 is calibrated at 640x360" in log
    assert "size_mismatch 40" in log
