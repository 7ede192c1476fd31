"""Binding OBUs to perceived tracks (services/rsu_gateway/binding.py), pure: vehicles driven
along the site's road at known speeds, OBUs reporting where they are (with GNSS noise, at 1 Hz),
trajectories at 10 Hz. Assertions are about which car an OBU rides in."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.messages import Trajectory
from services.guidance.core import Geometry, Part
from services.perception.roadmap import LaneShape, RoadMap
from services.rsu_gateway.binding import (
    LANE_MAX_OFFSET_M,
    Binder,
    BindingConfig,
    ObuReport,
)
from services.rsu_gateway.protocol import ObuStatus

S = 1_000_000_000
# the default site: 800 m of mainline to the gore, R1 150 m, R2 100 m, R3 150 m
GEO = Geometry(800.0, 150.0, 100.0, 150.0, 100 / 3.6, 40 / 3.6, 80 / 3.6)


def road(station_m: float) -> tuple[str, float]:
    """A ramp station as (part, distance along it)."""
    if station_m < -GEO.r2_length_m:
        return "r1", station_m + GEO.r1_length_m + GEO.r2_length_m
    if station_m < 0:
        return "r2", station_m + GEO.r2_length_m
    return "r3", station_m


def traj(vid: str, station_m: float, speed_mps: float, *, part: str | None = None,
         lane: int = 0) -> Trajectory:
    if part == "mainline":
        dist = station_m + GEO.upstream_length_m
    else:
        part, dist = road(station_m)
    return Trajectory(vehicle_id=vid, part=part, distance_m=dist, lane=lane,
                      speed_mps=speed_mps, accel_mps2=0.0, length_m=5.0, equipped=False,
                      pos_std_m=0.5, speed_std_mps=0.3)


def report(obu: str, t_s: float, station_m: float, speed_mps: float | None, *,
           part: str | None = None, **extra: float) -> ObuReport:
    if part == "mainline":
        dist = station_m + GEO.upstream_length_m
    else:
        part, dist = road(station_m)
    return ObuReport(obu, int(round(t_s * S)),
                     ObuStatus(part=part, distance_m=dist, speed_mps=speed_mps, **extra))


def bijective(b: Binder) -> bool:
    return (len(b.obu_of) == len(b.vehicle_of)
            and all(b.obu_of[v] == o for o, v in b.vehicle_of.items()))


class World:
    """Cars on the ramp at constant speed; car k carries OBU k (or none), which reports its
    position with GNSS noise once a second, each at its own phase."""

    def __init__(self, cars: dict[str, tuple[float, float]], obus: dict[str, str],
                 noise_m: float = 1.0, seed: int = 1) -> None:
        self.cars = cars  # track id -> (station at t=0, speed)
        self.obus = obus  # obu id -> track id of the car it rides in
        self.noise_m = noise_m
        self.rng = np.random.default_rng(seed)
        self.phase = {o: 0.1 + 0.8 * i / max(1, len(obus)) for i, o in enumerate(sorted(obus))}
        self.reports: dict[str, ObuReport] = {}

    def station(self, vid: str, t_s: float) -> float:
        s0, v = self.cars[vid]
        return s0 + v * t_s

    def tracks(self, t_s: float) -> list[Trajectory]:
        return [traj(vid, self.station(vid, t_s), v) for vid, (_s, v) in self.cars.items()]

    def tick(self, t_s: float, dt_s: float) -> None:
        """Heartbeats due in (t - dt, t]."""
        for obu, vid in self.obus.items():
            ph = self.phase[obu]
            k = math.floor((t_s - ph) / 1.0)
            t_beat = ph + k
            if t_beat > t_s - dt_s - 1e-9 and t_beat >= 0:
                s = self.station(vid, t_beat) + self.rng.normal(0, self.noise_m)
                self.reports[obu] = report(obu, t_beat, s, self.cars[vid][1])


def run(binder: Binder, world: World, seconds: float, rate_hz: float = 10.0,
        check=None) -> list:
    events = []
    dt = 1.0 / rate_hz
    for k in range(1, int(seconds * rate_hz) + 1):
        t = k * dt
        world.tick(t, dt)
        events += binder.update(int(round(t * S)), world.tracks(t), world.reports)
        assert bijective(binder)
        if check is not None:
            check(t, binder)
    return events


def test_a_ramp_queue_binds_every_obu_to_its_own_car_after_two_reports():
    # three cars 7.5 m apart (5 m long, 2.5 m gaps) creeping along R2, GNSS noise 1 m
    cars = {"f1": (-60.0, 3.0), "f2": (-67.5, 3.0), "f3": (-75.0, 3.0)}
    world = World(cars, {"obu-a": "f1", "obu-b": "f2", "obu-c": "f3"}, noise_m=1.0)
    binder = Binder(BindingConfig(confirm_reports=2), GEO)
    bound_at: dict[str, float] = {}

    def check(t: float, b: Binder) -> None:
        for obu, vid in b.vehicle_of.items():
            assert vid == world.obus[obu], f"{obu} bound to the wrong car {vid} at {t:.1f} s"
            bound_at.setdefault(obu, t)

    run(binder, world, 4.0, check=check)
    assert dict(binder.vehicle_of) == world.obus
    for obu, t in bound_at.items():
        # never on the first report: two reports a second apart, each OBU at its own phase
        assert t >= world.phase[obu] + 1.0 - 1e-9, (obu, t)
    assert binder.counters.bound == {"confirmed": 3}


def test_a_report_is_carried_forward_at_the_reported_speed():
    # leader and follower 22 m apart at 25 m/s; the OBU in the leader reported 0.9 s ago
    binder = Binder(BindingConfig(confirm_reports=1), GEO)
    t_traj = 10.9
    tracks = [traj("lead", -30.0, 25.0), traj("follow", -52.0, 25.0)]
    rep = report("obu-1", 10.0, -30.0 - 25.0 * 0.9, 25.0)  # where the leader was then
    assert abs(rep.status.distance_m - tracks[1].distance_m) < 1.0  # unmoved, it is the follower
    binder.update(int(t_traj * S), tracks, {"obu-1": rep})
    assert binder.vehicle_of == {"obu-1": "lead"}


@pytest.mark.parametrize("what, rep", [
    ("9 m off, gate 8 m", report("obu-1", 1.0, -41.0, 15.0)),
    ("6 m/s slower, gate 4 m/s", report("obu-1", 1.0, -50.0, 9.0)),
    ("on the mainline beside R2", report("obu-1", 1.0, -50.0, 15.0, part="mainline")),
])
def test_an_obu_outside_the_gate_is_never_bound(what, rep):
    binder = Binder(BindingConfig(confirm_reports=1), GEO)
    for k in range(5):
        r = ObuReport(rep.obu_id, rep.t_ns + k * S, rep.status)
        t_ns = r.t_ns
        binder.update(t_ns, [traj("f1", -50.0, 15.0)], {"obu-1": r})
    assert binder.vehicle_of == {}, what


def test_r3_and_the_mainline_beside_it_are_one_corridor():
    # mid-merge the OBU still says R3 while the fusion already has the car in the mainline
    binder = Binder(BindingConfig(confirm_reports=1), GEO)
    binder.update(S, [traj("f1", 60.0, 22.0, part="mainline")],
                  {"obu-1": report("obu-1", 1.0, 60.5, 22.0)})
    assert binder.vehicle_of == {"obu-1": "f1"}


def test_cars_side_by_side_stay_unbound_unless_xy_gives_the_lane():
    # two mainline lanes, two cars abreast at the same speed, 300 m before the gore
    tracks = [traj("f1", -300.0, 25.0, part="mainline", lane=0),
              traj("f2", -300.0, 25.0, part="mainline", lane=1)]
    by_road = Binder(BindingConfig(confirm_reports=1), GEO)
    for k in range(1, 6):
        by_road.update(k * S, tracks,
                       {"obu-1": report("obu-1", k, -300.0 + 0.3, 25.0, part="mainline")})
    assert by_road.vehicle_of == {} and by_road.counters.ambiguous == 5

    lanes = RoadMap([LaneShape("main_up", 0, np.array([[-800.0, -5.25], [0.0, -5.25]]), 3.5),
                     LaneShape("main_up", 1, np.array([[-800.0, -1.75], [0.0, -1.75]]), 3.5)],
                    GEO, max_offset_m=LANE_MAX_OFFSET_M)
    by_xy = Binder(BindingConfig(confirm_reports=1), GEO, lanes)
    # GNSS puts it 0.6 m off the centre of lane 1 (the inner lane), 0.3 m ahead
    status = ObuStatus(x_m=-299.7, y_m=-1.15, speed_mps=25.0)
    by_xy.update(S, tracks, {"obu-1": ObuReport("obu-1", S, status)})
    assert by_xy.vehicle_of == {"obu-1": "f2"}


def test_the_assignment_is_global_not_greedy():
    # OBU a at -50, b at -45; cars at -47 and -41. Nearest-first would give b the car at -47
    # (2 m) and leave a with nothing within the 8 m gate (9 m); the optimal assignment binds
    # both, a to -47 (3 m) and b to -41 (4 m).
    binder = Binder(BindingConfig(confirm_reports=1), GEO)
    binder.update(S, [traj("near", -47.0, 10.0), traj("far", -41.0, 10.0)],
                  {"a": report("a", 1.0, -50.0, 10.0), "b": report("b", 1.0, -45.0, 10.0)})
    assert dict(binder.vehicle_of) == {"a": "near", "b": "far"}


def test_a_track_that_changes_id_is_rebound_at_the_next_report():
    cfg = BindingConfig(confirm_reports=3)
    binder = Binder(cfg, GEO)
    for k in range(1, 4):
        binder.update(k * S, [traj("f3", -80.0 + 10 * k, 10.0)],
                      {"obu-1": report("obu-1", k, -80.0 + 10 * k, 10.0)})
    assert binder.vehicle_of == {"obu-1": "f3"}  # after three reports
    # the fusion loses f3 and finds the same car again as f9, where the OBU says it is
    ev = binder.update(int(4.1 * S), [traj("f9", -39.0, 10.0)],
                       {"obu-1": report("obu-1", 3.0, -50.0, 10.0)})
    assert [(e.kind, e.vehicle_id, e.reason) for e in ev] == [("unbound", "f3", "track_gone")]
    ev = binder.update(int(4.2 * S), [traj("f9", -38.0, 10.0)],
                       {"obu-1": report("obu-1", 4.15, -38.5, 10.0)})
    assert [(e.kind, e.vehicle_id, e.reason) for e in ev] == [("bound", "f9", "rebound")]
    # a new car's OBU still needs its three reports
    newcomer = Binder(cfg, GEO)
    newcomer.update(int(4.2 * S), [traj("f9", -38.0, 10.0)],
                    {"obu-1": report("obu-1", 4.15, -38.5, 10.0)})
    assert newcomer.vehicle_of == {}


def test_one_bad_report_keeps_the_binding_three_in_a_row_end_it():
    binder = Binder(BindingConfig(confirm_reports=1, release_reports=3), GEO)
    track = [traj("f1", -50.0, 0.0)]  # a stopped car
    binder.update(S, track, {"o": report("o", 1.0, -50.0, 0.0)})
    assert binder.vehicle_of == {"o": "f1"}
    # a GNSS multipath jump of 20 m, once
    binder.update(2 * S, track, {"o": report("o", 2.0, -30.0, 0.0)})
    binder.update(3 * S, track, {"o": report("o", 3.0, -50.2, 0.0)})
    assert binder.vehicle_of == {"o": "f1"}
    # the OBU really is elsewhere (it was never in that car): released on the third report
    evs = []
    for k in (4, 5, 6):
        evs += binder.update(k * S, track, {"o": report("o", k, -20.0, 0.0)})
    assert [(e.kind, e.reason) for e in evs] == [("unbound", "moved_away")]
    assert binder.vehicle_of == {}


def test_an_obu_that_leaves_is_unbound():
    binder = Binder(BindingConfig(confirm_reports=1), GEO)
    binder.update(S, [traj("f1", -50.0, 10.0)], {"o": report("o", 1.0, -50.0, 10.0)})
    ev = binder.sync_obus([], int(1.5 * S))
    assert [(e.kind, e.obu_id, e.vehicle_id, e.reason) for e in ev] == [
        ("unbound", "o", "f1", "obu_left")]
    assert binder.obu_of == {}


def test_a_stale_report_is_not_compared():
    binder = Binder(BindingConfig(confirm_reports=1, max_report_age_s=3.0), GEO)
    binder.update(5 * S, [traj("f1", -50.0, 0.0)], {"o": report("o", 1.0, -50.0, 0.0)})
    assert binder.vehicle_of == {}


def test_explicit_binding_pins_displaces_and_unbinding_vetoes():
    binder = Binder(BindingConfig(confirm_reports=1), GEO)
    tracks = [traj("f1", -50.0, 10.0), traj("f2", -20.0, 10.0)]
    reps = {"a": report("a", 1.0, -50.0, 10.0), "b": report("b", 1.0, -20.0, 10.0)}
    binder.update(S, tracks, reps)
    assert dict(binder.vehicle_of) == {"a": "f1", "b": "f2"}

    ok, why, ev = binder.bind("a", "f2", int(1.1 * S))
    assert ok and why == "bound a to f2"
    assert {(e.kind, e.obu_id, e.vehicle_id, e.reason) for e in ev} == {
        ("unbound", "b", "f2", "displaced"), ("unbound", "a", "f1", "displaced"),
        ("bound", "a", "f2", "operator")}
    # pinned: a's reports keep saying f1, and still it stays on f2; b finds nothing free
    for k in range(2, 6):
        binder.update(k * S, tracks, {"a": report("a", k, -50.0, 10.0),
                                      "b": report("b", k, -20.0, 10.0)})
    assert dict(binder.vehicle_of) == {"a": "f2"} and binder.pinned("a")

    ok, why, _ = binder.unbind("a", 6 * S)
    assert ok and why == "unbound a from f2"
    for k in range(7, 10):
        binder.update(k * S, tracks, {"a": report("a", k, -50.0, 10.0),
                                      "b": report("b", k, -20.0, 10.0)})
    assert dict(binder.vehicle_of) == {"a": "f1", "b": "f2"}
    # the operator says b is not in f2: vetoed as long as f2 is tracked
    binder.unbind("b", 10 * S)
    for k in range(11, 14):
        binder.update(k * S, tracks, {"a": report("a", k, -50.0, 10.0),
                                      "b": report("b", k, -20.0, 10.0)})
    assert "b" not in binder.vehicle_of

    assert binder.bind("ghost", "f1", 14 * S)[:2] == (False, "OBU ghost is not in range")
    assert binder.bind("a", "f7", 14 * S)[:2] == (False,
                                                  "no vehicle f7 in the latest trajectories")
    assert binder.unbind("b", 14 * S)[:2] == (False, "OBU b is not bound")


def test_an_explicit_binding_ends_with_its_track():
    binder = Binder(BindingConfig(mode="track"), GEO)
    binder.update(S, [traj("f1", -50.0, 10.0)], {"a": report("a", 1.0, 100.0, 10.0)})
    assert binder.bind("a", "f1", S)[0]
    ev = binder.update(2 * S, [], {"a": report("a", 2.0, 110.0, 10.0)})
    assert [(e.kind, e.reason) for e in ev] == [("unbound", "track_gone")]


def test_identity_mode_binds_by_id_and_yields_to_the_operator():
    binder = Binder(BindingConfig(mode="identity"), GEO)
    ev = binder.sync_obus(["r.1", "r.2"], S)
    assert dict(binder.obu_of) == {"r.1": "r.1", "r.2": "r.2"}
    assert {e.reason for e in ev} == {"identity"}
    binder.update(2 * S, [traj("r.1", -50.0, 10.0), traj("r.2", -40.0, 10.0)],
                  {o: report(o, 2.0, 500.0, 10.0) for o in ("r.1", "r.2")})
    assert dict(binder.obu_of) == {"r.1": "r.1", "r.2": "r.2"}  # positions are not compared
    ok, _, _ = binder.bind("r.1", "r.2", 3 * S)
    assert ok and dict(binder.obu_of) == {"r.2": "r.1"}
    binder.sync_obus([], 4 * S)
    assert binder.obu_of == {}


@pytest.fixture(scope="module")
def site_maps():
    """The default site's lane map as the gateway builds it for its binder, and the road map as
    the camera pipeline builds it (services/perception/main.py)."""
    pytest.importorskip("sumo")
    from rampguide import config
    from services.rsu_gateway.sitemap import site_lane_map
    from sim.arm import geometry

    cfg = config.load()
    return site_lane_map(cfg.site, GEO), RoadMap.from_site(cfg.site, geometry(cfg))


def test_lane_map_of_the_site_network_finds_parts_and_distances(site_maps):
    lanes, _camera = site_maps
    # on the straight R2 of the default site (from (-99.6, -12.2) to (-1.5, -5.4))
    hit = lanes.locate_one(-50.6, -8.8)
    assert (hit.part, hit.lane) == (Part.R2, 0) and abs(hit.distance_m - 50.0) < 1.5
    assert abs(hit.lateral_m) < 0.5
    hit = lanes.locate_one(-400.0, -1.75)  # upstream mainline
    assert (hit.part, hit.lane) == ("mainline", 0) and abs(hit.distance_m - 400.0) < 1.5
    hit = lanes.locate_one(80.0, -5.25)  # the merge lane, 80 m after the gore
    assert hit.part == "r3" and abs(hit.distance_m - 80.0) < 2.0
    hit = lanes.locate_one(80.0, -1.75)  # the mainline beside it
    assert hit.part == "mainline" and abs(hit.distance_m - 880.0) < 2.0
    assert lanes.locate_one(-400.0, 30.0) is None  # in the field
    assert lanes.locate_one(math.nan, -1.75) is None


def test_the_binder_and_the_cameras_place_a_point_on_the_same_road_coordinates(site_maps):
    """One map from the road plane to road coordinates: an OBU reporting x/y is placed by the
    binder exactly where the camera pipeline places a vehicle at that point. The binder only
    reaches further off a lane's centre line (LANE_MAX_OFFSET_M, for GNSS error)."""
    lanes, camera = site_maps
    assert camera.geo == GEO
    binder = Binder(BindingConfig(), GEO, lanes)
    rng = np.random.default_rng(7)
    shapes = np.concatenate([ln.shape for ln in camera.lanes])
    points = [rng.uniform(shapes.min(axis=0) - 10, shapes.max(axis=0) + 10, size=(600, 2))]
    for ln in camera.lanes:  # and points along every lane, across its width and beyond
        k = rng.integers(0, len(ln.shape) - 1, 150)
        t = rng.uniform(0, 1, 150)[:, None]
        d = ln.shape[k + 1] - ln.shape[k]
        normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1)[:, None]
        points.append(ln.shape[k] + t * d + rng.uniform(-4.5, 4.5, (150, 1)) * normal)
    xy = np.concatenate(points)
    seen_parts, beyond = set(), 0
    for (x, y), cam in zip(xy, camera.locate(xy), strict=True):
        obu = binder._report_position(ObuReport("obu-1", S, ObuStatus(x_m=float(x),
                                                                    y_m=float(y))))
        mine = lanes.locate_one(float(x), float(y))
        assert (obu is None) == (mine is None)
        if cam is None:
            # off the road for the camera; the binder places it only near a lane's edge
            assert mine is None or abs(mine.lateral_m) > 3.5 / 2 + camera.margin_m
            beyond += mine is not None
            continue
        seen_parts.add(cam.part)
        assert (mine.part, mine.lane) == (cam.part, cam.lane)
        assert mine.distance_m == pytest.approx(cam.distance_m, abs=1e-6)
        assert mine.lateral_m == pytest.approx(cam.lateral_m, abs=1e-6)
        want = binder._report_position(ObuReport("obu-1", S, ObuStatus(
            part=cam.part.value, distance_m=cam.distance_m)))
        assert obu.path == want.path and obu.part is cam.part
        assert obu.station_m == pytest.approx(want.station_m, abs=1e-6)
        assert obu.lane == (cam.lane if cam.part is Part.MAINLINE else None)
    assert seen_parts == set(Part) and beyond > 0


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_never_two_obus_on_one_vehicle_nor_one_obu_on_two(data):
    """Random OBUs and cars, random reports (true, noisy or nonsense), random operator commands
    and departures: the binding stays one to one, bound OBUs are in range and bound vehicles
    are tracked."""
    mode = data.draw(st.sampled_from(["track", "track", "identity"]))
    binder = Binder(BindingConfig(mode=mode, confirm_reports=data.draw(st.integers(1, 3))), GEO)
    n_cars = data.draw(st.integers(0, 6))
    stations = data.draw(st.lists(st.floats(-240, 140), min_size=n_cars, max_size=n_cars))
    speed = data.draw(st.floats(0, 25))
    for k in range(1, data.draw(st.integers(1, 12)) + 1):
        alive = [f"c{i}" for i in range(n_cars) if data.draw(st.booleans()) or k < 3]
        tracks = [traj(v, stations[int(v[1:])] + speed * k, speed) for v in alive]
        reps = {}
        for o in data.draw(st.lists(st.sampled_from([f"c{i}" for i in range(8)]), unique=True,
                                    max_size=6)):
            base = stations[int(o[1:])] if int(o[1:]) < n_cars else -100.0
            jitter = data.draw(st.floats(-12, 12))
            reps[o] = report(o, k - 0.3, base + speed * (k - 0.3) + jitter, speed)
        binder.update(k * S, tracks, reps)
        if data.draw(st.booleans()) and reps and tracks:
            binder.bind(data.draw(st.sampled_from(sorted(reps))),
                        data.draw(st.sampled_from([t.vehicle_id for t in tracks])), k * S)
        if data.draw(st.booleans()) and reps:
            binder.unbind(data.draw(st.sampled_from(sorted(reps))), k * S)
        assert bijective(binder)
        assert set(binder.vehicle_of) <= set(reps)
        if mode == "track":
            assert set(binder.obu_of) <= {t.vehicle_id for t in tracks}
