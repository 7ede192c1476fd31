"""Mode plan (services/guidance/plan.py): its kinematics, gap acceptance, assignment and
advice, by physical facts; and the guided arm in SUMO finishing every vehicle."""

from __future__ import annotations

import math

import pytest

from rampguide import config
from services.guidance import plan as P
from services.guidance.core import Geometry, GuidanceParams, Part, State, VehicleState, advise

CFG = config.load().with_overrides({"guidance.mode": "plan"})
SITE = CFG.site
GEO = Geometry.of_site(SITE)
PARAMS = GuidanceParams.from_config(CFG.params, SITE.mainline_speed_limit_mps)
PP = PARAMS.plan


def _integrate(v0: float, a0: float, j: float, t: float, n: int = 4000) -> tuple[float, float]:
    """Distance and end speed of a linear-acceleration profile, by small steps."""
    dt = t / n
    x, v = 0.0, v0
    for k in range(n):
        a = a0 + j * (k + 0.5) * dt
        x += v * dt + 0.5 * a * dt * dt
        v += a * dt
    return x, v


def test_min_accel_cubic_meets_both_ends():
    for d, v0, v1, t in ((130.0, 11.1, 24.0, 7.0), (280.0, 11.1, 24.0, 20.0), (50.0, 20, 5, 4)):
        a0, j = P.min_accel_cubic(d, v0, v1, t)
        x, v = _integrate(v0, a0, j, t)
        assert x == pytest.approx(d, abs=1e-3) and v == pytest.approx(v1, abs=1e-6)


def test_min_accel_cubic_is_cheaper_than_a_perturbed_profile():
    d, v0, v1, t = 200.0, 11.0, 24.0, 12.0
    a0, j = P.min_accel_cubic(d, v0, v1, t)
    best = P.cubic_cost(a0, j, t)
    # Any other profile through the same ends costs more: add a cosine, whose speed and
    # distance both come back to zero at t.
    n = 2000
    dt = t / n
    cost = 0.0
    for k in range(n):
        tau = (k + 0.5) * dt
        bump = 0.3 * math.cos(2 * math.pi * tau / t)
        cost += (a0 + j * tau + bump) ** 2 * dt
    assert cost > best


def test_bounded_profile_keeps_to_the_acceleration_bound_and_its_ends():
    d, v0, v1, t, a_max = 120.0, 11.0, 24.0, 9.0, 2.6  # a delay: slow first, then catch up
    a0, j = P.min_accel_cubic(d, v0, v1, t)
    assert a0 + j * t > a_max  # the plain cubic would ask for more than the driver has
    b0, bj, arc, _ = P.bounded_profile(d, v0, v1, t, a_max)
    assert arc > 0
    t_c = t - arc
    assert b0 + bj * t_c == pytest.approx(a_max, abs=1e-3)
    x, v = _integrate(v0, b0, bj, t_c)
    x += v * arc + 0.5 * a_max * arc * arc
    v += a_max * arc
    assert x == pytest.approx(d, abs=0.05) and v == pytest.approx(v1, abs=1e-3)


def test_natural_arrival_at_a_constant_limit_is_distance_over_speed():
    lim = P.Limits(-100.0, 20.0, 20.0, 20.0)
    t, v = P.natural_arrival(-200.0, 20.0, 30.0, lim, 2.6, 1.0)
    assert t == pytest.approx(230.0 / 20.0, rel=1e-3) and v == pytest.approx(20.0)
    # From a lower speed it takes longer and accelerates towards the limit.
    t2, v2 = P.natural_arrival(-200.0, 10.0, 30.0, lim, 2.6, 1.0)
    assert t2 > t and 10.0 < v2 <= 20.0


def test_drivers_accept_the_gaps_of_their_secure_gap_over_lcassertive():
    front = P.Mover("f", 100.0, 25.0, 5.0, 0.0, 0.0)
    back = P.Mover("b", 40.0, 25.0, 5.0, 0.0, 0.0)
    lead, lag = P.accepted_gaps_m(25.0, front, back, PP)
    want = PP.driver_min_gap_m + 25.0 * PP.driver_tau_s / PP.driver_assertive
    assert lead == pytest.approx(want) and lag == pytest.approx(want)
    # A follower closing in needs more room; a merging car slower than its leader needs less.
    _, lag_fast = P.accepted_gaps_m(20.0, front, back, PP)
    lead_slow, _ = P.accepted_gaps_m(20.0, front, back, PP)
    assert lag_fast > lag and lead_slow < lead


def _slots(n_gaps: int, per_gap: int) -> list[P.Slot]:
    lane = [P.Mover(f"m{k}", -30.0 * k, 25.0, 5.0, 0.0, 0.0) for k in range(n_gaps - 1)]
    return P.slots_of(lane, per_gap)


def _plan(cost: float) -> P.Plan:
    return P.Plan("k", None, None, cost, 1.0, 30.0, 25.0, 0.0, 0.0, 0.0)


def test_assignment_keeps_ramp_order_and_minimises_the_sum():
    slots = _slots(3, 2)  # gaps 0, 1, 2 with ranks 0, 1: orders 0..5
    ego = P.Ego("e", -100.0, 20.0, 5.0, True, False)
    # Vehicle 0 prefers gap 1 a little, and vehicle 1 needs gap 1 much more: the greedy
    # choice for vehicle 0 would push vehicle 1 into an expensive slot behind it.
    c0 = [_plan(1.0), None, _plan(0.9), None, _plan(50.0), None]
    c1 = [None, None, _plan(1.0), _plan(30.0), _plan(50.0), None]
    picks = P.assign([ego, ego], slots, [c0, c1])
    assert picks == [0, 2]  # 1.0 + 1.0 beats 0.9 + 30.0
    assert slots[picks[0]].order < slots[picks[1]].order


def test_assignment_fills_a_gap_from_its_front():
    slots = _slots(2, 3)
    ego = P.Ego("e", -100.0, 20.0, 5.0, True, False)
    # Vehicle 1 may take rank 1 of gap 0 only behind vehicle 0 in rank 0 of the same gap.
    c0 = [None, None, None, _plan(1.0), None, None]
    c1 = [None, _plan(0.0), None, None, _plan(5.0), None]
    assert P.assign([ego, ego], slots, [c0, c1]) == [3, 4]


def _main(i: int, station: float, speed: float) -> VehicleState:
    return VehicleState(f"m{i}", Part.MAINLINE, station + SITE.upstream_length_m, speed,
                        lane=0)


def _ramp(station: float, speed: float) -> VehicleState:
    part, dist = ((Part.R1, station + SITE.r1_length_m + SITE.r2_length_m)
                  if station < -SITE.r2_length_m else (Part.R2, station + SITE.r2_length_m))
    return VehicleState("r", part, dist, speed, equipped=True)


def test_a_ramp_vehicle_alone_is_not_slowed():
    a = advise([_ramp(-120.0, 11.0)], GEO, PARAMS).advice[0]
    assert a.state is State.PLAN and a.speed_mps >= 11.0 - 1e-9
    assert "0.0 s later" in a.reason


def test_a_ramp_vehicle_that_would_meet_a_platoon_is_slowed_gently_into_the_gap_behind():
    ego = _ramp(-120.0, 11.0)
    alone = advise([ego], GEO, PARAMS).advice[0]
    t_nat, _ = P.natural_arrival(-120.0, 11.0, PP.merge_station_m,
                                 P.Limits(-SITE.r2_length_m, SITE.r1_speed_limit_mps,
                                          SITE.r2_speed_limit_mps, SITE.mainline_speed_limit_mps),
                                 PP.driver_accel_mps2, 1.0)
    # A dense platoon at 25 m/s (1.2 s apart) that reaches the merge point with the ego, and
    # a long gap behind it.
    v = 25.0
    head = PP.merge_station_m - v * (t_nat - 3.0)
    platoon = [_main(k, head - 30.0 * k, v) for k in range(6)]
    tail = [_main(10 + k, head - 30.0 * 5 - 120.0 - 30.0 * k, v) for k in range(3)]
    a = advise([ego] + platoon + tail, GEO, PARAMS).advice[0]
    assert a.state is State.PLAN
    assert a.speed_mps < alone.speed_mps  # it gives way
    assert a.accel_mps2 >= -PP.b_comf_mps2 - 1e-9  # gently
    assert a.leader_id == "m5"  # into the long gap behind the platoon


def test_no_gap_left_before_r3_ends_gives_a_comfortable_stop():
    # In R3 beside a wall of mainline traffic with 20 m of R3 left.
    ego = VehicleState("r", Part.R3, SITE.r3_length_m - 20.0, 8.0, equipped=True)
    wall = [_main(k, SITE.r3_length_m + 20.0 - 12.0 * k, 8.0) for k in range(40)]
    a = advise([ego] + wall, GEO, PARAMS).advice[0]
    assert a.state is State.STOP
    assert a.speed_mps < 8.0 and a.accel_mps2 >= -PP.b_comf_mps2 - 1e-9


def _short(ramp_vph: float, step_s: float) -> config.Config:
    return CFG.with_overrides({"sim.ramp_vph": ramp_vph, "sim.step_s": step_s,
                               "sim.warmup_s": 60.0, "sim.window_s": 120.0,
                               "sim.drain_max_s": 400.0})


@pytest.mark.parametrize("step_s", [0.1, 0.5])
def test_guided_arm_finishes_every_vehicle(step_s):
    """Ramp 400 veh/h on the single-lane merge, at 0.1 s and 0.5 s steps: no guided vehicle is
    left on the road, none teleports, none collides."""
    from sim.runner import run_arm

    res = run_arm(_short(400.0, step_s), 3, True)
    assert res.set_ramp > 0 and res.advised_vehicles == res.set_ramp
    assert res.unfinished == 0 and res.teleports == 0 and res.collisions == 0


def test_guided_arm_finishes_where_mode_gap_strands_vehicles():
    """The default window at ramp 400 veh/h and 0.1 s steps, seed 2: the mainline ends up in a
    queue's even discharge (23.5 m/s, 1.85 s apart) that a car standing at the end of R3 can
    never enter; mode gap leaves 10 vehicles of the set on the road there, mode plan none."""
    from sim.runner import run_arm

    cfg = CFG.with_overrides({"sim.ramp_vph": 400.0, "sim.step_s": 0.1})
    res = run_arm(cfg, 2, True)
    assert res.unfinished == 0 and res.collisions == 0


def test_guided_arm_over_capacity_strands_no_more_vehicles_than_the_baseline():
    """Ramp 800 veh/h at 0.1 s steps is more than this merge carries (the baseline itself
    leaves vehicles of the set on the road when the run ends): guidance must not make it
    worse, nor collide."""
    from sim.runner import run_arm

    cfg = _short(800.0, 0.1).with_overrides({"sim.drain_max_s": 200.0})
    base = run_arm(cfg, 3, False)
    guided = run_arm(cfg, 3, True)
    assert base.unfinished > 0  # the case is over capacity, as stated
    assert guided.unfinished <= base.unfinished and guided.collisions == 0
