"""The camera-fed guided arm (sim/camera_arm.py) on a short real run: SUMO, rendered frames, the
committed detector, tracker, fusion, OBU binding by position and guidance in one process."""

import json
import math

import pytest

from rampguide import config
from sim.camera_arm import CameraArmResult, run_camera_arm
from sim.compare import fuel_saving
from sim.runner import ArmResult, PreparedRun, run_arm

pytestmark = [pytest.mark.sumo, pytest.mark.slow]

SEED = 1
RATE_HZ = 10.0
# A minute of simulated time in all: 20 s warm-up, 40 s window, at most 20 s of drain; a busy
# ramp so that a handful of equipped vehicles pass the camera.
SHORT = ["sim.warmup_s=20", "sim.window_s=40", "sim.drain_max_s=20", "sim.ramp_vph=600"]
POS_MEDIAN_TOL_M = 1.5   # measured about 0.9-1.0 m
POS_P90_TOL_M = 5.0      # measured about 3 m near the camera


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cfg = config.load(overrides=SHORT)
    prep = PreparedRun(cfg, SEED, tmp_path_factory.mktemp("camera-arm"))
    trace_base: dict = {}
    trace_cam: dict = {}
    base = run_arm(cfg, SEED, False, prepared=prep, trace=trace_base)
    cam = run_camera_arm(cfg, SEED, camera_rate_hz=RATE_HZ, prepared=prep, trace=trace_cam)
    return cfg, base, cam, trace_base, trace_cam


def test_the_camera_chain_runs_end_to_end(runs):
    _cfg, base, cam, _tb, _tc = runs
    assert isinstance(cam, CameraArmResult) and isinstance(cam, ArmResult)
    p = cam.perception
    assert p["frames"] == pytest.approx(cam.sim_end_s * RATE_HZ, abs=1)
    assert p["bad_frames"] == 0
    assert p["detections"] > 2 * p["frames"], "the rendered traffic should be detected"
    assert p["tracks"] > 0 and p["fused_vehicles"] > 0 and p["bindings"] >= 3
    assert cam.set_size == base.set_size
    assert math.isfinite(fuel_saving(base, cam))


def test_the_camera_fed_arm_advises_the_equipped_vehicles_it_binds(runs):
    _cfg, _base, cam, _tb, _tc = runs
    p = cam.perception
    assert cam.advised_vehicles >= 3, "ramp vehicles of the window should receive advice"
    assert p["advice_delivered"] >= 20
    assert p["delivered_share"] >= 0.9, p
    # advice reaches the SUMO vehicle the fused track really follows
    assert p["delivered_right_share"] >= 0.95, p
    # the camera sees R2 from near its start (-100 m): advice starts on R2
    assert -100.0 <= p["first_advice_station_median_m"] <= -20.0, p


def test_the_advice_moves_the_equipped_vehicles(runs):
    """The arms differ only by the advice applied, so a ramp vehicle driving differently from
    the baseline is the advice at work."""
    _cfg, _base, _cam, trace_base, trace_cam = runs
    moved = 0
    for vid, rows in trace_cam.items():
        if not vid.startswith("r."):
            continue
        base_speed = {t: v for t, _road, _pos, v, _lane in trace_base.get(vid, [])}
        diffs = [abs(v - base_speed[t]) for t, _road, _pos, v, _lane in rows if t in base_speed]
        if diffs and max(diffs) > 1.0:
            moved += 1
    assert moved >= 2


def test_fused_positions_agree_with_the_truth(runs):
    _cfg, _base, cam, _tb, _tc = runs
    p = cam.perception
    assert p["pos_err_near_median_m"] <= POS_MEDIAN_TOL_M, p
    assert p["pos_err_near_p90_m"] <= POS_P90_TOL_M, p
    assert p["pos_err_bound_median_m"] <= POS_MEDIAN_TOL_M, p
    # the camera sees nearly every vehicle from the start of R2 to past the end of the gore
    for b in p["recall_by_station"]:
        if -90.0 <= b["from_m"] and b["to_m"] <= 90.0 and b["true"] >= 10:
            assert b["recall"] >= 0.85, b


def test_no_collisions(runs):
    _cfg, base, cam, _tb, _tc = runs
    assert base.collisions == 0
    assert cam.collisions == 0
    assert cam.teleports == 0


def test_a_second_pole_upstream_sees_what_the_site_camera_cannot(tmp_path):
    """With deploy/sites/cameras/cam2.toml beside the site camera, both cameras' tracks reach
    fusion, and vehicles 120-180 m upstream of the gore (out of the site camera's view) are
    seen."""
    cfg = config.load(overrides=["sim.warmup_s=20", "sim.window_s=20", "sim.drain_max_s=10"])
    cam2 = config.with_camera(cfg, config.ROOT / "deploy" / "sites" / "cameras" / "cam2.toml")
    prep = PreparedRun(cfg, SEED, tmp_path)
    two = run_camera_arm(cfg, SEED, camera_rate_hz=RATE_HZ, prepared=prep,
                         extra_cameras=[cam2]).perception
    assert two["camera_ids"] == ["cam1", "cam2"]
    assert [c["camera_id"] for c in two["cameras"]] == ["cam1", "cam2"]
    for c in two["cameras"]:
        assert c["frames"] > 100 and c["tracks"] > 100 and c["bad_frames"] == 0, c
        assert c["stabilizer"]["registered"] > 0.9 * c["frames"], c
    assert two["frames"] == sum(c["frames"] for c in two["cameras"])
    upstream = [b for b in two["recall_by_station"]
                if -180.0 <= b["from_m"] and b["to_m"] <= -120.0 and b["true"]]
    assert upstream and all(b["recall"] >= 0.6 for b in upstream), upstream
    with pytest.raises(ValueError, match="camera ids must differ"):
        run_camera_arm(cfg, SEED, camera_rate_hz=RATE_HZ, prepared=prep, extra_cameras=[cfg])


def test_the_table_is_rebuilt_from_saved_runs_and_a_bad_row_is_refused(tmp_path, capsys):
    from sim.camera_arm import main

    short = [a for s in ("sim.warmup_s=20", "sim.window_s=20", "sim.drain_max_s=10")
             for a in ("--set", s)]
    assert main(["--seeds", "1", *short, "--out", str(tmp_path / "a")]) == 0
    table = (tmp_path / "a" / "table.md").read_text()
    runs = tmp_path / "a" / "runs.jsonl"
    assert main([*short, "--from-runs", str(runs), "--from-runs", str(runs),
                 "--out", str(tmp_path / "b")]) == 0
    # the same table but for the wall time of the summary itself, which the table omits
    assert (tmp_path / "b" / "table.md").read_text() == table
    # two seeds in two processes: seed 1 as the single process ran it
    assert main(["--seeds", "2", "--jobs", "2", *short, "--out", str(tmp_path / "j")]) == 0
    pooled = [json.loads(line)
              for line in (tmp_path / "j" / "runs.jsonl").read_text().splitlines()]
    single = json.loads(runs.read_text())
    assert [r["seed"] for r in pooled] == [1, 2]
    # (equal but for the order fuel is summed over vehicles, which follows string hashing)
    for arm in ("baseline", "truth", "camera"):
        assert pooled[0][arm]["fuel_g"] == pytest.approx(single[arm]["fuel_g"], rel=1e-12), arm
    bad = tmp_path / "bad.jsonl"
    bad.write_text(runs.read_text() + '{"seed": 2}\n')
    capsys.readouterr()
    assert main([*short, "--from-runs", str(bad), "--out", str(tmp_path / "c")]) == 2
    assert f"{bad}:2: not a camera-arm run row" in capsys.readouterr().err
