"""The recorder, its log tools and replay: real MCAP files, real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import msgspec
import pytest
from mcap.reader import make_reader

from rampguide.bus import Bus, loopback_config
from schemas import messages as m
from schemas import topics
from services.recorder import logtools, replay
from services.recorder.core import LogWriter, schema_name
from services.recorder.logtools import LogError, info, salvage
from services.recorder.main import Recorder, RecorderBus
from tests.procs import Inbox, free_port
from tests.procs import expect as wait_for

ROOT = Path(__file__).resolve().parent.parent
SITE = "t1"
T0 = 1_750_000_000_000_000_000  # 2025-06-15T15:06:40Z
MS = 1_000_000
S = 1_000_000_000
TIMEOUT_S = 5.0

CLOCK_KEY = topics.key("sim.clock", site=SITE)
TRAJ_KEY = topics.key("trajectories", site=SITE)


def track_key(camera: str) -> str:
    return topics.key("cam.tracks", site=SITE, camera=camera)






def stamped(msg: m.Message, seq: int, t_ns: int, source: str = "sim/1") -> bytes:
    """What a Bus would put on the wire."""
    return m.encode(msgspec.structs.replace(msg, seq=seq, t_ns=t_ns, source=source))


def clock(seq: int, t_ns: int, source: str = "sim/1") -> bytes:
    return stamped(m.SimClock(sim_time_s=seq * 0.1, real_time_factor=1.0), seq, t_ns, source)


def tracks(camera: str, seq: int, t_ns: int, n: int = 1) -> bytes:
    return stamped(m.CameraTracks(camera_id=camera, frame_index=seq, tracks=[
        m.Track(track_id=i, x1_px=1.0 + i, y1_px=2.0, x2_px=30.5 + seq, y2_px=40.25,
                class_name="car", score=0.9, part="mainline", distance_m=100.0 + seq * 0.37 + i,
                lane=0, x_m=seq * 1.7 + i, y_m=3.5) for i in range(n)]), seq, t_ns, "perc/1")


def read_log(path: Path) -> tuple[object, list[tuple[object, object, object]]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        return summary, list(reader.iter_messages(log_time_order=False))


def writer(tmp_path: Path, **kw: object) -> LogWriter:
    kw.setdefault("fsync", False)
    return LogWriter(tmp_path / "rec", **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# The log writer


def test_round_trip_keeps_channels_schemas_and_exact_bytes(tmp_path):
    w = writer(tmp_path, metadata={"site": SITE})
    # A payload from a newer producer: a field this code does not know must survive recording.
    future = msgpack.unpackb(clock(3, T0 + 3))
    future["from_the_future"] = [1, 2, 3]
    sent = [
        (CLOCK_KEY, clock(1, T0 + 1), T0 + 10 * MS),
        (track_key("c1"), tracks("c1", 1, T0 + 2, n=3), T0 + 20 * MS),
        (track_key("c2"), tracks("c2", 1, T0 + 2), T0 + 21 * MS),
        (CLOCK_KEY, clock(2, T0 + 2), T0 + 30 * MS),
        (CLOCK_KEY, msgpack.packb(future), T0 + 40 * MS),
    ]
    for key, data, t in sent:
        assert w.write(key, data, t) == "written"
    w.close()
    w.close()
    assert len(w.files) == 1
    path = w.files[0]
    assert re.fullmatch(r"rampguide-20250615T150640Z-0000\.mcap", path.name)
    summary, msgs = read_log(path)
    assert [(ch.topic, msg.data, msg.log_time) for _, ch, msg in msgs] == sent
    assert [msg.publish_time for _, _, msg in msgs] == [T0 + 1, T0 + 2, T0 + 2, T0 + 2, T0 + 3]
    assert [msg.sequence for _, _, msg in msgs] == [1, 1, 1, 2, 3]
    channels = {ch.topic: ch for ch in summary.channels.values()}
    assert set(channels) == {CLOCK_KEY, track_key("c1"), track_key("c2")}
    assert channels[track_key("c2")].metadata == {"topic": "cam.tracks", "site": SITE,
                                                  "camera": "c2"}
    assert channels[CLOCK_KEY].metadata == {"topic": "sim.clock", "site": SITE}
    assert {ch.message_encoding for ch in channels.values()} == {"msgpack"}
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {schema_name(m.SimClock), schema_name(m.CameraTracks)}
    # One schema per type, shared by the channels of that type.
    assert channels[track_key("c1")].schema_id == channels[track_key("c2")].schema_id
    for type_ in (m.SimClock, m.CameraTracks):
        s = schemas[schema_name(type_)]
        assert s.encoding == "jsonschema"
        assert json.loads(s.data) == m.json_schema(type_)
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert summary.statistics.message_count == 5
    c = w.counters
    assert c["received"] == c["written"] == 5 and c["written.sim.clock"] == 3
    assert c["files"] == 1 and c.get("seq_gaps", 0) == 0
    d = info(path)
    assert d["valid_summary"] and d["complete"] and d["messages"] == 5
    assert d["topics"] == {"cam.tracks": 2, "sim.clock": 3}
    assert d["metadata"]["rampguide.recording"]["site"] == SITE
    assert d["duration_s"] == pytest.approx(0.03)
    assert d["start_utc"] == "2025-06-15T15:06:40.010Z"
    text = logtools.format_info(d)
    assert "complete" in text and track_key("c1") in text and "sim.clock" in text


def test_rotation_by_size(tmp_path):
    rotate = 16 * 1024
    w = writer(tmp_path, rotate_bytes=rotate, chunk_bytes=4096)
    n = 300
    for i in range(1, n + 1):
        # Seq-dependent floats compress poorly, so the files grow quickly.
        assert w.write(track_key("c1"), tracks("c1", i, T0 + i, n=8), T0 + i * MS) == "written"
    w.close()
    assert len(w.files) >= 3
    assert [int(p.stem.rsplit("-", 1)[1]) for p in w.files] == list(range(len(w.files)))
    total = 0
    for p in w.files:
        summary, msgs = read_log(p)
        total += len(msgs)
        size = p.stat().st_size
        # The limit is checked per chunk: a file overshoots by at most one chunk and the summary.
        assert size < rotate + 4096 + 8192, (p, size)
        if p != w.files[-1]:
            assert size >= rotate
        assert summary.statistics.message_count == len(msgs) > 0
    assert total == n


def test_rotation_by_time_and_file_names(tmp_path):
    w = writer(tmp_path, rotate_s=10.0)
    for i in range(35):
        w.write(CLOCK_KEY, clock(i + 1, T0 + i * S), T0 + i * S)
    assert len(w.files) == 4 and w.current_path == w.files[-1]
    w.tick(T0 + 39 * S)
    assert w.current_path is not None  # 9 s old: still open
    w.tick(T0 + 40 * S)
    assert w.current_path is None  # 10 s old, idle: finished, and no empty file opened
    assert [p.name for p in w.files] == [
        "rampguide-20250615T150640Z-0000.mcap", "rampguide-20250615T150650Z-0001.mcap",
        "rampguide-20250615T150700Z-0002.mcap", "rampguide-20250615T150710Z-0003.mcap"]
    counts = [len(read_log(p)[1]) for p in w.files]
    assert counts == [10, 10, 10, 5]
    w.write(CLOCK_KEY, clock(36, T0 + 50 * S), T0 + 50 * S)
    w.close()
    assert len(w.files) == 5 and w.files[-1].name.endswith("150730Z-0004.mcap")
    assert w.counters.get("seq_gaps", 0) == 0


def test_a_chunk_reaches_the_disk_within_the_flush_interval(tmp_path):
    """What a crash would leave: the file's bytes at that moment, read without finish()."""
    w = writer(tmp_path)

    def recoverable() -> int:
        crash = tmp_path / "crash.mcap"
        crash.write_bytes(w.current_path.read_bytes())
        scan = logtools.LogScan(crash)
        return sum(1 for r in scan if type(r).__name__ == "Message")

    for i in range(6):  # 0.0 .. 0.5 s
        w.write(CLOCK_KEY, clock(i + 1, T0 + i * 100 * MS), T0 + i * 100 * MS)
    assert recoverable() == 0  # all in the open chunk, none older than 1 s
    w.tick(T0 + 999 * MS)
    assert recoverable() == 0
    w.tick(T0 + 1000 * MS)
    assert recoverable() == 6  # the oldest was 1 s old: the chunk was closed and written
    for i in range(6, 16):  # 0.6 .. 1.5 s: written by a write, not by a tick
        w.write(CLOCK_KEY, clock(i + 1, T0 + i * 100 * MS), T0 + i * 100 * MS)
    assert recoverable() == 6
    w.write(CLOCK_KEY, clock(17, T0 + 1600 * MS), T0 + 1600 * MS)
    assert recoverable() == 17
    w.close()


def test_unregistered_and_unrecorded_keys_are_counted_and_skipped(tmp_path):
    w = writer(tmp_path)
    data = clock(1, T0)
    assert w.write("somewhere/else", data, T0) == "unregistered"
    assert w.write("rampguide/t1/no/such/topic", data, T0) == "unregistered"
    assert w.write("rampguide/t1/cam/*/tracks", data, T0) == "unregistered"  # not concrete
    alive = topics.key("alive", site=SITE, service="guidance", instance="1")
    assert w.write(alive, b"", T0) == "unrecorded"
    c = w.counters
    assert c["received"] == 4 and c["unregistered"] == 3
    assert c["unrecorded"] == 1 and c["unrecorded.alive"] == 1
    assert c.get("written", 0) == 0
    assert w.files == [] and list((tmp_path / "rec").iterdir()) == []
    assert w.write(CLOCK_KEY, data, T0) == "written"
    w.close()
    assert [ch.topic for _, ch, _ in read_log(w.files[0])[1]] == [CLOCK_KEY]


def test_seq_gaps_restarts_and_bad_payloads_are_counted(tmp_path):
    w = writer(tmp_path)
    t = T0
    for seq in (1, 2, 3, 5, 6, 9):  # 4, 7 and 8 lost: two gaps, three messages
        t += MS
        w.write(CLOCK_KEY, clock(seq, t), t)
    for seq in (1, 2):  # a second publisher on the same key numbers its own messages
        t += MS
        w.write(CLOCK_KEY, clock(seq, t, source="sim/2"), t)
    t += MS
    w.write(CLOCK_KEY, clock(1, t), t)  # sim/1 restarted
    t += MS
    assert w.write(CLOCK_KEY, b"\xc1 not msgpack", t) == "undecodable"
    assert w.write(CLOCK_KEY, msgpack.packb({"seq": "x"}), t) == "undecodable"
    bad = msgpack.packb({"t_ns": t, "seq": 10, "source": "sim/1", "sim_time_s": -1.0,
                         "real_time_factor": 1.0})
    assert w.write(CLOCK_KEY, bad, t) == "rejected"
    w.write(track_key("c1"), tracks("c1", 4, t), t)
    w.write(track_key("c1"), tracks("c1", 5, t), t)
    w.close()
    st = w.channels()[CLOCK_KEY]
    assert (st.received, st.written, st.undecodable, st.rejected) == (12, 9, 2, 1)
    # The rejected message still arrived: 10 follows 1 from the restarted sim/1, a gap of 8.
    assert (st.seq_gaps, st.seq_missing, st.seq_backwards) == (3, 11, 1)
    assert w.channels()[track_key("c1")].seq_gaps == 0
    c = w.counters
    assert c["seq_gaps.sim.clock"] == 3 and c["undecodable"] == 2 and c["rejected"] == 1
    assert c["written"] == 11
    assert len(read_log(w.files[0])[1]) == 11


def test_without_validation_bad_payloads_are_recorded_but_still_counted(tmp_path):
    w = writer(tmp_path, validate=False)
    assert w.write(CLOCK_KEY, b"\xc1 not msgpack", T0) == "written"
    assert w.write(CLOCK_KEY, msgpack.packb({"seq": 4, "sim_time_s": -1.0}), T0 + 1) == "written"
    w.close()
    assert w.counters["undecodable"] == 1 and w.counters["written"] == 2
    assert [msg.data for _, _, msg in read_log(w.files[0])[1]][0] == b"\xc1 not msgpack"


def test_bad_settings_are_refused(tmp_path):
    for kw in ({"rotate_bytes": 0}, {"rotate_s": -1.0}, {"flush_s": 0}, {"chunk_bytes": None},
               {"prefix": "a/b"}, {"prefix": ""}, {"metadata": {"a": 1}}):
        with pytest.raises(ValueError):
            writer(tmp_path, **kw)
    w = writer(tmp_path)
    with pytest.raises(ValueError, match="recv_ns"):
        w.write(CLOCK_KEY, clock(1, T0), -5)
    w.close()
    with pytest.raises(RuntimeError, match="closed"):
        w.write(CLOCK_KEY, clock(1, T0), T0)


# ---------------------------------------------------------------------------------------------
# info and salvage


def _recording(tmp_path: Path, n: int = 60) -> tuple[bytes, Path, list[bytes]]:
    """A 10 Hz recording of n messages: its bytes before finish (what a crash leaves, a chunk
    a second plus the open one) and the finished file."""
    w = writer(tmp_path)
    sent = []
    for i in range(n):
        data = tracks("c1", i + 1, T0 + i * 100 * MS, n=2) if i % 3 else clock(i + 1, T0)
        sent.append(data)
        w.write(track_key("c1") if i % 3 else CLOCK_KEY, data, T0 + i * 100 * MS)
    raw = w.current_path.read_bytes()
    w.close()
    return raw, w.files[0], sent


def test_salvage_recovers_a_file_cut_at_any_point(tmp_path):
    raw, full, sent = _recording(tmp_path)
    assert full.read_bytes().startswith(raw)  # finishing only appends
    summary, _ = read_log(full)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 5
    # A message is recoverable once the whole chunk holding it is in the file.
    ends = [(c.chunk_start_offset + c.chunk_length, c.message_end_time) for c in chunks]
    first_chunk = chunks[0].chunk_start_offset
    cuts = {len(raw), len(raw) - 1, first_chunk, first_chunk + 20}
    for c in chunks[:-1]:
        end = c.chunk_start_offset + c.chunk_length
        cuts |= {end, end + 5, c.chunk_start_offset + c.chunk_length // 2}
    for cut in sorted(cuts):
        assert cut <= len(raw)
        src = tmp_path / f"cut-{cut}.mcap"
        src.write_bytes(raw[:cut])
        expected = sum(1 for i in range(len(sent))
                       if any(end <= cut and T0 + i * 100 * MS <= last for end, last in ends))
        d = info(src)
        assert not d["valid_summary"] and not d["complete"]
        assert d["messages"] == expected, cut
        assert d["read_up_to"] <= cut and d["problem"]
        dst = tmp_path / f"fixed-{cut}.mcap"
        r = salvage(src, dst)
        assert r["messages"] == expected and not r["source_complete"]
        assert r["read_up_to"] == d["read_up_to"] and r["problem"] == d["problem"]
        summary2, msgs = read_log(dst)  # the mcap library reads it through its summary
        assert [msg.data for _, _, msg in msgs] == sent[:expected], cut
        assert summary2.statistics.message_count == expected
        d2 = info(dst)
        assert d2["valid_summary"] and d2["messages"] == expected
        assert d2["metadata"]["rampguide.salvage"]["source"] == str(src)
        assert d2["metadata"]["rampguide.recording"]["file_index"] == "0"
    # Cut inside a record: the problem says so and where.
    src = tmp_path / "mid.mcap"
    src.write_bytes(raw[:first_chunk + 20])
    assert re.search(rf"ends inside a CHUNK record that starts at byte {first_chunk}",
                     info(src)["problem"])
    # A complete file is copied whole.
    r = salvage(full, tmp_path / "copy.mcap")
    assert r["source_complete"] and r["messages"] == len(sent) and r["problem"] is None


def test_salvage_stops_at_a_corrupt_chunk(tmp_path):
    raw, _, sent = _recording(tmp_path)
    src = tmp_path / "raw.mcap"
    chunk_starts = []
    scan_pos = 8
    while scan_pos < len(raw):  # walk the records to find the chunks
        op = raw[scan_pos]
        length = int.from_bytes(raw[scan_pos + 1:scan_pos + 9], "little")
        if op == 0x06:
            chunk_starts.append(scan_pos)
        scan_pos += 9 + length
    third = chunk_starts[2]
    damaged = bytearray(raw)
    damaged[third + 60] ^= 0xFF  # inside the compressed data
    src.write_bytes(bytes(damaged))
    r = salvage(src, tmp_path / "fixed.mcap")
    assert r["read_up_to"] == third
    assert f"corrupt CHUNK record at byte {third}" in r["problem"]
    _, msgs = read_log(tmp_path / "fixed.mcap")
    assert 0 < len(msgs) == r["messages"] < len(sent)
    assert [msg.data for _, _, msg in msgs] == sent[:len(msgs)]


def test_garbage_gives_a_log_error_naming_the_file(tmp_path, capsys):
    raw, full, _ = _recording(tmp_path, n=5)
    cases = {
        "missing.mcap": None,
        "empty.mcap": b"",
        "text.mcap": b"this is not a recording\n" * 10,
        "random.mcap": bytes(range(256)) * 4,
        "half-magic.mcap": raw[:4],
        "magic-only.mcap": raw[:8],
        "cut-header.mcap": raw[:20],
        "bad-first.mcap": raw[:8] + b"\x05" + (30).to_bytes(8, "little") + b"\0" * 30,
    }
    for name, content in cases.items():
        p = tmp_path / name
        if content is not None:
            p.write_bytes(content)
        for call in (lambda p=p: info(p), lambda p=p: salvage(p, tmp_path / "out.mcap"),
                     lambda p=p: list(logtools.LogScan(p))):
            with pytest.raises(LogError, match=re.escape(str(p))):
                call()
        assert not (tmp_path / "out.mcap").exists()
    with pytest.raises(LogError, match="not a regular file"):
        info(tmp_path)
    with pytest.raises(LogError, match="the destination is the source"):
        salvage(full, full)
    with pytest.raises(LogError, match="already exists"):
        salvage(full, tmp_path / "text.mcap")
    capsys.readouterr()
    assert logtools.main(["info", str(tmp_path / "text.mcap")]) == 2
    err = capsys.readouterr().err
    assert "text.mcap: not an MCAP file" in err and "Traceback" not in err
    assert logtools.main(["salvage", str(full), str(tmp_path / "s.mcap")]) == 0
    assert "recovered 5 messages" in capsys.readouterr().out
    assert logtools.main(["info", "--json", str(tmp_path / "s.mcap")]) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == 5


# ---------------------------------------------------------------------------------------------
# The recorder on a live bus


@pytest.fixture
def buses():
    pa, pb = free_port(), free_port()
    rec = RecorderBus.open(loopback_config(pa), "recorder", "1", SITE, heartbeat_period_s=0.1)
    try:
        pub = Bus.open(loopback_config(pb, [pa]), "sim", "1", SITE, heartbeat_period_s=None)
    except BaseException:
        rec.close()
        raise
    try:
        wait_for(lambda: rec.session.info.peers_zid() and pub.session.info.peers_zid(),
                 what="the sessions to connect")
        yield rec, pub
    finally:
        pub.close()
        rec.close()


def test_live_recording_holds_what_was_published(tmp_path, buses):
    rec_bus, pub = buses
    w = writer(tmp_path)
    recorder = Recorder(rec_bus, w)
    rec_bus.extra_counters = recorder.counters
    recorder.start()
    try:
        probe = m.SimClock(sim_time_s=0.0, real_time_factor=1.0)
        wait_for(lambda: recorder.counters().get("written.sim.clock", 0) >= 1,
                 poke=lambda: pub.publish("sim.clock", probe), what="the recorder to hear")
        n = 25
        sent = []
        for i in range(n):
            msg = m.Trajectories(site=SITE, trajectories=[m.Trajectory(
                vehicle_id=f"ramp.{i}", part="r2", distance_m=50.0 + i, lane=0, speed_mps=15.0,
                accel_mps2=0.5, length_m=4.5, equipped=True, pos_std_m=0.3,
                speed_std_mps=0.2)])
            sent.append(pub.publish("trajectories", msg))
        pub.session.put(topics.key("trajectories", site=SITE), b"\xc1 broken")
        wait_for(lambda: recorder.counters().get("written.trajectories", 0) >= n
                 and recorder.counters().get("undecodable", 0) >= 1, what="all of them")
        wait_for(lambda: recorder.counters().get("written.health", 0) >= 3,
                 what="the recorder's own heartbeats")
    finally:
        recorder.stop()
    assert w.current_path is None  # finished
    assert recorder.error is None
    _, msgs = read_log(w.files[0])
    traj = [(msg, ch) for _, ch, msg in msgs if ch.topic == TRAJ_KEY]
    assert len(traj) == n
    assert [m.decode(msg.data, m.Trajectories) for msg, _ in traj] == sent
    assert [msg.sequence for msg, _ in traj] == list(range(1, n + 1))
    assert traj[0][1].metadata == {"topic": "trajectories", "site": SITE}
    beats = [m.decode(msg.data, m.Heartbeat) for _, ch, msg in msgs
             if ch.topic == topics.key("health", site=SITE, service="recorder", instance="1")]
    assert beats and "recorder.written" in beats[-1].counters
    c = recorder.counters()
    assert c.get("seq_gaps", 0) == 0 and c.get("queue_overflow", 0) == 0


@pytest.mark.parametrize("drain_s", [0.0, 30.0])
def test_stop_bounds_the_drain_counts_what_it_drops_and_finishes_the_file(tmp_path, buses,
                                                                          drain_s):
    # A backlog queued before the writer thread runs: with no drain time nothing more is
    # written (all of it is counted as dropped_at_stop), with ample time all of it is; in both
    # cases the file is finished and holds exactly what was counted as written.  The backlog is
    # put on the queue directly: a real backlog needs a disk slower than the writer's drain.
    rec_bus, _ = buses
    w = writer(tmp_path)
    recorder = Recorder(rec_bus, w, queue_size=50_000, drain_s=drain_s)
    n = 20_000
    for i in range(n):
        recorder._queue.put_nowait((CLOCK_KEY, clock(i + 1, T0 + i * MS), T0 + i * MS))
    recorder.start()
    recorder.stop()
    c = recorder.counters()
    written = c.get("written.sim.clock", 0)
    assert written + c.get("dropped_at_stop", 0) >= n
    if drain_s == 0.0:
        assert c.get("dropped_at_stop", 0) > n // 2, c
    else:
        # (dropped_at_stop may still count heartbeats that arrived once stopping had begun)
        assert written == n, c
    assert w.current_path is None and recorder.error is None
    summary, msgs = read_log(w.files[0])
    assert summary is not None  # finished: summary and footer written
    assert sum(1 for _, ch, _ in msgs if ch.topic == CLOCK_KEY) == written


def test_a_negative_or_infinite_drain_is_refused(buses, tmp_path):
    rec_bus, _ = buses
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="drain_s"):
            Recorder(rec_bus, writer(tmp_path), drain_s=bad)


def _recorder_process(out: Path, port: int, rec_port: int, *extra: str) -> subprocess.Popen:
    """The recorder service writing SITE to out, listening on rec_port, joined to port."""
    return subprocess.Popen(
        [sys.executable, "-m", "services.recorder.main", "--site", SITE, "--out", str(out),
         *extra, "--listen", f"tcp/127.0.0.1:{rec_port}", "--connect", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_the_service_finishes_its_file_on_sigint(tmp_path):
    port, rec_port = free_port(), free_port()
    out = tmp_path / "rec"
    with Bus.open(loopback_config(port), "sim", "1", SITE, heartbeat_period_s=None) as pub:
        beats = Inbox()
        pub.subscribe("health", beats, service="recorder")
        proc = _recorder_process(out, port, rec_port, "--no-fsync")
        try:
            def written(topic: str) -> int:
                got = beats.snapshot()
                return got[-1][0].counters.get(f"recorder.written.{topic}", 0) if got else 0

            probe = m.SimClock(sim_time_s=0.0, real_time_factor=1.0)
            wait_for(lambda: written("sim.clock") >= 1, timeout_s=15.0,
                     poke=lambda: pub.publish("sim.clock", probe), what="the recorder")
            for i in range(10):
                pub.publish("guidance", m.Guidance(site=SITE, cycle=i, target_id=None,
                                                   advice=[], inputs_stale=False))
            wait_for(lambda: written("guidance") >= 10, timeout_s=10.0, what="ten guidance")
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=10.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "stopped;" in err
    files = list(out.glob(f"{SITE}-*.mcap"))
    assert len(files) == 1
    d = info(files[0])
    assert d["valid_summary"] and d["topics"]["guidance"] == 10
    assert d["metadata"]["rampguide.recording"]["site"] == SITE


def test_bad_options_are_refused_before_joining_the_bus(tmp_path, caplog):
    from services.recorder import main as recorder_main

    assert recorder_main.main(["--site", "a/b", "--out", str(tmp_path)]) == 2
    assert "site" in caplog.text
    assert replay.main([str(tmp_path / "missing.mcap")]) == 2
    assert "missing.mcap: no such file" in caplog.text


# ---------------------------------------------------------------------------------------------
# Replay


def _log_for_replay(tmp_path: Path, name: str = "a") -> tuple[Path, list[tuple[str, bytes]]]:
    """Over 1 s: a clock message every 0.1 s (11) and tracks of two cameras in between (10)."""
    w = LogWriter(tmp_path / name, fsync=False, validate=False)
    sent = []
    for i in range(11):
        t = T0 + i * 100 * MS
        sent.append((CLOCK_KEY, clock(i + 1, t)))
        w.write(CLOCK_KEY, sent[-1][1], t)
        if i < 10:
            cam = "c1" if i % 2 else "c2"
            sent.append((track_key(cam), tracks(cam, i // 2 + 1, t + 50 * MS)))
            w.write(track_key(cam), sent[-1][1], t + 50 * MS)
    w.write(CLOCK_KEY, b"\xc1 corrupt", T0 + 1010 * MS)  # recorded without validation
    w.close()
    return w.files[0], sent


def test_replay_into_a_live_subscriber_marks_and_keeps_headers(tmp_path):
    path, sent = _log_for_replay(tmp_path)
    pa, pb = free_port(), free_port()
    with Bus.open(loopback_config(pa), "replay", "1", SITE, heartbeat_period_s=None) as src, \
            Bus.open(loopback_config(pb, [pa]), "guidance", "1", SITE,
                     heartbeat_period_s=None) as dst:
        inbox = Inbox()
        dst.subscribe("sim.clock", inbox)
        dst.subscribe("cam.tracks", inbox)
        for topic, msg, fields in (
                ("sim.clock", m.SimClock(sim_time_s=0.0, real_time_factor=1.0), {}),
                ("cam.tracks", m.CameraTracks(camera_id="c9", frame_index=0, tracks=[]),
                 {"camera": "c9"})):
            wait_for(lambda topic=topic: any(k.split("/")[2] == topic.split(".")[0]
                                             for _, k in inbox.snapshot()),
                     poke=lambda t=topic, x=msg, f=fields: src.publish(t, x, **f),
                     what=f"{topic} to reach the subscriber")
        result = replay.replay([path], src, rate=50.0)
        assert result["published"] == len(sent) == 21 and result["corrupt"] == 1
        wait_for(lambda: sum(1 for x, _ in inbox.snapshot() if x.replay) >= len(sent),
                 what="every replayed message")
    got = [(k, x) for x, k in inbox.snapshot() if x.replay]
    expected = []
    for key, data in sent:
        type_ = topics.match(key)[0].type
        expected.append((key, msgspec.structs.replace(m.decode(data, type_), replay=True)))
    # Same keys, seq, t_ns, source and body, each key in recorded order. (Two subscriptions
    # are called on Zenoh's threads independently, so the interleaving across keys may differ.)
    def by_key(items):
        out: dict[str, list] = {}
        for k, x in items:
            out.setdefault(k, []).append(x)
        return out

    assert by_key(got) == by_key(expected)
    assert len(got) == len(expected)
    assert src.counters["published.cam.tracks"] >= 10


def test_replay_timing_filter_offset_merge_and_loop(tmp_path):
    path, sent = _log_for_replay(tmp_path)
    with Bus.open(loopback_config(None), "replay", "1", SITE, heartbeat_period_s=None) as bus:
        inbox = Inbox()
        bus.subscribe("sim.clock", inbox)  # same session: delivered locally, synchronously
        bus.subscribe("cam.tracks", inbox)

        began = time.monotonic()
        r = replay.replay([path], bus, rate=4.0)
        elapsed = time.monotonic() - began
        assert 0.15 < elapsed < 0.8, elapsed  # 1 s of recording at 4x: about 0.25 s
        assert r["published"] == 21
        wait_for(lambda: len(inbox.snapshot()) >= 21, what="the timed replay")
        assert len(inbox.snapshot()) == 21

        r = replay.replay([path], bus, rate=0, topics=["sim.clock"])
        assert (r["published"], r["filtered"], r["corrupt"]) == (11, 10, 1)
        r = replay.replay([path], bus, rate=float("inf"), topics=["rampguide/*/cam/c1/*"])
        assert (r["published"], r["filtered"]) == (5, 17)
        r = replay.replay([path], bus, rate=0, start_offset_s=0.5)
        assert r["before_start"] == 10 and r["published"] == 11
        with pytest.raises(ValueError, match="neither a topic"):
            replay.replay([path], bus, topics=["clock"])
        with pytest.raises(ValueError, match="rate"):
            replay.replay([path], bus, rate=-1.0)
        with pytest.raises(LogError, match="nothing.mcap"):
            replay.replay([path, tmp_path / "nothing.mcap"], bus)

        # Two files (say, two recorders) are merged in time order.
        w = LogWriter(tmp_path / "b", fsync=False)
        for i in range(5):
            t = T0 + i * 100 * MS + 25 * MS
            w.write(CLOCK_KEY, clock(100 + i, t, source="sim/2"), t)
        w.close()
        # Earlier replays' local deliveries may still be in flight on Zenoh's threads: let the
        # inbox go quiet (bounded) before starting afresh.
        deadline = time.monotonic() + TIMEOUT_S
        last = -1
        while len(inbox.snapshot()) != last and time.monotonic() < deadline:
            last = len(inbox.snapshot())
            time.sleep(0.3)
        inbox.items.clear()
        r = replay.replay([w.files[0], path], bus, rate=0, topics=["sim.clock"])
        assert r["published"] == 16
        # Local delivery runs on Zenoh's threads: wait for it (bounded) before comparing.
        wait_for(lambda: len(inbox.snapshot()) >= 16, what="the merged replay")
        seqs = [x.seq for x, _ in inbox.snapshot()]
        assert seqs == [1, 100, 2, 101, 3, 102, 4, 103, 5, 104, 6, 7, 8, 9, 10, 11]

        # An unfinished file (no summary) replays too, up to where it is readable.
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(path.read_bytes()[:-200])
        assert replay.replay([cut], bus, rate=0)["published"] == 21

        stop = threading.Event()
        threading.Timer(0.3, stop.set).start()
        r = replay.replay([path], bus, rate=20.0, loop=True, stop_event=stop)
        assert r["passes"] >= 2 and r["duration_s"] < 2.0


def test_salvaged_file_lists_in_info_text(tmp_path):
    raw, _, _ = _recording(tmp_path, n=12)
    src = tmp_path / "crash.mcap"
    src.write_bytes(raw)
    text = logtools.format_info(info(src))
    assert "UNFINISHED" in text and "salvage" in text
    assert f"read up to byte {len(raw)}" in text and "without a footer" in text


def test_a_recorder_killed_mid_run_loses_at_most_its_last_second(tmp_path):
    """kill -9 of the recorder service while it records 50 msg/s: `log salvage` recovers every
    message published up to a second before the kill (the flush interval)."""
    port, rec_port = free_port(), free_port()
    out = tmp_path / "rec"
    with Bus.open(loopback_config(port), "sim", "1", SITE, heartbeat_period_s=None) as pub:
        beats = Inbox()
        pub.subscribe("health", beats, service="recorder")
        proc = _recorder_process(out, port, rec_port)
        sent: list[tuple[float, int]] = []  # (monotonic time, seq)
        try:
            probe = m.SimClock(sim_time_s=0.0, real_time_factor=1.0)
            wait_for(lambda: beats.snapshot() and beats.snapshot()[-1][0].counters.get(
                "recorder.written.sim.clock", 0) >= 1, timeout_s=15.0,
                poke=lambda: pub.publish("sim.clock", probe), what="the recorder")
            t_end = time.monotonic() + 3.0
            k = 0
            while time.monotonic() < t_end:
                k += 1
                msg = pub.publish("sim.clock", m.SimClock(sim_time_s=float(k),
                                                          real_time_factor=1.0))
                sent.append((time.monotonic(), msg.seq))
                time.sleep(0.02)
            proc.send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            proc.communicate(timeout=10.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    files = list(out.glob(f"{SITE}-*.mcap"))
    assert len(files) == 1
    fixed = tmp_path / "fixed.mcap"
    salvage(files[0], fixed)
    with open(fixed, "rb") as fh:
        got = {msgspec.msgpack.decode(message.data)["seq"]
               for _s, channel, message in make_reader(fh).iter_messages()
               if channel.topic == topics.key("sim.clock", site=SITE)}
    due = [seq for t, seq in sent if t < t_kill - 1.0]
    assert len(due) > 50
    missing = sorted(set(due) - got)
    assert not missing, f"{len(missing)} of {len(due)} lost: {missing[:10]}"
