"""`rampguide demo`, part 1: the live system in closed loop on this machine.

Starts deploy/dataflow.toml under the supervisor (twin, guidance, RSU gateway, recorder, meeting
over the embedded loopback default: no router), prints a live summary from the bus while the
twin drives, then compares the closed-loop guided arm with the baseline arm of the same seed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from rampguide import bus as busmod
from rampguide import config
from schemas.messages import Guidance, ObuInstruction, SimClock, Trajectories

DATAFLOW = config.ROOT / "deploy" / "dataflow.toml"


def _report(deployment: str) -> Path:
    """Where deploy/dataflow.toml's twin writes its report in this deployment."""
    return config.ROOT / "out" / deployment / "twin-report.json"


class _Watch:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.sim_time_s = 0.0
        self.vehicles = 0
        self.cycles = 0
        self.advised: set[str] = set()
        self.instructions = 0
        self.traj_rx: dict[int, float] = {}
        self.latency_ms: list[float] = []

    def on_clock(self, m: SimClock, _k: str) -> None:
        with self.lock:
            self.sim_time_s = m.sim_time_s

    def on_traj(self, m: Trajectories, _k: str) -> None:
        with self.lock:
            self.vehicles = len(m.trajectories)
            self.traj_rx[m.t_ns] = time.perf_counter()

    def on_guidance(self, g: Guidance, _k: str) -> None:
        now = time.perf_counter()
        with self.lock:
            self.cycles += 1
            t0 = self.traj_rx.pop(g.t_ns, None)
            if t0 is not None:
                self.latency_ms.append(1000 * (now - t0))

    def on_instruction(self, m: ObuInstruction, _k: str) -> None:
        with self.lock:
            self.instructions += 1
            if not m.withdraw:
                self.advised.add(m.vehicle_id)

    def line(self) -> str:
        with self.lock:
            lat = np.percentile(self.latency_ms, [50, 99]) if self.latency_ms else (0, 0)
            return (f"  sim {self.sim_time_s:6.0f} s | {self.vehicles:3d} vehicles on site | "
                    f"{self.cycles:4d} guidance cycles | {len(self.advised):3d} vehicles advised "
                    f"| {self.instructions:5d} OBU instructions | trajectories -> guidance "
                    f"p50 {lat[0]:.1f} ms, p99 {lat[1]:.1f} ms")


def run_closed_loop(out_dir: Path, timeout_s: float = 600.0) -> dict[str, Any] | None:
    print(f"Part 1: the live system in closed loop ({DATAFLOW.relative_to(config.ROOT)}: "
          "twin -> guidance -> RSU gateway -> twin, recorded to MCAP)", flush=True)
    # A deployment of its own: another demo (or the site's system) on this host is not joined.
    deployment = f"demo-{os.getpid()}"
    report = _report(deployment)
    report.unlink(missing_ok=True)
    log_dir = out_dir / "logs"
    watch = _Watch()
    site = config.load().site.name
    bus = busmod.Bus.open(busmod.zenoh_config({"deployment": deployment}), "demo", "watch",
                          site, heartbeat_period_s=None, announce=False)  # watches only
    for topic, cb, extra in (("sim.clock", watch.on_clock, {}),
                             ("trajectories", watch.on_traj, {}),
                             ("guidance", watch.on_guidance, {}),
                             ("obu.instruction", watch.on_instruction, {"vehicle": None})):
        bus.subscribe(topic, cb, **extra)
    print(f"  deployment '{deployment}' on the loopback bus", flush=True)
    sup = subprocess.Popen([sys.executable, "-m", "rampguide.cli", "run", str(DATAFLOW),
                            "--log-dir", str(log_dir), "--deployment", deployment],
                           cwd=config.ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    t0 = time.monotonic()
    try:
        while not report.exists():
            if sup.poll() is not None:
                print(f"  the supervisor stopped early (exit {sup.returncode}); logs in "
                      f"{log_dir}", flush=True)
                return None
            if time.monotonic() - t0 > timeout_s:
                print(f"  no result after {timeout_s:.0f} s; logs in {log_dir}", flush=True)
                return None
            time.sleep(2.0)
            print(watch.line(), flush=True)
        time.sleep(1.0)  # the recorder takes the last cycles
    finally:
        if sup.poll() is None:
            sup.send_signal(signal.SIGINT)
            try:
                sup.wait(timeout=30)
            except subprocess.TimeoutExpired:
                sup.kill()
        bus.close()
    print(watch.line(), flush=True)
    res = json.loads(report.read_text())
    recordings = sorted((config.ROOT / "out" / "recordings" / deployment).glob("*.mcap"),
                        key=lambda p: p.stat().st_mtime)
    res["recording"] = str(recordings[-1]) if recordings else None
    res["log_dir"] = str(log_dir)
    return res


def report_closed_loop(res: dict[str, Any], cfg: config.Config) -> None:
    from sim.runner import run_arm

    base = run_arm(cfg, 1, False)
    saving = 1.0 - res["fuel_g"] / base.fuel_g
    print(f"\n  closed loop, seed 1, mode '{cfg.params['guidance.mode']}': fleet fuel "
          f"{res['fuel_g'] / res['set_size']:.1f} g/veh guided against "
          f"{base.fuel_g / base.set_size:.1f} g/veh baseline: saving {saving:+.1%}; "
          f"{res['advised_vehicles']} vehicles advised, {res['collisions']} collisions, "
          f"{res['missed_cycles']} cycles without advice in time")
    print("  (one seed, and equal to the in-process guided arm of that seed; part 2 shows the "
          "spread over seeds)")
    print(f"  MCAP log of the run: {res['recording']}  (rampguide log info FILE; "
          f"rampguide replay FILE)")
    print(f"  service logs: {res['log_dir']}\n")
