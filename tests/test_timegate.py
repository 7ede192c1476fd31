"""Message times a service orders by (rampguide/timegate.py), and the two services that order by
them: guidance's node (trajectories) and the RSU gateway's core (guidance cycles), fed a message
from the future, a forged cycle, a restarted producer and a new simulation run."""

from __future__ import annotations

import pytest

from rampguide import config
from rampguide.timegate import FUTURE, OLD, TimeGate
from schemas.messages import AdviceMsg, Guidance, Trajectories, Trajectory
from services.guidance.node import GuidanceNode
from services.rsu_gateway.core import Gateway

S = 1_000_000_000
T0 = 1_800_000_000 * S       # a time in 2027
YEAR_2100 = 4_102_444_800 * S
U64_MAX = 2 ** 64 - 1        # what the schema's t_ns accepts


def test_a_stream_within_its_step_is_taken_and_duplicates_are_old():
    g = TimeGate(10 * S)
    assert [g.judge(T0 + k * S // 10, source="twin/1", seq=k + 1) for k in range(20)] == \
        [None] * 20
    assert g.judge(T0, source="twin/1", seq=21) == OLD


@pytest.mark.parametrize("future", [T0 + 11 * S, YEAR_2100, U64_MAX])
def test_one_message_from_the_future_is_dropped_and_never_adopted(future):
    g = TimeGate(10 * S)
    assert g.judge(T0, source="twin/1", seq=1) is None
    assert g.judge(future, source="twin/1", seq=2) == FUTURE
    assert g.last_ns == T0
    # the real stream goes on as if nothing had come
    assert g.judge(T0 + S // 10, source="twin/1", seq=3) is None


def test_a_future_run_without_a_producer_restart_is_never_adopted():
    g = TimeGate(10 * S, resync_after=3)
    g.judge(T0, source="twin/1", seq=1)
    for k in range(10):
        assert g.judge(YEAR_2100 + k * S // 10, source="twin/1", seq=2 + k) == FUTURE
    assert g.last_ns == T0


def test_a_future_first_message_is_left_behind_by_the_real_stream():
    g = TimeGate(10 * S, resync_after=3)
    assert g.judge(YEAR_2100, source="evil/1", seq=1) is None  # nothing to judge it by yet
    verdicts = [g.judge(T0 + k * S // 10, source="twin/1", seq=100 + k) for k in range(4)]
    assert verdicts == [OLD, OLD, None, None]  # the third of a run that agrees: followed
    assert g.last_ns == T0 + 3 * S // 10 and g.resyncs == 1


def test_a_restarted_producer_is_followed_forward_and_a_new_run_backward():
    g = TimeGate(10 * S, resync_after=3)
    for k in range(5):
        g.judge(T0 + k * S, source="twin/1", seq=1 + k)
    later = T0 + 3600 * S  # the producer restarted an hour later: its seq starts again
    assert [g.judge(later + k * S // 10, source="twin/1", seq=1 + k) for k in range(3)] == \
        [FUTURE, FUTURE, None]
    assert g.last_ns == later + 2 * S // 10
    earlier = T0 - 3600 * S  # a new simulation run, further back
    assert [g.judge(earlier + k * S // 10, source="twin/1", seq=4 + k) for k in range(3)] == \
        [OLD, OLD, None]


def test_the_wall_clock_bounds_a_stream_that_keeps_it():
    g = TimeGate(10 * S, ahead_ns=2 * S)
    assert g.judge(T0, now_ns=T0 + S) is None
    assert g.judge(T0 + 3 * S, now_ns=T0) == FUTURE  # within the step, beyond the wall clock
    assert g.judge(T0 + S, now_ns=T0) is None
    for k in range(5):  # a run beyond the wall clock is never followed
        assert g.judge(YEAR_2100 + k, source="x/1", seq=1 + k, now_ns=T0) == FUTURE


def test_bad_gate_parameters_are_refused():
    with pytest.raises(ValueError):
        TimeGate(0)
    with pytest.raises(ValueError):
        TimeGate(S, ahead_ns=-1)


# ---------------------------------------------------------------------------------------------
# Guidance's node

CFG = config.load()


def _traj(t_ns: int, seq: int, source: str = "twin/1") -> Trajectories:
    return Trajectories(t_ns=t_ns, seq=seq, source=source, site=CFG.site.name, trajectories=[
        Trajectory(vehicle_id="r.1", part="r2", distance_m=50.0, lane=0, speed_mps=15.0,
                   accel_mps2=0.0, length_m=5.0, equipped=True, pos_std_m=0.0,
                   speed_std_mps=0.0)])


def test_guidance_is_not_stalled_by_one_trajectories_message_from_the_future():
    node = GuidanceNode(CFG)
    cycle_ns = node.cycle_ns
    t = (T0 // cycle_ns) * cycle_ns
    assert node.on_trajectories(_traj(t, 1)) is not None
    assert node.on_trajectories(_traj(YEAR_2100, 2)) is None
    assert node.counters.future == 1
    g = node.on_trajectories(_traj(t + cycle_ns, 3))
    assert g is not None and g.cycle == node.cycle_of(t) + 1  # the next cycle, on time
    assert node.last_dropped is None


def test_guidance_follows_a_new_simulation_run():
    node = GuidanceNode(CFG)
    cycle_ns = node.cycle_ns
    t = (T0 // cycle_ns) * cycle_ns
    for k in range(5):
        node.on_trajectories(_traj(t + k * cycle_ns, 1 + k))
    back = t - 600 * S  # the twin restarted: its times begin anew, further back
    got = [node.on_trajectories(_traj(back + k * cycle_ns, 1 + k)) for k in range(4)]
    assert got[0] is None and got[1] is None
    assert got[2] is not None and got[2].cycle == node.cycle_of(back + 2 * cycle_ns)
    assert node.counters.resyncs == 1


# ---------------------------------------------------------------------------------------------
# The RSU gateway's core

CYCLE_NS = S


def _guidance(cycle: int, *, t_ns: int | None = None, source: str = "guidance/a",
              seq: int = 1) -> Guidance:
    t = cycle * CYCLE_NS if t_ns is None else t_ns
    return Guidance(t_ns=t, seq=seq, source=source, site="s", cycle=cycle, target_id=None,
                    inputs_stale=False, advice=[AdviceMsg(
                        vehicle_id="r.1", accel_mps2=0.0, speed_mps=12.0, leader_id=None,
                        gap_m=None, state="slot", reason="", valid_until_ns=t + 2 * S)])


def test_a_forged_cycle_does_not_silence_the_gateway():
    gw = Gateway(cycle_ns=CYCLE_NS, gate=TimeGate(10 * S))
    c0 = T0 // CYCLE_NS
    assert gw.on_guidance(_guidance(c0, seq=1))
    # cycle 10^12 with the time of now: not the cycle of its time
    assert gw.on_guidance(_guidance(10 ** 12, t_ns=c0 * CYCLE_NS, source="guidance/evil")) == []
    # a consistent cycle far in the future: beyond the bound
    assert gw.on_guidance(_guidance(YEAR_2100 // CYCLE_NS, source="guidance/evil")) == []
    assert (gw.counters.implausible, gw.counters.future) == (1, 1)
    out = gw.on_guidance(_guidance(c0 + 1, seq=2))
    assert [i.vehicle_id for i in out] == ["r.1"]  # the real next cycle goes out


def test_the_gateway_follows_guidance_into_a_new_simulation_run():
    gw = Gateway(cycle_ns=CYCLE_NS, gate=TimeGate(10 * S, resync_after=3))
    c0 = T0 // CYCLE_NS
    for k in range(3):
        gw.on_guidance(_guidance(c0 + k, seq=1 + k))
    back = c0 - 600
    outs = [gw.on_guidance(_guidance(back + k, seq=4 + k)) for k in range(4)]
    assert outs[0] == [] and outs[1] == [] and outs[2] and outs[3]
    assert gw.counters.resyncs == 1


def test_a_stream_back_after_a_pause_is_followed_as_far_as_the_pause_was_long():
    g = TimeGate(10 * S)
    mono = 5 * S
    assert g.judge(T0, source="cam/1", seq=1, mono_ns=mono) is None
    # 60 s later, locally and in the stream, same producer, seq going on
    assert g.judge(T0 + 60 * S, source="cam/1", seq=2, mono_ns=mono + 60 * S) is None
    # but not further than the pause allows
    assert g.judge(T0 + 200 * S, source="cam/1", seq=3, mono_ns=mono + 61 * S) == FUTURE
    assert g.judge(YEAR_2100, source="cam/1", seq=4, mono_ns=mono + 62 * S) == FUTURE


def test_guidance_publishes_again_after_a_new_simulation_run():
    """The service's own cycle guard follows the node into a new run that starts further
    back (a restarted twin, a replay into a running deployment)."""
    import time

    from rampguide import bus as busmod
    from services.guidance.main import GuidanceService
    from tests.procs import free_port

    bus = busmod.Bus.open(busmod.loopback_config(free_port(), mode="router"), "guidance", "a",
                          CFG.site.name, heartbeat_period_s=None)
    got: list[Guidance] = []
    bus.subscribe("guidance", lambda g, _k: got.append(g))  # its own session delivers to it
    svc = GuidanceService(CFG, bus)
    try:
        cycle_ns = svc.node.cycle_ns
        t = (T0 // cycle_ns) * cycle_ns
        for k in range(5):
            svc.on_trajectories(_traj(t + k * cycle_ns, 1 + k), "k")
        back = t - 600 * S
        for k in range(6):
            svc.on_trajectories(_traj(back + k * cycle_ns, 1 + k), "k")
        want = svc.node.cycle_of(back + 2 * cycle_ns)
        deadline = time.monotonic() + 5.0
        while not any(g.cycle == want for g in got) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert any(g.cycle == want and not g.inputs_stale for g in got), [g.cycle for g in got]
    finally:
        svc.close()
        bus.close()
