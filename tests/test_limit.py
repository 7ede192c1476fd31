"""The limit of every comparison: the free-flow reference per seed (sim/freeflow.py), what is
avoidable and how much guidance recovers of it, the paired bootstrap intervals, the merge
capacity estimate and the stops (sim/compare.py)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from rampguide import cli, config
from sim import freeflow
from sim.compare import (
    bootstrap_ci,
    capacity_line,
    pooled_ratio,
    recovery,
    resampled_median,
    summarise,
)
from sim.freeflow import (
    cache_key,
    check_same_vehicles,
    clear_memo,
    compute_free_flow,
    free_flow,
    freeflow_configs,
    gap_acceptance_cars,
    merge_capacity_vph,
)
from sim.runner import ArmResult, open_arm, run_pair

# A short horizon with a busy ramp, so that the baseline ramp queues and stops in every seed.
SHORT = ["sim.window_s=60", "sim.warmup_s=30", "sim.drain_max_s=200", "sim.ramp_vph=600"]
SEED = 2


# ---- pure: recovery, bootstrap, capacity, on hand-made numbers ----------------------------------

def _arm(seed: int, fuel_g: float, ramp_g: float, guided: bool = False) -> dict:
    arm = {f.name: 0 for f in dataclasses.fields(ArmResult)}
    arm.update(seed=seed, guided=guided, fuel_g=fuel_g, fuel_g_ramp=ramp_g,
               fuel_g_main=fuel_g - ramp_g, set_size=10, set_ramp=5, set_main=5)
    return arm


def _free(seed: int, fuel_g: float, ramp_g: float, passages_s: list[float],
          mainline_flow_vph: float = 1000.0) -> dict:
    return {"seed": seed, "ramp_vph": 400.0, "fuel_g": fuel_g, "fuel_g_ramp": ramp_g,
            "set_size": 10, "set_ramp": 5, "ramp_travel_time_s": 40.0,
            "main_travel_time_s": 50.0, "ramp_stopped": 0, "main_stopped": 0, "unfinished": 0,
            "window_start_s": 0.0, "window_s": 10.0, "gore_passages_s": passages_s,
            "mainline_flow_vph": mainline_flow_vph, "downstream_capacity_vph": 3000.0}


def test_recovery_is_the_saving_over_what_was_avoidable():
    assert recovery(100.0, 96.0, 80.0) == pytest.approx(0.2)
    assert recovery(100.0, 104.0, 80.0) == pytest.approx(-0.2)
    assert recovery(100.0, 80.0, 80.0) == pytest.approx(1.0)
    assert math.isnan(recovery(100.0, 96.0, 100.0))   # nothing was avoidable
    assert math.isnan(recovery(100.0, 96.0, 110.0))


def test_summary_pools_and_takes_medians_of_recovery_over_seeds():
    # (seed, fleet / ramp fuel g): baseline, guided, free flow
    seeds = ((1, (100, 20), (96, 17), (80, 10)),
             (2, (200, 50), (196, 44), (150, 30)),
             (3, (150, 30), (160, 33), (100, 25)))
    pairs = [(_arm(s, *b), _arm(s, *g, guided=True)) for s, b, g, _ in seeds]
    # passages 0, 1.5, 4, 10 s in a 10 s window: 0 + 1 + 4 cars in 10 s = 1800 veh/h
    free = [_free(s, *f, [0.0, 1.5, 4.0, 10.0]) for s, _, _, f in seeds]
    s = summarise(pairs, free)
    # fleet per seed: 4/20, 4/50, -10/50; pooled -2/120
    assert s["fleet_recovery_median"] == pytest.approx(0.08)
    assert s["fleet_recovery_pooled"] == pytest.approx(-2 / 120)
    # ramp per seed: 3/10, 6/20, -3/5; pooled 6/35
    assert s["ramp_recovery_median"] == pytest.approx(0.3)
    assert s["ramp_recovery_pooled"] == pytest.approx(6 / 35)
    assert s["ramp_avoidable_fuel_g_per_veh"] == pytest.approx(35 / 15)
    assert s["fleet_avoidable_share"] == pytest.approx(120 / 450)
    assert s["ramp_avoidable_share"] == pytest.approx(35 / 450)
    assert s["freeflow_fuel_g_per_veh"] == pytest.approx((8 + 15 + 10) / 3)
    assert s["ramp_fuel_saving_pooled"] == pytest.approx(1 - 94 / 100)
    assert s["merge_capacity_vph"] == pytest.approx(1800.0)
    assert s["ramp_demand_over_capacity"] == pytest.approx(400 / 1800)
    lo, hi = s["fuel_saving_ci95"]
    assert lo <= s["fuel_saving_pooled"] <= hi
    with pytest.raises(ValueError):
        summarise(pairs, free[::-1])   # free flows of other seeds


def test_bootstrap_interval_contains_the_estimate_is_reproducible_and_narrows():
    rng = np.random.default_rng(5)

    def data(n: int) -> tuple[np.ndarray, np.ndarray]:
        base = rng.uniform(9000, 11000, n)
        return base, base * (1 - rng.normal(0.01, 0.02, n))

    base, guided = data(8)
    stat = pooled_ratio(base - guided, base)
    point = 1 - guided.sum() / base.sum()
    lo, hi = bootstrap_ci(stat, len(base))
    assert lo < point < hi
    assert bootstrap_ci(stat, len(base)) == [lo, hi]                  # fixed RNG seed
    assert bootstrap_ci(stat, len(base), rng_seed=99) != [lo, hi]     # it does resample
    savings = 1 - guided / base
    mlo, mhi = bootstrap_ci(resampled_median(savings), len(base))
    assert mlo <= float(np.median(savings)) <= mhi
    base_n, guided_n = data(128)
    lo_n, hi_n = bootstrap_ci(pooled_ratio(base_n - guided_n, base_n), len(base_n))
    assert hi_n - lo_n < 0.5 * (hi - lo)   # 16 times the seeds: about a quarter the width
    assert all(math.isnan(x) for x in bootstrap_ci(stat, 1))


def test_bootstrap_is_paired_seed_by_seed():
    # The same 2 % saving in every seed, on very different baselines: every resample of whole
    # seeds gives 2 % (an unpaired resampling of the two arms would not).
    base = np.array([50.0, 100.0, 400.0, 900.0])
    lo, hi = bootstrap_ci(pooled_ratio(0.02 * base, base), len(base))
    assert lo == pytest.approx(0.02) and hi == pytest.approx(0.02)


def test_no_bootstrap_interval_where_the_estimate_is_undefined():
    # nothing avoidable in total (the second seed's free flow burns 30 g more than its
    # baseline): no pooled recovery, so no interval, although some resamples would have one
    base, guided, free = np.array([100.0, 100.0]), np.array([99.0, 99.0]), np.array([90.0, 130.0])
    stat = pooled_ratio(base - guided, base - free)
    assert math.isnan(stat(np.array([[0, 1]]))[0])
    assert stat(np.array([[0, 0]]))[0] == pytest.approx(0.1)
    assert all(math.isnan(x) for x in bootstrap_ci(stat, 2))


def test_gap_acceptance_cars_per_headway():
    assert [gap_acceptance_cars(h) for h in (1.0, 1.99, 2.0, 3.29, 3.3, 4.6, 6.0)] == [
        0, 0, 1, 1, 2, 3, 4]
    assert gap_acceptance_cars(5.0, t_c_s=3.0, t_f_s=2.0) == 2


def test_merge_capacity_counts_the_headway_behind_each_passage_in_the_window():
    # in [0, 10): headways 1.5 (0 cars), 2.5 (1), 6.0 (4); the passage at -3 is before the
    # window and the one at 10 only closes the last headway
    passages = [-3.0, 0.0, 1.5, 4.0, 10.0, 12.0]
    assert merge_capacity_vph(passages, 0.0, 10.0) == pytest.approx(5 / 10 * 3600)
    assert merge_capacity_vph(passages[::-1], 0.0, 10.0) == pytest.approx(1800.0)
    assert merge_capacity_vph(passages, 0.0, 10.0, t_c_s=1.0, t_f_s=1.0) == pytest.approx(
        (1 + 2 + 6) / 10 * 3600)
    assert merge_capacity_vph([], 0.0, 10.0) == math.inf   # no mainline: nothing to merge into


def test_capacity_line_says_whether_the_ramp_demand_exceeds_it():
    cfg = config.load(overrides=["sim.ramp_vph=900"])
    over = capacity_line(cfg, {"merge_capacity_vph": 600.0, "ramp_demand_over_capacity": 1.5})
    under = capacity_line(cfg, {"merge_capacity_vph": 1800.0, "ramp_demand_over_capacity": 0.5})
    assert "600 veh/h" in over and "1.50" in over and "unavoidable" in over
    assert "1800 veh/h" in under and "unavoidable" not in under


def test_cache_key_covers_the_site_sim_keys_and_seed_not_guidance():
    cfg = config.load()
    key = cache_key(cfg, 1)
    assert cache_key(cfg.with_overrides({"guidance.mode": "paper"}), 1) == key
    assert cache_key(cfg.with_overrides({"sim.vtype.tau_s": 1.2}), 1) != key
    assert cache_key(cfg.with_overrides({"site.ramp.r2.length_m": 50.0}), 1) != key
    assert cache_key(cfg, 2) != key


def test_free_flow_demand_check_fails_when_the_streams_are_not_independent(monkeypatch):
    cfg = config.load(overrides=SHORT)
    check_same_vehicles(cfg, SEED)
    real = freeflow.make_trips

    def coupled(params, lanes, seed):   # the ramp's draws depending on the mainline demand
        trips = real(params, lanes, seed)
        return trips[1:] if params["sim.mainline_vph"] == 0 else trips

    monkeypatch.setattr(freeflow, "make_trips", coupled)
    with pytest.raises(RuntimeError):
        check_same_vehicles(cfg, SEED)


# ---- real SUMO ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def short_runs(tmp_path_factory):
    cfg = config.load(overrides=SHORT)
    cache = tmp_path_factory.mktemp("freeflow")
    clear_memo()
    fresh = compute_free_flow(cfg, SEED)
    stored = free_flow(cfg, SEED, cache_dir=cache)
    base, guided = run_pair(cfg, SEED)
    return cfg, cache, fresh, stored, base, guided


@pytest.mark.sumo
def test_free_flow_runs_hold_the_vehicles_of_the_arms(short_runs):
    cfg, _cache, fresh, _stored, base, _guided = short_runs
    ramp_cfg, main_cfg = freeflow_configs(cfg)
    sets = {}
    for name, c in (("full", cfg), ("ramp", ramp_cfg), ("main", main_cfg)):
        with open_arm(c, SEED) as sim:
            sets[name] = {v: sim.records[v].ramp for v in sim.in_set}
    assert {v for v, ramp in sets["full"].items() if ramp} == set(sets["ramp"])
    assert {v for v, ramp in sets["full"].items() if not ramp} == set(sets["main"])
    assert all(sets["ramp"].values()) and not any(sets["main"].values())
    assert (fresh["set_ramp"], fresh["set_main"]) == (base.set_ramp, base.set_main)
    assert fresh["set_ramp"] >= 5 and fresh["set_main"] >= 20


@pytest.mark.sumo
def test_free_flow_ramp_vehicles_burn_no_more_than_the_baseline_and_never_stop(short_runs):
    _cfg, _cache, fresh, _stored, base, _guided = short_runs
    assert base.ramp_stopped > 0      # the baseline ramp does stop here: the check can fail
    assert fresh["ramp_stopped"] == 0 and fresh["ramp_time_stopped_s"] == 0.0
    assert fresh["main_stopped"] == 0
    assert fresh["fuel_g_ramp"] < base.fuel_g_ramp
    assert fresh["ramp_travel_time_s"] < base.ramp_travel_time_s
    assert fresh["unfinished"] == 0 and fresh["collisions"] == 0
    # the outer-lane mainline passes the gore in order, never closer than IDM's tau allows
    passages = fresh["gore_passages_s"]
    assert passages == sorted(passages) and passages[0] >= 30.0
    assert min(np.diff(passages)) > 1.0
    assert 0 < merge_capacity_vph(passages, 30.0, 60.0) < 3600 / freeflow.T_FOLLOW_UP_S


@pytest.mark.sumo
def test_a_cached_free_flow_is_exactly_a_fresh_run(short_runs, monkeypatch):
    cfg, cache, fresh, stored, _base, _guided = short_runs
    assert stored == fresh
    path = cache / f"{cache_key(cfg, SEED)}.json"
    assert json.loads(path.read_text()) == fresh

    def no_run(*_a, **_k):
        raise AssertionError("the cache should have answered")

    monkeypatch.setattr(freeflow, "compute_free_flow", no_run)
    clear_memo()
    assert free_flow(cfg, SEED, cache_dir=cache) == fresh               # from disk
    path.unlink()
    assert free_flow(cfg, SEED, cache_dir=cache) == fresh               # from the memo
    # another guidance mode shares the seed's free flow
    assert free_flow(cfg.with_overrides({"guidance.mode": "paper"}), SEED,
                     cache_dir=cache) == fresh


@pytest.mark.sumo
def test_compare_json_reports_the_limit(short_runs, monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(freeflow, "CACHE_DIR", tmp_path)
    clear_memo()
    argv = ["sim", "compare", "--seeds", "2", "--first-seed", str(SEED), "--workers", "1",
            "--json"] + [x for kv in SHORT for x in ("--set", kv)]
    assert cli.main(argv) == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("ramp_recovery_pooled", "fleet_recovery_pooled", "ramp_recovery_median",
                "fleet_recovery_median", "ramp_avoidable_fuel_g_per_veh", "fleet_avoidable_share",
                "freeflow_fuel_g_per_veh", "ramp_stops_baseline", "ramp_stops_guided",
                "mainline_stops_baseline", "mainline_stops_guided",
                "ramp_time_stopped_s_baseline", "ramp_time_stopped_s_guided",
                "merge_capacity_vph", "ramp_demand_over_capacity"):
        assert isinstance(s[key], int | float), key
    for key in ("fuel_saving_ci95", "fuel_saving_median_ci95", "ramp_fuel_saving_ci95",
                "ramp_recovery_ci95"):
        lo, hi = s[key]
        assert lo <= hi, key
    assert s["fuel_saving_ci95"][0] <= s["fuel_saving_pooled"] <= s["fuel_saving_ci95"][1]
    assert {"fuel_saving_median", "fuel_saving_pooled", "ramp_fuel_saving_median",
            "hard_brakes_guided", "collisions_guided"} <= set(s)     # the keys it had before
    assert s["freeflow_fuel_g_per_veh"] < s["baseline_fuel_g_per_veh"]
    assert s["ramp_stops_baseline"] >= 6          # seed 2 of SHORT alone stops 6 ramp vehicles
    assert s["ramp_demand_over_capacity"] == pytest.approx(600.0 / s["merge_capacity_vph"])
    assert len(list(tmp_path.glob("*.json"))) == 2   # one free-flow entry per seed


def test_merge_capacity_is_the_smaller_of_gap_acceptance_and_the_road_downstream():
    pairs = [(_arm(1, 100, 20), _arm(1, 96, 17, guided=True))]
    # gap acceptance 1800 veh/h; the road downstream 3000 less a mainline of 2700: 300 veh/h
    s = summarise(pairs, [_free(1, 80, 10, [0.0, 1.5, 4.0, 10.0], mainline_flow_vph=2700.0)])
    assert s["merge_capacity_gap_acceptance_vph"] == pytest.approx(1800.0)
    assert s["merge_capacity_downstream_vph"] == pytest.approx(300.0)
    assert s["merge_capacity_vph"] == pytest.approx(300.0)
    assert s["ramp_demand_over_capacity"] == pytest.approx(400 / 300)


def test_lane_capacity_is_the_idm_equilibrium_flow_at_its_best_speed():
    params = config.load().params
    c = freeflow.lane_capacity_vph(params, 100 / 3.6)
    # One IDM lane at 100 km/h, tau 1 s, minGap 2.5 m, 5 m cars: about 2 350 veh/h, less than
    # the 2 830 veh/h of spacing at the standstill-plus-headway gap at full speed, more than
    # the flow at 90 % of the limit (where the free-road term widens the gap).
    assert 2300 < c < 2400
    v = 0.9 * 100 / 3.6
    s_e = (2.5 + v) / math.sqrt(1 - 0.9 ** 4)
    assert c > v / (5 + s_e) * 3600
    assert freeflow.lane_capacity_vph(params, 60 / 3.6) < c
