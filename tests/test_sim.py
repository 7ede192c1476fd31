"""SUMO integration through real libsumo, on short horizons."""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import pytest

from rampguide import config
from sim.demand import make_trips
from sim.network import EDGE_MERGE, EDGE_R2, build_network
from sim.runner import run_arm, run_pair

pytestmark = pytest.mark.sumo

SHORT = ["sim.warmup_s=60", "sim.window_s=120", "sim.drain_max_s=200"]


def test_network_matches_the_site(tmp_path):
    cfg = config.load(overrides=["site.ramp.r2.length_m=50", "site.ramp.r3.length_m=120"])
    net = build_network(cfg.site, tmp_path / "n.net.xml")
    root = ET.parse(net).getroot()
    lanes = {ln.get("id"): float(ln.get("length")) for e in root.iter("edge")
             if not e.get("function") for ln in e.iter("lane")}
    assert lanes[f"{EDGE_R2}_0"] == pytest.approx(50.0, abs=0.1)
    assert lanes[f"{EDGE_MERGE}_0"] == pytest.approx(120.0, abs=0.1)
    assert f"{EDGE_MERGE}_1" in lanes and f"{EDGE_MERGE}_2" not in lanes  # 1 mainline lane
    # The merge lane R3 leads nowhere: ramp vehicles must change lanes before it ends.
    assert not [c for c in root.iter("connection")
                if c.get("from") == EDGE_MERGE and c.get("fromLane") == "0"]


def test_mainline_of_a_seed_does_not_depend_on_ramp_demand():
    a = config.load(overrides=["sim.ramp_vph=0"])
    b = config.load(overrides=["sim.ramp_vph=500"])
    main_a = [t for t in make_trips(a.params, 1, 3) if not t.ramp]
    main_b = [t for t in make_trips(b.params, 1, 3) if not t.ramp]
    assert main_a == main_b and len(main_a) > 100


def test_lorries_are_drawn_from_their_own_stream_and_run_in_sumo_with_their_length():
    from sim.demand import VTYPE_HEAVY, vtypes_xml
    from sim.render import TwinFeed
    from sim.runner import open_arm

    cars = config.load(overrides=SHORT)
    mixed = config.load(overrides=SHORT + ["sim.heavy.share=0.3"])
    a, b = make_trips(cars.params, 1, 3), make_trips(mixed.params, 1, 3)
    # the same vehicles at the same times at the same speeds; only some are lorries
    assert [dataclasses.replace(t, heavy=False) for t in b] == a
    assert not any(t.heavy for t in a) and not any(t.heavy for t in b if t.ramp)
    main = [t for t in b if not t.ramp]
    assert 0.2 < sum(t.heavy for t in main) / len(main) < 0.4
    assert VTYPE_HEAVY not in vtypes_xml(cars.params)
    assert f'id="{VTYPE_HEAVY}"' in vtypes_xml(mixed.params)
    with open_arm(mixed, 3) as sim:
        feed = TwinFeed(sim)
        assert feed.advance_to(80.0)
        lengths = {v.vehicle_id: v.length_m for v in feed.states_at(80.0)}
    heavy = {t.vehicle_id for t in main if t.heavy}
    seen = [lengths[v] for v in lengths if v in heavy]
    assert seen and all(ln == pytest.approx(12.0) for ln in seen)
    assert all(ln == pytest.approx(5.0) for v, ln in lengths.items() if v not in heavy)


def _station(road: str, pos: float, site: config.Site) -> float:
    return {"main_up": pos - site.upstream_length_m, "merge": pos,
            "main_down": site.r3_length_m + pos}.get(road, float("nan"))


def _mainline_deviation_before_merges(cooperative: bool, ramp_vph: float = 500.0,
                                     extra: tuple[str, ...] = ()) -> tuple[float, int]:
    """Run the baseline with ramp traffic and without; the largest position difference (m) of
    any mainline vehicle from the mainline-only run before a ramp vehicle has entered its lane
    ahead of it (the only way a non-cooperative mainline may be affected), and how many
    vehicles were compared."""
    over = SHORT + list(extra) + [f"sim.ramp_vph={ramp_vph}",
                                  f"sim.cooperative={str(cooperative).lower()}"]
    cfg = config.load(overrides=over)
    ref_cfg = config.load(overrides=over[:-2] + ["sim.ramp_vph=0",
                                                 f"sim.cooperative={str(cooperative).lower()}"])
    with_ramp: dict = {}
    reference: dict = {}
    run_arm(cfg, 5, False, trace=with_ramp)
    run_arm(ref_cfg, 5, False, trace=reference)
    site = cfg.site
    merges = []  # (time, station) of every ramp vehicle entering the outer mainline lane
    for vid, rows in with_ramp.items():
        if vid.startswith("r."):
            for t, road, pos, _v, lane in rows:
                if (road == EDGE_MERGE and lane >= 1) or road == "main_down":
                    merges.append((t, _station(road, pos, site)))
                    break
    assert merges, "no ramp vehicle merged: the test scenario is empty"
    worst = 0.0
    compared = 0
    for vid, ref_rows in reference.items():
        rows = {r[0]: r for r in with_ramp.get(vid, [])}
        ref_by_t = {r[0]: r for r in ref_rows}
        # The first merge landing ahead of this vehicle (before it entered, all are ahead).
        t_in = ref_rows[0][0]
        t_aff = min((t for t, x in merges if t < t_in or (
            t in ref_by_t and x > _station(ref_by_t[t][1], ref_by_t[t][2], site))),
            default=1e9)
        before = [t for t in ref_by_t if t < t_aff - 1e-9]
        if not before:
            continue
        compared += 1
        for t in before:
            x_ref = _station(ref_by_t[t][1], ref_by_t[t][2], site)
            if t not in rows:  # not on the road at all: held back at insertion, or gone
                worst = max(worst, math.inf)
                continue
            worst = max(worst, abs(_station(rows[t][1], rows[t][2], site) - x_ref))
    return worst, compared


# Ramp drivers that need help (lcAssertive 1): where a cooperative mainline visibly yields.
NEEDY = ("sim.ramp.lc_assertive=1", "sim.window_s=240")


def test_non_cooperative_mainline_is_untouched_by_ramp_traffic():
    # Identical up to floating-point noise: SUMO's sums differ by ~1e-12 m when other vehicles
    # exist, and IDM's string instability near capacity grows that to centimetres.
    worst, compared = _mainline_deviation_before_merges(False, 300, NEEDY)
    assert compared >= 8
    assert worst < 0.5
    # The same with the calibrated (assertive) ramp drivers of the evaluation.
    worst, compared = _mainline_deviation_before_merges(False, 300, ("sim.window_s=240",))
    assert compared >= 8
    assert worst < 1.0


def test_cooperative_mainline_does_yield_so_the_check_can_fail():
    worst, compared = _mainline_deviation_before_merges(True, 300, NEEDY)
    assert compared >= 8
    assert worst > 10.0  # mainline drivers slowed by tens of metres to let a car in


@pytest.mark.parametrize("mode", config.GUIDANCE_MODES)
def test_guided_arm_has_no_collisions_and_advises(mode):
    cfg = config.load(overrides=SHORT + [f"guidance.mode={mode}", "sim.ramp_vph=500"])
    res = run_arm(cfg, 2, True)
    assert res.collisions == 0
    assert res.advice_count > 50 and res.advised_vehicles >= 3
    assert res.unfinished == 0


def test_same_seed_same_result_and_arms_share_the_vehicle_set():
    cfg = config.load(overrides=SHORT)
    b1, g1 = run_pair(cfg, 4)
    b2 = run_arm(cfg, 4, False)
    assert b1.fuel_g == pytest.approx(b2.fuel_g)
    assert (b1.set_size, b1.set_ramp) == (g1.set_size, g1.set_ramp)
    assert b1.advice_count == 0 and g1.advice_count > 0


@pytest.mark.slow
def test_guided_arm_saves_fuel_where_the_baseline_ramp_starts_to_congest():
    """Default mode, full default horizon, the congestion onset of the calibrated baseline
    (300 and 400 veh/h at 2000 veh/h/lane, docs/EVALUATION.md), seeds 1-10 of each: in total the
    guided arm uses less fuel, for the fleet and for the ramp vehicles, with no collision.
    (A single setting over 10 seeds is not enough: the 100-seed spread is wide.)"""
    from sim.compare import run_pairs, workers_default

    pairs = []
    tasks = [(rv, config.load(overrides=[f"sim.ramp_vph={rv}"]), seed)
             for rv in (300, 400) for seed in range(1, 11)]
    run_pairs(tasks, workers_default(), lambda _k, _s, b, g, _f: pairs.append((b, g)),
              progress=False)
    base = sum(b["fuel_g"] for b, _ in pairs)
    guided = sum(g["fuel_g"] for _, g in pairs)
    base_ramp = sum(b["fuel_g_ramp"] for b, _ in pairs)
    guided_ramp = sum(g["fuel_g_ramp"] for _, g in pairs)
    assert guided < base
    assert guided_ramp < base_ramp
    assert sum(g["collisions"] for _, g in pairs) == 0


def test_sweep_writes_its_outputs_and_resumes(tmp_path):
    """A small custom sweep: every output is written, a re-run runs nothing again, and a pair
    lost from the store (an interrupted run) is the only one run again."""
    import csv
    import json

    from sim.sweep import Series, Sweep, run_sweep

    cfg = config.load(overrides=SHORT)
    sweep = Sweep("t", "test", "sim.ramp_vph", "ramp demand (veh/h)", (200.0, 400.0),
                  (Series("paper", {"guidance.mode": "paper"}),), paper={"paper": "x"})
    rows = run_sweep(cfg, sweep, 2, tmp_path, workers=2, progress=False).rows
    assert [r["value"] for r in rows] == [200.0, 400.0] and all(r["runs"] == 2 for r in rows)
    for name in ("runs.jsonl", "runs.csv", "summary.csv", "fuel_saving.png", "table.md",
                 "config.toml"):
        assert (tmp_path / name).stat().st_size > 0, name
    with open(tmp_path / "runs.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 2 * 2 * 2  # points x seeds x arms
    store = tmp_path / "runs.jsonl"
    lines = store.read_text().splitlines()
    assert len(lines) == 4
    again = run_sweep(cfg, sweep, 2, tmp_path, workers=1, progress=False).rows
    assert len(store.read_text().splitlines()) == 4  # nothing ran again
    assert json.dumps(again) == json.dumps(rows)  # equal, nan (an undefined recovery) too
    # An interrupted run: one pair missing and a line cut in half.
    store.write_text("\n".join(lines[:3]) + "\n" + lines[3][:40])
    run_sweep(cfg, sweep, 2, tmp_path, workers=1, progress=False)
    done = [json.loads(x) for x in store.read_text().splitlines()[3:] if x.startswith("{")
            and x.endswith("}")]
    assert len(done) == 1 and (done[0]["point"], done[0]["seed"]) == (
        json.loads(lines[3])["point"], json.loads(lines[3])["seed"])
    assert "| paper | 200 |" in (tmp_path / "table.md").read_text()


def test_kept_share_is_paired_with_the_ground_truth_series_seed_by_seed():
    from sim.sweep import Series, Sweep, kept_rows, kept_table, point_key

    truth, noisy = Series("ground truth", {}), Series("noisy", {})
    sweep = Sweep("t", "test", "sim.ramp_vph", "ramp", (300.0,), (truth, noisy), paper={})

    def arm(fuel: float, ramp: float) -> dict:
        return {"fuel_g": fuel, "fuel_g_ramp": ramp, "collisions": 0}

    done = {}
    # seed 1: baseline 100 g (ramp 20), truth-guided 98 (ramp 18), noisy-guided 99 (ramp 19)
    # seed 2: baseline 200 g (ramp 40), truth-guided 196 (ramp 36), noisy-guided 194 (ramp 38)
    for seed, base, t, n in ((1, (100, 20), (98, 18), (99, 19)),
                             (2, (200, 40), (196, 36), (194, 38))):
        done[(point_key(truth, "sim.ramp_vph", 300.0), seed)] = (arm(*base), arm(*t))
        done[(point_key(noisy, "sim.ramp_vph", 300.0), seed)] = (arm(*base), arm(*n))
    (row,) = kept_rows(sweep, done, [1, 2], [300.0])
    assert row["series"] == "noisy" and row["seeds"] == 2
    assert row["ref_fleet_pooled"] == pytest.approx(6 / 300)    # 1 - 294/300
    assert row["fleet_pooled"] == pytest.approx(7 / 300)        # 1 - 293/300
    assert row["kept_fleet_pooled"] == pytest.approx(7 / 6)
    assert row["kept_ramp_pooled"] == pytest.approx((3 / 60) / (6 / 60))
    # per seed: truth saves 2 % and 2 %, noisy 1 % and 3 %: mean 2 % against 2 %, kept 100 %,
    # differences -1 and +1 points (SD 1.41 points), 95 % half-width 1.96 * 1.41 / sqrt 2
    assert row["kept_mean"] == pytest.approx(1.0)
    assert row["diff_sd"] == pytest.approx(math.sqrt(2) / 100)
    assert row["kept_mean_hi"] - 1.0 == pytest.approx(1.96 * 0.01 / 0.02)
    assert "| noisy | 300 | 2 |" in kept_table([row])
    # no reference series: nothing to pair with
    assert kept_rows(Sweep("t", "t", "sim.ramp_vph", "r", (300.0,), (noisy,), paper={}), done,
                     [1, 2], [300.0]) == []
