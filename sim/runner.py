"""One simulation arm (baseline or guided) of one seed, driven through libsumo (or traci).

The guided arm calls the same guidance core as the live service every guidance cycle and makes
each advised vehicle follow its advice the way a driver follows an OBU screen: it changes speed
smoothly to the recommended speed over one cycle (SUMO's slowDown), never faster than its own
car-following model allows behind the vehicle it can see ahead of it.

Measured vehicle set: every vehicle *scheduled* to depart in the window [warmup, warmup+window].
Both arms run until every vehicle of the set has arrived (or drain_max_s after the window), so a
vehicle that waits longer, queues or crawls in one arm is counted in full there. A vehicle held
back at insertion (the ramp queue reaching back past the network's start) idles: its wait is
charged at the emission model's idle fuel rate. A vehicle that halts on the road (sim/arm.py
STOP_SPEED_MPS) is a stopped vehicle; its time stopped is summed per arm.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Any

from rampguide.config import Config
from services.guidance.core import (
    Geometry,
    GuidanceParams,
    advise,
)
from sim.arm import ArmSim
from sim.demand import make_trips, write_routes
from sim.network import build_network


def _sumo_binary() -> str:
    import sumo

    return str(Path(sumo.SUMO_HOME) / "bin" / "sumo")


@lru_cache(maxsize=8)
def idle_fuel_mg_per_s(emission_class: str) -> float:
    """The emission model's fuel rate of a car standing still, from SUMO's own
    emissionsDrivingCycle tool."""
    import sumo

    tool = Path(sumo.SUMO_HOME) / "bin" / "emissionsDrivingCycle"
    with tempfile.TemporaryDirectory(prefix="rampguide-idle-") as tmp:
        cyc = Path(tmp) / "idle.csv"
        cyc.write_text("0;0\n1;0\n2;0\n")
        out = Path(tmp) / "out.csv"
        res = subprocess.run([str(tool), "-t", str(cyc), "-e", emission_class, "-o", str(out),
                              "--compute-a"], capture_output=True, text=True, check=False)
        if res.returncode != 0:
            raise RuntimeError(f"emission class '{emission_class}' is not known to SUMO: "
                               f"{res.stderr.strip() or res.stdout.strip()}")
        last = out.read_text().strip().splitlines()[-1].split(";")
        return float(last[9])


@dataclasses.dataclass
class VehicleRecord:
    vehicle_id: str
    ramp: bool
    equipped: bool
    scheduled_s: float
    depart_s: float | None = None
    arrive_s: float | None = None
    fuel_mg: float = 0.0
    hard_brakes: int = 0
    braking: bool = False
    min_ttc_s: float = math.inf
    advised: bool = False
    moved: bool = False     # has reached STOP_SPEED_MPS on the road
    stopped_s: float = 0.0  # time on the road below STOP_SPEED_MPS after that


@dataclasses.dataclass
class ArmResult:
    seed: int
    guided: bool
    set_size: int
    set_ramp: int
    set_main: int
    unfinished: int
    fuel_g: float
    fuel_g_ramp: float
    fuel_g_main: float
    idle_fuel_g: float
    ramp_travel_time_s: float
    main_travel_time_s: float
    ramp_time_loss_s: float
    main_time_loss_s: float
    throughput_vph: float
    ramp_queue_max: int
    ramp_queue_mean: float
    insertion_delay_s: float
    main_insertion_delay_s: float
    collisions: int
    teleports: int
    hard_brakes: int
    ramp_stopped: int          # ramp vehicles of the set that came to a halt on the road
    main_stopped: int          # mainline vehicles of the set that did
    ramp_time_stopped_s: float  # their total time stopped
    main_time_stopped_s: float
    min_ttc_s: float
    advised_vehicles: int
    advice_count: int
    sim_end_s: float
    vehicle_steps: int

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class PreparedRun:
    """Network and route files for one (config, seed), shared by both arms."""

    def __init__(self, cfg: Config, seed: int, folder: Path) -> None:
        self.net = build_network(cfg.site, folder / "site.net.xml")
        self.trips = make_trips(cfg.params, cfg.site.mainline_lanes, seed)
        self.routes = write_routes(self.trips, cfg.params, folder / f"seed{seed}.rou.xml")


def sumo_command(cfg: Config, prep: PreparedRun, seed: int) -> list[str]:
    """The SUMO command line of one arm (shared with the digital twin)."""
    p = cfg.params
    t_max = p["sim.warmup_s"] + p["sim.window_s"] + p["sim.drain_max_s"]
    return [_sumo_binary(), "-n", str(prep.net), "-r", str(prep.routes),
            "--step-length", str(p["sim.step_s"]), "--seed", str(seed), "--no-step-log", "true",
            "--no-warnings", "true", "--collision.action", "warn",
            "--collision.check-junctions", "true", "--collision.mingap-factor", "0",
            "--time-to-teleport", "300", "--max-depart-delay", "-1",
            "--end", str(t_max + 1)]


@contextmanager
def open_arm(cfg: Config, seed: int, *, prepared: PreparedRun | None = None,
             backend: str = "libsumo", workdir: Path | None = None,
             trace: dict[str, list[tuple[Any, ...]]] | None = None) -> Iterator[ArmSim]:
    """A running SUMO arm of one seed (network, demand, SUMO started; closed on exit): what the
    in-process evaluation, the digital twin and the camera sources all step."""
    if backend == "libsumo":
        import libsumo as traci
    elif backend == "traci":
        import traci
    else:
        raise ValueError(f"unknown SUMO backend '{backend}' (libsumo or traci)")
    from traci import constants as tc

    with tempfile.TemporaryDirectory(prefix="rampguide-sim-") as tmp:
        folder = Path(workdir) if workdir else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        prep = prepared or PreparedRun(cfg, seed, folder)
        traci.start(sumo_command(cfg, prep, seed))
        try:
            yield ArmSim(traci, tc, cfg, prep.trips, VehicleRecord, trace)
        finally:
            traci.close()


def summarise_arm(sim: ArmSim, cfg: Config, seed: int, guided: bool) -> ArmResult:
    return _summarise(cfg, seed, guided, sim.records, sim.in_set, sim.collisions, sim.teleports,
                      sim.queue_samples, sim.advice_count, sim.t, sim.vehicle_steps, sim.geo)


def run_arm(cfg: Config, seed: int, guided: bool, *, prepared: PreparedRun | None = None,
            backend: str = "libsumo", workdir: Path | None = None,
            trace: dict[str, list[tuple[Any, ...]]] | None = None,
            on_step: Callable[[ArmSim], None] | None = None) -> ArmResult:
    """Run one arm. `trace`, when given, collects (time, road, position on it, speed, lane) of
    every vehicle of the measured set at every step, for tests and plots; `on_step`, when given,
    is called with the arm after every step (an extra measurement of one run)."""
    with open_arm(cfg, seed, prepared=prepared, backend=backend, workdir=workdir,
                  trace=trace) as sim:
        return _loop(sim, cfg, guided, seed, on_step)


def _loop(sim: ArmSim, cfg: Config, guided: bool, seed: int,
          on_step: Callable[[ArmSim], None] | None = None) -> ArmResult:
    """The in-process arm: every guidance cycle the guidance core advises on the snapshot and
    the advised drivers follow it in the same step (sim/twin.py does the same over the bus)."""
    gparams = GuidanceParams.from_config(cfg.params, cfg.site.mainline_speed_limit_mps)
    memory: dict[str, str | None] = {}
    perception = None
    if guided and (cfg.params["sim.perception.pos_noise_m"] > 0
                   or cfg.params["sim.perception.outlier_rate"] > 0):
        from sim.perceived import Perception

        perception = Perception(cfg, seed)
    while not sim.done():
        sim.step()
        if on_step is not None:
            on_step(sim)
        due = guided and sim.cycle_due()
        seen = (perception.observe(sim.snapshot(), sim.t, estimate=due)
                if perception is not None else None)
        if due:
            g = advise(seen if seen is not None else sim.snapshot(), sim.geo, gparams, memory)
            memory = g.memory
            for a in g.advice:
                sim.apply(a.vehicle_id, a.speed_mps, gparams.cycle_s)
    return summarise_arm(sim, cfg, seed, guided)


def _free_flow_s(rec: VehicleRecord, cfg: Config) -> float:
    s = cfg.site
    v_main = s.mainline_speed_limit_mps
    main_len = s.r3_length_m + s.downstream_length_m
    if rec.ramp:
        return (s.r1_length_m / s.r1_speed_limit_mps + s.r2_length_m / s.r2_speed_limit_mps
                + main_len / v_main)
    return (s.upstream_length_m + main_len) / v_main


def _summarise(cfg: Config, seed: int, guided: bool, records: dict[str, VehicleRecord],
               in_set: set[str], collisions: set[tuple[str, str]], teleports: int,
               queue_samples: list[int], advice_count: int, t_end: float,
               vehicle_steps: int, geo: Geometry) -> ArmResult:
    idle = idle_fuel_mg_per_s(cfg.params["sim.emission_class"])
    w0 = cfg.params["sim.warmup_s"]
    w1 = w0 + cfg.params["sim.window_s"]
    fuel_ramp = fuel_main = idle_total = 0.0
    tt = {True: [], False: []}
    loss = {True: [], False: []}
    delay = 0.0
    main_delay = 0.0
    unfinished = 0
    brakes = 0
    stopped = {True: 0, False: 0}
    time_stopped_s = {True: 0.0, False: 0.0}
    min_ttc = math.inf
    for vid in in_set:
        rec = records[vid]
        depart = rec.depart_s if rec.depart_s is not None else t_end
        wait = max(0.0, depart - rec.scheduled_s)
        if rec.ramp:
            delay += wait
        else:
            main_delay += wait
            wait = 0.0  # mainline demand beyond the upstream capacity: not the merge's doing
        fuel = rec.fuel_mg + wait * idle
        idle_total += wait * idle
        if rec.ramp:
            fuel_ramp += fuel
        else:
            fuel_main += fuel
        brakes += rec.hard_brakes
        if rec.stopped_s > 0:
            stopped[rec.ramp] += 1
            time_stopped_s[rec.ramp] += rec.stopped_s
        min_ttc = min(min_ttc, rec.min_ttc_s)
        if rec.arrive_s is None:
            unfinished += 1
            continue
        # Ramp: from the scheduled time (its queue is the merge's doing); mainline: from entry.
        travel = rec.arrive_s - (rec.scheduled_s if rec.ramp else depart)
        tt[rec.ramp].append(travel)
        loss[rec.ramp].append(travel - _free_flow_s(rec, cfg))
    arrivals_in_window = sum(1 for r in records.values()
                             if r.arrive_s is not None and w0 <= r.arrive_s < w1)

    def mean(xs: list[float]) -> float:
        return sum(xs) / len(xs) if xs else float("nan")

    n_ramp = sum(1 for v in in_set if records[v].ramp)
    return ArmResult(
        seed=seed, guided=guided, set_size=len(in_set), set_ramp=n_ramp,
        set_main=len(in_set) - n_ramp, unfinished=unfinished,
        fuel_g=(fuel_ramp + fuel_main) / 1000.0, fuel_g_ramp=fuel_ramp / 1000.0,
        fuel_g_main=fuel_main / 1000.0, idle_fuel_g=idle_total / 1000.0,
        ramp_travel_time_s=mean(tt[True]), main_travel_time_s=mean(tt[False]),
        ramp_time_loss_s=mean(loss[True]), main_time_loss_s=mean(loss[False]),
        throughput_vph=arrivals_in_window / (w1 - w0) * 3600.0,
        ramp_queue_max=max(queue_samples, default=0),
        ramp_queue_mean=mean([float(q) for q in queue_samples]) if queue_samples else 0.0,
        insertion_delay_s=delay, main_insertion_delay_s=main_delay,
        collisions=len(collisions), teleports=teleports,
        hard_brakes=brakes, ramp_stopped=stopped[True], main_stopped=stopped[False],
        ramp_time_stopped_s=time_stopped_s[True], main_time_stopped_s=time_stopped_s[False],
        min_ttc_s=min_ttc if math.isfinite(min_ttc) else 1e9,
        advised_vehicles=sum(1 for v in in_set if records[v].advised),
        advice_count=advice_count, sim_end_s=t_end, vehicle_steps=vehicle_steps,
    )


def run_pair(cfg: Config, seed: int, backend: str = "libsumo") -> tuple[ArmResult, ArmResult]:
    """Baseline and guided arm of one seed on the same network and demand."""
    with tempfile.TemporaryDirectory(prefix="rampguide-pair-") as tmp:
        prep = PreparedRun(cfg, seed, Path(tmp))
        base = run_arm(cfg, seed, False, prepared=prep, backend=backend)
        guided = run_arm(cfg, seed, True, prepared=prep, backend=backend)
    return base, guided
