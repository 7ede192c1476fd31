"""The camera-fed guided arm: guidance fed by the perception pipeline instead of ground truth.

Per simulation step of one SUMO arm (sim/runner.py: open_arm, the same network, demand and
drivers as the other arms):

1. the site camera (deploy/sites/*.toml, camera.*) renders the twin at its own frame rate
   (sim/render.py: TwinFeed interpolates SUMO between its steps, Renderer draws the frame with
   the default realism effects);
2. each frame goes through the site's camera pipeline (services/perception/main.py:
   build_pipeline): the committed detector (DNN1 + DNN2), the tracker, the surveyed homography
   and the road map, giving a CameraTracks message;
3. the denoise service's fusion (services/denoise/fusion.py, parameters denoise.*) turns the
   camera tracks into fused trajectories, ids f1, f2, ... that know nothing of SUMO;
4. the equipped SUMO vehicles' OBUs report their own true position and speed once a second
   (heartbeats, phase set by the vehicle's departure), and the RSU gateway's binder
   (services/rsu_gateway/binding.py, parameters rsu_gateway.binding.*, mode "track") binds each
   OBU to the fused trajectory that fits it, with its gate, margin and hysteresis;
5. the fused trajectories, the bound ones marked equipped (the bindings of the previous step, as
   the live denoise service has them from the gateway's obu.bindings), go to the guidance node
   (services/guidance/node.py) every guidance cycle;
6. advice addressed to a fused vehicle is applied (sim.arm.ArmSim.apply, the driver following
   the screen as in the other arms) to the SUMO vehicle whose OBU is bound to it; advice for a
   vehicle no OBU is bound to (any more) is not delivered.

Further poles of the site (`--extra-camera deploy/sites/cameras/cam2.toml`) are rendered from the
same twin at the same instants, each through a pipeline of its own, and fusion joins their
tracks as the live denoise service joins several cameras'.

What the camera does not see is unknown to guidance: one pole upstream of the gore covers R2
from about 10 m after its start, the mainline beside it and R3, and the mainline downstream to
about 150 m past the gore, thinning out beyond (the measured recall by station is part of the
result). Guidance runs from the start of the run, like the ground-truth arm.

Timing is ideal: a frame's tracks reach fusion in the step they were taken, guidance uses the
fused state of the step's end (no processing latency, no radio loss).

`python -m sim.camera_arm --seeds 5 --ramp-vph 300 --camera-hz 10 --out out/camera-arm` runs,
per seed, the baseline, the ground-truth guided arm and the camera-fed guided arm, prints the
fuel savings (equation 7, sim/compare.py) and writes runs.jsonl (one line per seed, written as
each finishes), summary.json and table.md. `--decompose` renders nothing: per seed it runs
ground-truth guidance everywhere, restricted to the camera's view, and restricted to the view
with ramp vehicles advisable only from a later station (the binding delay), to tell how much of
the camera arm's loss is coverage and delay rather than perception error (decomposition.md).
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import json
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rampguide import config
from rampguide.config import Config
from schemas.messages import Trajectory
from services.guidance.core import Geometry, Part, VehicleState
from services.rsu_gateway.binding import BindingConfig, ObuReport
from services.rsu_gateway.protocol import ObuStatus
from sim.arm import ArmSim
from sim.compare import saving
from sim.runner import ArmResult, PreparedRun, open_arm, run_arm, summarise_arm

__all__ = ["CAMERA_RATE_HZ", "CameraArmResult", "main", "run_camera_arm"]

CAMERA_RATE_HZ = 10.0     # frames per simulated second (the camera itself gives 25)
HEARTBEAT_S = 1.0         # OBU position reports (rsu_gateway: 1 Hz heartbeats)
MATCH_M = 5.0             # a true vehicle counts as seen when a fused one is this near
COVERAGE_BIN_M = 30.0     # station bins of the coverage table
COVERAGE_RANGE_M = (-300.0, 420.0)
NEAR_RANGE_M = (-90.0, 150.0)  # where the camera sees nearly every vehicle (measured)
FORGET_EVERY = 250        # frames between dropping the renderer's cached looks of gone cars


@dataclasses.dataclass
class CameraArmResult(ArmResult):
    """An ArmResult (the same summary as the other arms) plus the perception chain's counters
    and accuracy (see _perception_summary)."""

    perception: dict[str, Any] = dataclasses.field(default_factory=dict)


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def binding_config(p: Mapping[str, Any]) -> BindingConfig:
    """The gateway's binder settings from the parameter file (rsu_gateway.binding.*), by
    position: the simulated OBUs report where they are, they do not share SUMO's ids."""
    b = "rsu_gateway.binding."
    return BindingConfig(mode="track", gate_m=p[b + "gate_m"],
                         speed_gate_mps=p[b + "speed_gate_mps"], margin_m=p[b + "margin_m"],
                         confirm_reports=p[b + "confirm_reports"],
                         release_reports=p[b + "release_reports"],
                         max_report_age_s=p[b + "max_report_age_s"],
                         rebind_window_s=p[b + "rebind_window_s"])


class _Obus:
    """The equipped SUMO vehicles' OBUs: each reports its true road position and speed every
    HEARTBEAT_S, starting when it enters the network."""

    def __init__(self, period_s: float = HEARTBEAT_S) -> None:
        self.period_s = period_s
        self.reports: dict[str, ObuReport] = {}
        self._last_s: dict[str, float] = {}

    def update(self, sim: ArmSim, snapshot: Sequence[VehicleState],
               t_s: float) -> dict[str, ObuReport]:
        """The OBUs in range (every equipped vehicle on the network) and their last reports.
        A vehicle on a junction's internal lane (not in the snapshot) keeps its last report."""
        present = {vid for vid in sim.results if sim.records[vid].equipped}
        for v in snapshot:
            if v.vehicle_id not in present:
                continue
            last = self._last_s.get(v.vehicle_id)
            if last is not None and t_s - last < self.period_s - 1e-6:
                continue
            self._last_s[v.vehicle_id] = t_s
            self.reports[v.vehicle_id] = ObuReport(
                v.vehicle_id, _ns(t_s),
                ObuStatus(part=v.part.value, distance_m=float(v.distance_m),
                          speed_mps=float(max(v.speed_mps, 0.0)), length_m=float(v.length_m)))
        for vid in [v for v in self.reports if v not in present]:
            del self.reports[vid]
            self._last_s.pop(vid, None)
        return self.reports


def _corridor(part: Part | str) -> str:
    return "mainline" if str(part) == Part.MAINLINE.value else "ramp"


class _Accuracy:
    """Fused trajectories against the truth at every guidance cycle: position error of each
    fused vehicle to the nearest true vehicle of its corridor, coverage (recall by station),
    and whether each binding is the vehicle the fused track follows."""

    def __init__(self, geo: Geometry) -> None:
        self.geo = geo
        lo, hi = COVERAGE_RANGE_M
        self.edges = list(np.arange(lo, hi + 1e-9, COVERAGE_BIN_M))
        self.seen = [0] * (len(self.edges) - 1)
        self.total = [0] * (len(self.edges) - 1)
        self.err_near: list[float] = []       # signed, fused - true, in NEAR_RANGE_M
        self.err_bound: list[float] = []      # signed, fused - bound vehicle's truth
        self.bound_checks = 0
        self.bound_wrong = 0                  # bound, but the track is > MATCH_M off it
        self.ghosts = 0                       # fused vehicles with no true one within MATCH_M
        self.ghosts_twin = 0   # ... of them with another fused vehicle within MATCH_M (a double)
        self.ghosts_still = 0  # ... of them standing still (below 1 m/s)
        self.fused_near = 0
        self.fused_per_cycle: list[int] = []

    def _station(self, part: str, distance_m: float) -> float:
        return self.geo.station(VehicleState("", Part(part), distance_m, 0.0))

    def check(self, truth: Sequence[VehicleState], fused: Sequence[Trajectory],
              obu_of: Mapping[str, str]) -> None:
        geo = self.geo
        true_pos = {v.vehicle_id: (_corridor(v.part), geo.station(v)) for v in truth}
        by_corr: dict[str, list[tuple[float, str]]] = {"mainline": [], "ramp": []}
        for vid, (c, s) in true_pos.items():
            by_corr[c].append((s, vid))
        for lst in by_corr.values():
            lst.sort()
        fused_pos = [(_corridor(t.part), self._station(t.part, t.distance_m), t.vehicle_id)
                     for t in fused]
        speed_of = {t.vehicle_id: t.speed_mps for t in fused}
        self.fused_per_cycle.append(len(fused_pos))
        near_lo, near_hi = NEAR_RANGE_M

        def corridors(c: str, s: float) -> tuple[str, ...]:
            # beside R3 a merging car is on either, and the camera may say the other
            return ("mainline", "ramp") if -MATCH_M <= s <= geo.r3_length_m else (c,)

        def nearest(c: str, s: float) -> tuple[float, str] | None:
            cand = []
            for cc in corridors(c, s):
                lst = by_corr[cc]
                i = bisect.bisect_left(lst, (s, ""))
                cand += [lst[j] for j in (i - 1, i) if 0 <= j < len(lst)]
            return min(cand, key=lambda x: abs(x[0] - s)) if cand else None

        for c, s, gid in fused_pos:
            if near_lo <= s <= near_hi:
                hit = nearest(c, s)
                self.fused_near += 1
                if hit is None or abs(hit[0] - s) > MATCH_M:
                    self.ghosts += 1
                    self.ghosts_twin += any(g2 != gid and c2 == c and abs(s2 - s) <= MATCH_M
                                            for c2, s2, g2 in fused_pos)
                    self.ghosts_still += speed_of[gid] < 1.0
                else:
                    self.err_near.append(s - hit[0])
            obu = obu_of.get(gid)
            if obu is not None and obu in true_pos:
                err = s - true_pos[obu][1]
                self.bound_checks += 1
                self.err_bound.append(err)
                # the fused track no longer follows the vehicle its OBU rides in
                self.bound_wrong += abs(err) > MATCH_M
        fused_by_corr: dict[str, list[float]] = {"mainline": [], "ramp": []}
        for c, s, _gid in fused_pos:
            fused_by_corr[c].append(s)
        for lst in fused_by_corr.values():
            lst.sort()
        for c, s in true_pos.values():
            k = bisect.bisect_right(self.edges, s) - 1
            if not 0 <= k < len(self.total):
                continue
            close = False
            for cc in corridors(c, s):
                lst = fused_by_corr[cc]
                i = bisect.bisect_left(lst, s)
                close = close or any(abs(lst[j] - s) <= MATCH_M for j in (i - 1, i)
                                     if 0 <= j < len(lst))
            self.total[k] += 1
            self.seen[k] += close

    def summary(self) -> dict[str, Any]:
        def q(xs: list[float], p: float) -> float:
            return float(np.percentile(np.abs(xs), p)) if xs else math.nan

        recall = [{"from_m": float(self.edges[k]), "to_m": float(self.edges[k + 1]),
                   "true": self.total[k],
                   "recall": self.seen[k] / self.total[k] if self.total[k] else math.nan}
                  for k in range(len(self.total))]
        return {
            "pos_err_near_median_m": q(self.err_near, 50),
            "pos_err_near_p90_m": q(self.err_near, 90),
            "pos_bias_near_m": float(np.median(self.err_near)) if self.err_near else math.nan,
            "pos_err_bound_median_m": q(self.err_bound, 50),
            "pos_err_bound_p90_m": q(self.err_bound, 90),
            "pos_err_bound_max_m": q(self.err_bound, 100),
            "binding_checks": self.bound_checks,
            "binding_wrong": self.bound_wrong,
            "ghost_share_near": self.ghosts / self.fused_near if self.fused_near else math.nan,
            "ghosts_near": self.ghosts,
            "ghosts_near_double": self.ghosts_twin,
            "ghosts_near_still": self.ghosts_still,
            "fused_vehicles_per_cycle_mean": (float(np.mean(self.fused_per_cycle))
                                              if self.fused_per_cycle else 0.0),
            "recall_by_station": recall,
            "match_m": MATCH_M,
            "near_range_m": list(NEAR_RANGE_M),
        }


def camera_ids(cfg: Config, extra_cameras: Sequence[Config] = ()) -> list[str]:
    """The ids of the site camera and the extra poles; ValueError if two are the same (fusion
    tells cameras apart by id)."""
    ids = [c.site_values["camera.id"] for c in (cfg, *extra_cameras)]
    if len(set(ids)) != len(ids):
        raise ValueError(f"camera ids must differ: {ids}")
    return ids


def run_camera_arm(cfg: Config, seed: int, *, camera_rate_hz: float = CAMERA_RATE_HZ,
                   prepared: PreparedRun | None = None, weights: str | None = None,
                   effects: Any = None,
                   trace: dict[str, list[tuple[Any, ...]]] | None = None,
                   extra_cameras: Sequence[Config] = ()) -> CameraArmResult:
    """One camera-fed guided arm of one seed (see the module doc). `trace` as in
    sim.runner.run_arm. extra_cameras: configurations of further poles of the site
    (rampguide.config.with_camera), each rendered and run through a pipeline of its own; the
    fusion stage joins all cameras' tracks."""
    import torch

    from services.denoise.fusion import Fusion
    from services.guidance.node import GuidanceNode
    from services.perception.core import TrackerInputError
    from services.perception.main import build_pipeline
    from services.rsu_gateway.binding import Binder
    from sim.render import Effects, Renderer, RoadScene, TwinFeed

    if not camera_rate_hz > 0:
        raise ValueError(f"camera_rate_hz must be > 0, not {camera_rate_hz!r}")
    torch.set_num_threads(1)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    p = cfg.params
    ids = camera_ids(cfg, extra_cameras)
    scene = RoadScene.from_site(cfg.site)
    cams = []
    for k, c in enumerate((cfg, *extra_cameras)):
        setup, fit, pipe = build_pipeline(c, weights)
        # the site camera's renderer keeps the seed it always had; further poles their own
        renderer = Renderer(setup.camera, scene,
                            effects=effects if effects is not None else Effects(),
                            seed=seed if k == 0 else seed * 1000 + k, frame_rate_hz=camera_rate_hz)
        cams.append((setup, fit, pipe, renderer))
    setup, fit, pipe, _ = cams[0]
    node = GuidanceNode(cfg)
    cycle_s = node.params.cycle_s
    obus = _Obus()
    render_cpu: list[float] = []
    pipe_cpu: list[float] = []
    back_cpu = 0.0  # fusion, binding, guidance
    addressed = delivered = delivered_checked = delivered_right = withdrawn = 0
    first_advice_station: dict[str, float] = {}
    setup_cpu = time.process_time() - cpu0
    with open_arm(cfg, seed, prepared=prepared, trace=trace) as sim:
        geo = sim.geo
        fusion = Fusion.from_params(geo, p)
        binder = Binder(binding_config(p), geo)
        acc = _Accuracy(geo)
        feed = TwinFeed(sim)
        frame_k = 0
        while not sim.done():
            feed.step()
            t = sim.t
            while (frame_k + 1) / camera_rate_hz <= t + 1e-9:
                frame_k += 1
                tk = frame_k / camera_rate_hz
                states = feed.states_at(tk)
                for _setup, _fit, cpipe, renderer in cams:
                    c0 = time.process_time()
                    frame = renderer.render(states, tk)
                    c1 = time.process_time()
                    try:
                        res = cpipe.process(frame.image, _ns(tk), frame_k)
                    except (TrackerInputError, ValueError):
                        cpipe.counters.bad_frames += 1
                        continue
                    c2 = time.process_time()
                    render_cpu.append(c1 - c0)
                    pipe_cpu.append(c2 - c1)
                    fusion.on_tracks(res.tracks)
                    back_cpu += time.process_time() - c2
                if frame_k % FORGET_EVERY == 0:
                    for *_, renderer in cams:
                        renderer.forget(sim.results)
            c0 = time.process_time()
            t_ns = _ns(t)
            truth = sim.snapshot()
            # the bindings as the gateway last published them mark the equipped vehicles
            traj = fusion.trajectories(t_ns, cfg.site.name, frozenset(binder.obu_of))
            binder.update(t_ns, traj.trajectories, obus.update(sim, truth, t))
            if sim.cycle_due():
                acc.check(truth, traj.trajectories, binder.obu_of)
                g = node.on_trajectories(traj)
                true_by_id = {v.vehicle_id: v for v in truth}
                fused_by_id = {tr.vehicle_id: tr for tr in traj.trajectories}
                for a in (g.advice if g is not None else ()):
                    if not a.valid:
                        withdrawn += 1
                        continue
                    addressed += 1
                    obu = binder.obu_of.get(a.vehicle_id)
                    if obu is None or not sim.apply(obu, a.speed_mps, cycle_s):
                        continue
                    delivered += 1
                    fused = fused_by_id[a.vehicle_id]
                    true_v = true_by_id.get(obu)
                    if true_v is None:  # on a junction's internal lane for this step
                        continue
                    delivered_checked += 1
                    s_true = geo.station(true_v)
                    s_fused = geo.station(VehicleState("", Part(fused.part), fused.distance_m,
                                                       0.0))
                    delivered_right += abs(s_fused - s_true) <= MATCH_M
                    first_advice_station.setdefault(obu, s_true)
            back_cpu += time.process_time() - c0
        arm = summarise_arm(sim, cfg, seed, True)
        fc = dataclasses.asdict(fusion.counters)
        bc = binder.counters
        per_camera = [{"camera_id": cs.camera_id, "calibration_rms_px": float(cf.rms_px),
                       **dataclasses.asdict(cp.counters),
                       "stabilizer": (dataclasses.asdict(cp.stabilizer.counters)
                                      if cp.stabilizer is not None else None)}
                      for cs, cf, cp, _ in cams]
        pc = {k: sum(c[k] for c in per_camera)
              for k in dataclasses.asdict(pipe.counters)}
    frames = len(render_cpu)
    starts = sorted(first_advice_station.values())
    perception = {
        "camera_rate_hz": camera_rate_hz,
        "camera_id": setup.camera_id,
        "camera_ids": ids,
        "cameras": per_camera,
        "calibration_rms_px": float(fit.rms_px),
        "frames": pc["frames"],
        "bad_frames": pc["bad_frames"],
        "detections": pc["detections"],
        "detections_per_frame": pc["detections"] / frames if frames else 0.0,
        "tracks": pc["tracks"],
        "off_road_tracks": pc["off_road"],
        "fused_vehicles": fc["new_vehicles"],
        "fusion": fc,
        "bindings": sum(bc.bound.values()),
        "bindings_by_reason": dict(bc.bound),
        "unbindings_by_reason": dict(bc.unbound),
        "binding_ambiguous_reports": bc.ambiguous,
        "advice_addressed": addressed,
        "advice_delivered": delivered,
        "advice_delivered_right_vehicle": delivered_right,
        "advice_withdrawn": withdrawn,
        "delivered_share": delivered / addressed if addressed else math.nan,
        "delivered_right_share": (delivered_right / delivered_checked if delivered_checked
                                  else math.nan),
        "guidance_rejected_inputs": node.counters.rejected_inputs,
        "first_advice_station_median_m": statistics.median(starts) if starts else math.nan,
        "render_cpu_ms_median": 1e3 * statistics.median(render_cpu) if frames else math.nan,
        "pipeline_cpu_ms_median": 1e3 * statistics.median(pipe_cpu) if frames else math.nan,
        "cpu_ms_per_frame_mean": (1e3 * (sum(render_cpu) + sum(pipe_cpu)) / frames
                                  if frames else math.nan),
        "fusion_binding_guidance_cpu_s": back_cpu,
        "setup_cpu_s": setup_cpu,
        "cpu_s": time.process_time() - cpu0,
        "wall_s": time.perf_counter() - wall0,
        **acc.summary(),
    }
    return CameraArmResult(**arm.as_dict(), perception=perception)


VIEW_M = (-90.0, 180.0)  # stations where the camera's recall is at least 0.5 (measured)


def run_truth_view_arm(cfg: Config, seed: int, *, view_m: tuple[float, float] = VIEW_M,
                       advise_from_m: float | None = None,
                       prepared: PreparedRun | None = None) -> ArmResult:
    """A ground-truth guided arm that sees only what the camera covers: vehicles at stations
    within view_m, and (advise_from_m) equipped ramp vehicles advisable only from that station
    on, as when binding takes a while after the camera first sees a car. Cheap (no frames): it
    splits the camera arm's loss into coverage and binding delay against perception errors."""
    from services.guidance.core import GuidanceParams, advise

    gparams = GuidanceParams.from_config(cfg.params, cfg.site.mainline_speed_limit_mps)
    memory: dict[str, str | None] = {}
    lo, hi = view_m
    with open_arm(cfg, seed, prepared=prepared) as sim:
        geo = sim.geo
        while not sim.done():
            sim.step()
            if not sim.cycle_due():
                continue
            snap = []
            for v in sim.snapshot():
                st = geo.station(v)
                if not lo <= st <= hi:
                    continue
                if advise_from_m is not None and v.equipped and st < advise_from_m:
                    v = dataclasses.replace(v, equipped=False)
                snap.append(v)
            g = advise(snap, geo, gparams, memory)
            memory = g.memory
            for a in g.advice:
                sim.apply(a.vehicle_id, a.speed_mps, gparams.cycle_s)
        return summarise_arm(sim, cfg, seed, True)


def decompose(cfg: Config, seeds: Sequence[int], advise_from_m: float,
              view_m: tuple[float, float] = VIEW_M) -> dict[str, Any]:
    """Fuel saving of ground truth everywhere, within the camera's view, and within the view
    with advice from advise_from_m on, per seed (no rendering: seconds per seed)."""
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory(prefix="rampguide-camarm-") as tmp:
            prep = PreparedRun(cfg, seed, Path(tmp))
            base = run_arm(cfg, seed, False, prepared=prep).as_dict()
            arms = {"truth": run_arm(cfg, seed, True, prepared=prep),
                    "view": run_truth_view_arm(cfg, seed, view_m=view_m, prepared=prep),
                    "view_late": run_truth_view_arm(cfg, seed, view_m=view_m,
                                                    advise_from_m=advise_from_m,
                                                    prepared=prep)}
        row: dict[str, Any] = {"seed": seed, "baseline": base}
        for name, arm in arms.items():
            d = arm.as_dict()
            row[name] = d
            row[f"saving_{name}"] = _saving(base, d)
            row[f"ramp_saving_{name}"] = _saving(base, d, "fuel_g_ramp")
        rows.append(row)
    out: dict[str, Any] = {"view_m": list(view_m), "advise_from_m": advise_from_m,
                           "rows": rows, **_savings(rows, ("truth", "view", "view_late"))}
    for name in ("truth", "view", "view_late"):
        out[f"collisions_{name}"] = int(sum(r[name]["collisions"] for r in rows))
        out[f"hard_brakes_{name}"] = int(sum(r[name]["hard_brakes"] for r in rows))
    out["hard_brakes_baseline"] = int(sum(r["baseline"]["hard_brakes"] for r in rows))
    return out


def format_decomposition(d: Mapping[str, Any]) -> str:
    lo, hi = d["view_m"]
    lines = [f"Ground truth seen as the camera sees it ({len(d['rows'])} seeds): everywhere; "
             f"only stations {lo:g}..{hi:g} m; and there with ramp vehicles advisable only "
             f"from station {d['advise_from_m']:g} m.", "",
             "| seed | fleet, truth | fleet, view | fleet, view + late | ramp, truth | "
             "ramp, view | ramp, view + late |", "|---|---|---|---|---|---|---|"]
    for r in d["rows"]:
        lines.append(f"| {r['seed']} | " + " | ".join(
            _pct(r[f"{k}{n}"]) for k in ("saving_", "ramp_saving_")
            for n in ("truth", "view", "view_late")) + " |")
    for agg in ("median", "pooled"):
        lines.append(f"| **{agg}** | " + " | ".join(
            _pct(d[f"{k}{n}_{agg}"]) for k in ("saving_", "ramp_saving_")
            for n in ("truth", "view", "view_late")) + " |")
    lines.append("")
    lines.append("Collisions: " + ", ".join(f"{n} {d[f'collisions_{n}']}" for n in
                                             ("truth", "view", "view_late"))
                 + "; hard brakes: baseline " + str(d["hard_brakes_baseline"]) + ", "
                 + ", ".join(f"{n} {d[f'hard_brakes_{n}']}" for n in
                             ("truth", "view", "view_late")) + ".")
    return "\n".join(lines) + "\n"


# -- the comparison --------------------------------------------------------------------------


def _saving(base: Mapping[str, Any], arm: Mapping[str, Any], key: str = "fuel_g") -> float:
    return saving(base[key], arm[key])


def run_seed(cfg: Config, seed: int, camera_rate_hz: float,
             weights: str | None = None,
             extra_cameras: Sequence[Config] = ()) -> dict[str, Any]:
    """Baseline, ground-truth guided and camera-fed guided arm of one seed, same demand."""
    with tempfile.TemporaryDirectory(prefix="rampguide-camarm-") as tmp:
        prep = PreparedRun(cfg, seed, Path(tmp))
        t0 = time.perf_counter()
        base = run_arm(cfg, seed, False, prepared=prep)
        truth = run_arm(cfg, seed, True, prepared=prep)
        t1 = time.perf_counter()
        cam = run_camera_arm(cfg, seed, camera_rate_hz=camera_rate_hz, prepared=prep,
                             weights=weights, extra_cameras=extra_cameras)
        t2 = time.perf_counter()
    b, g, c = base.as_dict(), truth.as_dict(), cam.as_dict()
    return {"seed": seed, "baseline": b, "truth": g, "camera": c,
            "saving_truth": _saving(b, g), "saving_camera": _saving(b, c),
            "ramp_saving_truth": _saving(b, g, "fuel_g_ramp"),
            "ramp_saving_camera": _saving(b, c, "fuel_g_ramp"),
            "wall_s_ground_truth_arms": t1 - t0, "wall_s_camera_arm": t2 - t1}


def _median_of(rows: Sequence[Mapping[str, Any]], key: str) -> float:
    """Median of rows[key] over the rows, NaN left out."""
    xs = [r[key] for r in rows if r[key] == r[key]]
    return float(statistics.median(xs)) if xs else math.nan


def _savings(rows: Sequence[Mapping[str, Any]], arms: Sequence[str]) -> dict[str, float]:
    """Per arm: the fleet's and the ramp vehicles' fuel saving against the baseline, median
    over the rows' seeds (NaN left out) and pooled (total fuel over all seeds)."""
    def pooled(arm: str, key: str) -> float:
        b = sum(r["baseline"][key] for r in rows)
        return 1.0 - sum(r[arm][key] for r in rows) / b if b > 0 else math.nan

    out: dict[str, float] = {}
    for arm in arms:
        out[f"saving_{arm}_median"] = _median_of(rows, f"saving_{arm}")
        out[f"saving_{arm}_pooled"] = pooled(arm, "fuel_g")
        out[f"ramp_saving_{arm}_median"] = _median_of(rows, f"ramp_saving_{arm}")
        out[f"ramp_saving_{arm}_pooled"] = pooled(arm, "fuel_g_ramp")
    return out


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"seeds": [r["seed"] for r in rows], **_savings(rows, ("truth",
                                                                                "camera"))}
    for arm in ("baseline", "truth", "camera"):
        for key in ("collisions", "hard_brakes", "teleports", "unfinished", "advised_vehicles",
                    "advice_count", "set_ramp"):
            out[f"{key}_{arm}"] = int(sum(r[arm][key] for r in rows))
    pc = [r["camera"]["perception"] for r in rows]
    for key in ("delivered_share", "delivered_right_share", "pos_err_near_median_m",
                "pos_err_bound_median_m", "pos_err_bound_p90_m", "cpu_ms_per_frame_mean",
                "first_advice_station_median_m", "ghost_share_near"):
        xs = [x[key] for x in pc if x[key] == x[key]]
        out[f"camera_{key}"] = float(statistics.median(xs)) if xs else math.nan
    for key in ("frames", "detections", "tracks", "fused_vehicles", "bindings",
                "binding_wrong", "binding_checks", "advice_addressed", "advice_delivered",
                "ghosts_near", "ghosts_near_double", "ghosts_near_still"):
        out[f"camera_{key}"] = int(sum(x.get(key, 0) for x in pc))
    # recall by station over all seeds
    bins = pc[0]["recall_by_station"] if pc else []
    recall = []
    for k, b in enumerate(bins):
        n = sum(x["recall_by_station"][k]["true"] for x in pc)
        seen = sum(x["recall_by_station"][k]["true"] * x["recall_by_station"][k]["recall"]
                   for x in pc if x["recall_by_station"][k]["true"])
        recall.append({"from_m": b["from_m"], "to_m": b["to_m"], "true": n,
                       "recall": seen / n if n else math.nan})
    out["camera_recall_by_station"] = recall
    out["wall_s_camera_arm_median"] = _median_of(rows, "wall_s_camera_arm")
    return out


def _pct(x: float) -> str:
    return "n/a" if x != x else f"{x:+.1%}"


def _cameras_text(rows: Sequence[Mapping[str, Any]]) -> str:
    ids = (rows[0]["camera"]["perception"].get("camera_ids") if rows else None) or ["?"]
    return ("camera " if len(ids) == 1 else "cameras ") + ", ".join(ids)


def format_table(cfg: Config, rows: Sequence[Mapping[str, Any]], s: Mapping[str, Any],
                 camera_rate_hz: float) -> str:
    p = cfg.params
    lines = [
        f"Camera-fed against ground-truth-fed guidance, site '{cfg.site.name}', mode "
        f"'{p['guidance.mode']}'; mainline {p['sim.mainline_vph']:g} veh/h/lane, ramp "
        f"{p['sim.ramp_vph']:g} veh/h, penetration {p['sim.penetration']:.0%}; window "
        f"{p['sim.window_s']:g} s after {p['sim.warmup_s']:g} s warm-up (drain at most "
        f"{p['sim.drain_max_s']:g} s); {_cameras_text(rows)} at {camera_rate_hz:g} "
        f"frames/s; "
        f"{len(rows)} seeds. Fuel saving: equation 7 against the baseline of the same seed.",
        "",
        "| seed | fleet saving, truth | fleet saving, camera | ramp saving, truth | "
        "ramp saving, camera | ramp veh. | advised (truth / camera) | collisions b/t/c | "
        "hard brakes b/t/c | advice delivered | camera arm wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        b, g, c = r["baseline"], r["truth"], r["camera"]
        pc = c["perception"]
        lines.append(
            f"| {r['seed']} | {_pct(r['saving_truth'])} | {_pct(r['saving_camera'])} | "
            f"{_pct(r['ramp_saving_truth'])} | {_pct(r['ramp_saving_camera'])} | "
            f"{b['set_ramp']} | {g['advised_vehicles']} / {c['advised_vehicles']} | "
            f"{b['collisions']}/{g['collisions']}/{c['collisions']} | "
            f"{b['hard_brakes']}/{g['hard_brakes']}/{c['hard_brakes']} | "
            f"{pc['delivered_share']:.0%} | {r['wall_s_camera_arm']:.0f} |")
    lines.append(
        f"| **median** | {_pct(s['saving_truth_median'])} | {_pct(s['saving_camera_median'])} "
        f"| {_pct(s['ramp_saving_truth_median'])} | {_pct(s['ramp_saving_camera_median'])} | "
        "| | | | | |")
    lines.append(
        f"| **pooled** | {_pct(s['saving_truth_pooled'])} | {_pct(s['saving_camera_pooled'])} "
        f"| {_pct(s['ramp_saving_truth_pooled'])} | {_pct(s['ramp_saving_camera_pooled'])} | "
        f"{s['set_ramp_baseline']} | {s['advised_vehicles_truth']} / "
        f"{s['advised_vehicles_camera']} | {s['collisions_baseline']}/{s['collisions_truth']}/"
        f"{s['collisions_camera']} | {s['hard_brakes_baseline']}/{s['hard_brakes_truth']}/"
        f"{s['hard_brakes_camera']} | | |")
    lines += [
        "",
        f"Camera chain (all seeds): {s['camera_frames']} frames, {s['camera_detections']} "
        f"detections, {s['camera_tracks']} camera tracks, {s['camera_fused_vehicles']} fused "
        f"vehicles, {s['camera_bindings']} OBU bindings; advice addressed "
        f"{s['camera_advice_addressed']}, delivered to a bound vehicle "
        f"{s['camera_advice_delivered']} (median share {s['camera_delivered_share']:.0%}, of "
        f"them to the vehicle the track follows {s['camera_delivered_right_share']:.0%}); "
        f"bindings checked {s['camera_binding_checks']} times, wrong "
        f"{s['camera_binding_wrong']}.",
        f"Fused position error (median |fused - true| over seeds' medians): "
        f"{s['camera_pos_err_near_median_m']:.2f} m for vehicles at stations "
        f"{NEAR_RANGE_M[0]:g}..{NEAR_RANGE_M[1]:g} m, {s['camera_pos_err_bound_median_m']:.2f} m "
        f"(p90 {s['camera_pos_err_bound_p90_m']:.2f} m) for bound vehicles; first advice at "
        f"station {s['camera_first_advice_station_median_m']:.0f} m (median; R2 begins at "
        f"{-(cfg.site.r2_length_m):g} m). CPU per frame (render + detect + track): "
        f"{s['camera_cpu_ms_per_frame_mean']:.1f} ms.",
        f"Fused vehicles at stations {NEAR_RANGE_M[0]:g}..{NEAR_RANGE_M[1]:g} m with no true "
        f"vehicle within {MATCH_M:g} m: median share {s['camera_ghost_share_near']:.1%} over "
        f"seeds; of {s['camera_ghosts_near']} such (vehicle, cycle) sightings, "
        f"{s['camera_ghosts_near_double']} had another fused vehicle within {MATCH_M:g} m (a "
        f"double) and {s['camera_ghosts_near_still']} stood still.",
        "",
        "Camera coverage, recall of true vehicles by station (a fused vehicle within "
        f"{MATCH_M:g} m on the same corridor), all seeds:",
        "",
        "| station m | " + " | ".join(f"{b['from_m']:g}..{b['to_m']:g}"
                                     for b in s["camera_recall_by_station"]) + " |",
        "|---|" + "---|" * len(s["camera_recall_by_station"]),
        "| recall | " + " | ".join("n/a" if b["recall"] != b["recall"] else f"{b['recall']:.2f}"
                                   for b in s["camera_recall_by_station"]) + " |",
    ]
    return "\n".join(lines) + "\n"


def _jsonable(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def _nan_for_none(x: Any) -> Any:
    if x is None:
        return math.nan
    if isinstance(x, dict):
        return {k: _nan_for_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_for_none(v) for v in x]
    return x


def _load_runs(files: Sequence[Path]) -> list[dict[str, Any]]:
    """Rows of runs.jsonl files (JSON's nulls back to NaN), one per seed (the first kept), in
    seed order."""
    rows: dict[int, dict[str, Any]] = {}
    for f in files:
        for n, line in enumerate(f.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = _nan_for_none(json.loads(line))
                seed = int(row["seed"])
                row["camera"]["perception"]  # noqa: B018 - a camera-arm row has it
            except (ValueError, KeyError, TypeError) as err:
                raise ValueError(f"{f}:{n}: not a camera-arm run row ({err})") from None
            rows.setdefault(seed, row)
    return [rows[seed] for seed in sorted(rows)]


def _seed_job(job: tuple[Config, int, float, str | None, Sequence[Config]]) -> dict[str, Any]:
    cfg, seed, camera_hz, weights, extra = job
    return run_seed(cfg, seed, camera_hz, weights, extra)


def _run_seeds(cfg: Config, seeds: Sequence[int], camera_hz: float, weights: str | None,
               extra: Sequence[Config], jobs: int, max_wall_min: float | None, t0: float):
    """The seeds' rows in seed order: in this process one after the other, or in a pool of
    jobs processes; with max_wall_min no seed starts after that much wall time."""
    def in_budget(done: int) -> bool:
        if max_wall_min is None or done == 0 or time.perf_counter() - t0 <= 60.0 * max_wall_min:
            return True
        print(f"wall-time budget of {max_wall_min:g} min spent: stopping after {done} seeds",
              file=sys.stderr)
        return False

    if jobs == 1:
        for k, seed in enumerate(seeds):
            if not in_budget(k):
                return
            yield run_seed(cfg, seed, camera_hz, weights, extra)
        return
    import multiprocessing

    work = [(cfg, seed, camera_hz, weights, extra) for seed in seeds]
    with multiprocessing.get_context("spawn").Pool(jobs) as pool:
        pending = [pool.apply_async(_seed_job, (w,)) for w in work[:jobs]]
        nxt = jobs
        done = 0
        while pending:
            res = pending.pop(0)
            yield res.get()
            done += 1
            if nxt < len(work) and in_budget(done):
                pending.append(pool.apply_async(_seed_job, (work[nxt],)))
                nxt += 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rampguide sim camera",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="number of seeds (default 3)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--ramp-vph", type=float, default=300.0)
    ap.add_argument("--mainline-vph", type=float, default=None,
                    help="veh/h per mainline lane (default: the parameter file's)")
    ap.add_argument("--camera-hz", type=float, default=CAMERA_RATE_HZ,
                    help=f"camera frames per simulated second (default {CAMERA_RATE_HZ:g})")
    ap.add_argument("--weights", default=None, help="model weights (default: the committed)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="override a site or parameter key (repeatable)")
    ap.add_argument("--max-wall-min", type=float, default=None,
                    help="start no new seed after this many minutes of wall time")
    ap.add_argument("--decompose", action="store_true",
                    help="no camera: ground truth everywhere, within the camera's view, and "
                         "there with late binding (see --advise-from-m); seconds per seed")
    ap.add_argument("--advise-from-m", type=float, default=-60.0,
                    help="--decompose: station from which ramp vehicles can be advised "
                         "(default -60, about the camera arm's median first advice)")
    ap.add_argument("--view-m", type=float, nargs=2, default=list(VIEW_M),
                    metavar=("FROM", "TO"),
                    help=f"--decompose: the stations seen (default {VIEW_M[0]:g} {VIEW_M[1]:g}, "
                         "the site camera's)")
    ap.add_argument("--extra-camera", dest="extra_cameras", action="append", default=[],
                    type=Path, metavar="FILE",
                    help="a further pole of the site: a camera file (deploy/sites/cameras/), "
                         "rendered and run through a pipeline of its own (repeatable)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="seeds run side by side in this many processes (default 1)")
    ap.add_argument("--from-runs", dest="from_runs", action="append", default=[], type=Path,
                    metavar="RUNS_JSONL",
                    help="run nothing: the summary and table of earlier runs (runs.jsonl of "
                         "runs with the same settings, e.g. seeds split over machines; "
                         "repeatable, a seed's first row counts)")
    ap.add_argument("--out", type=Path, default=Path("out/camera-arm"))
    args = ap.parse_args(argv)
    if args.seeds < 1 or not args.camera_hz > 0 or args.jobs < 1:
        print("error: --seeds and --jobs must be >= 1 and --camera-hz > 0", file=sys.stderr)
        return 2
    overrides = [f"sim.ramp_vph={args.ramp_vph}"]
    if args.mainline_vph is not None:
        overrides.append(f"sim.mainline_vph={args.mainline_vph}")
    try:
        cfg = config.load(overrides=overrides + list(args.overrides))
        extra = [config.with_camera(cfg, f) for f in args.extra_cameras]
        ids = camera_ids(cfg, extra)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.decompose:
        d = decompose(cfg, seeds, args.advise_from_m, (args.view_m[0], args.view_m[1]))
        name = f"decomposition_{args.view_m[0]:g}_{args.view_m[1]:g}"
        (args.out / f"{name}.json").write_text(json.dumps(_jsonable(d), indent=2))
        text = format_decomposition(d)
        (args.out / f"{name}.md").write_text(text)
        print(text)
        return 0
    rows = []
    t0 = time.perf_counter()
    runs = args.out / "runs.jsonl"
    if args.from_runs:
        try:
            rows = _load_runs(args.from_runs)
        except (OSError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        if rows:
            ids = rows[0]["camera"]["perception"].get("camera_ids", ids)
        with runs.open("w") as fh:
            fh.writelines(json.dumps(_jsonable(r)) + "\n" for r in rows)
    else:
        runs.write_text("")
        for row in _run_seeds(cfg, seeds, args.camera_hz, args.weights, extra, args.jobs,
                              args.max_wall_min, t0):
            rows.append(row)
            with runs.open("a") as fh:
                fh.write(json.dumps(_jsonable(row)) + "\n")
            pc = row["camera"]["perception"]
            print(f"seed {row['seed']}: saving truth {_pct(row['saving_truth'])}, camera "
                  f"{_pct(row['saving_camera'])} (ramp {_pct(row['ramp_saving_truth'])} / "
                  f"{_pct(row['ramp_saving_camera'])}); {pc['frames']} frames, camera arm "
                  f"{row['wall_s_camera_arm']:.0f} s wall; total {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr, flush=True)
    if not rows:
        print("error: no runs to summarise", file=sys.stderr)
        return 2
    s = summarise(rows)
    table = format_table(cfg, rows, s, args.camera_hz)
    (args.out / "summary.json").write_text(json.dumps(_jsonable(
        {"settings": {"camera_hz": args.camera_hz, "overrides": overrides + args.overrides,
                      "cameras": ids, "extra_camera_files": [str(f) for f in
                                                             args.extra_cameras],
                      "guidance_mode": cfg.params["guidance.mode"],
                      "warmup_s": cfg.params["sim.warmup_s"],
                      "window_s": cfg.params["sim.window_s"],
                      "drain_max_s": cfg.params["sim.drain_max_s"]},
         "summary": s, "wall_s": time.perf_counter() - t0}), indent=2))
    (args.out / "table.md").write_text(table)
    print(table)
    print(f"wrote {args.out}/runs.jsonl, summary.json, table.md in "
          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
