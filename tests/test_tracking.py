"""The tracker core (services/perception/core.py) and the MOT metrics wrapper (mot.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.perception.core import Detections, Tracker, TrackerInputError, TrackerParams
from services.perception.mot import MotFileError, evaluate, read_mot

REF = Path(__file__).resolve().parents[2] / "shared" / "data" / "mot-reference" / "TUD-Campus"


@pytest.mark.shared_data
def test_metrics_wrapper_gives_the_known_answer_on_tud_campus():
    # ../shared/data/README.md: MOTA 0.5265, IDF1 0.5577, 7 ID switches, HOTA 0.3914
    # (DetA 0.418, AssA 0.369), by motmetrics 1.4.0 and trackeval 1.3.0
    m = evaluate(read_mot(REF / "gt.txt", min_conf=0.5), read_mot(REF / "test.txt"))
    assert m["MOTA"] == pytest.approx(0.5265, abs=5e-5)
    assert m["IDF1"] == pytest.approx(0.5577, abs=5e-5)
    assert m["IDSW"] == 7
    assert m["HOTA"] == pytest.approx(0.3914, abs=5e-5)
    assert m["DetA"] == pytest.approx(0.418, abs=5e-4)
    assert m["AssA"] == pytest.approx(0.369, abs=5e-4)


def test_a_bad_mot_file_names_file_and_line(tmp_path):
    f = tmp_path / "bad.txt"
    f.write_text("1,1,10,10,5,5,1\n2,x,10,10,5,5,1\n")
    with pytest.raises(MotFileError, match=r"bad.txt:2"):
        read_mot(f)


def _scene(seed: int, n_frames: int = 120, dropout: float = 0.0):
    """Cars driving down the image and growing (approaching), each with its own appearance:
    gt rows, detections per frame (noisy boxes, noisy embeddings, some dropped)."""
    rng = np.random.default_rng(seed)
    n_cars = 8
    emb = rng.normal(size=(n_cars, 32))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    start = rng.uniform(0, 60, n_cars).astype(int)
    lane_x = rng.choice([200.0, 300.0, 400.0], n_cars)
    gt, frames = {}, []
    for k in range(n_frames):
        boxes, embs, ids = [], [], []
        for c in range(n_cars):
            age = k - start[c]
            if age < 0 or age > 80:
                continue
            y = 60.0 + 3.0 * age
            h = 10.0 + 0.5 * age
            w = 1.3 * h
            x = lane_x[c] + 0.02 * age * (lane_x[c] - 300.0)
            box = np.array([x - w / 2, y - h / 2, x + w / 2, y + h / 2])
            gt.setdefault(k + 1, []).append((c + 1, box[0], box[1], w, h))
            if rng.random() < dropout:
                continue
            boxes.append(box + rng.normal(0, 0.05 * h, 4))
            e = emb[c] + rng.normal(0, 0.05, 32)
            embs.append(e / np.linalg.norm(e))
            ids.append(c)
        n = len(boxes)
        frames.append(Detections(np.array(boxes).reshape(-1, 4), rng.uniform(0.6, 1.0, n),
                                 np.zeros(n, dtype=int),
                                 np.array(embs, dtype=np.float32).reshape(-1, 32)))
    return gt, frames


def _run(mode: str, frames, **kw):
    tr = Tracker(TrackerParams(mode=mode, **kw))
    out = {}
    for k, det in enumerate(frames):
        for t in tr.update(det, k / 25.0):
            x1, y1, x2, y2 = t.box
            out.setdefault(k + 1, []).append((t.track_id, x1, y1, x2 - x1, y2 - y1))
    return out, tr


def test_default_tracker_keeps_ids_through_dropouts_where_the_paper_mode_does_not():
    gt, frames = _scene(1, dropout=0.15)
    m_def = evaluate(gt, _run("default", frames)[0], range(1, len(frames) + 1))
    m_pap = evaluate(gt, _run("paper", frames)[0], range(1, len(frames) + 1))
    # one missed detection ends a paper-mode track: a new id for the same car each time
    assert m_pap["IDSW"] > 10
    assert m_def["IDSW"] <= 2
    assert m_def["IDF1"] > 0.9 and m_def["HOTA"] > m_pap["HOTA"]


def test_without_dropouts_both_modes_track_every_car_with_one_id():
    gt, frames = _scene(2)
    for mode in ("paper", "default"):
        m = evaluate(gt, _run(mode, frames)[0], range(1, len(frames) + 1))
        assert m["IDSW"] == 0, mode
        assert m["tracker_ids"] == m["gt_ids"], mode
        assert m["IDF1"] > 0.95, mode


def test_one_frame_false_positives_never_become_tracks():
    gt, frames = _scene(3)
    rng = np.random.default_rng(0)
    noisy = []
    for det in frames:
        fp = np.array([[rng.uniform(0, 600), rng.uniform(0, 300)]])
        box = np.hstack([fp, fp + 20.0])
        e = rng.normal(size=(1, 32))
        e /= np.linalg.norm(e)
        noisy.append(Detections(np.vstack([det.boxes, box]), np.append(det.scores, 0.9),
                                np.append(det.classes, 0),
                                np.vstack([det.embeddings, e.astype(np.float32)])))
    out, tr = _run("default", noisy)
    m = evaluate(gt, out, range(1, len(frames) + 1))
    assert m["FP"] == 0 and m["IDSW"] == 0


def test_a_second_box_on_a_tracked_car_is_not_a_new_vehicle():
    """A detector that sometimes puts a second, shifted box on a car (a real clip's vans and
    lorries): with the birth rule one id per car, without it extra ids."""
    gt, frames = _scene(4)
    rng = np.random.default_rng(1)
    doubled = []
    for det in frames:
        n = len(det.boxes)
        extra = rng.random(n) < 0.3
        h = (det.boxes[extra, 3] - det.boxes[extra, 1])[:, None]
        box2 = det.boxes[extra] + np.array([0.15, 0.1, 0.15, 0.1]) * h  # IoU about 0.7
        e2 = det.embeddings[extra] + rng.normal(0, 0.3, (int(extra.sum()), 32))
        e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
        doubled.append(Detections(np.vstack([det.boxes, box2]),
                                  np.append(det.scores, rng.uniform(0.6, 1.0, extra.sum())),
                                  np.zeros(n + int(extra.sum()), dtype=int),
                                  np.vstack([det.embeddings, e2.astype(np.float32)])))
    frames_range = range(1, len(frames) + 1)
    out, tr = _run("default", doubled)
    m = evaluate(gt, out, frames_range)
    out_all, tr_all = _run("default", doubled, birth_max_iou=1.0)
    m_all = evaluate(gt, out_all, frames_range)
    assert tr.counters.duplicate_births > 100 and tr_all.counters.duplicate_births == 0
    # without the rule the second boxes become vehicles of their own; with it, at most one
    assert m["tracker_ids"] <= m["gt_ids"] + 1 and m["IDSW"] <= 1
    assert m_all["tracker_ids"] >= m["tracker_ids"] + 3
    assert m_all["FP"] > 3 * m["FP"]


def test_cars_side_by_side_still_get_a_track_each():
    # two cars abreast, boxes touching (IoU 0): both start tracks in the same frame
    e = np.eye(2, 32, dtype=np.float32)
    tr = Tracker(TrackerParams())
    for k in range(4):
        box = np.array([[100.0, 50.0 + k, 140.0, 80.0 + k], [140.0, 50.0 + k, 180.0, 80.0 + k]])
        out = tr.update(Detections(box, np.array([0.9, 0.9]), np.zeros(2, dtype=int), e),
                        k / 25.0)
    assert sorted(t.track_id for t in out) == [1, 2]
    assert tr.counters.duplicate_births == 0


def test_contact_point_is_the_bottom_centre_and_centre_is_the_middle():
    det = Detections(np.array([[100.0, 50.0, 140.0, 80.0]]), np.array([0.9]),
                     np.array([0]), np.ones((1, 4), dtype=np.float32) / 2.0)
    for point, want in (("contact", (120.0, 80.0)), ("centre", (120.0, 65.0))):
        tr = Tracker(TrackerParams(position_point=point, min_hits=1))
        (t,) = tr.update(det, 0.0)
        assert t.point_px == want


def test_bad_frames_are_rejected_counted_and_change_nothing():
    tr = Tracker()
    good = Detections(np.array([[0.0, 0.0, 10.0, 10.0]]), np.array([0.9]), np.array([0]),
                      np.ones((1, 2), dtype=np.float32) / np.sqrt(2))
    tr.update(good, 1.0)
    bad = [
        (good, 1.0),  # not after the previous frame
        (good, float("nan")),
        (Detections(np.array([[0.0, 0.0, np.nan, 10.0]]), np.array([0.9]), np.array([0]),
                    good.embeddings), 2.0),
        (Detections(np.zeros((2, 4)), np.array([0.9]), np.array([0]), good.embeddings), 2.0),
    ]
    for det, t in bad:
        with pytest.raises(TrackerInputError):
            tr.update(det, t)
    assert tr.counters.rejected_frames == 4 and tr.counters.frames == 1
    assert len(tr.update(good, 2.0)) == 1  # the track goes on (hits 2)
    with pytest.raises(ValueError):
        TrackerParams(mode="magic")


def _dets(boxes, scores, dim=4, first_unit=0):
    emb = np.zeros((len(boxes), dim), dtype=np.float32)
    for i in range(len(boxes)):
        emb[i, (first_unit + i) % dim] = 1.0
    return Detections(np.asarray(boxes, float).reshape(-1, 4), np.asarray(scores, float),
                      np.zeros(len(boxes), dtype=int), emb)


def test_a_second_scale_adds_tall_boxes_and_replaces_weaker_ones_it_overlaps():
    from services.perception.core import merge_second_scale

    first = _dets([[0, 0, 20, 20], [100, 50, 160, 130], [200, 0, 220, 30]], [0.9, 0.3, 0.8])
    second = _dets([[102, 48, 162, 128],   # on the weak tall box, scores higher: replaces it
                    [98, 52, 158, 132],    # the same box, lower: the better one wins
                    [0, 100, 90, 200],     # tall and on nothing: added
                    [201, 1, 219, 29],     # short: dropped, whatever it scores
                    [200, -10, 220, 40]],  # tall, on the confident box, lower: left out
                   [0.6, 0.4, 0.5, 0.99, 0.7], first_unit=1)
    out = merge_second_scale(first, second, min_height_px=50)
    assert len(out) == 4
    np.testing.assert_allclose(out.boxes[0], [0, 0, 20, 20])
    np.testing.assert_allclose(out.boxes[1], [102, 48, 162, 128])
    assert out.scores[1] == 0.6
    np.testing.assert_array_equal(out.embeddings[1], second.embeddings[0])  # its own embedding
    np.testing.assert_allclose(out.boxes[2], [200, 0, 220, 30])
    assert out.scores[2] == 0.8
    np.testing.assert_allclose(out.boxes[3], [0, 100, 90, 200])
    np.testing.assert_array_equal(out.embeddings[3], second.embeddings[2])
    # the inputs are left as they were
    np.testing.assert_allclose(first.boxes[1], [100, 50, 160, 130])


def test_a_second_scale_on_an_empty_frame_and_bad_arguments():
    from services.perception.core import merge_second_scale

    second = _dets([[0, 0, 50, 80], [0, 0, 10, 10]], [0.7, 0.9])
    out = merge_second_scale(Detections.empty(4), second, min_height_px=40)
    assert len(out) == 1 and out.scores[0] == 0.7
    first = _dets([[0, 0, 10, 10]], [0.5])
    assert merge_second_scale(first, _dets([], []), 40) is first
    with pytest.raises(ValueError, match="min_iou"):
        merge_second_scale(first, second, 40, min_iou=0.0)
    with pytest.raises(ValueError, match="embeddings"):
        merge_second_scale(first, _dets([[0, 0, 50, 80]], [0.7], dim=8), 40)


def test_a_box_many_times_a_tracks_area_is_not_that_track_with_the_area_gate():
    """A car's track beside a lorry that appears overlapping it and looking alike: without the
    gate the car's track takes the lorry's box (a track on two vehicles); with it the lorry
    starts a track of its own and the car's track waits for the car."""
    assert TrackerParams().max_area_ratio == 4.0
    e = np.zeros((2, 32), dtype=np.float32)
    e[0, 0] = 1.0
    e[1, :2] = (0.8, 0.6)  # cosine 0.8 with the car
    car = np.array([[93.0, 171.0, 129.0, 203.0]])
    lorry = np.array([[123.0, 97.0, 248.0, 240.0]])  # 15 times the car's area, IoU 0.03

    def run(**kw):
        tr = Tracker(TrackerParams(**kw))
        for k in range(3):
            tr.update(Detections(car + [0, -k, 0, -k], np.array([0.9]), np.zeros(1, int), e[:1]),
                      k / 25.0)
        out = tr.update(Detections(lorry, np.array([0.9]), np.zeros(1, int), e[1:]), 3 / 25.0)
        return tr, out

    tr, out = run(max_area_ratio=math.inf)
    assert [o.track_id for o in out] == [1]  # the car's id now on the lorry
    assert tr.counters.area_gated == 0
    tr, out = run()  # the default gate, 4
    assert tr.counters.area_gated == 1
    assert all(o.track_id != 1 for o in out)
    assert [t.track_id for t in tr.tracks] == [1, 2]  # the car's track kept, the lorry's new
    with pytest.raises(ValueError, match="max_area_ratio"):
        TrackerParams(max_area_ratio=0.5)
