"""The closed loop started from the deploy file by the supervisor, as real processes over a real
Zenoh session on loopback; its MCAP recording then replays into a fresh guidance instance, which
must give the recorded advice (openpilot-style process replay)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
from mcap.reader import make_reader

from rampguide import bus as busmod
from rampguide import config
from schemas import topics
from schemas.messages import Guidance, decode
from services.recorder.replay import replay
from sim.runner import run_arm
from tests.procs import free_port, processes, service, wait_for

pytestmark = [pytest.mark.sumo, pytest.mark.slow]

SHORT = ["sim.warmup_s=30", "sim.window_s=60", "sim.drain_max_s=200", "sim.ramp_vph=500"]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)


def _write_dataflow(flow: dict, path: Path) -> None:
    lines = []
    for k, v in flow.items():
        if not isinstance(v, dict | list) or (isinstance(v, list) and not v
                                              or isinstance(v, list)
                                              and not isinstance(v[0], dict)):
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in flow.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            for kk, vv in v.items():
                if isinstance(vv, dict):
                    continue
                lines.append(f"{kk} = {_toml_value(vv)}")
            for kk, vv in v.items():
                if isinstance(vv, dict):
                    lines.append(f"[{k}.{kk}]")
                    lines += [f"{a} = {_toml_value(b)}" for a, b in vv.items()]
    for proc in flow["process"]:
        lines.append("[[process]]")
        lines += [f"{a} = {_toml_value(b)}" for a, b in proc.items() if not isinstance(b, dict)]
        for a, b in proc.items():
            if isinstance(b, dict):
                lines.append(f"[process.{a}]")
                lines += [f"{x} = {_toml_value(y)}" for x, y in b.items()]
    path.write_text("\n".join(lines) + "\n")


def _recorded(path: Path, topic_name: str) -> list:
    topic = topics.TOPICS[topic_name]
    out = []
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages():
            hit = topics.match(channel.topic)
            if hit is not None and hit[0].name == topic_name:
                out.append(decode(message.data, topic.type))
    return out


SETS = [a for s in SHORT for a in ("--set", s)]


def _short_flow(folder: Path, hub: int, seed: int = 1) -> Path:
    """deploy/dataflow.toml on the short run, every process on the hub at loopback port hub, the
    twin's report at folder/twin.json and the recording in folder/rec."""
    flow = tomllib.loads((config.ROOT / "deploy" / "dataflow.toml").read_text())
    flow["workdir"] = str(config.ROOT)
    # a loaded machine: the recorder writes its backlog before it finishes the file, which can
    # take longer than the deploy file's grace period (then SIGKILL leaves it unfinished)
    flow.setdefault("supervisor", {})["grace_s"] = 30.0
    folder.mkdir(parents=True, exist_ok=True)
    for proc in flow["process"]:
        proc["zenoh"] = {"listen": [f"tcp/127.0.0.1:{free_port()}"],
                         "connect": [f"tcp/127.0.0.1:{hub}"]}
        if proc["name"] == "recorder":
            proc["args"] = ["--site", "{site}", "--out", str(folder / "rec"), "--no-fsync"]
        else:
            proc["args"] = list(proc.get("args", [])) + SETS
        if proc["name"] == "twin":
            proc["args"] += ["--report", str(folder / "twin.json"), "--seed", str(seed)]
            proc["restart"] = "never"
    flow_path = folder / "flow.toml"
    _write_dataflow(flow, flow_path)
    return flow_path


def _supervise(flow_path: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rampguide.cli", "run", str(flow_path),
                             "--log-dir", str(flow_path.parent / "logs"), *extra],
                            cwd=config.ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _stop(sup: subprocess.Popen) -> str:
    if sup.poll() is None:
        sup.send_signal(signal.SIGINT)
    out, _ = sup.communicate(timeout=60)
    return out


def test_deploy_file_closed_loop_then_recorded_advice_replays_identically(tmp_path):
    hub = free_port()
    flow_path = _short_flow(tmp_path, hub)
    report = tmp_path / "twin.json"
    rec_dir = tmp_path / "rec"
    sets = SETS

    site = config.load().site.name
    deployment = tomllib.loads(flow_path.read_text())["deployment"]
    watcher = busmod.Bus.open(busmod.loopback_config(hub, mode="router", deployment=deployment),
                              "test", "watch", site, heartbeat_period_s=None,
                              announce=False)  # a watcher, not an instance of the deployment
    seen_instr = []
    watcher.subscribe("obu.instruction", lambda m, _k: seen_instr.append(m), vehicle=None)
    sup = _supervise(flow_path)
    try:
        assert wait_for(report.exists, 180), "the twin did not finish"
        time.sleep(1.5)  # let the recorder take the last cycles
    finally:
        out = _stop(sup)
        watcher.close()
    assert sup.returncode == 0, out

    import json

    res = json.loads(report.read_text())
    ref = run_arm(config.load(overrides=SHORT), 1, True)
    assert res["missed_cycles"] == 0 and res["collisions"] == 0
    assert res["advised_vehicles"] > 3 and seen_instr
    assert res["fuel_g"] == pytest.approx(ref.fuel_g, rel=1e-9)  # the loop is the evaluation

    logs = sorted(rec_dir.glob("*.mcap"))
    assert logs, f"no recording in {rec_dir}"
    recorded_guidance = [g for log in logs for g in _recorded(log, "guidance")
                         if not g.inputs_stale]
    recorded_traj = [t for log in logs for t in _recorded(log, "trajectories")]
    assert len(recorded_guidance) > 100 and len(recorded_traj) >= len(recorded_guidance)

    # Process replay: a fresh guidance instance fed the recorded trajectories.
    hub2 = free_port()
    bus = busmod.Bus.open(busmod.loopback_config(hub2, mode="router"), "replay", "test", site,
                          heartbeat_period_s=None)
    got: list[Guidance] = []
    lock = threading.Lock()

    def on_guidance(g: Guidance, _k: str) -> None:
        with lock:
            got.append(g)

    bus.subscribe("guidance", on_guidance)
    try:
        with processes(service("services.guidance.main", hub2, *sets, "--instance", "fresh")):
            assert wait_for(lambda: ("guidance", "fresh") in set(bus.alive(timeout_s=0.3)), 20)
            counters = replay(logs, bus, rate=0, topics=["trajectories"])
            assert counters["published"] == len(recorded_traj)
            assert wait_for(lambda: len([g for g in got if not g.inputs_stale])
                            >= len(recorded_guidance), 60)
    finally:
        bus.close()
    fresh = {g.cycle: g for g in got if not g.inputs_stale}
    for g in recorded_guidance:
        f = fresh[g.cycle]
        assert (f.t_ns, f.target_id) == (g.t_ns, g.target_id)
        assert f.advice == g.advice, f"cycle {g.cycle} differs"


def test_two_deployments_on_one_bus_each_keep_to_their_own(tmp_path):
    """Two closed loops of the same deploy file at once, as deployments 'one' and 'two' on one
    hub (two demos on one host): each twin's fuel is that of its own solo run, and each
    recording holds its own deployment's traffic only (one twin's sequence on each key, no
    message of the other's)."""
    hub = free_port()
    router = busmod.Bus.open(busmod.loopback_config(hub, mode="router"), "test", "hub",
                             config.load().site.name, heartbeat_period_s=None)
    runs = {name: (tmp_path / name, seed) for name, seed in (("one", 1), ("two", 2))}
    sups = {name: _supervise(_short_flow(folder, hub, seed), "--deployment", name)
            for name, (folder, seed) in runs.items()}
    outs = {}
    try:
        assert wait_for(lambda: all((f / "twin.json").exists() for f, _ in runs.values()), 180), \
            "the twins did not finish"
        time.sleep(1.5)  # let the recorders take the last cycles
    finally:
        for name, sup in sups.items():
            outs[name] = _stop(sup)
        router.close()
    import json

    for name, (folder, seed) in runs.items():
        assert sups[name].returncode == 0, outs[name]
        res = json.loads((folder / "twin.json").read_text())
        solo = run_arm(config.load(overrides=SHORT), seed, True)
        assert res["missed_cycles"] == 0 and res["fuel_g"] == pytest.approx(solo.fuel_g,
                                                                              rel=1e-9), name
        logs = sorted((folder / "rec").glob("*.mcap"))
        assert logs, name
        per_key: dict[tuple[str, str], list[int]] = {}
        for log in logs:
            with open(log, "rb") as fh:
                for _schema, channel, message in make_reader(fh).iter_messages():
                    hit = topics.match(channel.topic)
                    if hit is None or hit[0].type is None:
                        continue
                    msg = decode(message.data, hit[0].type)
                    per_key.setdefault((channel.topic, msg.source), []).append(msg.seq)
        traj = per_key[(topics.key("trajectories", site=config.load().site.name), "twin/1")]
        assert len(traj) > 100, name
        for key, seqs in per_key.items():  # one producer per key and source: never two twins'
            assert seqs == sorted(set(seqs)), f"{name}: {key} holds two sequences"


def test_an_instance_the_deploy_file_does_not_name_is_not_heard(tmp_path):
    """Under the supervisor, 'guidance/evil' sends the next cycle before the primary does,
    every cycle, consistent with its time (what would make the primary step down and move the
    gateway's cycle past the real one): the deployment's subscribers drop it (counted) and the
    loop gives its solo run."""
    hub = free_port()
    flow_path = _short_flow(tmp_path, hub)
    deployment = tomllib.loads(flow_path.read_text())["deployment"]
    site = config.load().site.name
    cycle_ns = int(config.load().params["guidance.cycle_s"] * 1e9)
    watcher = busmod.Bus.open(busmod.loopback_config(hub, mode="router", deployment=deployment),
                              "test", "watch", site, heartbeat_period_s=None, announce=False)
    evil = busmod.Bus.open(busmod.loopback_config(None, [hub], deployment=deployment),
                           "guidance", "evil", site, heartbeat_period_s=None, announce=False)
    beats: dict[str, dict[str, int]] = {}
    watcher.subscribe("health", lambda m, _k: beats.__setitem__(m.service, m.counters),
                      service=None, instance=None)
    forged = []

    def forge(g: Guidance, _k: str) -> None:
        if g.source == "guidance/a" and not g.inputs_stale:
            nxt = g.cycle + 1
            forged.append(evil.publish("guidance", Guidance(
                t_ns=nxt * cycle_ns, site=site, cycle=nxt, target_id=None, advice=[],
                inputs_stale=False)))

    watcher.subscribe("guidance", forge)
    sup = _supervise(flow_path)
    try:
        assert wait_for((tmp_path / "twin.json").exists, 180), "the twin did not finish"
        assert wait_for(lambda: beats.get("guidance", {}).get("unauthorised.guidance", 0) > 10
                        and beats.get("rsu_gateway", {}).get("unauthorised.guidance", 0) > 10,
                        10), beats
    finally:
        out = _stop(sup)
        evil.close()
        watcher.close()
    assert sup.returncode == 0, out
    import json

    res = json.loads((tmp_path / "twin.json").read_text())
    solo = run_arm(config.load(overrides=SHORT), 1, True)
    assert len(forged) > 50
    assert res["missed_cycles"] == 0 and res["fuel_g"] == pytest.approx(solo.fuel_g, rel=1e-9)
