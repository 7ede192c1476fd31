"""Careless input at the command line, as real processes: each case ends in one clear line and
the right exit status, never a traceback. (Hostile input on the bus: tests/test_closed_loop.py,
tests/test_bus.py, tests/test_timegate.py; deployments: tests/test_deploy_loop.py.)"""

from __future__ import annotations

import subprocess
import sys

from rampguide import config
from schemas.messages import SimClock, encode
from services.recorder.core import LogWriter
from tests.procs import free_port

ROOT = config.ROOT
S = 1_000_000_000


def _rampguide(*args: str, timeout_s: float = 120.0, **kw: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rampguide.cli", *args], cwd=ROOT,
                          timeout=timeout_s, text=True, **kw)  # type: ignore[call-overload]


def test_output_into_a_pipe_that_closes_early_ends_quietly():
    # `rampguide validate FILE | head -0`: the reader is gone before the first line.
    proc = subprocess.Popen([sys.executable, "-m", "rampguide.cli", "validate",
                             str(ROOT / "deploy" / "dataflow.toml")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 0
    assert "Traceback" not in err and "BrokenPipe" not in err, err


def test_replaying_a_recording_cut_before_its_first_message_says_so(tmp_path):
    w = LogWriter(tmp_path / "rec")
    w.write("rampguide/s1/sim/clock", encode(SimClock(t_ns=S, seq=1, source="sim/1",
                                                      sim_time_s=1.0, real_time_factor=1.0)),
            S)
    w.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(w.files[0].read_bytes()[:100])
    res = _rampguide("replay", str(cut), "--listen", f"tcp/127.0.0.1:{free_port()}",
                     capture_output=True)
    assert res.returncode == 2
    assert f"{cut}: no message could be read: the file ends inside" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_perception_on_a_folder_of_unreadable_pictures_fails(tmp_path):
    for name in ("a.jpg", "b.png"):
        (tmp_path / name).write_bytes(b"not a picture")
    res = _rampguide("perception", "--source", str(tmp_path), "--listen",
                     f"tcp/127.0.0.1:{free_port()}", capture_output=True)
    assert res.returncode == 1, res.stderr[-2000:]
    assert f"no frame of {tmp_path} could be read (2 unreadable" in res.stderr
    assert "Traceback" not in res.stderr
