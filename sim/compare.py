"""Baseline against guided over K seeds for one setting: the paired comparison and its summary."""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from rampguide.config import Config
from sim.runner import ArmResult, run_pair


def saving(base_fuel_g: float, guided_fuel_g: float) -> float:
    """Equation 7: 1 - fuel_guided / fuel_baseline, over the same vehicle set (nan when the
    baseline burned nothing)."""
    return 1.0 - guided_fuel_g / base_fuel_g if base_fuel_g > 0 else float("nan")


def fuel_saving(base: ArmResult, guided: ArmResult) -> float:
    """Equation 7 of two arms of one seed."""
    return saving(base.fuel_g, guided.fuel_g)


def _pair_task(args: tuple[Any, Config, int, str]) -> tuple[Any, int, dict[str, Any],
                                                              dict[str, Any]]:
    key, cfg, seed, backend = args
    base, guided = run_pair(cfg, seed, backend)
    return key, seed, base.as_dict(), guided.as_dict()


def workers_default() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def run_pairs(tasks: Sequence[tuple[Any, Config, int]], workers: int,
              on_done: Callable[[Any, int, dict[str, Any], dict[str, Any]], None],
              backend: str = "libsumo", progress: bool = True, label: str = "runs") -> None:
    """Run (key, config, seed) pairs on `workers` processes; on_done gets each finished pair."""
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
        results: Iterable[tuple[Any, int, dict[str, Any], dict[str, Any]]] = map(_pair_task, args)
        for key, seed, b, g in results:
            on_done(key, seed, b, g)
            done += 1
            report()
    else:
        # libsumo holds one simulation per process: each worker runs its pairs one by one.
        with mp.get_context("spawn").Pool(workers, maxtasksperchild=200) as pool:
            for key, seed, b, g in pool.imap_unordered(_pair_task, args, chunksize=1):
                on_done(key, seed, b, g)
                done += 1
                report()
    if progress and tty:
        sys.stderr.write("\n")


def _q(xs: Iterable[float], q: float) -> float:
    arr = np.array([x for x in xs if x == x], dtype=float)
    return float(np.percentile(arr, q)) if arr.size else float("nan")


def summarise(pairs: Sequence[tuple[dict[str, Any], dict[str, Any]]]) -> dict[str, Any]:
    """The comparison over seeds. Fuel per vehicle is over the vehicle set of each seed; travel
    times and time losses are means over seeds of the per-seed means."""
    def savings_of(key: str) -> list[float]:
        return [saving(b[key], g[key]) for b, g in pairs if b[key] > 0]

    savings = savings_of("fuel_g")

    def mean(arm: int, key: str) -> float:
        vals = [p[arm][key] for p in pairs if p[arm][key] == p[arm][key]]
        return float(np.mean(vals)) if vals else float("nan")

    def per_veh(arm: int) -> float:
        return float(np.mean([p[arm]["fuel_g"] / p[arm]["set_size"] for p in pairs
                              if p[arm]["set_size"]]))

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
        "baseline_fuel_g_per_veh": per_veh(0),
        "guided_fuel_g_per_veh": per_veh(1),
    }
    for name, arm in (("baseline", 0), ("guided", 1)):
        out[f"collisions_{name}"] = total(arm, "collisions")
        out[f"teleports_{name}"] = total(arm, "teleports")
        out[f"unfinished_{name}"] = total(arm, "unfinished")
        out[f"hard_brakes_{name}"] = total(arm, "hard_brakes")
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
    return out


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
    return "\n".join(lines)
