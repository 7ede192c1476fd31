"""Hot-swap of the guidance service, as real processes on loopback: a planned swap misses no
cycle and doubles none; a kill -9 of the primary is covered within a second; a hung primary
(SIGSTOP) is replaced and steps down when it comes back."""

from __future__ import annotations

import signal
import threading
import time

import pytest

from rampguide import bus as busmod
from rampguide import config
from schemas.messages import Guidance, Trajectories, Trajectory
from tests.procs import free_port, output, processes, service, wait_for

CYCLE_S = 0.2
SETS = ["--set", f"guidance.cycle_s={CYCLE_S}"]
SITE = config.load().site


class Feeder:
    """Publishes a small scene every cycle and records every Guidance (cycle -> sources)."""

    def __init__(self, hub: int, deployment: str = "") -> None:
        # The hub routes (router mode): delivery between the services does not depend on their
        # gossip mesh forming, which under heavy load can take longer than a test waits.
        self.bus = busmod.Bus.open(busmod.loopback_config(hub, mode="router",
                                                          deployment=deployment),
                                   "twin", "feeder",
                                   SITE.name,
                                   heartbeat_period_s=None)
        self.seen: dict[int, list[tuple[str, float]]] = {}
        self.lock = threading.Lock()
        self.bus.subscribe("guidance", self.on_guidance)
        self.stop = threading.Event()
        self.cycle_ns = int(CYCLE_S * 1e9)
        self.thread = threading.Thread(target=self.run, daemon=True)

    def on_guidance(self, g: Guidance, _key: str) -> None:
        with self.lock:
            self.seen.setdefault(g.cycle, []).append((g.source, time.monotonic()))

    def run(self) -> None:
        base = time.time_ns() // self.cycle_ns * self.cycle_ns
        k = 0
        t0 = time.monotonic()
        while not self.stop.is_set():
            k += 1
            traj = [Trajectory(vehicle_id="ramp1", part="r2", distance_m=(k % 20) * 4.0, lane=0,
                               speed_mps=15.0, accel_mps2=0.0, length_m=5.0, equipped=True,
                               pos_std_m=0.0, speed_std_mps=0.0),
                    Trajectory(vehicle_id="main1", part="mainline",
                               distance_m=SITE.upstream_length_m - 30 + (k % 20) * 4.0,
                               lane=0, speed_mps=25.0, accel_mps2=0.0, length_m=5.0,
                               equipped=False, pos_std_m=0.0, speed_std_mps=0.0)]
            self.bus.publish("trajectories", Trajectories(t_ns=base + k * self.cycle_ns,
                                                          site=SITE.name, trajectories=traj))
            delay = t0 + k * CYCLE_S - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def cycles(self) -> dict[int, list[str]]:
        with self.lock:
            return {c: [s for s, _ in v] for c, v in self.seen.items()}

    def published_by(self, instance: str) -> int:
        return sum(1 for v in self.cycles().values() for s in v if s == f"guidance/{instance}")

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.bus.close()


@pytest.fixture
def hub():
    port = free_port()
    feeder = Feeder(port)
    feeder.thread.start()
    yield port, feeder
    feeder.close()


def _no_doubles(cycles: dict[int, list[str]]) -> None:
    doubles = {c: s for c, s in cycles.items() if len(s) > 1}
    assert not doubles, f"cycles advised twice: {doubles}"


def test_planned_swap_misses_no_cycle_and_doubles_none(hub):
    port, feeder = hub
    a = service("services.guidance.main", port, *SETS, "--instance", "a")
    with processes(a):
        assert wait_for(lambda: feeder.published_by("a") >= 5, 20)
        b = service("services.guidance.main", port, *SETS, "--instance", "b", "--take-over")
        with processes(b):
            assert wait_for(lambda: feeder.published_by("b") >= 10, 20), feeder.cycles()
            cycles = feeder.cycles()
    _no_doubles(cycles)
    first_b = min(c for c, s in cycles.items() if s == ["guidance/b"])
    span = range(min(cycles), max(cycles) + 1)
    missing = [c for c in span if c not in cycles]
    assert not missing, f"cycles missed around the swap at {first_b}: {missing}"
    assert all(s == ["guidance/a"] for c, s in cycles.items() if c < first_b)
    assert all(s == ["guidance/b"] for c, s in cycles.items() if c >= first_b)


def test_kill_9_of_the_primary_is_covered_within_one_second(hub):
    port, feeder = hub
    a = service("services.guidance.main", port, *SETS, "--instance", "a")
    b = service("services.guidance.main", port, *SETS, "--instance", "b", "--standby")
    with processes(a, b):
        assert wait_for(lambda: feeder.published_by("a") >= 5, 20), output(a) + output(b)
        assert feeder.published_by("b") == 0
        a.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        assert wait_for(lambda: feeder.published_by("b") >= 5, 20)
    with feeder.lock:
        last_a = max(t for v in feeder.seen.values() for s, t in v if s == "guidance/a")
        first_b = min(t for v in feeder.seen.values() for s, t in v if s == "guidance/b")
    _no_doubles(feeder.cycles())
    assert first_b - t_kill < 1.0
    assert first_b - last_a < 1.0 + CYCLE_S


def test_hung_primary_is_replaced_and_steps_down_when_it_returns(hub):
    port, feeder = hub
    a = service("services.guidance.main", port, *SETS, "--instance", "a")
    b = service("services.guidance.main", port, *SETS, "--instance", "b", "--standby")
    with processes(a, b):
        assert wait_for(lambda: feeder.published_by("a") >= 5, 20)
        a.send_signal(signal.SIGSTOP)
        try:
            assert wait_for(lambda: feeder.published_by("b") >= 5, 20), feeder.cycles()
        finally:
            a.send_signal(signal.SIGCONT)
        n_a = feeder.published_by("a")
        n_b = feeder.published_by("b")
        assert wait_for(lambda: feeder.published_by("b") >= n_b + 10, 20)
        assert feeder.published_by("a") == n_a  # a came back as a standby
    _no_doubles(feeder.cycles())


def test_operator_swap_command_hands_over_to_the_standby(hub):
    import subprocess
    import sys

    port, feeder = hub
    a = service("services.guidance.main", port, *SETS, "--instance", "a")
    b = service("services.guidance.main", port, *SETS, "--instance", "b", "--standby")
    with processes(a, b):
        assert wait_for(lambda: feeder.published_by("a") >= 5, 20)
        res = subprocess.run([sys.executable, "-m", "rampguide.cli", "swap", "guidance",
                              "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect",
                              f"tcp/127.0.0.1:{port}"], cwd=config.ROOT, capture_output=True,
                             text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        assert "asked guidance to hand over" in res.stdout
        assert wait_for(lambda: feeder.published_by("b") >= 5, 20), feeder.cycles()
        cycles = feeder.cycles()
    _no_doubles(cycles)
    first_b = min(c for c, s in cycles.items() if s == ["guidance/b"])
    assert not [c for c in range(min(cycles), max(cycles) + 1) if c not in cycles]
    assert all(s == ["guidance/a"] for c, s in cycles.items() if c < first_b)


def test_kill_9_of_the_only_instance_is_restarted_by_the_supervisor(tmp_path):
    """No standby: the supervisor restarts a killed guidance and advice is back within
    seconds (backoff 0.5 s, then the process's start-up), with no cycle advised twice."""
    import os

    from rampguide import dataflow as dfmod
    from rampguide.supervisor import Supervisor

    port = free_port()
    feeder = Feeder(port, deployment="flow")  # the deployment of flow.toml
    feeder.thread.start()
    flow_path = tmp_path / "flow.toml"
    flow_path.write_text(
        f'site = "{SITE.name}"\nworkdir = "{config.ROOT}"\nexternal_inputs = ["trajectories"]\n'
        f'[defaults.zenoh]\nconnect = ["tcp/127.0.0.1:{port}"]\n'
        f'listen = ["tcp/127.0.0.1:{free_port()}"]\n'
        '[[process]]\nname = "guidance"\nrun = ["{python}", "-m", "services.guidance.main"]\n'
        f'args = {SETS!r}\n'.replace("'", '"')
        + 'inputs = ["trajectories", "guidance", "control"]\noutputs = ["guidance", "control"]\n')
    flow = dfmod.load(flow_path)
    sup = Supervisor(flow, tmp_path / "logs", backoff_initial_s=0.5, grace_s=2.0)
    runner = threading.Thread(target=sup.run, daemon=True)
    runner.start()
    try:
        assert wait_for(lambda: feeder.published_by("a") >= 5, 30)
        pid = sup.status()[0].pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        n = feeder.published_by("a")
        assert wait_for(lambda: sup.status()[0].restarts >= 1, 10)
        assert wait_for(lambda: feeder.published_by("a") >= n + 5, 30)
        with feeder.lock:
            back = min(t for v in feeder.seen.values() for s, t in v if t > t_kill)
    finally:
        sup.stop()
        runner.join(timeout=30)
        feeder.close()
    _no_doubles(feeder.cycles())
    assert back - t_kill < 6.0
