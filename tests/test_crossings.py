"""Count lines (services/perception/crossings.py): where tracks cross them, and the score
against hand-counted crossings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.perception import crossings as xing

VIDEO = Path(__file__).resolve().parents[2] / "shared" / "data" / "video"
CCTV = "highway_cctv_320x240_25fps.avi"

DOC = {
    "clip": "x.avi", "frames": 200, "fps": 25.0,
    "lines": {
        # traffic moves up the image (y falls); near line at y = 150, far line at y = 70
        "near": {"carriageway": "c", "p0": [0, 150], "p1": [100, 150], "split": 0.5,
                 "lane1": "p0"},
        "far": {"carriageway": "c", "p0": [0, 70], "p1": [100, 70], "split": 0.5,
                "lane1": "p0"},
    },
    "vehicles": {
        "A": ["near", 40, 1, "far", 80, 1],
        "B": ["near", 100, 2, "far", 140, 2],
    },
}


def ref() -> xing.Reference:
    return xing.Reference.from_doc(DOC, "doc")


def path(tid: int, x: float, f_near: float, f_far: float, first: int, last: int):
    """A track at x moving up at constant speed, at y = 150 in frame f_near and y = 70 in
    f_far, seen from frame first to last: rows frame -> [(tid, box)] with a 10 x 10 box."""
    rows = {}
    v = (70 - 150) / (f_far - f_near)
    for f in range(first, last + 1):
        y = 150 + v * (f - f_near)
        rows.setdefault(f, []).append((tid, x - 5, y - 5, x + 5, y + 5))
    return rows


def merge(*parts):
    out: dict[int, list] = {}
    for p in parts:
        for f, rs in p.items():
            out.setdefault(f, []).extend(rs)
    return out


def test_a_track_crossing_a_line_is_found_once_at_the_interpolated_frame_and_lane():
    line = ref().lines["near"]
    rows = path(7, 20.0, 40.0, 80.0, 30, 90)
    got = xing.track_crossings(rows, {"near": line})
    assert len(got) == 1
    assert got[0].who == "7" and got[0].lane == 1
    assert got[0].frame == pytest.approx(40.0, abs=1e-9)
    # a jitter back over the line is not a second crossing
    rows[41] = [(7, 15, 150, 25, 160)]
    assert len(xing.track_crossings(rows, {"near": line})) == 1
    # observations too far apart in time do not make a crossing
    sparse = {30: [(7, 15, 160, 25, 170)], 70: [(7, 15, 130, 25, 140)]}
    assert xing.track_crossings(sparse, {"near": line}, max_gap_frames=25) == []
    assert len(xing.track_crossings(sparse, {"near": line}, max_gap_frames=50)) == 1


def test_lanes_follow_the_split_and_the_median_side():
    line = xing.CountLine("l", "c", (0, 0), (0, 100), 0.4, lane1_at_p0=False)
    assert line.lane(0.2) == 2 and line.lane(0.6) == 1
    assert line.meet((5, 50), (-5, 50)) == pytest.approx((0.5, 0.5))
    assert line.meet((5, 150), (-5, 150)) is None  # past the line's end
    assert line.meet((5, 50), (6, 50)) is None  # does not reach it


def test_one_track_per_vehicle_scores_every_vehicle_carried():
    rows = merge(path(1, 20.0, 40, 80, 20, 100), path(2, 70.0, 100, 140, 80, 160))
    s = xing.score(ref(), xing.track_crossings(rows, ref().lines))
    assert s["through"] == {"vehicles": 2, "one_track": 2, "split": 0, "missed": 0}
    assert s["totals"]["matched"] == 4 and s["totals"]["missed"] == 0
    assert s["totals"]["doubles"] == 0 and s["totals"]["false"] == 0


def test_a_reborn_track_is_a_split_a_second_box_a_double_a_stray_a_false_crossing():
    rows = merge(
        path(1, 20.0, 40, 80, 20, 60), path(5, 20.0, 40, 80, 61, 100),  # A: lost, reborn
        path(2, 70.0, 100, 140, 80, 160), path(3, 75.0, 101, 141, 80, 160),  # B: two boxes
        path(4, 40.0, 170, 190, 165, 199),  # crosses near at 170 where nobody was counted
    )
    s = xing.score(ref(), xing.track_crossings(rows, ref().lines))
    assert s["vehicles"] == {"A": "split", "B": "one_track"}
    assert s["totals"]["doubles"] == 2  # B's second box at both lines
    assert s["totals"]["tracks_on_two_vehicles"] == 0
    assert s["lines"]["near"]["false"] == 1
    assert s["totals"]["missed"] == 0


def test_windows_that_cut_a_clip_score_every_crossing_once():
    """Consecutive windows of whole frames hold every crossing, fractional frames included:
    their counts add up to the whole clip's (a stray crossing at 99.5 in neither would be
    lost)."""
    rows = merge(path(1, 20.0, 40, 80, 20, 100), path(2, 70.0, 100, 140, 80, 160),
                 path(4, 40.0, 99.5, 139.5, 95, 145))  # a stray at 99.5 (near), 139.5 (far)
    got = xing.track_crossings(rows, ref().lines)
    assert any(g.frame == pytest.approx(99.5) for g in got)
    whole = xing.score(ref(), got)
    parts = [xing.score(ref(), got, window=w) for w in ((0, 99), (100, 199))]
    for key in ("counted", "matched", "track_crossings", "doubles", "false"):
        assert sum(p["totals"][key] for p in parts) == whole["totals"][key], key
    assert whole["totals"]["false"] + whole["totals"]["doubles"] == 2


def test_of_two_tracks_on_a_vehicle_the_one_seen_at_both_lines_is_matched():
    # vehicle A: track 1 crosses both lines; track 3, a box of A seen at the near line only,
    # crosses it a frame closer to the counted frame. Matching track 3 there would call A
    # split; the track seen at both lines wins and track 3 is the double.
    rows = merge(path(1, 20.0, 41, 81, 20, 100), path(3, 22.0, 40, 80, 30, 45))
    s = xing.score(ref(), xing.track_crossings(rows, ref().lines))
    assert s["vehicles"]["A"] == "one_track"
    assert s["lines"]["near"]["doubles"] == 1


def test_a_false_crossing_in_the_other_lane_is_not_a_double():
    rows = merge(path(1, 20.0, 40, 80, 20, 100), path(9, 80.0, 42, 82, 30, 47))
    s = xing.score(ref(), xing.track_crossings(rows, ref().lines))
    assert s["lines"]["near"]["false"] == 1 and s["lines"]["near"]["doubles"] == 0


def test_a_track_that_jumps_from_one_vehicle_to_the_next_is_counted():
    # track 1 follows A over the near line, then B over the far line (B's near crossing is
    # its own track 2)
    rows = merge(path(1, 20.0, 40, 80, 20, 60), path(2, 70.0, 100, 140, 80, 115))
    rows = merge(rows, {f: [(1, 65.0, y - 5, 75.0, y + 5)]
                        for f, y in ((f, 150 - 2.0 * (f - 100)) for f in range(116, 160))})
    s = xing.score(ref(), xing.track_crossings(rows, ref().lines))
    assert s["vehicles"] == {"A": "missed", "B": "split"}
    assert s["totals"]["tracks_on_two_vehicles"] == 1


def test_a_missed_line_and_the_window_and_margins():
    rows = path(1, 20.0, 40, 80, 20, 70)  # A seen at the near line only; B never
    s = xing.score(ref(), xing.track_crossings(rows, ref().lines))
    assert s["vehicles"] == {"A": "missed", "B": "missed"}
    assert s["totals"]["missed"] == 3
    # only frames 90-199: B's crossings count, A's are outside
    s = xing.score(ref(), xing.track_crossings(rows, ref().lines), window=(90, 199))
    assert s["through"]["vehicles"] == 1 and s["totals"]["counted"] == 2
    # a clip cut at frame 145: B's far crossing (140) is inside the end margin of 8 frames
    s = xing.score(ref(), [], frames=145)
    assert s["through"]["vehicles"] == 1 and s["totals"]["counted"] == 3


@pytest.mark.parametrize("change, words", [
    (lambda d: d.pop("frames"), "frames is missing"),
    (lambda d: d["lines"]["near"].pop("p1"), "lines.near.p1 is missing"),
    (lambda d: d["vehicles"].update(C=["nowhere", 3, 1]), "vehicles.C: no line 'nowhere'"),
    (lambda d: d["vehicles"].update(C=["near", 3, 7]), "vehicles.C: lane 7"),
    (lambda d: d["vehicles"].update(C=["near", 3]), "vehicles.C must be"),
    (lambda d: d["lines"]["far"].update(split=1.5), "lines.far.split must be in (0, 1)"),
    (lambda d: d["lines"]["far"].update(lane1="left"), "lines.far.lane1 must be 'p0' or 'p1'"),
    (lambda d: d["lines"]["far"].update(p0="ab"), "lines.far.p0 must be a point"),
    (lambda d: d["lines"]["far"].update(p0=["1", 2]), "lines.far.p0 must be a number"),
    (lambda d: d["lines"]["far"].update(p1=[0, 70]), "lines.far.p0 and p1 are the same"),
    (lambda d: d.update(frames=0), "frames must be > 0"),
    (lambda d: d["vehicles"].update(C=["near", 3, 1.9]), "vehicles.C: a lane must be an integer"),
    (lambda d: d["vehicles"].update(C=["near", 3, 1, "near", 9, 1]), "crosses one line twice"),
    (lambda d: d["vehicles"].update(C=["near", 30, 1, "far", 9, 1]), "in time order"),
    (lambda d: (d["lines"].update(other={"carriageway": "d", "p0": [0, 0], "p1": [9, 0],
                                         "split": 0.5, "lane1": "p0"}),
                d["vehicles"].update(C=["near", 3, 1, "other", 9, 1])), "two carriageways"),
])
def test_a_bad_reference_names_what_and_where(change, words):
    import copy

    doc = copy.deepcopy(DOC)
    change(doc)
    with pytest.raises(xing.ReferenceError, match="doc") as err:
        xing.Reference.from_doc(doc, "doc")
    assert words in str(err.value)


def test_an_unreadable_reference_file_names_the_file(tmp_path):
    bad = tmp_path / "x.toml"
    bad.write_text("frames = [")
    with pytest.raises(xing.ReferenceError, match="x.toml"):
        xing.Reference.load(bad)
    assert xing.reference_for("nothing.avi", tmp_path) is None


def test_the_cctv_reference_is_consistent():
    r = xing.reference_for(CCTV)
    assert r is not None and r.frames == 748
    assert set(r.lines) == {"right_near", "right_far", "left_near", "left_far"}
    through = [xs for xs in r.vehicles.values() if len(xs) == 2]
    assert len(r.vehicles) == 47 and len(through) == 41
    for vid, xs in r.vehicles.items():
        ways = {r.lines[c.line].carriageway for c in xs}
        assert len(ways) == 1, vid  # one carriageway per vehicle
        if len(xs) == 2:
            assert xs[0].line != xs[1].line, vid
            assert 15 <= xs[1].frame - xs[0].frame <= 70, vid  # a plausible travel time
            # the right carriageway goes away from the camera (near line first), the left
            # one comes towards it (far line first)
            first = "right_near" if vid.startswith("R") else "left_far"
            assert xs[0].line == first, vid


@pytest.mark.shared_data
def test_the_counted_crossings_lie_on_streaks_of_the_real_clip():
    """Registration of the reference with the clip: at each counted crossing the line's pixels
    differ from the line's own median (the empty road) far more than at a typical frame."""
    import cv2

    r = xing.reference_for(CCTV)
    cap = cv2.VideoCapture(str(VIDEO / CCTV))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    assert len(frames) == r.frames
    for name, line in r.lines.items():
        scan = xing.line_scan(frames, line).astype(np.float32)
        busy = np.abs(scan - np.median(scan, axis=0)).max(axis=2)  # (frames, length)
        per_frame = (busy > 30).mean(axis=1)
        at = [per_frame[max(int(c.frame) - 2, 0):int(c.frame) + 3].max()
              for c in r.crossings() if c.line == name]
        assert len(at) >= 19, name
        typical = float(np.median(per_frame))
        assert np.median(at) > 2.0 * typical, name
        assert np.mean(np.array(at) > typical) >= 0.9, name


def test_a_malformed_reference_is_reported_and_the_clip_still_runs(tmp_path, monkeypatch,
                                                                   capsys):
    import json

    import cv2

    from services.perception import footage

    videos = tmp_path / "video"
    videos.mkdir()
    writer = cv2.VideoWriter(str(videos / CCTV), cv2.VideoWriter_fourcc(*"MJPG"), 25.0,
                             (320, 240))
    for k in range(30):
        img = np.full((240, 320, 3), 110, np.uint8)
        cv2.rectangle(img, (150, 200 - 3 * k), (180, 220 - 3 * k), (30, 30, 200), -1)
        writer.write(img)
    writer.release()
    refs = tmp_path / "reference"
    refs.mkdir()
    (refs / (Path(CCTV).stem + ".toml")).write_text('clip = "x"\nframes = "many"\n')
    monkeypatch.setattr(xing, "REFERENCE_DIR", refs)
    out = tmp_path / "out"
    code = footage.main(["--video-dir", str(videos), "--clip", CCTV, "--out", str(out)])
    printed = capsys.readouterr()
    err = printed.err
    assert code == 2
    # without --weights the rendered-only weights run, and it says how a site is brought up
    assert "rendered frames only" in printed.out and "train site" in printed.out
    assert "frames must be an integer" in err and "runs without count lines" in err
    report = json.loads((out / "footage.json").read_text())
    assert len(report["bad_references"]) == 1 and str(refs) in report["bad_references"][0]
    (clip,) = report["clips"]
    assert clip["frames"] == 30 and "count_lines" not in clip
    assert (out / (Path(CCTV).stem + "_sheet.png")).is_file()
