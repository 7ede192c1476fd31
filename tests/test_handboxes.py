"""Hand-drawn boxes of a site's frames (services/perception/handboxes.py): the file's checks,
how they enter the site fine-tune's dataset (train.Dataset.from_pseudo_labels), the cross-fit's
sums (sitefolds.hand_box_totals), and the committed boxes of the CCTV clip."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception import crossings as xing
from services.perception.handboxes import HandBoxError, HandBoxes, load_hand_boxes
from services.perception.sitefolds import hand_box_totals
from services.perception.train import HAND_ID_BASE, HAND_ID_STRIDE, Dataset

CCTV_BOXES = xing.REFERENCE_DIR / "highway_cctv_320x240_25fps.boxes.toml"
OVERPASS_BOXES = xing.REFERENCE_DIR / "highway_overpass_320x240.boxes.toml"


def _doc(**frame):
    return {"clip": "site.avi", "frame": [{"index": 4, "boxes": [[1, 10, 10, 30, 20],
                                                                [2, 40, 12, 60, 24]],
                                          "ignore": [[0, 0, 20, 5]], **frame}]}


def test_a_good_file_reads_into_frames_of_boxes_ids_and_ignore_areas(tmp_path):
    p = tmp_path / "b.toml"
    p.write_text('clip = "site.avi"\n[[frame]]\nindex = 7\nboxes = [[3, 1, 2, 11, 12]]\n'
                 '[[frame]]\nindex = 2\nboxes = [[1, 5, 5, 9, 9], [2, 20, 5, 29, 11]]\n'
                 'ignore = [[0, 0, 64, 4]]\n')
    hb = load_hand_boxes(p, (48, 64), 10, "site.avi")
    assert list(hb.frames) == [2, 7] and hb.boxes_total() == 3
    assert hb.frames[2].ids.tolist() == [1, 2]
    assert hb.frames[2].boxes.tolist() == [[5, 5, 9, 9], [20, 5, 29, 11]]
    assert hb.frames[2].ignore.tolist() == [[0, 0, 64, 4]]
    assert hb.frames[7].ignore.shape == (0, 4)


@pytest.mark.parametrize("change, message", [
    (dict(index=-1), "'index' must be a frame number"),
    (dict(index=12), "the clip has 10 frames"),
    (dict(boxes=[[1, 10, 10, 30, 20], [1, 40, 12, 60, 24]]), "box ids repeat"),
    (dict(boxes=[[1.5, 10, 10, 30, 20]]), "whole numbers from 0 to 9999"),
    (dict(boxes=[[10000, 10, 10, 30, 20]]), "whole numbers from 0 to 9999"),
    (dict(boxes=[[-1, 10, 10, 30, 20]]), "whole numbers from 0 to 9999"),
    (dict(boxes=[[10**30, 10, 10, 30, 20]]), "not a finite pixel number"),
    (dict(boxes=[[1, 10, 10, 30, float("inf")]]), "not a finite pixel number"),
    (dict(boxes=[[1, 30, 10, 10, 20]]), "x2 <= x1"),
    (dict(boxes=[[1, 10, 10, 30]]), "expected 5 numbers"),
    (dict(boxes=[[1, 10, 10, 30, 99]]), "outside the 64x48 frame"),
    (dict(ignore=[[0, 0, "a", 5]]), "expected 4 numbers"),
    (dict(boxes=[], ignore=[]), "no boxes and no ignore areas"),
    (dict(colour="red"), "unknown key"),
])
def test_a_bad_entry_is_named_with_its_frame(change, message):
    with pytest.raises(HandBoxError, match=message) as err:
        HandBoxes.from_doc(_doc(**change), "b.toml", (48, 64), 10)
    assert "b.toml" in str(err.value)


def test_bad_files_say_what_is_wrong(tmp_path):
    with pytest.raises(HandBoxError, match="no \\[\\[frame\\]\\] tables"):
        HandBoxes.from_doc({"clip": "x.avi"}, "b.toml")
    doc = _doc()
    doc["frame"].append(dict(doc["frame"][0]))
    with pytest.raises(HandBoxError, match="frame 4: boxed twice"):
        HandBoxes.from_doc(doc, "b.toml")
    p = tmp_path / "b.toml"
    p.write_text("[[frame]\n")
    with pytest.raises(HandBoxError, match="not TOML"):
        load_hand_boxes(p)
    with pytest.raises(HandBoxError, match="cannot read"):
        load_hand_boxes(tmp_path / "none.toml")
    p.write_text('clip = "other.avi"\n[[frame]]\nindex = 1\nboxes = [[1, 1, 1, 2, 2]]\n')
    with pytest.raises(HandBoxError, match="boxes of other.avi, not of site.avi"):
        load_hand_boxes(p, clip_name="site.avi")


def _site(n=12):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(n)]
    # one pseudo-labelled track through every frame
    boxes = {k: [(5, 10.0 + k, 10.0, 30.0 + k, 20.0)] for k in range(n)}
    hand = HandBoxes.from_doc(_doc(), "b.toml", (48, 64), n).frames
    return frames, boxes, hand


def test_a_hand_frame_replaces_its_pseudo_labels_and_is_paired_only_with_itself():
    frames, boxes, hand = _site()
    unsure = {4: [(0.0, 30.0, 10.0, 40.0)], 6: [(0.0, 30.0, 10.0, 40.0)]}
    ds = Dataset.from_pseudo_labels(frames, boxes, width_px=128, unsure=unsure, hand=hand,
                                    hand_repeat=3)
    plain = Dataset.from_pseudo_labels(frames, boxes, width_px=128, unsure=unsure)
    # the frame's slot in the dataset: the frame pairs with itself, three times, and with no
    # other frame
    slot = [i for i, p in enumerate(ds.pairs) if p[0] == p[1]]
    assert len(slot) == 3 and len({int(ds.pairs[i][0]) for i in slot}) == 1
    s = int(ds.pairs[slot[0]][0])
    assert all(s not in (int(a), int(b)) for a, b in ds.pairs if a != b)
    rows = ds.labels_of(s)
    # its labels are the two hand boxes (ids apart from every track's), scaled by 2, and its
    # only 'don't care' row is the hand ignore area: the pseudo-label and unsure box are gone
    pos = rows[rows[:, 6] == 1.0]
    assert sorted(pos[:, 1].tolist()) == [HAND_ID_BASE + HAND_ID_STRIDE * 4 + i for i in (1, 2)]
    assert sorted(pos[:, 2].tolist()) == [2 * 10 + 0.5, 2 * 40 + 0.5]
    care = rows[rows[:, 6] == 0.0]
    assert care[:, 2:6].tolist() == [[0.5, 0.5, 40.5, 10.5]] and (care[:, 1] == -1).all()
    # the other frames keep their pseudo-labels; the pairs (0, 1), (2, 4), (4, 7), (6, 7),
    # (8, 10) lose the two with frame 4, and so frame 2 (frame 6 keeps its unsure box)
    assert _track_frames(plain) == {0, 1, 2, 4, 6, 7, 8, 10}
    assert _track_frames(ds) == {0, 1, 6, 7, 8, 10}
    assert len(ds.labels[ds.labels[:, 1] == -1]) == 2  # frame 4's ignore area, frame 6's


def _track_frames(ds: Dataset) -> set[int]:
    """The clip frames where ds has a positive of track 5 (_site: its box starts at x = 10 + k
    in frame k's pixels, 2 (10 + k) + 0.5 in the dataset's)."""
    r = ds.labels[(ds.labels[:, 1] == 5) & (ds.labels[:, 6] == 1.0)]
    return {int(round((x - 0.5) / 2 - 10)) for x in r[:, 2]}


def test_a_hand_frame_outside_the_allowed_frames_is_not_used():
    frames, boxes, hand = _site()
    allowed = [k != 4 for k in range(len(frames))]
    ds = Dataset.from_pseudo_labels(frames, boxes, width_px=128, allowed=allowed, hand=hand,
                                    hand_repeat=3)
    plain = Dataset.from_pseudo_labels(frames, boxes, width_px=128, allowed=allowed)
    assert (ds.labels == plain.labels).all() and (ds.pairs == plain.pairs).all()
    assert not (ds.labels[:, 1] >= HAND_ID_BASE).any()
    with pytest.raises(ValueError, match="hand_repeat"):
        Dataset.from_pseudo_labels(frames, boxes, width_px=128, hand=hand, hand_repeat=0)


def test_the_folds_hand_box_scores_add_up():
    def part(tp, fp, fn, frames):
        s = {"true_positives": tp, "false_positives": fp, "false_negatives": fn}
        return {"frames": frames, "boxes": tp + fn, "iou_0.5": s, "iou_0.3": s}

    t = hand_box_totals([part(8, 2, 2, [1, 2]), part(1, 3, 9, [5]), part(0, 0, 0, [])])
    assert t["frames"] == 3 and t["boxes"] == 20
    assert t["iou_0.5"]["precision"] == pytest.approx(9 / 14)
    assert t["iou_0.5"]["recall"] == pytest.approx(9 / 20)
    assert hand_box_totals([part(0, 0, 0, [])]) is None and hand_box_totals([]) is None


def test_the_cctv_clips_hand_boxes_read_and_cover_every_fold():
    ref = xing.reference_for("highway_cctv_320x240_25fps.avi")
    hb = load_hand_boxes(CCTV_BOXES, (240, 320), ref.frames, ref.clip)
    assert len(hb.frames) >= 20 and hb.boxes_total() >= 150
    # frames in each third of the clip (each fold of `eval site-folds` holds some out)
    thirds = {k * 3 // ref.frames for k in hb.frames}
    assert thirds == {0, 1, 2}
    for k, fb in hb.frames.items():
        # boxes of vehicles, not slivers or the whole road (the widest: a lorry near the camera)
        w, h = fb.boxes[:, 2] - fb.boxes[:, 0], fb.boxes[:, 3] - fb.boxes[:, 1]
        assert (w >= 3).all() and (h >= 3).all() and (w <= 200).all(), k


def test_train_site_finds_a_clips_own_hand_boxes_by_its_name():
    from services.perception.finetune import clip_hand_boxes

    assert clip_hand_boxes("highway_cctv_320x240_25fps.avi") == CCTV_BOXES
    assert clip_hand_boxes("/any/folder/highway_cctv_320x240_25fps.avi") == CCTV_BOXES
    assert clip_hand_boxes("highway_overpass_320x240.avi") == OVERPASS_BOXES
    assert clip_hand_boxes("some_other_camera.avi") is None


def test_the_overpass_clips_hand_boxes_read_and_hold_its_box_truck():
    hb = load_hand_boxes(OVERPASS_BOXES, (240, 320), 1700, "highway_overpass_320x240.avi")
    assert sorted(hb.frames) == [160, 175, 190, 205, 220, 235, 250, 265, 280, 290]
    assert hb.boxes_total() == 38
    # the truck is the tallest box of each frame from 190 on, and grows as it nears
    tallest = [float((fb.boxes[:, 3] - fb.boxes[:, 1]).max())
               for k, fb in sorted(hb.frames.items()) if 190 <= k < 280]
    assert tallest == sorted(tallest) and tallest[-1] > 100
