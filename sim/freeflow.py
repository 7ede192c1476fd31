"""The free-flow reference of one seed, and the merge capacity estimate from it.

Free flow: each vehicle of the measured set with the other traffic stream off the road. Two
unguided SUMO runs on the seed's demand: one with the mainline empty (sim.mainline_vph=0: the
ramp vehicles alone) and one with the ramp empty (sim.ramp_vph=0: the mainline vehicles alone).
sim/demand.py draws the two streams from separate random streams, so both runs hold exactly the
vehicles (ids, scheduled departures, speed factors) of the baseline and guided arms; that is
checked before the runs. The ramp vehicles' free-flow fuel, travel time and stops come from the
first run, the mainline vehicles' from the second.

Merge capacity, two bounds: by gap acceptance, the mainline-only run records when the
outer-lane mainline vehicles (lane 0 of main_up, next to the ramp) pass the gore (station 0, the
end of main_up), and a headway h between two consecutive vehicles takes
n(h) = floor((h - t_c) / t_f) + 1 merging cars (none below t_c), summed over the measured window
and divided by its length; by the road downstream, what its lanes carry at most
(lane_capacity_vph) less the mainline flow of the mainline-only run. The merge's capacity is the
smaller.

A seed's free flow is cached in process and on disk (CACHE_DIR, one JSON file per seed), keyed by
a hash of what an unguided run depends on: the site, every sim.* parameter and the seed (not the
guidance.* keys), the SUMO version and the source of the modules that make and measure the run
(UNGUIDED_SOURCES). A cached entry is the very dict a fresh run returns; the capacity is computed
from the stored passages when summarised, so the headway constants below can change without
invalidating the cache.
"""

from __future__ import annotations

import copy
import hashlib
import importlib.metadata
import json
import math
import os
import tempfile
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

from rampguide.config import Config
from sim.arm import ArmSim
from sim.demand import make_trips
from sim.network import EDGE_MAIN_UP
from sim.runner import ArmResult, run_arm

# Gap acceptance of a merging car at the gore, at matched speed: the headway between two
# consecutive outer-lane mainline cars needed for one ramp car to merge (critical headway t_c)
# and for each further ramp car (follow-up headway t_f), for the IDM drivers' tau of 1 s and the
# ramp drivers' gap acceptance (sim.ramp.lc_assertive). The guidance engineer may refine them.
T_CRITICAL_S = 2.0
T_FOLLOW_UP_S = 1.3

_SIM = Path(__file__).resolve().parent
CACHE_DIR = _SIM.parent / "out" / "cache" / "freeflow"
# The modules an unguided run and its free-flow entry come from: their source is part of the key.
UNGUIDED_SOURCES = tuple(_SIM / name for name in ("arm.py", "runner.py", "network.py",
                                                   "demand.py", "freeflow.py"))

_MEMO: dict[str, dict[str, Any]] = {}


def freeflow_configs(cfg: Config) -> tuple[Config, Config]:
    """The two reference configurations of cfg: the ramp vehicles alone (mainline empty) and
    the mainline vehicles alone (ramp empty)."""
    return (cfg.with_overrides({"sim.mainline_vph": 0.0}),
            cfg.with_overrides({"sim.ramp_vph": 0.0}))


def check_same_vehicles(cfg: Config, seed: int) -> None:
    """Raise unless the ramp-only and mainline-only demand of a seed are exactly the ramp and
    the mainline vehicles of cfg's demand (ids, scheduled departures, speed factors, lanes)."""
    ramp_cfg, main_cfg = freeflow_configs(cfg)
    lanes = cfg.site.mainline_lanes
    full = make_trips(cfg.params, lanes, seed)
    if ([t for t in full if t.ramp] != make_trips(ramp_cfg.params, lanes, seed)
            or [t for t in full if not t.ramp] != make_trips(main_cfg.params, lanes, seed)):
        raise RuntimeError(f"seed {seed}: the free-flow runs would not hold the arms' vehicles "
                           "(sim/demand.py must draw the two streams independently)")


class GorePassages:
    """Times at which outer-lane mainline vehicles (lane 0 of main_up) pass the gore (the end
    of main_up), from `since_s` on: call observe(sim) after every step. A passing time is
    interpolated within its step from the vehicle's last position and speed on main_up."""

    def __init__(self, since_s: float = 0.0) -> None:
        self.since_s = since_s
        self._times_s: list[float] = []
        self._last: dict[str, tuple[float, float, float]] = {}  # vid -> (t, position, speed)
        self._lane_length_m: float | None = None

    @property
    def times_s(self) -> list[float]:
        return sorted(self._times_s)

    def observe(self, sim: ArmSim) -> None:
        tc = sim.tc
        if self._lane_length_m is None:
            self._lane_length_m = float(sim.traci.lane.getLength(f"{EDGE_MAIN_UP}_0"))
        last, t = self._last, sim.t
        for vid, r in sim.results.items():
            if r[tc.VAR_ROAD_ID] == EDGE_MAIN_UP:
                if r[tc.VAR_LANE_INDEX] == 0:
                    last[vid] = (t, r[tc.VAR_LANEPOSITION], r[tc.VAR_SPEED])
                else:
                    last.pop(vid, None)
            elif vid in last:
                t0, x0, v0 = last.pop(vid)
                t_pass = min(t, t0 + (self._lane_length_m - x0) / v0) if v0 > 0 else t
                if t_pass >= self.since_s:
                    self._times_s.append(t_pass)


def gap_acceptance_cars(headway_s: float, t_c_s: float = T_CRITICAL_S,
                        t_f_s: float = T_FOLLOW_UP_S) -> int:
    """Merging cars a mainline headway takes: floor((h - t_c) / t_f) + 1, none below t_c (a
    headway within 1e-9 s of a step counts as reaching it)."""
    if headway_s < t_c_s - 1e-9:
        return 0
    return math.floor((headway_s - t_c_s) / t_f_s + 1e-9) + 1


def merge_capacity_vph(passages_s: Sequence[float], window_start_s: float, window_s: float,
                       t_c_s: float = T_CRITICAL_S, t_f_s: float = T_FOLLOW_UP_S) -> float:
    """Ramp cars per hour the mainline's gaps take by gap acceptance: n(h) summed over the
    headway behind every passage in [window_start, window_start + window) (to the next passage,
    which may fall after the window), divided by the window length. Infinite when no mainline
    vehicle passes in the window (nothing to merge into)."""
    times = sorted(passages_s)
    w1 = window_start_s + window_s
    if not any(window_start_s <= a < w1 for a in times):
        return math.inf
    cars = sum(gap_acceptance_cars(b - a, t_c_s, t_f_s)
               for a, b in zip(times, times[1:], strict=False) if window_start_s <= a < w1)
    return cars / window_s * 3600.0


def lane_capacity_vph(params: dict[str, Any], speed_limit_mps: float) -> float:
    """The most one lane of the simulated drivers carries: the IDM equilibrium flow
    v / (length + s_e(v)), s_e(v) = (minGap + v tau) / sqrt(1 - (v / v0)^4), at its best speed
    (about 17 m/s at 100 km/h with tau 1 s), v0 the limit at the mean speed factor of 1. Past
    it the lane cannot take more, whatever the merging cars do; a lane that has broken down
    discharges less (SUMO's IDM queue: about 2 100 veh/h against 2 350)."""
    tau, s0 = params["sim.vtype.tau_s"], params["sim.vtype.min_gap_m"]
    length = params["sim.vtype.length_m"]
    best = 0.0
    for i in range(1, 1000):
        v = speed_limit_mps * i / 1000.0
        s_e = (s0 + v * tau) / math.sqrt(1.0 - (v / speed_limit_mps) ** 4)
        best = max(best, v / (length + s_e))
    return best * 3600.0


@lru_cache(maxsize=1)
def _code_version() -> str:
    """The SUMO version and a hash of UNGUIDED_SOURCES."""
    try:
        sumo = importlib.metadata.version("eclipse-sumo")
    except importlib.metadata.PackageNotFoundError:
        sumo = "unknown"
    digest = hashlib.sha256()
    for path in UNGUIDED_SOURCES:
        digest.update(path.read_bytes())
    return f"sumo {sumo}, source {digest.hexdigest()[:16]}"


def cache_key(cfg: Config, seed: int) -> str:
    """Hash of everything an unguided run of the seed depends on: the site, every sim.*
    parameter, the seed, the SUMO version and the source of UNGUIDED_SOURCES (not the
    guidance.* keys)."""
    what = {"code": _code_version(), "seed": seed, "site": cfg.site_values,
            "sim": {k: v for k, v in cfg.params.items() if k.startswith("sim.")}}
    text = json.dumps(what, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _entry(cfg: Config, seed: int, ramp: ArmResult, main: ArmResult,
           passages_s: list[float]) -> dict[str, Any]:
    """The free-flow dict of a seed from its ramp-only and mainline-only runs."""
    p = cfg.params
    return {
        "seed": seed,
        "ramp_vph": p["sim.ramp_vph"], "mainline_vph": p["sim.mainline_vph"],
        "set_size": ramp.set_ramp + main.set_main, "set_ramp": ramp.set_ramp,
        "set_main": main.set_main,
        "fuel_g": ramp.fuel_g_ramp + main.fuel_g_main, "fuel_g_ramp": ramp.fuel_g_ramp,
        "fuel_g_main": main.fuel_g_main,
        "ramp_travel_time_s": ramp.ramp_travel_time_s,
        "main_travel_time_s": main.main_travel_time_s,
        "ramp_time_loss_s": ramp.ramp_time_loss_s, "main_time_loss_s": main.main_time_loss_s,
        "ramp_stopped": ramp.ramp_stopped, "main_stopped": main.main_stopped,
        "ramp_time_stopped_s": ramp.ramp_time_stopped_s,
        "main_time_stopped_s": main.main_time_stopped_s,
        "insertion_delay_s": ramp.insertion_delay_s,
        "collisions": ramp.collisions + main.collisions,
        "teleports": ramp.teleports + main.teleports,
        "unfinished": ramp.unfinished + main.unfinished,
        "window_start_s": p["sim.warmup_s"], "window_s": p["sim.window_s"],
        "gore_passages_s": passages_s,
        "mainline_flow_vph": main.throughput_vph,
        "downstream_capacity_vph": cfg.site.mainline_lanes * lane_capacity_vph(
            p, cfg.site.mainline_speed_limit_mps),
    }


def compute_free_flow(cfg: Config, seed: int, backend: str = "libsumo") -> dict[str, Any]:
    """The free-flow dict of a seed from its two reference runs (no cache)."""
    check_same_vehicles(cfg, seed)
    ramp_cfg, main_cfg = freeflow_configs(cfg)
    ramp = run_arm(ramp_cfg, seed, False, backend=backend)
    gore = GorePassages(since_s=cfg.params["sim.warmup_s"])
    main = run_arm(main_cfg, seed, False, backend=backend, on_step=gore.observe)
    return _entry(cfg, seed, ramp, main, gore.times_s)


def free_flow(cfg: Config, seed: int, backend: str = "libsumo",
              cache_dir: Path | None = None) -> dict[str, Any]:
    """The free-flow dict of a seed: from this process's memo, else from the disk cache in
    `cache_dir` (default CACHE_DIR), else computed and stored in both. Returns a copy."""
    key = cache_key(cfg, seed)
    entry = _MEMO.get(key)
    path = (cache_dir if cache_dir is not None else CACHE_DIR) / f"{key}.json"
    if entry is None and path.exists():
        try:
            entry = json.loads(path.read_text())
        except ValueError:  # a file cut short: computed again below
            entry = None
    if entry is None:
        entry = compute_free_flow(cfg, seed, backend)
        _write_atomic(path, json.dumps(entry))
    _MEMO[key] = entry
    return copy.deepcopy(entry)


def clear_memo() -> None:
    """Forget this process's free-flow memo (the disk cache stays)."""
    _MEMO.clear()


def _write_atomic(path: Path, text: str) -> None:
    """Write a file whole or not at all (workers of a sweep may write the same entry)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.stem, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
