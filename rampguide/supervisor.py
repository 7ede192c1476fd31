"""Start the processes of a deploy file and keep them running: the launcher of the live system.

It starts only what the deploy file (rampguide/dataflow.py) declares, so what runs on a site is
what the reviewed file says. Each process is a real subprocess in a process group of its own:
Ctrl-C in the terminal reaches the supervisor alone, which then stops the children in order
(SIGTERM to each group, the grace period, then SIGKILL), instead of every process getting the
signal at once and the supervisor restarting the ones that die of it. A group also takes a
process's own children with it when it ends.

A process that ends is restarted according to its policy (always, on-failure, never) after a
delay that doubles with every quick failure, from backoff_initial_s up to backoff_max_s, and
starts over once the process has stayed up for stable_after_s: a crash loop costs a few restarts
a minute, not a hundred a second, and a service that crashes once a day comes back at once.

Each process writes stdout and stderr to `<log_dir>/<name>.log`, appended across restarts, with
a line from the supervisor before each start and after each exit. The supervisor logs a compact
status line to its logger at start and on every change.

The supervisor polls its children (every poll_s) rather than reacting to SIGCHLD: the loop is
then plain sequential code, and a signal handler does nothing but set a flag (taking a lock, or
logging, in a handler can deadlock the thread it interrupted).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import logging
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import zenoh

from rampguide import bus as busmod
from rampguide import dataflow as dfmod
from rampguide.dataflow import Dataflow, DataflowError, Process
from schemas import topics

__all__ = ["ProcessStatus", "Supervisor", "main_run", "main_validate"]

log = logging.getLogger("rampguide.supervisor")

# Process states. running: up; backoff: ended, restart scheduled; exited/failed: ended with
# 0/non-zero (or could not start) and not restarted; stopping/stopped: at shutdown.
RUNNING, BACKOFF, EXITED, FAILED, STOPPING, STOPPED = (
    "running", "backoff", "exited", "failed", "stopping", "stopped")
_ENDED = (EXITED, FAILED, STOPPED)


@dataclasses.dataclass(frozen=True)
class ProcessStatus:
    name: str
    pid: int | None
    state: str
    restarts: int
    uptime_s: float | None
    exit_code: int | None  # of the last exit; negative: killed by that signal


class _Child:
    """The supervisor's record of one process."""

    def __init__(self, process: Process, backoff_s: float) -> None:
        self.process = process
        self.popen: subprocess.Popen[bytes] | None = None
        self.state = BACKOFF
        self.starts = 0
        self.started_at = 0.0
        self.next_start_at = 0.0
        self.backoff_s = backoff_s
        self.exit_code: int | None = None

    @property
    def restarts(self) -> int:
        return max(0, self.starts - 1)


class Supervisor:
    """Runs a validated dataflow until it is stopped or nothing is left to run.

    grace_s, backoff_initial_s, backoff_max_s, stable_after_s: None takes the deploy file's
    [supervisor] value. Thread-safe: status() and stop() may be called from any thread while
    run() blocks in another."""

    def __init__(self, flow: Dataflow, log_dir: Path | str, *, grace_s: float | None = None,
                 backoff_initial_s: float | None = None, backoff_max_s: float | None = None,
                 stable_after_s: float | None = None, poll_s: float = 0.05) -> None:
        errors = [p for p in dfmod.validate(flow) if p.severity == "error"]
        if errors:
            raise DataflowError(errors)
        opts = flow.supervisor
        self.flow = flow
        self.log_dir = Path(log_dir)
        self.grace_s = opts.grace_s if grace_s is None else grace_s
        self.backoff_initial_s = (opts.backoff_initial_s if backoff_initial_s is None
                                  else backoff_initial_s)
        self.backoff_max_s = opts.backoff_max_s if backoff_max_s is None else backoff_max_s
        self.stable_after_s = opts.stable_after_s if stable_after_s is None else stable_after_s
        self.poll_s = poll_s
        self._children = [_Child(p, self.backoff_initial_s) for p in flow.processes]
        self._lock = threading.Lock()
        self._stop_requested = False   # set by stop() or the first signal
        self._kill_requested = False   # set by a second signal: skip the grace period
        self._last_line = ""

    # -- control ---------------------------------------------------------------------------

    def stop(self) -> None:
        """Ask run() to shut down (safe from any thread and from a signal handler)."""
        if self._stop_requested:
            self._kill_requested = True
        self._stop_requested = True

    def status(self) -> list[ProcessStatus]:
        now = time.monotonic()
        with self._lock:
            return [ProcessStatus(
                c.process.name,
                c.popen.pid if c.popen is not None and c.state in (RUNNING, STOPPING) else None,
                c.state, c.restarts,
                now - c.started_at if c.state in (RUNNING, STOPPING) else None,
                c.exit_code) for c in self._children]

    def run(self) -> int:
        """Start everything and supervise until stopped (0) or until every process has ended
        for good (0 if all exited with 0, else 1). In the main thread, SIGINT, SIGTERM and
        SIGHUP stop it; a second one skips the grace period."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with self._signals():
            log.info("starting %d process(es) of %s (site %s), logs in %s",
                     len(self._children), self.flow.file, self.flow.site, self.log_dir)
            try:
                for c in self._children:
                    self._start(c)
                self._report()
                while not self._stop_requested:
                    now = time.monotonic()
                    changed = self._reap(now) | self._restart_due(now)
                    if changed:
                        self._report()
                    if all(c.state in _ENDED for c in self._children):
                        failed = [c.process.name for c in self._children if c.state == FAILED]
                        log.info("nothing left to run%s",
                                 f"; failed: {', '.join(failed)}" if failed else "")
                        return 1 if failed else 0
                    time.sleep(self._sleep_s(now))
            finally:
                self._shutdown()
        return 0

    # -- internals -------------------------------------------------------------------------

    @contextmanager
    def _signals(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        wanted = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        previous = {s: signal.signal(s, lambda *_: self.stop()) for s in wanted}
        try:
            yield
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _log_path(self, c: _Child) -> Path:
        return self.log_dir / f"{c.process.name}.log"

    def _note(self, c: _Child, text: str) -> None:
        """A supervisor line in the process's log file, between its own output: one line
        (newlines escaped), so that it cannot be mistaken for the process's own output."""
        stamp = datetime.datetime.now().isoformat(timespec="milliseconds")
        text = text.replace("\\", "\\\\").replace("\n", "\\n")
        with open(self._log_path(c), "ab") as f:
            f.write(f"=== {stamp} supervisor: {text} ===\n".encode())

    def _start(self, c: _Child) -> None:
        p = c.process
        cmd = self.flow.command(p)
        with self._lock:
            c.starts += 1
            c.exit_code = None
        self._note(c, f"start {c.starts} of {p.name}: {shlex.join(cmd)}")
        try:
            with open(self._log_path(c), "ab") as out:
                popen = subprocess.Popen(
                    cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                    cwd=self.flow.workdir, env=self.flow.environment(p), process_group=0)
        except OSError as err:
            self._note(c, f"could not start {p.name}: {err}")
            log.error("could not start %s: %s", p.name, err)
            with self._lock:
                c.popen, c.exit_code = None, None
            self._ended(c, time.monotonic(), failed=True)
            return
        with self._lock:
            c.popen = popen
            c.state = RUNNING
            c.started_at = time.monotonic()

    def _reap(self, now: float) -> bool:
        changed = False
        for c in self._children:
            if c.state != RUNNING or c.popen is None or c.popen.poll() is None:
                continue
            changed = True
            code = c.popen.returncode
            _kill_group(c.popen.pid, signal.SIGKILL)  # whatever it left behind in its group
            uptime = now - c.started_at
            with self._lock:
                c.exit_code = code
            self._ended(c, now, failed=code != 0, uptime_s=uptime)
        return changed

    def _ended(self, c: _Child, now: float, *, failed: bool, uptime_s: float = 0.0) -> None:
        """Decide what happens to a process that ended (or never started)."""
        p = c.process
        restart = p.restart == "always" or (p.restart == "on-failure" and failed)
        if uptime_s >= self.stable_after_s:
            c.backoff_s = self.backoff_initial_s
        how = _exit_text(c.exit_code) if c.exit_code is not None else "failed to start"
        if restart:
            delay = c.backoff_s
            c.backoff_s = min(self.backoff_max_s, 2 * c.backoff_s)
            with self._lock:
                c.state = BACKOFF
                c.next_start_at = now + delay
            after = f"restart in {delay:g} s"
        else:
            with self._lock:
                c.state = FAILED if failed else EXITED
            after = f"not restarted (restart = {p.restart})"
        self._note(c, f"{p.name} {how} after {uptime_s:.2f} s; {after}")
        (log.warning if failed else log.info)("%s %s after %.2f s; %s", p.name, how, uptime_s,
                                              after)

    def _restart_due(self, now: float) -> bool:
        changed = False
        for c in self._children:
            if c.state == BACKOFF and now >= c.next_start_at and not self._stop_requested:
                self._start(c)
                changed = True
        return changed

    def _sleep_s(self, now: float) -> float:
        due = [c.next_start_at - now for c in self._children if c.state == BACKOFF]
        return max(0.001, min([self.poll_s, *due]))

    def _report(self) -> None:
        line = " | ".join(_status_text(s) for s in self.status())
        if line != self._last_line:
            self._last_line = line
            log.info("%s", line)

    def _shutdown(self) -> None:
        """SIGTERM to every running group, SIGKILL to what is left after the grace period."""
        running = [c for c in self._children if c.state == RUNNING and c.popen is not None]
        with self._lock:
            for c in self._children:
                if c.state == BACKOFF:
                    c.state = STOPPED
                elif c.state == RUNNING:
                    c.state = STOPPING
        if not running:
            self._report()
            return
        log.info("stopping %s (grace %g s)", ", ".join(c.process.name for c in running),
                 self.grace_s)
        for c in running:
            assert c.popen is not None
            if c.popen.poll() is None:
                _kill_group(c.popen.pid, signal.SIGTERM)
        self._report()
        deadline = time.monotonic() + self.grace_s
        left = running
        while left and time.monotonic() < deadline and not self._kill_requested:
            time.sleep(min(self.poll_s, max(0.0, deadline - time.monotonic())))
            left = [c for c in left if c.popen is not None and c.popen.poll() is None]
        for c in running:
            assert c.popen is not None
            killed = c.popen.poll() is None
            if killed:
                log.warning("%s did not stop within %g s: SIGKILL", c.process.name,
                            self.grace_s)
            # Also when the leader is gone: children it left in its group go with it.
            _kill_group(c.popen.pid, signal.SIGKILL)
            try:
                code = c.popen.wait(timeout=10.0)
            except subprocess.TimeoutExpired:  # unkillable (D state): leave it, say so
                log.error("%s (pid %d) survived SIGKILL", c.process.name, c.popen.pid)
                continue
            with self._lock:
                c.exit_code = code
                c.state = STOPPED
            self._note(c, f"{c.process.name} stopped: {_exit_text(code)}"
                          + (f" (still running after the {self.grace_s:g} s grace period)"
                             if killed else ""))
        self._report()


def _kill_group(pgid: int, sig: signal.Signals) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass  # the group is empty already


def _exit_text(code: int | None) -> str:
    if code is None:
        return "running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


def _status_text(s: ProcessStatus) -> str:
    parts = [s.name, s.state]
    if s.pid is not None:
        parts.append(f"pid={s.pid}")
    if s.state in (EXITED, FAILED, STOPPED, BACKOFF) and s.exit_code is not None:
        parts.append(f"exit={s.exit_code}")
    if s.restarts:
        parts.append(f"restarts={s.restarts}")
    return " ".join(parts)


# ---------------------------------------------------------------------------------------------
# Command-line entry points (wired into rampguide/cli.py as `rampguide run` and `validate`)


def main_validate(path: Path | str, *, check_modules: bool = False) -> int:
    """Print the problems of a deploy file (stderr) or a summary of its wiring (stdout);
    0 if it has no errors (warnings allowed), 2 if it has any."""
    problems = dfmod.check(path, modules=check_modules)
    for p in problems:
        print(p, file=sys.stderr)
    errors = sum(p.severity == "error" for p in problems)
    if errors:
        print(f"{path}: {errors} error(s), {len(problems) - errors} warning(s)",
              file=sys.stderr)
        return 2
    flow = dfmod.load(path)
    print(f"{path}: valid: site '{flow.site}', {len(flow.processes)} process(es), "
          f"{len(problems)} warning(s)")
    width = max(len(p.name) for p in flow.processes)
    for p in flow.processes:
        ins = ", ".join(e.name for e in p.inputs) or "-"
        outs = ", ".join(e.name for e in p.outputs) or "-"
        print(f"  {p.name:<{width}}  in: {ins}  out: {outs}")
    return 0


def alive_in(flow: Dataflow, *, attempts: int = 3) -> list[str]:
    """The instances alive in the flow's deployment on the bus its first process joins
    ("site service/instance"), from their liveliness tokens: a short-lived session of its own."""
    ap = argparse.ArgumentParser()
    busmod.add_zenoh_args(ap)
    args = ap.parse_args([*flow.processes[0].zenoh.args(), "--deployment", flow.deployment])
    try:
        session = busmod.open_session(busmod.zenoh_config(args))
    except (ValueError, zenoh.ZError) as err:
        # Nothing to look on yet (a client whose router is not up): the processes retry.
        log.warning("could not look for deployment '%s' on its bus before starting: %s",
                    flow.deployment, str(err).split(" at ")[0])
        return []
    found: set[str] = set()
    try:
        for k in range(attempts):  # the mesh forms over gossip: look again a moment later
            for reply in session.liveliness().get(topics.wildcard("alive"), timeout=0.5):
                hit = topics.match(str(reply.ok.key_expr)) if reply.ok is not None else None
                if hit is not None and hit[0].name == "alive":
                    f = hit[1]
                    found.add(f"{f['site']} {f['service']}/{f['instance']}")
            if found or k == attempts - 1:
                break
            time.sleep(0.3)
    finally:
        session.close()
    return sorted(found)


def main_run(path: Path | str, log_dir: Path | str | None = None, *,
             check_modules: bool = False, grace_s: float | None = None,
             backoff_initial_s: float | None = None, backoff_max_s: float | None = None,
             stable_after_s: float | None = None, deployment: str | None = None) -> int:
    """Validate, then supervise until Ctrl-C/SIGTERM (0) or until every process has ended
    (0, or 1 if one failed); 2 if the file has errors, or if its deployment (the file's, or
    `deployment`) already has live instances on the bus: the same deployment twice would
    merge.

    log_dir None: out/logs/<deployment>-<YYYYmmdd-HHMMSS> under the dataflow's workdir. A copy
    of the deploy file and the supervisor's own log (_supervisor.log) go there too, so a run's
    logs say what was run."""
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
    problems = dfmod.check(path, modules=check_modules)
    for p in problems:
        (log.error if p.severity == "error" else log.warning)("%s", p)
    if any(p.severity == "error" for p in problems):
        return 2
    flow = dfmod.load(path)
    if deployment is not None:
        try:
            flow = flow.with_deployment(deployment)
        except ValueError as err:
            log.error("%s: --deployment: %s", path, err)
            return 2
    running = alive_in(flow)
    if running:
        log.error("%s: deployment '%s' is already running on this bus (alive: %s); stop it, "
                  "or start this one as another: rampguide run %s --deployment NAME", path,
                  flow.deployment, ", ".join(running), path)
        return 2
    log.info("deployment '%s' of %s: reach it with --deployment %s (or $%s)",
             flow.deployment, path, flow.deployment, busmod.DEPLOYMENT_ENV)
    if log_dir is None:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        log_dir = flow.workdir / "out" / "logs" / f"{flow.deployment}-{stamp}"
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    (log_dir / Path(path).name).write_text(flow.text, encoding="utf-8")
    handler = logging.FileHandler(log_dir / "_supervisor.log", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    if log.getEffectiveLevel() > logging.INFO:
        log.setLevel(logging.INFO)
    try:
        sup = Supervisor(flow, log_dir, grace_s=grace_s, backoff_initial_s=backoff_initial_s,
                         backoff_max_s=backoff_max_s, stable_after_s=stable_after_s)
        return sup.run()
    finally:
        log.removeHandler(handler)
        handler.close()
