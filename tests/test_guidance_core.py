"""Guidance core: physical unit tests and the four tasks of section 2.3."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rampguide import config
from services.guidance.core import (
    Geometry,
    GuidanceInputError,
    GuidanceParams,
    IdmParams,
    Part,
    State,
    VehicleState,
    advise,
    idm_accel,
)

CFG = config.load()
SITE = CFG.site
GEO = Geometry(SITE.upstream_length_m, SITE.r1_length_m, SITE.r2_length_m, SITE.r3_length_m,
               SITE.mainline_speed_limit_mps)
V_MAX = SITE.mainline_speed_limit_mps


def params(mode: str = "paper", **over: float | str) -> GuidanceParams:
    flat = dict(CFG.params)
    flat["guidance.mode"] = mode
    flat.update(over)
    return GuidanceParams.from_config(flat, V_MAX)


def r2(vid: str, station: float, speed: float, equipped: bool = True) -> VehicleState:
    return VehicleState(vid, Part.R2, SITE.r2_length_m + station, speed, equipped=equipped)


def r3(vid: str, station: float, speed: float, equipped: bool = True) -> VehicleState:
    return VehicleState(vid, Part.R3, station, speed, equipped=equipped)


def main(vid: str, station: float, speed: float) -> VehicleState:
    return VehicleState(vid, Part.MAINLINE, SITE.upstream_length_m + station, speed, lane=0)


def test_free_road_accelerates_towards_v_max_as_idm_says():
    p = params()
    g = advise([r2("a", -80.0, 15.0)], GEO, p)
    (adv,) = g.advice
    expected = p.idm.a_max_mps2 * (1 - (15.0 / V_MAX) ** p.idm.delta)
    assert adv.state is State.FREE
    assert adv.accel_mps2 == pytest.approx(expected)
    assert adv.speed_mps == pytest.approx(15.0 + expected * p.cycle_s)
    # At v_max the free-road term vanishes: no further acceleration.
    g = advise([r2("a", -80.0, V_MAX)], GEO, p)
    assert g.advice[0].accel_mps2 == pytest.approx(0.0, abs=1e-9)


def test_closing_on_slower_virtual_leader_brakes_as_idm_says():
    p = params()
    ego = r2("a", -60.0, 25.0)
    lead = main("m", -40.0, 15.0)  # 20 m ahead of the virtual vehicle, 10 m/s slower
    g = advise([ego, lead], GEO, p)
    (adv,) = g.advice
    gap = 20.0 - lead.length_m
    i = p.idm
    s_star = i.s_min_m + i.t_headway_s * 25.0 + 25.0 * 10.0 / (2 * math.sqrt(
        i.a_max_mps2 * i.b_comf_mps2))
    expected = i.a_max_mps2 * (1 - (25.0 / V_MAX) ** i.delta - (s_star / gap) ** 2)
    assert adv.leader_id == "m" and adv.state is State.FOLLOW
    assert adv.gap_m == pytest.approx(gap)
    assert adv.accel_mps2 == pytest.approx(max(expected, -9.0))
    assert adv.accel_mps2 < -p.idm.b_comf_mps2  # an emergency, not a comfortable brake
    assert adv.speed_mps < 25.0


def test_idm_equilibrium_gap_gives_zero_acceleration():
    i = IdmParams(1.5, 2.0, 2.5, 1.5, 4.0, 30.0)
    v = 20.0
    s_e = (i.s_min_m + i.t_headway_s * v) / math.sqrt(1 - (v / i.v_max_mps) ** i.delta)
    assert idm_accel(i, v, s_e, v) == pytest.approx(0.0, abs=1e-9)
    assert idm_accel(i, v, s_e * 1.5, v) > 0 > idm_accel(i, v, s_e * 0.7, v)


def test_leader_beyond_range_is_free_road():
    p = params(**{"guidance.leader_range_m": 50.0})
    g = advise([r2("a", -60.0, 20.0), main("m", 100.0, 20.0)], GEO, p)
    assert g.advice[0].leader_id is None and g.advice[0].state is State.FREE


def test_target_is_leading_ineligible_r3_vehicle():
    # R3 vehicle beside a mainline car (no gap): ineligible, so it is the target, not R2's.
    veh = [r3("b", 40.0, 20.0), main("m", 42.0, 27.0), r2("a", -50.0, 18.0)]
    g = advise(veh, GEO, params())
    assert g.eligible_r3 == ()
    assert g.target_id == "b"
    assert [a.vehicle_id for a in g.advice] == ["b"]  # paper mode guides the target only


def test_eligible_r3_vehicle_hands_target_to_r2_leader():
    # Empty outer lane, matching speed: the R3 vehicle may change lanes; R2 leader is the target.
    veh = [r3("b", 40.0, 26.0), r2("a", -30.0, 18.0), r2("c", -80.0, 15.0)]
    g = advise(veh, GEO, params())
    assert g.eligible_r3 == ("b",)
    assert g.target_id == "a"
    assert [a.vehicle_id for a in g.advice] == ["a"]
    assert g.segments == {"r1": (), "r2": ("a", "c"), "r3": ("b",)}


def test_speed_difference_makes_r3_vehicle_ineligible():
    p = params()
    fast_lane = [r3("b", 40.0, 10.0), main("m", 200.0, 27.0)]
    assert advise(fast_lane, GEO, p).eligible_r3 == ()


def test_no_advice_outside_r2_and_r3():
    veh = [VehicleState("r1car", Part.R1, 10.0, 10.0, equipped=True), main("m", -100.0, 27.0),
           VehicleState("down", Part.MAINLINE, SITE.upstream_length_m + 300, 27.0)]
    g = advise(veh, GEO, params("all"))
    assert g.advice == () and g.target_id is None


def test_unequipped_vehicles_get_no_advice():
    g = advise([r2("a", -30.0, 18.0, equipped=False)], GEO, params("all"))
    assert g.advice == ()


def test_mapping_window_limits_r2_mapping():
    veh = [r2("a", -80.0, 15.0)]
    assert advise(veh, GEO, params(**{"guidance.mapping_window_m": 50.0})).advice == ()
    assert len(advise(veh, GEO, params(**{"guidance.mapping_window_m": 90.0})).advice) == 1


def test_mode_all_guides_every_equipped_vehicle_in_merged_order():
    veh = [r2("a", -20.0, 20.0), r2("c", -70.0, 16.0), main("m", 10.0, 25.0)]
    g = advise(veh, GEO, params("all"))
    by_id = {a.vehicle_id: a for a in g.advice}
    assert set(by_id) == {"a", "c"}
    assert by_id["a"].leader_id == "m"
    assert by_id["c"].leader_id == "a"  # the ramp vehicle ahead, mapped onto the mainline


def test_time_mapping_places_slow_vehicle_farther_back():
    p = params(**{"guidance.virtual_position": "time"})
    veh = [r2("a", -50.0, 12.5), main("m", 100.0, 25.0)]
    adv = advise(veh, GEO, p).advice[0]
    assert adv.virtual_station_m == pytest.approx(-50.0 / 12.5 * 25.0)


def test_gap_mode_brakes_gently_into_a_gap_that_fits_where_paper_brakes_hard():
    # The virtual vehicle overlaps the nearest mainline car ("lead", 4 m ahead): the paper's
    # IDM brakes at emergency strength; gap mode drops back into the 50 m gap behind "lead".
    veh = [r2("a", -40.0, 24.0), main("lead", -36.0, 24.0), main("back", -90.0, 24.0),
           main("front", 100.0, 24.0)]
    paper = advise(veh, GEO, params("paper")).advice[0]
    gap = advise(veh, GEO, params("gap")).advice[0]
    assert paper.leader_id == "lead" and paper.accel_mps2 < -4.0
    assert gap.state is State.SLOT and gap.leader_id == "lead"
    assert -params().idm.b_comf_mps2 <= gap.accel_mps2 < 0.0


def test_gap_mode_on_an_empty_mainline_leaves_the_driver_its_own_acceleration():
    p = params("gap")
    adv = advise([r2("a", -60.0, 15.0)], GEO, p).advice[0]
    assert adv.leader_id is None and adv.state is State.FREE
    # The drivers' acceleration (guidance.plan.driver.accel_mps2), not IDM's a_m.
    assert adv.accel_mps2 == pytest.approx(p.plan.driver_accel_mps2)
    assert adv.accel_mps2 > p.idm.a_max_mps2


def test_gap_mode_does_not_hold_back_a_driver_whose_own_way_merges_with_room():
    # Mainline car 90 m behind at 26 m/s: the ramp car, accelerating on its own, reaches
    # 30 m into R3 some 40 m ahead of it, more than the comfortable spacing (0.8 s).
    p = params("gap")
    veh = [r2("a", -60.0, 16.6), main("m", -150.0, 26.0)]
    adv = advise(veh, GEO, p).advice[0]
    assert adv.state is State.FREE
    assert adv.speed_mps == pytest.approx(16.6 + p.plan.driver_accel_mps2)


def test_gap_mode_corrects_a_driver_whose_own_way_meets_a_mainline_car():
    # The same ramp car with the mainline car 45 m behind: on its own it would reach the merge
    # point beside it, so a gap is chosen and tracked instead.
    p = params("gap")
    veh = [r2("a", -60.0, 16.6), main("m", -105.0, 26.0), main("m0", -300.0, 26.0)]
    adv = advise(veh, GEO, p).advice[0]
    assert adv.state is State.SLOT


def test_gap_mode_never_chooses_a_gap_too_short():
    p = params("gap")
    # Tight platoon (20 m spacing) except one 90 m gap between m2 and m3.
    stations = [60.0, 40.0, 20.0, -70.0, -90.0, -110.0]
    veh = [r2("a", -60.0, 24.0)] + [main(f"m{i}", x, 24.0) for i, x in enumerate(stations)]
    adv = advise(veh, GEO, p).advice[0]
    assert adv.leader_id in ("m2", None)


def test_gap_mode_keeps_its_gap_between_cycles():
    p = params("gap")
    veh = [r2("a", -60.0, 22.0), main("m1", -10.0, 24.0), main("m2", -110.0, 24.0),
           main("m0", 90.0, 24.0)]
    first = advise(veh, GEO, p)
    again = advise(veh, GEO, p, first.memory)
    assert again.advice[0].leader_id == first.advice[0].leader_id


def _marginal_gap(sd: float) -> list[VehicleState]:
    """An R2 vehicle level with a mainline gap 1 m longer than it needs at 24 m/s (headways of
    2.5 + 0.5 * 24 m both sides, 5-m cars), and long gaps ahead and behind it."""
    lane = [main("m0", 150.0, 24.0), main("m1", -20.0, 24.0), main("m2", -60.0, 24.0),
            main("m3", -250.0, 24.0)]
    lane = [dataclasses.replace(m, pos_sd_m=sd, speed_sd_mps=sd) for m in lane]
    return [r2("a", -40.0, 24.0)] + lane


def test_gap_margin_changes_nothing_when_the_states_are_exact():
    veh = _marginal_gap(0.0)
    for k in (0.0, 2.0, 5.0):
        assert advise(veh, GEO, params("gap", **{"guidance.gap.sigma_k": k})).advice == \
            advise(veh, GEO, params("gap", **{"guidance.gap.sigma_k": 0.0})).advice


def test_gap_margin_needs_room_to_take_up_a_gap_and_keeps_a_chosen_one():
    veh = _marginal_gap(0.5)  # the 1 m to spare is 1.4 sd of the estimated gap length
    exact = params("gap", **{"guidance.gap.sigma_k": 0.0})
    assert advise(veh, GEO, exact).advice[0].leader_id == "m1"
    k2 = params("gap", **{"guidance.gap.sigma_k": 2.0})
    assert advise(veh, GEO, k2).advice[0].leader_id != "m1"  # not fit by 2 sd: not taken up
    kept = advise(veh, GEO, k2, {"a": "m1"})
    assert kept.advice[0].leader_id == "m1"  # chosen before and not 2 sd short: kept
    short = [dataclasses.replace(v, distance_m=v.distance_m + 3.0) if v.vehicle_id == "m2"
             else v for v in veh]  # now 2 m short: more than 2 sd (1.4 m)
    assert advise(short, GEO, k2, {"a": "m1"}).advice[0].leader_id != "m1"


def test_negative_standard_deviation_rejected():
    bad = dataclasses.replace(r2("x", -10.0, 10.0), pos_sd_m=-0.1)
    with pytest.raises(GuidanceInputError, match="vehicle 'x'.*standard deviation"):
        advise([bad], GEO, params())


@pytest.mark.parametrize("bad, needle", [
    (VehicleState("x", Part.R2, float("nan"), 10.0, equipped=True), "distance_m is not finite"),
    (VehicleState("x", Part.R2, 10.0, -1.0, equipped=True), "negative"),
    (VehicleState("x", Part.R2, 5000.0, 10.0, equipped=True), "outside r2"),
    (VehicleState("x", Part.R3, 10.0, 10.0, length_m=0.0), "length_m"),
])
def test_invalid_inputs_rejected_with_clear_error(bad, needle):
    with pytest.raises(GuidanceInputError, match="vehicle 'x'.*" + needle):
        advise([bad], GEO, params())


def test_duplicate_vehicle_rejected():
    with pytest.raises(GuidanceInputError, match="appears twice"):
        advise([r2("a", -10, 10), r2("a", -20, 10)], GEO, params())


def test_unknown_mode_rejected():
    with pytest.raises(GuidanceInputError, match="unknown guidance mode 'fast'"):
        advise([], GEO, params("fast"))


_part = st.sampled_from(list(Part))


@st.composite
def snapshots(draw):
    n = draw(st.integers(0, 25))
    out = []
    for i in range(n):
        part = draw(_part)
        limit = {Part.R1: SITE.r1_length_m, Part.R2: SITE.r2_length_m,
                 Part.R3: SITE.r3_length_m}.get(part, 2000.0)
        out.append(VehicleState(f"v{i}", part, draw(st.floats(0, limit)),
                                draw(st.floats(0, 40)), draw(st.floats(-5, 5)),
                                draw(st.integers(0, 1)), draw(st.booleans()),
                                draw(st.floats(3, 12))))
    return out


@settings(max_examples=150, deadline=None)
@given(snapshots(), st.sampled_from(config.GUIDANCE_MODES))
def test_any_valid_snapshot_gives_bounded_advice_for_equipped_ramp_vehicles(snap, mode):
    p = params(mode)
    g = advise(snap, GEO, p)
    by_id = {v.vehicle_id: v for v in snap}
    for a in g.advice:
        v = by_id[a.vehicle_id]
        assert v.equipped
        # Mode plan plans from the ramp's entry and lets drivers accelerate as they do.
        parts = (Part.R1, Part.R2, Part.R3) if mode == "plan" else (Part.R2, Part.R3)
        assert v.part in parts
        # Modes plan and gap bring a vehicle above v_max down at a comfortable rate, not at
        # once, and leave a driver with room to merge its own acceleration.
        own = mode in ("plan", "gap")
        v_top = max(p.idm.v_max_mps, v.speed_mps) if own else p.idm.v_max_mps
        assert 0.0 <= a.speed_mps <= v_top + 1e-9
        a_max = max(p.plan.driver_accel_mps2, p.idm.a_max_mps2) if own else p.idm.a_max_mps2
        assert math.isfinite(a.accel_mps2) and -9.0 - 1e-9 <= a.accel_mps2 <= a_max + 1e-9
        if mode == "plan":  # never harder braking than comfortable
            assert a.accel_mps2 >= -p.plan.b_comf_mps2 - 1e-9
    if mode == "paper":
        assert len(g.advice) <= 1
