"""Simulation throughput: libsumo (in-process) against traci (SUMO as a subprocess over a socket),
measured in the same run on the same seeds, and the projected wall time of the sweep presets.

    .venv/bin/python -m bench.bench_sim [--pairs 6]

Prints runs per CPU-second and simulated vehicle-seconds per wall-second for both backends, the
ratio, and what fig9 + fig10 at 100 seeds per point cost on this machine's cores.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

from rampguide import config
from sim.compare import workers_default
from sim.runner import run_pair
from sim.sweep import PRESETS


def _cpu_s() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def measure(backend: str, cfg: config.Config, seeds: list[int]) -> dict[str, float]:
    walls, cpus, veh_s = [], [], []
    for seed in seeds:
        c0, w0 = _cpu_s(), time.perf_counter()
        base, guided = run_pair(cfg, seed, backend)
        walls.append(time.perf_counter() - w0)
        cpus.append(_cpu_s() - c0)
        veh_s.append((base.vehicle_steps + guided.vehicle_steps) * cfg.params["sim.step_s"])
    return {
        "pair_wall_s_median": statistics.median(walls),
        "runs_per_cpu_s": 2 * len(seeds) / sum(cpus),
        "veh_s_per_wall_s": statistics.median(v / w for v, w in zip(veh_s, walls, strict=True)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=6, help="seeds per backend")
    args = ap.parse_args()
    cfg = config.load()
    seeds = list(range(1, args.pairs + 1))
    measure("libsumo", cfg, seeds[:1])  # warm caches (imports, netconvert)
    res = {b: measure(b, cfg, seeds) for b in ("libsumo", "traci")}
    print(f"machine: {os.cpu_count()} cores; setting: mainline "
          f"{cfg.params['sim.mainline_vph']:g} veh/h, ramp {cfg.params['sim.ramp_vph']:g} veh/h, "
          f"window {cfg.params['sim.window_s']:g} s, step {cfg.params['sim.step_s']:g} s, "
          f"{args.pairs} seeds (baseline + guided each)")
    print(f"{'backend':<10}{'pair wall s (median)':>22}{'runs / CPU-s':>15}"
          f"{'veh-s / wall-s':>17}")
    for b, r in res.items():
        print(f"{b:<10}{r['pair_wall_s_median']:>22.2f}{r['runs_per_cpu_s']:>15.2f}"
              f"{r['veh_s_per_wall_s']:>17.0f}")
    lib, tra = res["libsumo"], res["traci"]
    cpu_ratio = lib["runs_per_cpu_s"] / tra["runs_per_cpu_s"]
    wall_ratio = lib["veh_s_per_wall_s"] / tra["veh_s_per_wall_s"]
    print(f"ratio libsumo/traci: runs per CPU-second x{cpu_ratio:.2f}, "
          f"vehicle-seconds per wall-second x{wall_ratio:.2f}")
    workers = workers_default()
    total = total_cpu = 0.0
    for name in ("fig9", "fig10"):
        sw = PRESETS[name]
        pairs = len(sw.values) * len(sw.series) * 100
        est = pairs * lib["pair_wall_s_median"] / workers / 60
        est_cpu = 2 * pairs / lib["runs_per_cpu_s"] / workers / 60
        total += est
        total_cpu += est_cpu
        print(f"projected {name}: {pairs} pairs at 100 seeds on {workers} workers: "
              f"{est:.0f} min from wall time, {est_cpu:.0f} min from CPU time (this setting's "
              "cost per pair; lighter points run faster)")
    print(f"projected fig9 + fig10: {total:.0f} min from wall time, {total_cpu:.0f} min from "
          "CPU time (the CPU figure holds on a quiet machine; target: under 60)")


if __name__ == "__main__":
    main()
