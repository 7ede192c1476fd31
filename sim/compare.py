"""Baseline against guided over K seeds for one setting: the paired comparison and its summary.

Every pair comes with its seed's free-flow reference (sim/freeflow.py): what is avoidable at all
(baseline - free flow) and how much of it guidance recovers, with paired bootstrap intervals over
the seeds and the merge's capacity beside the ramp demand.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from rampguide.config import Config
from sim.freeflow import T_CRITICAL_S, T_FOLLOW_UP_S, free_flow, merge_capacity_vph
from sim.runner import ArmResult, run_pair

Arm = dict[str, Any]
# on_done(key, seed, baseline, guided, free flow) of run_pairs
OnDone = Callable[[Any, int, Arm, Arm, Arm], None]

BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 20240      # fixed: the printed intervals are reproducible


def saving(base_fuel_g: float, guided_fuel_g: float) -> float:
    """Equation 7: 1 - fuel_guided / fuel_baseline, over the same vehicle set (nan when the
    baseline burned nothing)."""
    return 1.0 - guided_fuel_g / base_fuel_g if base_fuel_g > 0 else float("nan")


def fuel_saving(base: ArmResult, guided: ArmResult) -> float:
    """Equation 7 of two arms of one seed."""
    return saving(base.fuel_g, guided.fuel_g)


# A recovery is reported only where the avoidable fuel is at least this share of the baseline's
# fuel: below it the ratio divides by next to nothing (at light demand free flow burns about as
# much as the baseline, or more: a car held behind a slower one burns less than alone; and
# guided drivers, who accelerate more gently than SUMO's, can burn less than free flow).
MIN_AVOIDABLE_SHARE = 0.05


def recovery(base_g: float, guided_g: float, free_g: float) -> float:
    """Share of the avoidable fuel (baseline - free flow) that guidance saves:
    (baseline - guided) / (baseline - free flow); nan when less than MIN_AVOIDABLE_SHARE of the
    baseline was avoidable."""
    avoidable = base_g - free_g
    return ((base_g - guided_g) / avoidable if avoidable > MIN_AVOIDABLE_SHARE * base_g
            else float("nan"))


def pooled_recovery(base_g: Sequence[float], guided_g: Sequence[float],
                    free_g: Sequence[float]) -> Callable[[np.ndarray], np.ndarray]:
    """The statistic sum(baseline - guided) / sum(baseline - free flow) over the seeds of each
    row of an index matrix; nan where the avoidable sum is under MIN_AVOIDABLE_SHARE of the
    baseline's."""
    b, g, f = (np.asarray(x, dtype=float) for x in (base_g, guided_g, free_g))

    def stat(idx: np.ndarray) -> np.ndarray:
        saved, avoid, total = (b - g)[idx].sum(axis=1), (b - f)[idx].sum(axis=1), b[idx].sum(
            axis=1)
        ok = avoid > MIN_AVOIDABLE_SHARE * total
        return np.divide(saved, avoid, out=np.full(saved.shape, np.nan), where=ok)

    return stat


def _pair_task(args: tuple[Any, Config, int, str]) -> tuple[Any, int, Arm, Arm, Arm]:
    """One seed: baseline and guided arm, and the seed's free flow (cached)."""
    key, cfg, seed, backend = args
    base, guided = run_pair(cfg, seed, backend)
    return key, seed, base.as_dict(), guided.as_dict(), free_flow(cfg, seed, backend)


def workers_default() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def run_pairs(tasks: Sequence[tuple[Any, Config, int]], workers: int, on_done: OnDone,
              backend: str = "libsumo", progress: bool = True, label: str = "runs") -> None:
    """Run (key, config, seed) pairs on `workers` processes; on_done(key, seed, baseline,
    guided, free flow) gets each finished pair with its seed's free flow."""
    total = len(tasks)
    if total == 0:
        return
    t0 = time.monotonic()
    done = 0

    tty = sys.stderr.isatty()
    last_line = [-1]

    def report() -> None:
        if not progress:
            return
        frac = done / total
        el = time.monotonic() - t0
        eta = el / done * (total - done) if done else 0.0
        text = (f"{label} [{'#' * int(frac * 30):<30}] {done}/{total} pairs, "
                f"{el / 60:.1f} min, eta {eta / 60:.1f} min")
        if tty:
            sys.stderr.write("\r" + text + " ")
        elif int(frac * 20) != last_line[0]:  # a log file: one line per 5 %
            last_line[0] = int(frac * 20)
            sys.stderr.write(text + "\n")
        sys.stderr.flush()

    report()
    args = [(key, cfg, seed, backend) for key, cfg, seed in tasks]
    if workers <= 1:
        results: Iterable[tuple[Any, int, Arm, Arm, Arm]] = map(_pair_task, args)
        for key, seed, b, g, f in results:
            on_done(key, seed, b, g, f)
            done += 1
            report()
    else:
        # libsumo holds one simulation per process: each worker runs its pairs one by one.
        with mp.get_context("spawn").Pool(workers, maxtasksperchild=200) as pool:
            for key, seed, b, g, f in pool.imap_unordered(_pair_task, args, chunksize=1):
                on_done(key, seed, b, g, f)
                done += 1
                report()
    if progress and tty:
        sys.stderr.write("\n")


def run_seeds(tasks: Sequence[tuple[Any, Config, int]], workers: int,
              backend: str = "libsumo", progress: bool = True,
              ) -> tuple[list[tuple[Arm, Arm]], list[Arm]]:
    """run_pairs collected for summarise: the (baseline, guided) pairs and their free flows,
    in seed order."""
    done: list[tuple[Arm, Arm, Arm]] = []
    run_pairs(tasks, workers, lambda _k, _s, b, g, f: done.append((b, g, f)), backend=backend,
              progress=progress)
    done.sort(key=lambda d: d[0]["seed"])
    return [(b, g) for b, g, _ in done], [f for _, _, f in done]


def _q(xs: Iterable[float], q: float) -> float:
    arr = np.array([x for x in xs if x == x], dtype=float)
    return float(np.percentile(arr, q)) if arr.size else float("nan")


def _ratio(num: float, den: float) -> float:
    return float(num / den) if den > 0 else float("nan")


def _mean_of(rows: Sequence[Arm], key: str) -> float:
    """Mean over seeds of one value, nan values left out."""
    vals = [r[key] for r in rows if r[key] == r[key]]
    return float(np.mean(vals)) if vals else float("nan")


def _per_veh(rows: Sequence[Arm]) -> float:
    """Mean over seeds of the fuel per vehicle of each seed's vehicle set."""
    vals = [r["fuel_g"] / r["set_size"] for r in rows if r["set_size"]]
    return float(np.mean(vals)) if vals else float("nan")


def bootstrap_ci(stat: Callable[[np.ndarray], np.ndarray], n_seeds: int,
                 resamples: int = BOOTSTRAP_RESAMPLES, rng_seed: int = BOOTSTRAP_SEED,
                 level: float = 0.95) -> list[float]:
    """Paired percentile bootstrap interval [lo, hi] of a statistic over seeds. The seeds are
    resampled with replacement, a seed's arms and free flow together: `stat` maps a
    (resamples, n_seeds) matrix of seed indices to one value per row. Rows where the statistic
    is undefined (nan) are left out; [nan, nan] for fewer than two seeds or where the statistic
    is undefined on the seeds as they are (e.g. a recovery with nothing avoidable)."""
    nan = float("nan")
    if n_seeds < 2 or not math.isfinite(at_point(stat, n_seeds)):
        return [nan, nan]
    rng = np.random.default_rng(rng_seed)
    idx = rng.integers(0, n_seeds, size=(resamples, n_seeds))
    vals = np.asarray(stat(idx), dtype=float)
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        return [nan, nan]
    tail = 50.0 * (1.0 - level)
    lo, hi = np.percentile(vals, [tail, 100.0 - tail])
    return [float(lo), float(hi)]


def pooled_ratio(num: Sequence[float], den: Sequence[float]) -> Callable[[np.ndarray],
                                                                         np.ndarray]:
    """The statistic sum(num) / sum(den) over the seeds of each row of an index matrix (nan
    where sum(den) <= 0). With num = baseline - guided and den = baseline it is the pooled
    saving."""
    top, bottom = np.asarray(num, dtype=float), np.asarray(den, dtype=float)

    def stat(idx: np.ndarray) -> np.ndarray:
        t, b = top[idx].sum(axis=1), bottom[idx].sum(axis=1)
        return np.divide(t, b, out=np.full(t.shape, np.nan), where=b > 0)

    return stat


def resampled_median(values: Sequence[float]) -> Callable[[np.ndarray], np.ndarray]:
    """The statistic median(values) over the seeds of each row of an index matrix (nan values
    left out; nan where a row has none)."""
    vals = np.asarray(values, dtype=float)

    def stat(idx: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a row of nan alone: nan
            return np.nanmedian(vals[idx], axis=1)

    return stat


def at_point(stat: Callable[[np.ndarray], np.ndarray], n_seeds: int) -> float:
    """A resampling statistic on the seeds as they are (its point estimate)."""
    return float(stat(np.arange(n_seeds)[None, :])[0])


def summarise(pairs: Sequence[tuple[Arm, Arm]], free: Sequence[Arm]) -> dict[str, Any]:
    """The comparison over seeds; `free` holds each pair's free flow (sim/freeflow.py), in the
    same order. Fuel per vehicle is over the vehicle set of each seed; travel times and time
    losses are means over seeds of the per-seed means; counts (hard brakes, stops, ...) and
    time stopped are totals over the seeds."""
    if [b["seed"] for b, _ in pairs] != [f["seed"] for f in free]:
        raise ValueError("summarise: the free-flow results do not match the pairs seed by seed")
    arms = ([b for b, _ in pairs], [g for _, g in pairs])

    def savings_of(key: str) -> list[float]:
        return [saving(b[key], g[key]) for b, g in pairs if b[key] > 0]

    savings = savings_of("fuel_g")

    def mean(arm: int, key: str) -> float:
        return _mean_of(arms[arm], key)

    def total(arm: int, key: str) -> int:
        return int(sum(p[arm][key] for p in pairs))

    ramp_savings = savings_of("fuel_g_ramp")
    main_savings = savings_of("fuel_g_main")
    out: dict[str, Any] = {
        "runs": len(pairs),
        "ramp_fuel_saving_median": _q(ramp_savings, 50),
        "ramp_fuel_saving_p25": _q(ramp_savings, 25),
        "ramp_fuel_saving_p75": _q(ramp_savings, 75),
        "mainline_fuel_saving_median": _q(main_savings, 50),
        "fuel_saving_median": _q(savings, 50),
        "fuel_saving_p25": _q(savings, 25),
        "fuel_saving_p75": _q(savings, 75),
        "fuel_saving_mean": float(np.mean(savings)) if savings else float("nan"),
        "fuel_saving_pooled": saving(sum(b["fuel_g"] for b, _ in pairs),
                                     sum(g["fuel_g"] for _, g in pairs)),
        "baseline_fuel_g_per_veh": _per_veh(arms[0]),
        "guided_fuel_g_per_veh": _per_veh(arms[1]),
    }
    for name, arm in (("baseline", 0), ("guided", 1)):
        out[f"collisions_{name}"] = total(arm, "collisions")
        out[f"teleports_{name}"] = total(arm, "teleports")
        out[f"unfinished_{name}"] = total(arm, "unfinished")
        out[f"hard_brakes_{name}"] = total(arm, "hard_brakes")
        out[f"ramp_stops_{name}"] = total(arm, "ramp_stopped")
        out[f"mainline_stops_{name}"] = total(arm, "main_stopped")
        out[f"ramp_time_stopped_s_{name}"] = float(sum(p[arm]["ramp_time_stopped_s"]
                                                       for p in pairs))
        out[f"mainline_time_stopped_s_{name}"] = float(sum(p[arm]["main_time_stopped_s"]
                                                           for p in pairs))
        out[f"ramp_travel_time_s_{name}"] = mean(arm, "ramp_travel_time_s")
        out[f"ramp_time_loss_s_{name}"] = mean(arm, "ramp_time_loss_s")
        out[f"mainline_travel_time_s_{name}"] = mean(arm, "main_travel_time_s")
        out[f"mainline_time_loss_s_{name}"] = mean(arm, "main_time_loss_s")
        out[f"throughput_vph_{name}"] = mean(arm, "throughput_vph")
        out[f"ramp_queue_max_{name}"] = mean(arm, "ramp_queue_max")
        out[f"ramp_queue_mean_{name}"] = mean(arm, "ramp_queue_mean")
        out[f"min_ttc_s_{name}"] = float(min((p[arm]["min_ttc_s"] for p in pairs),
                                             default=math.inf))
        out[f"idle_fuel_g_{name}"] = mean(arm, "idle_fuel_g")
    out["vehicles_per_run"] = mean(0, "set_size")
    out["ramp_vehicles_per_run"] = mean(0, "set_ramp")
    out["advised_vehicles_per_run"] = mean(1, "advised_vehicles")
    out.update(_limit(arms[0], arms[1], free))
    return out


def _limit(base: Sequence[Arm], guided: Sequence[Arm], free: Sequence[Arm]) -> dict[str, Any]:
    """What is avoidable (baseline - free flow) and how much guidance recovers of it, pooled over
    the seeds (sums) and as medians of per-seed values; the paired bootstrap intervals; the
    merge's capacity (medians over seeds of its two bounds, the smaller) against the ramp
    demand."""
    def col(rows: Sequence[Arm], key: str) -> np.ndarray:
        return np.array([r[key] for r in rows], dtype=float)

    n = len(base)
    b_fleet, g_fleet, f_fleet = (col(rows, "fuel_g") for rows in (base, guided, free))
    b_ramp, g_ramp, f_ramp = (col(rows, "fuel_g_ramp") for rows in (base, guided, free))
    fleet_saving = pooled_ratio(b_fleet - g_fleet, b_fleet)
    ramp_saving = pooled_ratio(b_ramp - g_ramp, b_ramp)
    fleet_recovery = pooled_recovery(b_fleet, g_fleet, f_fleet)
    ramp_recovery = pooled_recovery(b_ramp, g_ramp, f_ramp)
    per_seed_saving = [saving(b, g) for b, g in zip(b_fleet, g_fleet, strict=True)]
    gap_vph = _q((merge_capacity_vph(f["gore_passages_s"], f["window_start_s"],
                                     f["window_s"]) for f in free), 50)
    road_vph = _q((f["downstream_capacity_vph"] - f["mainline_flow_vph"] for f in free), 50)
    capacity_vph = min(gap_vph, road_vph) if free else float("nan")
    ramp_vph = free[0]["ramp_vph"] if free else float("nan")
    return {
        "freeflow_fuel_g_per_veh": _per_veh(free),
        "freeflow_ramp_travel_time_s": _mean_of(free, "ramp_travel_time_s"),
        "freeflow_mainline_travel_time_s": _mean_of(free, "main_travel_time_s"),
        "ramp_avoidable_fuel_g_per_veh": _ratio((b_ramp - f_ramp).sum(),
                                                col(base, "set_ramp").sum()),
        "fleet_avoidable_fuel_g_per_veh": _ratio((b_fleet - f_fleet).sum(),
                                                 col(base, "set_size").sum()),
        "fleet_avoidable_share": _ratio((b_fleet - f_fleet).sum(), b_fleet.sum()),
        "ramp_avoidable_share": _ratio((b_ramp - f_ramp).sum(), b_fleet.sum()),
        "ramp_recovery_pooled": at_point(ramp_recovery, n) if n else float("nan"),
        "fleet_recovery_pooled": at_point(fleet_recovery, n) if n else float("nan"),
        "ramp_recovery_median": _q(map(recovery, b_ramp, g_ramp, f_ramp), 50),
        "fleet_recovery_median": _q(map(recovery, b_fleet, g_fleet, f_fleet), 50),
        "ramp_fuel_saving_pooled": at_point(ramp_saving, n) if n else float("nan"),
        "fuel_saving_ci95": bootstrap_ci(fleet_saving, n),
        "fuel_saving_median_ci95": bootstrap_ci(resampled_median(per_seed_saving), n),
        "ramp_fuel_saving_ci95": bootstrap_ci(ramp_saving, n),
        "ramp_recovery_ci95": bootstrap_ci(ramp_recovery, n),
        "merge_capacity_vph": capacity_vph,
        "merge_capacity_gap_acceptance_vph": gap_vph,
        "merge_capacity_downstream_vph": road_vph,
        "downstream_capacity_vph": _q((f["downstream_capacity_vph"] for f in free), 50),
        "mainline_flow_vph": _q((f["mainline_flow_vph"] for f in free), 50),
        "ramp_demand_over_capacity": (ramp_vph / capacity_vph if capacity_vph > 0
                                      else math.inf),
        "ramp_stops_freeflow": int(col(free, "ramp_stopped").sum()),
        "mainline_stops_freeflow": int(col(free, "main_stopped").sum()),
        "unfinished_freeflow": int(col(free, "unfinished").sum()),
    }


def format_summary(cfg: Config, s: dict[str, Any]) -> str:
    p = cfg.params
    lines = [
        f"rampguide sim compare: site '{cfg.site.name}', mode '{p['guidance.mode']}', "
        f"{'cooperative' if p['sim.cooperative'] else 'non-cooperative'} mainline",
        f"  demand: mainline {p['sim.mainline_vph']:g} veh/h/lane x {cfg.site.mainline_lanes}, "
        f"ramp {p['sim.ramp_vph']:g} veh/h, penetration {p['sim.penetration']:.0%}; "
        f"window {p['sim.window_s']:g} s after {p['sim.warmup_s']:g} s warm-up; "
        f"{s['runs']} seeds",
        f"  vehicle set per seed: {s['vehicles_per_run']:.0f} vehicles "
        f"({s['ramp_vehicles_per_run']:.0f} from the ramp, "
        f"{s['advised_vehicles_per_run']:.0f} of them advised)",
        "",
        f"  fuel saving (eq. 7), median over seeds: {s['fuel_saving_median']:+.1%}  "
        f"(IQR {s['fuel_saving_p25']:+.1%} .. {s['fuel_saving_p75']:+.1%}; "
        f"pooled {s['fuel_saving_pooled']:+.1%})",
        f"    of which: ramp vehicles {s['ramp_fuel_saving_median']:+.1%}, mainline vehicles "
        f"{s['mainline_fuel_saving_median']:+.1%} (medians)",
        "",
        f"  {'':32}{'baseline':>12}{'guided':>12}",
    ]
    rows = [
        ("fuel per vehicle (g)", "baseline_fuel_g_per_veh", "guided_fuel_g_per_veh", "{:.1f}"),
        ("ramp travel time (s)", "ramp_travel_time_s_baseline", "ramp_travel_time_s_guided",
         "{:.1f}"),
        ("ramp time loss (s)", "ramp_time_loss_s_baseline", "ramp_time_loss_s_guided", "{:.1f}"),
        ("mainline time loss (s)", "mainline_time_loss_s_baseline",
         "mainline_time_loss_s_guided", "{:.2f}"),
        ("throughput (veh/h)", "throughput_vph_baseline", "throughput_vph_guided", "{:.0f}"),
        ("ramp queue, mean (veh)", "ramp_queue_mean_baseline", "ramp_queue_mean_guided",
         "{:.2f}"),
        ("hard braking events", "hard_brakes_baseline", "hard_brakes_guided", "{:d}"),
        ("min time-to-collision (s)", "min_ttc_s_baseline", "min_ttc_s_guided", "{:.2f}"),
        ("collisions", "collisions_baseline", "collisions_guided", "{:d}"),
        ("teleports", "teleports_baseline", "teleports_guided", "{:d}"),
        ("vehicles unfinished at the end", "unfinished_baseline", "unfinished_guided", "{:d}"),
    ]
    for label, kb, kg, fmt in rows:
        lines.append(f"  {label:<32}{fmt.format(s[kb]):>12}{fmt.format(s[kg]):>12}")
    return "\n".join(lines + [""] + avoidable_lines(cfg, s))


def fmt_pct(x: float, digits: int = 1) -> str:
    """x as a signed percentage, or n/a where it is undefined (nan)."""
    return f"{x:+.{digits}%}" if x == x else "n/a"


def _ci(pair: Sequence[float], digits: int = 1) -> str:
    return f"[{fmt_pct(pair[0], digits)}, {fmt_pct(pair[1], digits)}]"


def capacity_line(cfg: Config, s: dict[str, Any]) -> str:
    """One line: the ramp demand against the merge's estimated capacity (the smaller of its
    gap-acceptance and downstream-road bounds), and whether it exceeds it (so that part of the
    delay is unavoidable whatever the advice)."""
    ratio = s["ramp_demand_over_capacity"]
    verdict = ("above it: part of the delay is unavoidable whatever the advice" if ratio > 1
               else "below it: the merge can carry the ramp demand on average until it "
               "breaks down, and then it discharges less (docs/EVALUATION.md, Figure 9)")
    bounds = ""
    if "merge_capacity_gap_acceptance_vph" in s:
        bounds = (f" (gap acceptance, t_c {T_CRITICAL_S:.1f} s, t_f {T_FOLLOW_UP_S:.1f} s: "
                  f"{s['merge_capacity_gap_acceptance_vph']:.0f}; the road downstream, "
                  f"{s['downstream_capacity_vph']:.0f} less the mainline's "
                  f"{s['mainline_flow_vph']:.0f}: {s['merge_capacity_downstream_vph']:.0f})")
    return (f"merge capacity, median over seeds, {s['merge_capacity_vph']:.0f} veh/h{bounds}; "
            f"ramp demand {cfg.params['sim.ramp_vph']:g} veh/h is {ratio:.2f} of it, {verdict}")


def avoidable_lines(cfg: Config, s: dict[str, Any]) -> list[str]:
    """The summary's block "what is avoidable": the free flow, the avoidable fuel, how much of
    it guidance recovers, the capacity line, the bootstrap intervals and the stops."""
    n = s["runs"]
    nothing_avoidable = (s["ramp_recovery_pooled"] != s["ramp_recovery_pooled"]
                         or s["fleet_recovery_pooled"] != s["fleet_recovery_pooled"])
    lines = [
        "  what is avoidable (free flow: the same vehicles with the other stream off the road, "
        "unguided)",
        f"    free-flow fuel per vehicle {s['freeflow_fuel_g_per_veh']:.1f} g (baseline "
        f"{s['baseline_fuel_g_per_veh']:.1f}, guided {s['guided_fuel_g_per_veh']:.1f}); "
        f"free-flow ramp travel time {s['freeflow_ramp_travel_time_s']:.1f} s",
        f"    avoidable fuel (baseline - free flow): {s['ramp_avoidable_fuel_g_per_veh']:.1f} g "
        f"per ramp vehicle, {s['ramp_avoidable_share']:.1%} of the fleet's fuel; all vehicles "
        f"{s['fleet_avoidable_share']:.1%}",
        f"    recovered by guidance (saving / avoidable): ramp "
        f"{fmt_pct(s['ramp_recovery_pooled'], 0)} pooled, {fmt_pct(s['ramp_recovery_median'], 0)}"
        f" median; fleet {fmt_pct(s['fleet_recovery_pooled'], 0)} pooled, "
        f"{fmt_pct(s['fleet_recovery_median'], 0)} median",
    ] + ([
        "    (free flow is no fuel floor: alone on the road vehicles keep their desired speed, "
        "which burns more than following slower traffic; where less than "
        f"{MIN_AVOIDABLE_SHARE:.0%} of the baseline's fuel is avoidable the recovery is n/a)"]
        if nothing_avoidable else []) + [
        f"    {capacity_line(cfg, s)}",
        f"    95 % intervals, paired bootstrap over the {n} seeds:",
        f"      fleet saving pooled {fmt_pct(s['fuel_saving_pooled'])} "
        f"{_ci(s['fuel_saving_ci95'])}, median {fmt_pct(s['fuel_saving_median'])} "
        f"{_ci(s['fuel_saving_median_ci95'])}",
        f"      ramp saving pooled {fmt_pct(s['ramp_fuel_saving_pooled'])} "
        f"{_ci(s['ramp_fuel_saving_ci95'])}, ramp recovery pooled "
        f"{fmt_pct(s['ramp_recovery_pooled'], 0)} {_ci(s['ramp_recovery_ci95'], 0)}",
        f"    stopped vehicles, total over the {n} seeds, baseline -> guided (free flow):",
        f"      ramp {s['ramp_stops_baseline']} -> {s['ramp_stops_guided']} "
        f"({s['ramp_stops_freeflow']}), mainline {s['mainline_stops_baseline']} -> "
        f"{s['mainline_stops_guided']} ({s['mainline_stops_freeflow']}); time stopped ramp "
        f"{s['ramp_time_stopped_s_baseline']:.0f} -> {s['ramp_time_stopped_s_guided']:.0f} s, "
        f"mainline {s['mainline_time_stopped_s_baseline']:.0f} -> "
        f"{s['mainline_time_stopped_s_guided']:.0f} s",
    ]
    return lines
