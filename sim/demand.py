"""Demand for one seed: explicit vehicles with exponential headways, written as a SUMO route file.

Every vehicle is listed with its scheduled departure, so that both arms of a comparison see the
same vehicles at the same scheduled times and the measured vehicle set is known in advance.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from sim.network import RAMP_VCLASS, ROUTE_MAIN, ROUTE_RAMP

VTYPE_MAIN = "mainline"
VTYPE_RAMP = "ramp"
VTYPE_HEAVY = "heavy"


@dataclasses.dataclass(frozen=True, slots=True)
class Trip:
    vehicle_id: str
    depart_s: float
    ramp: bool
    lane: int
    equipped: bool
    speed_factor: float = 1.0
    heavy: bool = False     # a heavy goods vehicle (mainline only; sim.heavy.*)


def exponential_departures(rng: np.random.Generator, vph: float, t_end_s: float) -> list[float]:
    """Poisson arrivals: exponential headways with mean 3600/vph, from t=0 to t_end."""
    if vph <= 0:
        return []
    mean = 3600.0 / vph
    n = int(t_end_s / mean * 1.5) + 20
    times = np.cumsum(rng.exponential(mean, size=n))
    while times[-1] < t_end_s:
        times = np.concatenate([times, times[-1] + np.cumsum(rng.exponential(mean, size=n))])
    return [float(t) for t in times[times < t_end_s]]


def _speed_factors(rng: np.random.Generator, n: int, dev: float) -> np.ndarray:
    return np.clip(rng.normal(1.0, dev, size=n), 1.0 - 2 * dev, 1.0 + 2 * dev)


def make_trips(params: dict[str, Any], mainline_lanes: int, seed: int) -> list[Trip]:
    """The vehicles of one seed; the same for both arms. Mainline and ramp vehicles draw from
    separate random streams, so the mainline of a seed is the same whatever the ramp demand
    (and a mainline-only run is its exact reference). Each vehicle's desired-speed factor is
    drawn here rather than by SUMO, whose draws would depend on the insertion order. Which
    mainline vehicles are lorries (sim.heavy.share) comes from a stream of its own, so a
    share of 0 leaves every other draw as it was."""
    t_end = params["sim.warmup_s"] + params["sim.window_s"] + params["sim.drain_max_s"]
    dev = params["sim.vtype.speed_dev"]
    main_rng = np.random.default_rng([seed, 1])
    ramp_rng = np.random.default_rng([seed, 2])
    heavy_rng = np.random.default_rng([seed, 3])
    share = params["sim.heavy.share"]
    trips: list[Trip] = []
    for lane in range(mainline_lanes):
        times = exponential_departures(main_rng, params["sim.mainline_vph"], t_end)
        factors = _speed_factors(main_rng, len(times), dev)
        heavy = heavy_rng.random(len(times)) < share
        for k, t in enumerate(times):
            trips.append(Trip(f"m{lane}.{k}", t, False, lane, False, float(factors[k]),
                              bool(heavy[k])))
    ramp_times = exponential_departures(ramp_rng, params["sim.ramp_vph"], t_end)
    factors = _speed_factors(ramp_rng, len(ramp_times), dev)
    equip = ramp_rng.random(len(ramp_times)) < params["sim.penetration"]
    for k, t in enumerate(ramp_times):
        trips.append(Trip(f"r.{k}", t, True, 0, bool(equip[k]), float(factors[k])))
    trips.sort(key=lambda tr: (tr.depart_s, tr.vehicle_id))
    return trips


def _vtype(vid: str, params: dict[str, Any], extra: str, heavy: bool = False) -> str:
    p = params
    accel = p["sim.heavy.accel_mps2"] if heavy else p["sim.vtype.accel_mps2"]
    length = p["sim.heavy.length_m"] if heavy else p["sim.vtype.length_m"]
    return (f'  <vType id="{vid}" carFollowModel="IDM" accel="{accel}" '
            f'decel="{p["sim.vtype.decel_mps2"]}" '
            f'emergencyDecel="{p["sim.vtype.emergency_decel_mps2"]}" '
            f'tau="{p["sim.vtype.tau_s"]}" minGap="{p["sim.vtype.min_gap_m"]}" '
            f'length="{length}" sigma="{p["sim.vtype.sigma"]}" '
            f'speedDev="{p["sim.vtype.speed_dev"]}" delta="4" '
            f'emissionClass="{p["sim.emission_class"]}"{extra}/>\n')


def vtypes_xml(params: dict[str, Any]) -> str:
    """Mainline and ramp driver types. A non-cooperative mainline driver never adapts speed to
    help a merging vehicle (lcCooperativeSpeed=0, lcCooperativeHelpTime=-1) and never changes
    lane for it (lcCooperative=0); a cooperative one keeps SUMO's defaults."""
    if params["sim.cooperative"]:
        main_extra = ""
    else:
        main_extra = (' lcCooperative="0" lcCooperativeSpeed="0" '
                      'lcCooperativeHelpTime="-1"')
    ramp_extra = f' lcAssertive="{params["sim.ramp.lc_assertive"]}" vClass="{RAMP_VCLASS}"'
    xml = _vtype(VTYPE_MAIN, params, main_extra) + _vtype(VTYPE_RAMP, params, ramp_extra)
    if params["sim.heavy.share"] > 0:
        # A mainline driver in a lorry: the same manners, a lorry's length, top speed and
        # pick-up (its fuel is still the passenger car's emission class: sim.emission_class).
        heavy_extra = f' vClass="truck" maxSpeed="{params["sim.heavy.max_speed_mps"]}"{main_extra}'
        xml += _vtype(VTYPE_HEAVY, params, heavy_extra, heavy=True)
    return xml


def write_routes(trips: list[Trip], params: dict[str, Any], out_file: Path) -> Path:
    lines = ["<routes>\n", vtypes_xml(params),
             f'  <route id="main" edges="{" ".join(ROUTE_MAIN)}"/>\n',
             f'  <route id="ramp" edges="{" ".join(ROUTE_RAMP)}"/>\n']
    for tr in trips:
        if tr.ramp:
            lines.append(f'  <vehicle id="{tr.vehicle_id}" type="{VTYPE_RAMP}" route="ramp" '
                         f'depart="{tr.depart_s:.2f}" departLane="0" departSpeed="max" '
                         f'speedFactor="{tr.speed_factor:.4f}"/>\n')
        else:
            vtype = VTYPE_HEAVY if tr.heavy else VTYPE_MAIN
            lines.append(f'  <vehicle id="{tr.vehicle_id}" type="{vtype}" route="main" '
                         f'depart="{tr.depart_s:.2f}" departLane="{tr.lane}" '
                         f'departSpeed="desired" speedFactor="{tr.speed_factor:.4f}"/>\n')
    lines.append("</routes>\n")
    out_file = Path(out_file)
    out_file.write_text("".join(lines))
    return out_file
