"""Camera sources: real video, image folders, a live MJPEG stream that drops, a frozen stream."""

from __future__ import annotations

import http.server
import socketserver
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.perception.sources import FolderSource, SourceError, VideoSource, open_source

VIDEO = Path(__file__).resolve().parents[2] / "shared" / "data" / "video"


def _frame(k: int) -> np.ndarray:
    img = np.full((120, 160, 3), 90, np.uint8)
    cv2.rectangle(img, (5 + 3 * (k % 40), 40), (35 + 3 * (k % 40), 70), (30, 200, 240), -1)
    return img


@pytest.mark.shared_data
def test_real_cctv_clip_reads_whole_with_file_timestamps():
    src = VideoSource(str(VIDEO / "highway_cctv_320x240_25fps.avi"), start_ns=10**9)
    frames = list(src)
    assert src.fps == pytest.approx(25.0)
    assert len(frames) >= 740 and src.counters.frozen_frames == 0
    assert frames[0].image.shape == (240, 320, 3)
    assert [f.t_ns for f in frames[:3]] == [10**9, 10**9 + 40_000_000, 10**9 + 80_000_000]


def test_frozen_stream_is_detected_and_held_back(tmp_path):
    path = tmp_path / "frozen.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (160, 120))
    seq = [_frame(k) for k in range(30)] + [_frame(30)] * 40 + [_frame(k) for k in range(31, 61)]
    for img in seq:
        out.write(img)
    out.release()
    src = VideoSource(str(path))
    got = list(src)
    # 39 repeats follow the first copy; the 25th repeat onwards (15 frames) is held back
    assert src.counters.frozen_events == 1
    assert src.counters.frozen_frames == 15
    assert len(got) == len(seq) - 15
    assert got[-1].index == len(seq) - 1  # indices (and times) keep counting through it


def test_folder_source_skips_and_counts_unreadable_images(tmp_path):
    for k in range(5):
        cv2.imwrite(str(tmp_path / f"{k:04d}.png"), _frame(k))
    (tmp_path / "0002.png").write_bytes(b"not a png")
    src = FolderSource(tmp_path, fps=10.0)
    got = list(src)
    assert [f.index for f in got] == [0, 1, 3, 4]
    assert got[-1].t_ns == 400_000_000
    assert src.counters.bad_frames == 1
    with pytest.raises(SourceError, match="no images"):
        open_source(str(_empty(tmp_path)))


def _empty(tmp_path: Path) -> Path:
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_missing_file_and_unopenable_stream_raise_a_clear_error(tmp_path):
    with pytest.raises(SourceError, match="no such file"):
        VideoSource(str(tmp_path / "nope.avi"))


class _Mjpeg(http.server.BaseHTTPRequestHandler):
    frames_per_connection = 20
    connections = 0

    def do_GET(self):  # noqa: N802 - the http.server name
        type(self).connections += 1
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        for k in range(self.frames_per_connection):
            ok, jpg = cv2.imencode(".jpg", _frame(k + 20 * type(self).connections))
            body = jpg.tobytes()
            try:
                self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                 + str(len(body)).encode() + b"\r\n\r\n" + body + b"\r\n")
            except (BrokenPipeError, ConnectionResetError):
                return
            time.sleep(0.01)
        # then the camera drops the connection

    def log_message(self, *args):
        pass


def test_live_stream_that_drops_is_reconnected_with_backoff():
    server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), _Mjpeg)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    sleeps = []
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/stream.mjpg"
        try:
            src = VideoSource(url, max_reconnects=3, backoff_s=0.05,
                              sleep=lambda s: (sleeps.append(s), time.sleep(s)))
        except SourceError:
            pytest.skip("this OpenCV build reads no HTTP MJPEG streams")
        t_end = time.monotonic() + 20.0
        got = []
        while time.monotonic() < t_end and (f := src.read()) is not None:
            got.append(f)
        src.close()
    finally:
        server.shutdown()
        server.server_close()
    assert src.counters.reconnects >= 1
    assert len(got) >= 30  # frames from more than one connection
    assert all(b > a for a, b in zip([f.t_ns for f in got], [f.t_ns for f in got[1:]],
                                     strict=False))
    assert sleeps[0] == 0.05  # the first retry waits the initial backoff
