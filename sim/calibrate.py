"""Baseline calibration: where does the unguided ramp start to congest?

Runs the baseline arm alone over ramp demand for a few values of a ramp-driver parameter
(lcAssertive by default) at the configured mainline demand, and tabulates ramp travel time,
ramp queue, vehicles stuck at the end of the merge lane (teleports) and unfinished vehicles.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Sequence
from typing import Any

import numpy as np

from rampguide.config import Config
from sim.runner import run_arm


def _task(args: tuple[Config, int]) -> dict[str, Any]:
    cfg, seed = args
    return run_arm(cfg, seed, False).as_dict()


def calibrate(cfg: Config, key: str, key_values: Sequence[float], ramp_values: Sequence[float],
              seeds: int, workers: int) -> list[dict[str, Any]]:
    points = [(kv, rv) for kv in key_values for rv in ramp_values]
    tasks = [(cfg.with_overrides({key: kv, "sim.ramp_vph": rv}), s)
             for kv, rv in points for s in range(1, seeds + 1)]
    with mp.get_context("spawn").Pool(workers) as pool:
        results = pool.map(_task, tasks, chunksize=1)
    rows = []
    for i, (kv, rv) in enumerate(points):
        rs = results[i * seeds:(i + 1) * seeds]
        free = (cfg.site.r1_length_m / cfg.site.r1_speed_limit_mps
                + cfg.site.r2_length_m / cfg.site.r2_speed_limit_mps
                + (cfg.site.r3_length_m + cfg.site.downstream_length_m)
                / cfg.site.mainline_speed_limit_mps)
        tts = [r["ramp_travel_time_s"] for r in rs if r["ramp_travel_time_s"] == r[
            "ramp_travel_time_s"]]
        rows.append({
            key: kv, "ramp_vph": rv, "seeds": seeds,
            "ramp_travel_time_s": float(np.median(tts)) if tts else float("nan"),
            "free_flow_s": free,
            "ramp_queue_mean": float(np.mean([r["ramp_queue_mean"] for r in rs])),
            "teleports": int(sum(r["teleports"] for r in rs)),
            "unfinished": int(sum(r["unfinished"] for r in rs)),
            "ramp_vehicles": int(sum(r["set_ramp"] for r in rs)),
            "hard_brakes_per_run": float(np.mean([r["hard_brakes"] for r in rs])),
            "mainline_time_loss_s": float(np.mean([r["main_time_loss_s"] for r in rs])),
        })
    return rows


def markdown(rows: list[dict[str, Any]], key: str, mainline_vph: float) -> str:
    out = [f"Baseline only, mainline {mainline_vph:g} veh/h/lane; medians over seeds of the "
           "mean ramp travel time (scheduled departure to arrival, so a queue spilling back "
           "past the ramp's start counts).", "",
           f"| {key} | ramp veh/h | ramp travel time s (free flow) | ramp queue mean veh | "
           "stuck and teleported | unfinished / ramp vehicles | hard brakes per run | "
           "mainline time loss s |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r[key]:g} | {r['ramp_vph']:g} | {r['ramp_travel_time_s']:.0f} "
                   f"({r['free_flow_s']:.0f}) | {r['ramp_queue_mean']:.1f} | {r['teleports']} | "
                   f"{r['unfinished']} / {r['ramp_vehicles']} | "
                   f"{r['hard_brakes_per_run']:.0f} | {r['mainline_time_loss_s']:.1f} |")
    return "\n".join(out) + "\n"
