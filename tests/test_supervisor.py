"""The supervisor and the router with real processes on loopback: tiny `python -c` children whose
behaviour (fail, ignore SIGTERM, spawn a grandchild) is what a supervisor has to survive, and
timings shrunk so the whole file takes seconds."""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import zenoh

from rampguide import dataflow as dfmod
from rampguide.bus import loopback_config
from rampguide.supervisor import ProcessStatus, Supervisor

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 20.0

# Fails (exit 1) on its first two runs, then stays up; every start appends its time to argv[1].
FLAKY = """\
import os, sys, time
p = sys.argv[1]
n = len(open(p).read().splitlines()) if os.path.exists(p) else 0
open(p, "a").write(f"{time.time()}\\n")
if n < 2:
    print(f"failing {n}", flush=True)
    sys.exit(1)
print("steady", flush=True)
time.sleep(60)
"""

# Writes its pid, says so on SIGTERM and exits 0.
POLITE = """\
import os, signal, sys, time
def bye(*_):
    print("got SIGTERM", flush=True)
    sys.exit(0)
signal.signal(signal.SIGTERM, bye)
open(sys.argv[1], "w").write(str(os.getpid()))
print("ready", flush=True)
time.sleep(60)
"""

# Ignores SIGTERM, and so does the grandchild it starts in its process group: only SIGKILL of
# the group ends them. Writes "<pid> <grandchild pid>" to argv[1].
STUBBORN = """\
import os, signal, subprocess, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
g = subprocess.Popen([sys.executable, "-c",
                      "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                      "print('grandchild', flush=True); time.sleep(60)"])
open(sys.argv[1], "w").write(f"{os.getpid()} {g.pid}")
print("ready", flush=True)
time.sleep(60)
"""


def toml_str(s: str) -> str:
    return json.dumps(s)  # a JSON string is a TOML basic string


def flow_text(*processes: dict[str, object], extra: str = "") -> str:
    out = ['site = "t1"', extra]
    for p in processes:
        out.append("[[process]]")
        for k, v in p.items():
            if isinstance(v, list):
                out.append(f"{k} = [{', '.join(toml_str(x) for x in v)}]")
            else:
                out.append(f"{k} = {toml_str(str(v))}")
    return "\n".join(out) + "\n"


def private_bus(port: int | None = None) -> str:
    """[defaults.zenoh] on a loopback port of the test's own (main_run looks on the bus for its
    deployment before it starts anything: never the machine's rendezvous)."""
    port = port or free_port()
    return (f'[defaults.zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
            f'connect = ["tcp/127.0.0.1:{port}"]\n')


def child(name: str, code: str, *args: object, restart: str = "on-failure") -> dict[str, object]:
    return {"name": name, "run": ["{python}", "-c", code], "args": [str(a) for a in args],
            "restart": restart}


def make_flow(tmp_path: Path, *processes: dict[str, object]) -> dfmod.Dataflow:
    path = tmp_path / "flow.toml"
    path.write_text(flow_text(*processes))
    return dfmod.load(path)


def wait_for(pred: Callable[[], object], what: str, timeout_s: float = TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def gone(pid: int) -> bool:
    """Dead: no such process, or a zombie nobody has reaped yet (it runs nothing)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return True
    return state in ("Z", "X")


def kill_leftovers(pids: list[int]) -> None:
    for pid in pids:
        if not gone(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


class Running:
    """Supervisor.run() in a thread, with its result and a bounded stop."""

    def __init__(self, sup: Supervisor) -> None:
        self.sup = sup
        self.result: int | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.result = self.sup.run()

    def state(self, name: str) -> ProcessStatus:
        return next(s for s in self.sup.status() if s.name == name)

    def stop(self, timeout_s: float = TIMEOUT_S) -> int | None:
        self.sup.stop()
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "supervisor did not stop"
        return self.result


@contextmanager
def running(sup: Supervisor) -> Iterator[Running]:
    r = Running(sup)
    r.thread.start()
    try:
        yield r
    finally:
        pids = [s.pid for s in sup.status() if s.pid is not None]
        sup.stop()
        r.thread.join(TIMEOUT_S)
        kill_leftovers(pids)


def read(path: Path) -> str:
    """The file's text so far ('' before the supervisor has created it)."""
    try:
        return path.read_text()
    except FileNotFoundError:
        return ""


def output(log: Path) -> list[str]:
    """The lines the process wrote (the supervisor's own lines, which quote the command, left
    out)."""
    return [line for line in read(log).splitlines() if not line.startswith("=== ")]


def notes(log: Path) -> list[str]:
    return [line for line in log.read_text().splitlines() if line.startswith("=== ")]


# ---------------------------------------------------------------------------------------------


def test_a_failing_process_is_restarted_with_backoff_and_counted(tmp_path):
    counter = tmp_path / "starts"
    flow = make_flow(tmp_path, child("flaky", FLAKY, counter))
    sup = Supervisor(flow, tmp_path / "logs", backoff_initial_s=0.2, backoff_max_s=5.0,
                     stable_after_s=30.0, grace_s=2.0)
    with running(sup) as r:
        wait_for(lambda: r.state("flaky").restarts == 2 and r.state("flaky").state == "running"
                 and "steady" in output(tmp_path / "logs" / "flaky.log"),
                 "two restarts and a steady run")
        status = r.state("flaky")
        assert status.pid is not None and status.uptime_s is not None
        assert r.stop() == 0
    starts = [float(t) for t in counter.read_text().split()]
    assert len(starts) == 3
    assert starts[1] - starts[0] >= 0.2 and starts[2] - starts[1] >= 0.4  # doubled
    assert output(tmp_path / "logs" / "flaky.log") == ["failing 0", "failing 1", "steady"]
    lines = notes(tmp_path / "logs" / "flaky.log")
    assert any("exited with code 1" in n and "restart in 0.2 s" in n for n in lines)
    assert any("exited with code 1" in n and "restart in 0.4 s" in n for n in lines)
    assert sup.status()[0].state == "stopped" and sup.status()[0].restarts == 2


def test_backoff_is_capped_and_starts_over_after_a_stable_run(tmp_path):
    # sh, not python: its start-up is short enough that "quick" is never mistaken for stable
    quick = {"name": "quick", "run": ["sh", "-c", "exit 3"]}
    slow = {"name": "slow", "run": ["sh", "-c", "sleep 0.4; exit 3"]}
    flow = make_flow(tmp_path, quick, slow)
    sup = Supervisor(flow, tmp_path / "logs", backoff_initial_s=0.05, backoff_max_s=0.1,
                     stable_after_s=0.25)
    with running(sup) as r:
        wait_for(lambda: r.state("quick").restarts >= 3 and r.state("slow").restarts >= 3,
                 "three restarts of each")
        assert r.stop() == 0
    quick_delays = [n.rsplit("restart in ", 1)[1] for n in notes(tmp_path / "logs" / "quick.log")
                    if "restart in" in n]
    slow_delays = [n.rsplit("restart in ", 1)[1] for n in notes(tmp_path / "logs" / "slow.log")
                   if "restart in" in n]
    assert quick_delays[:3] == ["0.05 s ===", "0.1 s ===", "0.1 s ==="]
    assert slow_delays[:3] == ["0.05 s ===", "0.05 s ===", "0.05 s ==="]


def test_restart_policies_and_one_log_file_per_process(tmp_path):
    counter = tmp_path / "never-runs"
    flow = make_flow(
        tmp_path,
        child("never", "import sys; open(sys.argv[1], 'a').write('x'); print('to stdout'); "
                       "print('to stderr', file=sys.stderr); sys.exit(1)", counter,
              restart="never"),
        child("done", "print('done here')", restart="on-failure"),
        child("again", "print('again')", restart="always"),
        {"name": "missing", "run": [str(tmp_path / "no-such-program")], "restart": "never"},
    )
    sup = Supervisor(flow, tmp_path / "logs", backoff_initial_s=0.05, backoff_max_s=0.05)
    with running(sup) as r:
        wait_for(lambda: r.state("again").restarts >= 2 and r.state("never").state == "failed"
                 and r.state("done").state == "exited", "the policies to play out")
        time.sleep(0.3)  # long enough for a wrong restart of never or done to show
        never, done, missing = r.state("never"), r.state("done"), r.state("missing")
        assert (never.state, never.restarts, never.exit_code) == ("failed", 0, 1)
        assert (done.state, done.restarts, done.exit_code) == ("exited", 0, 0)
        assert (missing.state, missing.restarts, missing.exit_code) == ("failed", 0, None)
        assert r.stop() == 0
    assert counter.read_text() == "x"
    logs = tmp_path / "logs"
    assert sorted(p.name for p in logs.iterdir()) == ["again.log", "done.log", "missing.log",
                                                        "never.log"]
    assert sorted(output(logs / "never.log")) == ["to stderr", "to stdout"]
    assert output(logs / "done.log") == ["done here"]
    assert output(logs / "again.log")[:3] == ["again"] * 3
    assert "could not start missing" in read(logs / "missing.log")


def test_run_returns_when_nothing_is_left_to_run(tmp_path):
    flow = make_flow(tmp_path, child("ok", "pass", restart="never"),
                     child("bad", "import sys; sys.exit(2)", restart="never"))
    r = Running(Supervisor(flow, tmp_path / "logs"))
    r.thread.start()
    r.thread.join(TIMEOUT_S)
    assert r.result == 1  # one failed
    flow = make_flow(tmp_path, child("ok", "pass", restart="on-failure"))
    r = Running(Supervisor(flow, tmp_path / "logs2"))
    r.thread.start()
    r.thread.join(TIMEOUT_S)
    assert r.result == 0


def test_shutdown_sends_sigterm_then_kills_what_ignores_it_after_the_grace_period(tmp_path):
    flow = make_flow(tmp_path, child("polite", POLITE, tmp_path / "polite.pid"),
                     child("stubborn", STUBBORN, tmp_path / "stubborn.pid"))
    logs = tmp_path / "logs"
    sup = Supervisor(flow, logs, grace_s=0.6)
    with running(sup) as r:
        wait_for(lambda: "ready" in output(logs / "polite.log")
                 and "ready" in output(logs / "stubborn.log")
                 and "grandchild" in output(logs / "stubborn.log"), "both ready")
        pids = [int(read(tmp_path / "polite.pid")),
                *map(int, read(tmp_path / "stubborn.pid").split())]
        try:
            t0 = time.monotonic()
            assert r.stop() == 0
            took = time.monotonic() - t0
            assert 0.6 <= took < 10.0
            polite, stubborn = sup.status()
            assert (polite.state, polite.exit_code) == ("stopped", 0)
            assert (stubborn.state, stubborn.exit_code) == ("stopped", -signal.SIGKILL)
            wait_for(lambda: all(gone(p) for p in pids), "every child and grandchild gone", 5.0)
        finally:
            kill_leftovers(pids)
    assert output(logs / "polite.log") == ["ready", "got SIGTERM"]
    assert any("killed by SIGKILL (still running after the 0.6 s grace period)" in n
               for n in notes(logs / "stubborn.log"))


def test_the_supervisor_process_exits_0_on_sigint_with_every_child_gone(tmp_path):
    path = tmp_path / "flow.toml"
    path.write_text(flow_text(child("polite", POLITE, tmp_path / "polite.pid"),
                              child("stubborn", STUBBORN, tmp_path / "stubborn.pid"),
                              extra=private_bus()))
    logs = tmp_path / "logs"
    code = ("import sys; from rampguide.supervisor import main_run; "
            "sys.exit(main_run(sys.argv[1], sys.argv[2], grace_s=0.5))")
    with open(tmp_path / "supervisor.out", "wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", code, str(path), str(logs)], cwd=ROOT,
                                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    pids: list[int] = []
    try:
        wait_for(lambda: (tmp_path / "polite.pid").exists() and (tmp_path / "stubborn.pid")
                 .exists() and "ready" in output(logs / "stubborn.log")
                 and "ready" in output(logs / "polite.log"), "the children to start")
        pids = [int(read(tmp_path / "polite.pid")),
                *map(int, read(tmp_path / "stubborn.pid").split())]
        assert not any(gone(p) for p in pids)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=TIMEOUT_S) == 0
        wait_for(lambda: all(gone(p) for p in pids), "every child and grandchild gone", 5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        kill_leftovers(pids)
    sup_log = read(logs / "_supervisor.log")
    assert "polite running pid=" in sup_log and "stubborn stopped exit=-9" in sup_log
    assert (logs / "flow.toml").read_text() == path.read_text()
    assert output(logs / "polite.log") == ["ready", "got SIGTERM"]


def test_the_supervisor_refuses_a_dataflow_with_errors(tmp_path):
    flow = make_flow(tmp_path, {**child("a", "pass"), "inputs": ["guidance"]})
    try:
        Supervisor(flow, tmp_path / "logs")
    except dfmod.DataflowError as err:
        assert "input 'guidance' has no producer" in str(err)
    else:
        raise AssertionError("a dataflow with errors was accepted")
    assert not (tmp_path / "logs").exists()


# ---------------------------------------------------------------------------------------------
# The router


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_clients_exchange_a_message_through_the_router(tmp_path):
    port = free_port()
    router = subprocess.Popen(
        [sys.executable, "-m", "rampguide.router", "--listen", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
        text=True)
    lines: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(x) for x in router.stderr], daemon=True)
    reader.start()
    sessions: list[zenoh.Session] = []
    try:
        deadline = time.monotonic() + TIMEOUT_S
        ready = ""
        while "listening on" not in ready:
            ready = lines.get(timeout=max(0.01, deadline - time.monotonic()))
        assert f"tcp/127.0.0.1:{port}" in ready
        zid = ready.split("zenoh router ", 1)[1].split()[0]

        a = zenoh.open(loopback_config(None, [port], mode="client"))
        sessions.append(a)
        b = zenoh.open(loopback_config(None, [port], mode="client"))
        sessions.append(b)
        assert [str(z) for z in a.info.routers_zid()] == [zid]
        got: list[bytes] = []
        sub = b.declare_subscriber("rgtest/router/hello",
                                   lambda s: got.append(s.payload.to_bytes()))

        def delivered() -> bool:
            if not got:  # again: the subscription takes a moment to reach the other client
                a.put("rgtest/router/hello", b"hi")
            return bool(got)

        wait_for(delivered, "the message through the router", 10.0)
        assert got[0] == b"hi"
        sub.undeclare()
        for s in sessions:
            s.close()
        sessions.clear()

        router.send_signal(signal.SIGINT)
        assert router.wait(timeout=TIMEOUT_S) == 0
    finally:
        for s in sessions:
            s.close()
        if router.poll() is None:
            router.kill()
        router.wait(5)
        reader.join(5)


def test_a_deployment_already_on_the_bus_is_not_started_twice(tmp_path, caplog):
    """The same deploy file started twice on one bus would merge its twin processes: the second
    start is refused with the way out; under another deployment name it runs."""
    from rampguide import bus as busmod
    from rampguide.supervisor import main_run

    hub = free_port()
    path = tmp_path / "north.toml"
    marker = tmp_path / "ran"
    path.write_text(flow_text(child("once", f"open({str(marker)!r}, 'w').close()",
                                    restart="never"), extra=private_bus(hub)))
    first = busmod.Bus.open(busmod.loopback_config(hub, mode="router", deployment="north"),
                            "guidance", "a", "t1", heartbeat_period_s=None)
    try:
        with caplog.at_level(logging.ERROR, logger="rampguide.supervisor"):
            assert main_run(path, tmp_path / "logs1") == 2
        assert not marker.exists()
        assert ("deployment 'north' is already running on this bus (alive: t1 guidance/a)"
                in caplog.text)
        assert "--deployment NAME" in caplog.text
        assert main_run(path, tmp_path / "logs2", deployment="north-2") == 0
        assert marker.exists()
        assert main_run(path, tmp_path / "logs3", deployment="a/b") == 2
    finally:
        first.close()
