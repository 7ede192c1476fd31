"""Real service processes on loopback for tests: free ports, start, stop, bounded waits.

Each test's own bus session is the hub every service process connects to, opened in router
mode, so that messages between two services are forwarded by the hub whether or not their
direct (gossip) link has formed yet: under a loaded machine that can take longer than a test
should wait."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager

from rampguide import config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service(module: str, hub: int, *args: str) -> subprocess.Popen:
    """Start `python -m module` on loopback, connected to the hub. Its output goes to a
    temporary file, never a pipe: nobody drains a pipe while the test runs, and a process whose
    pipe is full blocks on its next log line (output(p) reads the file)."""
    port = free_port()
    cmd = [sys.executable, "-m", module, "--listen", f"tcp/127.0.0.1:{port}",
           "--connect", f"tcp/127.0.0.1:{hub}", *args]
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(cmd, cwd=config.ROOT, stdout=log, stderr=subprocess.STDOUT,
                            text=True)
    proc.log_file = log  # type: ignore[attr-defined]
    return proc


def output(proc: subprocess.Popen) -> str:
    """What a process started by service() has written so far."""
    log = proc.log_file  # type: ignore[attr-defined]
    log.flush()
    log.seek(0)
    return log.read()


@contextmanager
def processes(*procs: subprocess.Popen):
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def expect(pred: Callable[[], object], timeout_s: float = 5.0,
           poke: Callable[[], object] | None = None, what: str = "condition") -> None:
    """Poll pred until true or fail the test; poke (e.g. publish again) between polls, since a
    subscription needs a moment to reach the other session."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        if poke is not None:
            poke()
        time.sleep(0.02)


class Inbox:
    """A thread-safe bus callback that records the (message, key) pairs it receives."""

    def __init__(self) -> None:
        self.items: list[tuple[object, str]] = []
        self._lock = threading.Lock()

    def __call__(self, msg: object, key: str) -> None:
        with self._lock:
            self.items.append((msg, key))

    def snapshot(self) -> list[tuple[object, str]]:
        with self._lock:
            return list(self.items)
