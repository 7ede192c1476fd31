"""Several cameras, one fused stream: the fusion core on synthetic traffic, then the twin cameras
and the denoise service as real processes on loopback, checked against SUMO's ground truth."""

from __future__ import annotations

import json
import math
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from rampguide import bus as busmod
from rampguide import config
from schemas.messages import CameraTracks, Track, Trajectories, encode
from services.denoise.fusion import Fusion
from services.guidance.core import Geometry, Part, VehicleState
from sim.cameras import CameraSource, CameraView, default_views
from tests.procs import free_port, output, processes, service

GEO = Geometry(800.0, 150.0, 100.0, 150.0, 100 / 3.6)
T0 = 1_700_000_000_000_000_000


def _ns(t_s: float) -> int:
    return T0 + round(t_s * 1e9)


def _mainline(vid: str, station: float, speed: float, lane: int = 0) -> VehicleState:
    return VehicleState(vid, Part.MAINLINE, station + GEO.upstream_length_m, speed, 0.0, lane)


def _station(t) -> float:
    return GEO.station(VehicleState("", Part(t.part), t.distance_m, 0.0))


def _run(sources, fusion, snapshots, dt):
    """Feed every camera every frame; the fused snapshot after each frame."""
    out = []
    for k, snap in enumerate(snapshots):
        t_ns = _ns(k * dt)
        for src in sources:
            fusion.on_tracks(CameraTracks(t_ns=t_ns, camera_id=src.view.camera_id,
                                          frame_index=k, tracks=src.tracks(snap, k)))
        traj = fusion.trajectories(t_ns, "test")
        encode(traj)  # what the service would publish must pass the schema
        out.append(traj)
    return out


def _two_cameras(noise: float = 0.0):
    rng = np.random.default_rng(5)
    return [CameraSource(CameraView("a", -300.0, -100.0), rng, noise, geo=GEO),
            CameraSource(CameraView("b", -140.0, 100.0), rng, noise, geo=GEO)]


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_one_vehicle_keeps_one_id_through_the_handover(noise):
    fusion = Fusion(GEO, meas_std_m=max(noise, 0.1))
    dt = 0.1
    snaps = [[_mainline("sumo.7", -290.0 + 25.0 * k * dt, 25.0)] for k in range(int(15 / dt))]
    out = _run(_two_cameras(noise), fusion, snaps, dt)
    ids = {t.vehicle_id for m in out for t in m.trajectories}
    assert ids == {"f1"}
    assert all(len(m.trajectories) <= 1 for m in out)
    assert fusion.counters.handovers == 1 and fusion.counters.new_vehicles == 1
    # After two seconds of tracking the speed is right, in both fields of view and the overlap.
    late = [m.trajectories[0] for m in out[20:] if m.trajectories]
    assert len(late) > 100
    err = np.array([abs(t.speed_mps - 25.0) for t in late])
    overlap = np.array([abs(t.speed_mps - 25.0) for t in late if -140 <= _station(t) <= -100])
    assert len(overlap) > 10
    if noise == 0:
        assert err.max() < 0.5 and overlap.max() < 0.5
    else:  # 0.3 m of camera noise at 10 Hz: within 0.5 m/s but for the odd frame
        assert np.sqrt(np.mean(err ** 2)) < 0.35 and np.mean(err < 0.5) > 0.85
        assert np.sqrt(np.mean(overlap ** 2)) < 0.4
    assert max(abs(t.accel_mps2) for t in late) < 1.5
    assert all(t.pos_std_m > 0 and t.speed_std_mps > 0 and not t.equipped for t in late)


def test_vehicles_side_by_side_stay_separate():
    """Mainline lanes 0 and 1 and R3 beside lane 0, all at the same station and speed, plus a
    queue 7 m apart: every vehicle keeps its own id through the handover."""
    fusion = Fusion(GEO)
    dt = 0.1
    snaps = []
    for k in range(int(12 / dt)):
        s = -130.0 + 12.0 * k * dt
        snap = [_mainline("m0", s, 12.0, 0), _mainline("m1", s, 12.0, 1)]
        if s >= 0:
            snap.append(VehicleState("r", Part.R3, s, 12.0))
        elif s >= -100:
            snap.append(VehicleState("r", Part.R2, s + 100.0, 12.0))
        else:
            snap.append(VehicleState("r", Part.R1, s + 250.0, 12.0))
        snap += [_mainline(f"q{i}", s - 20.0 - 7.0 * i, 12.0, 0) for i in range(4)]
        snaps.append(snap)
    out = _run(_two_cameras(0.2), fusion, snaps, dt)
    # The same seven ids from the first published frame to the last.
    assert {len(m.trajectories) for m in out[2:]} == {7}
    first = {t.vehicle_id for t in out[2].trajectories}
    assert all({t.vehicle_id for t in m.trajectories} == first for m in out[2:])
    assert fusion.counters.new_vehicles == 7 and fusion.counters.handovers == 7
    # Each id stays on its own path.
    paths = defaultdict(set)
    for m in out[2:]:
        for t in m.trajectories:
            paths[t.vehicle_id].add("ramp" if t.part != "mainline" else f"lane{t.lane}")
    assert all(len(p) == 1 for p in paths.values())
    assert sorted(p.pop() for p in paths.values()).count("lane0") == 5


def test_a_vehicle_lost_longer_than_lost_after_s_disappears():
    fusion = Fusion(GEO, lost_after_s=2.0)
    src = _two_cameras()[:1]
    dt = 0.1
    snaps = [[_mainline("x", -250.0 + 20.0 * k * dt, 20.0)] for k in range(20)]
    snaps += [[] for _ in range(30)]  # occluded: the camera reports no tracks
    out = _run(src, fusion, snaps, dt)
    last_seen = 19
    coasting = out[last_seen + 19].trajectories  # 1.9 s without an observation: predicted on
    assert len(coasting) == 1
    assert _station(coasting[0]) == pytest.approx(-250.0 + 20.0 * (last_seen + 19) * dt, abs=0.5)
    assert coasting[0].pos_std_m > out[last_seen].trajectories[0].pos_std_m
    assert out[last_seen + 21].trajectories == []
    assert fusion.counters.expired == 1
    assert fusion.vehicles == {} and fusion.assoc == {}


def test_bad_input_is_counted_and_does_not_disturb_the_state():
    fusion = Fusion(GEO)

    def track(tid, dist, part="mainline"):
        return Track(track_id=tid, x1_px=0.0, y1_px=0.0, x2_px=10.0, y2_px=10.0,
                     class_name="car", score=0.9, part=part, distance_m=dist, lane=0,
                     x_m=dist, y_m=0.0)

    for k in range(5):
        fusion.on_tracks(CameraTracks(t_ns=_ns(0.1 * k), camera_id="a", frame_index=k,
                                      tracks=[track(1, 500.0 + 2.0 * k)]))
    assert fusion.counters.rejected == 0
    fusion.on_tracks(CameraTracks(t_ns=_ns(0.5), camera_id="a", frame_index=5,
                                  tracks=[track(1, 510.0), track(2, math.nan),
                                          track(3, math.inf), track(4, 1.0, "r9")]))
    assert fusion.counters.rejected == 3
    # A frame older than the camera's newest, and a repeated frame: rejected whole.
    fusion.on_tracks(CameraTracks(t_ns=_ns(0.2), camera_id="a", frame_index=2,
                                  tracks=[track(1, 0.0)]))
    fusion.on_tracks(CameraTracks(t_ns=_ns(0.5), camera_id="a", frame_index=5,
                                  tracks=[track(1, 0.0)]))
    assert fusion.counters.rejected == 5
    traj = fusion.trajectories(_ns(0.5), "test").trajectories
    assert len(traj) == 1 and fusion.counters.new_vehicles == 1
    assert traj[0].distance_m == pytest.approx(510.0, abs=0.1)
    assert traj[0].speed_mps == pytest.approx(20.0, abs=0.5)


def _trk(tid, dist, part="mainline", lane=0):
    return Track(track_id=tid, x1_px=0.0, y1_px=0.0, x2_px=10.0, y2_px=10.0, class_name="car",
                 score=0.9, part=part, distance_m=dist, lane=lane, x_m=dist, y_m=0.0)


def test_a_camera_track_jumping_tens_of_metres_is_split_off_not_followed():
    # The camera's tracker swaps its id onto a car 40 m ahead: the vehicle must not be dragged
    # there; the jumped track becomes (or joins) another vehicle and the jump is counted.
    fusion = Fusion(GEO)
    for k in range(30):
        trs = [_trk(7, 300.0 + 2.0 * k)] if k < 20 else [_trk(7, 340.0 + 2.0 * k)]
        fusion.on_tracks(CameraTracks(t_ns=_ns(0.1 * k), camera_id="a", frame_index=k,
                                      tracks=trs))
    assert fusion.counters.jumps == 1
    assert fusion.counters.new_vehicles == 2
    traj = {t.vehicle_id: t for t in fusion.trajectories(_ns(2.9), "test").trajectories}
    first = traj["f1"]  # coasting on its own prediction, where the car really is
    assert first.distance_m == pytest.approx(300.0 + 2.0 * 29, abs=1.0)
    assert traj["f2"].distance_m == pytest.approx(340.0 + 2.0 * 29, abs=0.5)


def test_single_outlier_observations_are_gated_and_counted():
    fusion = Fusion(GEO, meas_std_m=0.3)
    rng = np.random.default_rng(1)
    for k in range(60):
        d = 300.0 + 2.0 * k + rng.normal(0.0, 0.3) + (6.0 if k in (25, 40) else 0.0)
        fusion.on_tracks(CameraTracks(t_ns=_ns(0.1 * k), camera_id="a", frame_index=k,
                                      tracks=[_trk(1, d)]))
    fusion.trajectories(_ns(6.0), "test")
    assert fusion.counters.outliers == 2 and fusion.counters.reinits == 0
    tr = fusion.trajectories(_ns(5.9), "test").trajectories[0]
    assert tr.speed_mps == pytest.approx(20.0, abs=1.0)


def test_a_track_that_never_moves_is_not_published_with_min_travel():
    """A false positive on a sign 200 m away stands still from its first frame; a car crawling
    at 2 m/s enters the view moving. With min_travel_m the first is never shown and counted
    when it expires; the second is shown once it has moved that far."""
    rng = np.random.default_rng(3)
    shown = {0.0: set(), 3.0: set()}
    first_shown_k = {}
    for min_travel in shown:
        fusion = Fusion(GEO, meas_std_m=0.5, min_travel_m=min_travel)
        for k in range(70):
            trs = [_trk(1, 900.0 + rng.normal(0.0, 0.5)), _trk(2, 300.0 + 0.2 * k)]
            fusion.on_tracks(CameraTracks(t_ns=_ns(0.1 * k), camera_id="a", frame_index=k,
                                          tracks=trs if k < 40 else []))
            for t in fusion.trajectories(_ns(0.1 * k), "test").trajectories:
                shown[min_travel].add(round(t.distance_m, -2))
                first_shown_k.setdefault((min_travel, round(t.distance_m, -2)), k)
        if min_travel:
            assert fusion.counters.never_moved == 1 and fusion.counters.expired == 2
    assert shown[0.0] == {900.0, 300.0}
    assert shown[3.0] == {300.0}
    # the crawling car: 3 m at 2 m/s is 1.5 s, give or take the smoothing
    assert 10 <= first_shown_k[(3.0, 300.0)] <= 25
    with pytest.raises(ValueError, match="min_travel_m"):
        Fusion(GEO, min_travel_m=-1.0)


def test_thousands_of_tracks_pass_through_in_bounded_memory():
    # 3 000 vehicles cross one camera's view, one entering per frame, each seen for 30 frames:
    # finished vehicles expire after lost_after_s (10 frames), and each live vehicle's smoother
    # holds about a second of samples
    fusion = Fusion(GEO, lost_after_s=1.0)
    dt, longest, live = 0.1, 0, 0
    for k in range(3030):
        trs = [_trk(i, 20.0 * (k - i) * dt, lane=i % 2) for i in range(max(0, k - 29), k + 1)
               if i < 3000]
        fusion.on_tracks(CameraTracks(t_ns=_ns(k * dt), camera_id="a", frame_index=k,
                                      tracks=trs))
        live = max(live, len(fusion.vehicles))
        longest = max([longest] + [len(v.sm.nodes) for v in fusion.vehicles.values()])
    assert fusion.counters.new_vehicles == 3000
    assert live <= 30 + 11 and len(fusion.assoc) <= 30 + 11
    assert longest <= 12  # lag + block = 1 s at 10 Hz, plus the anchor sample
    assert fusion.counters.jumps == 0 and fusion.counters.rejected == 0
    fusion.trajectories(_ns(3030 * dt + 2.0), "test")
    assert fusion.vehicles == {} and fusion.counters.expired == 3000


def test_default_views_cover_the_site_with_overlaps():
    views = default_views(GEO, 3)
    assert views[0].station_from_m == pytest.approx(-450.0)
    assert views[-1].station_to_m == pytest.approx(250.0)
    for a, b in zip(views, views[1:], strict=False):
        assert a.station_to_m - b.station_from_m == pytest.approx(40.0)
    src = CameraSource(views[0], geo=GEO)
    snap = [_mainline("v", -300.0, 20.0)]
    first = src.tracks(snap, 0)[0].track_id
    assert src.tracks(snap, 1)[0].track_id == first
    assert src.tracks([], 2) == []
    assert src.tracks(snap, 3)[0].track_id != first  # seen again: a new track


# ---------------------------------------------------------------------------------------------
# Real processes


def _path(part: str, lane: int) -> tuple[str, int]:
    return ("ramp", 0) if part != "mainline" else ("mainline", lane)


SHORT = ["sim.warmup_s=20", "sim.window_s=30", "sim.drain_max_s=30", "site.mainline.lanes=2",
         "sim.ramp_vph=600"]


@pytest.mark.sumo
def test_three_cameras_fused_over_the_bus_match_the_ground_truth(tmp_path):
    hub = free_port()
    sets = [a for s in SHORT for a in ("--set", s)]
    site = config.load().site.name
    bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "test", "fusion", site,
                          heartbeat_period_s=None)
    got: list[Trajectories] = []
    lock = threading.Lock()

    def on_traj(m: Trajectories, _key: str) -> None:
        with lock:
            got.append(m)

    bus.subscribe("trajectories", on_traj)
    report = tmp_path / "truth.json"
    try:
        with processes(service("services.denoise.main", hub, "--rate-hz", "20", *sets)) as (den,):
            t_end = time.monotonic() + 20.0
            while ("denoise", "1") not in set(bus.alive(timeout_s=0.3)):
                assert time.monotonic() < t_end and den.poll() is None, "denoise did not start"
            cams = service("sim.cameras", hub, "--cameras", "3", "--seed", "2", "--pos-noise-m",
                          "0.3", "--real-time-factor", "10", "--max-steps", "110",
                          "--wait-for", "denoise", "--report", str(report), *sets)
            with processes(cams):
                cams.wait(timeout=30)
                assert cams.returncode == 0, output(cams)
            time.sleep(0.3)
        den_log = output(den)
    finally:
        bus.close()
    truth = json.loads(report.read_text())
    lo, hi = truth["coverage_m"]
    steps = {s["t_ns"]: s for s in truth["steps"]}
    with lock:
        msgs = [m for m in got if m.t_ns in steps and steps[m.t_ns]["t_s"] >= 10.0]
    assert len(msgs) > 50, f"{len(got)} trajectories received\n{den_log}"
    assert all(m.source == "denoise/1" for m in got)

    # A vehicle in its first frame in coverage is not published yet (one frame gives no speed).
    first_k = {}
    for st in truth["steps"]:
        for vid, *_rest in st["vehicles"]:
            first_k.setdefault(vid, st["k"])
    count_diff = []
    confirmed_diff = []
    speed_err = []
    duplicates = 0
    matched: dict[str, list[str]] = defaultdict(list)
    unmatched = checked = 0
    for m in msgs:
        fused = [(t.vehicle_id, _path(t.part, t.lane), _station(t)) for t in m.trajectories]
        fused = [f for f in fused if lo <= f[2] <= hi]
        step = steps[m.t_ns]
        count_diff.append(len(fused) - len(step["vehicles"]))
        entering = sum(1 for v in step["vehicles"] if first_k[v[0]] == step["k"])
        confirmed_diff.append(len(fused) - len(step["vehicles"]) + entering)
        speeds = {t.vehicle_id: t.speed_mps for t in m.trajectories}
        for i, (_, pa, sa) in enumerate(fused):
            duplicates += sum(1 for _, pb, sb in fused[i + 1:] if pa == pb and abs(sa - sb) < 2)
        for vid, part, _dist, lane, station, speed in step["vehicles"]:
            if first_k[vid] == step["k"]:
                continue
            checked += 1
            near = [(abs(s - station), fid) for fid, p, s in fused if p == _path(part, lane)]
            best = min(near, default=None)
            if best is None or best[0] > 3.0:
                unmatched += 1
                continue
            matched[vid].append(best[1])
            speed_err.append(speeds[best[1]] - speed)
    switches = {vid: sum(1 for a, b in zip(ids, ids[1:], strict=False) if a != b)
                for vid, ids in matched.items()}
    # Vehicles whose path crossed a camera boundary while the test watched.
    bounds = [v["station_to_m"] for v in truth["cameras"][:-1]]
    stations = defaultdict(list)
    for m in msgs:
        for vid, _part, _dist, _lane, station, _speed in steps[m.t_ns]["vehicles"]:
            stations[vid].append(station)
    crossing = [vid for vid, s in stations.items() if any(min(s) < b < max(s) for b in bounds)]
    diffs = np.abs(np.array(count_diff))
    speed_rms = float(np.sqrt(np.mean(np.square(speed_err))))
    print(f"\n{len(msgs)} fused snapshots; true vehicles per snapshot "
          f"{np.mean([len(steps[m.t_ns]['vehicles']) for m in msgs]):.1f}; |fused - true| "
          f"mean {diffs.mean():.2f} max {diffs.max()}, {sum(1 for d in confirmed_diff if d)} "
          f"snapshots differ without the vehicles in their first frame; duplicates {duplicates}; "
          f"{len(matched)} true vehicles, {len(crossing)} crossing a camera boundary, "
          f"id switches {sum(switches.values())}; {unmatched} of {checked} true positions "
          f"without a fused vehicle within 3 m; speed error rms {speed_rms:.2f} m/s")
    # Vehicles enter the site on two mainline lanes and the ramp: a few per frame at most.
    assert diffs.max() <= 3 and diffs.mean() <= 1.0
    assert sum(1 for d in confirmed_diff if d) <= 0.05 * len(msgs)
    assert speed_rms < 1.0
    assert duplicates == 0
    assert len(crossing) >= 5
    assert sum(switches.values()) == 0, {v: s for v, s in switches.items() if s}
    assert unmatched <= 0.01 * checked
    assert "denoise 1 stopped" in den_log


@contextmanager
def _denoise_on_a_hub() -> Iterator[tuple[object, busmod.Bus, list[Trajectories]]]:
    """The denoise service's logic on one router session (Zenoh delivers to its own
    subscribers), with every trajectories message it publishes collected."""
    from services.denoise import main as den

    cfg = config.load()
    hub = busmod.Bus.open(busmod.loopback_config(free_port(), mode="router"), "test", "hub",
                          cfg.site.name, heartbeat_period_s=None)
    got: list[Trajectories] = []
    hub.subscribe("trajectories", lambda m, _k: got.append(m))
    svc = den.DenoiseService(cfg, hub)
    try:
        yield svc, hub, got
    finally:
        svc.close()
        hub.close()


def test_vehicles_bound_to_an_obu_are_published_equipped():
    # the RSU gateway's bindings (obu.bindings) reach the denoise service over the bus and mark
    # exactly the bound vehicles equipped, until they are no longer confirmed
    from schemas.messages import ObuBinding, ObuBindings
    from services.denoise import main as den

    with _denoise_on_a_hub() as (svc, hub, got):
        for k in range(3):
            svc.on_tracks(CameraTracks(t_ns=_ns(0.1 * k), camera_id="a", frame_index=k,
                                       tracks=[_trk(1, 300.0 + 2.0 * k), _trk(2, 340.0 + 2.0 * k,
                                                                             lane=1)]),
                          "")
        hub.publish("obu.bindings", ObuBindings(bindings=[ObuBinding(vehicle_id="f2",
                                                                     obu_id="obu-7")]))
        deadline = time.monotonic() + 5.0
        while svc.equipped != frozenset({"f2"}) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert svc.tick()
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
        eq = {t.vehicle_id: t.equipped for t in got[-1].trajectories}
        assert eq == {"f1": False, "f2": True}
        # not reconfirmed within BINDINGS_STALE_S: nobody is equipped any more
        svc.bindings_mono -= den.BINDINGS_STALE_S + 0.1
        svc.on_tracks(CameraTracks(t_ns=_ns(0.3), camera_id="a", frame_index=3,
                                   tracks=[_trk(1, 306.0), _trk(2, 346.0, lane=1)]), "")
        n = len(got)
        assert svc.tick()
        deadline = time.monotonic() + 5.0
        while len(got) == n and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not any(t.equipped for t in got[-1].trajectories)


def test_one_camera_frame_from_the_future_does_not_stop_the_trajectories():
    """A schema-valid cam.tracks from 2100 is dropped and counted (the input's TimeGate): the
    next real frames are fused and published at their own times, as if it had not come."""
    year_2100 = 4_102_444_800 * 1_000_000_000
    with _denoise_on_a_hub() as (svc, _hub, got):
        svc.on_tracks(CameraTracks(t_ns=_ns(0.0), camera_id="a", frame_index=0,
                                   tracks=[_trk(1, 300.0)]), "")
        assert svc.tick()
        svc.on_tracks(CameraTracks(t_ns=year_2100, camera_id="a", frame_index=1,
                                   tracks=[_trk(1, 302.0)]), "")
        assert svc.future == 1 and not svc.tick()
        assert "dropping cam.tracks: the last from" in svc.drop_reason
        svc.on_tracks(CameraTracks(t_ns=_ns(0.1), camera_id="a", frame_index=2,
                                   tracks=[_trk(1, 302.0)]), "")
        assert svc.tick()
        deadline = time.monotonic() + 5.0
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert [m.t_ns for m in got] == [_ns(0.0), _ns(0.1)]
        assert svc.drop_reason == ""
