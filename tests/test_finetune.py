"""Site bootstrapping fine-tune (services/perception/finetune.py): the pseudo-label dataset of
the real CCTV clip, a reproducible fine-tune from the committed weights, the command's files and
its errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.perception import finetune
from services.perception.bootstrap import BootstrapParams, pseudo_label
from services.perception.model import WEIGHTS_DIR, WEIGHTS_FILE, Detector, load_model
from services.perception.train import Dataset, pseudo_label_table, train

CLIP = Path(__file__).resolve().parents[2] / "shared" / "data" / "video" / \
    "highway_cctv_320x240_25fps.avi"
OVERLAY = (0, 0, 130, 25)  # the CCTV clip's camera text, top left
N_FRAMES = 120

needs_clip = pytest.mark.skipif(not CLIP.is_file(), reason=f"shared clip {CLIP} is absent")


@pytest.fixture(scope="module")
def clip_part():
    if not CLIP.is_file():
        pytest.skip(f"shared clip {CLIP} is absent")
    frames, fps = finetune.read_clip(CLIP, 25.0, max_frames=N_FRAMES)
    pl = pseudo_label(iter(frames), BootstrapParams(mask_boxes=(OVERLAY,)), fps=fps)
    return frames, pl


@pytest.fixture(scope="module")
def site_ds(clip_part) -> Dataset:
    frames, pl = clip_part
    return Dataset.from_pseudo_labels(frames, pl.boxes, width_px=640)


@needs_clip
def test_pseudo_label_dataset_has_upscaled_frames_labels_inside_and_matching_pair_ids(
        clip_part, site_ds):
    frames, pl = clip_part
    ds = site_ds
    assert len(frames) == N_FRAMES
    assert ds.frames.shape[1:] == (480, 640, 3) and ds.frames.dtype == np.uint8
    assert ds.labels.shape[1] == 8 and len(ds.pairs) >= 20
    positive = ds.labels[:, 6] == 1.0
    assert positive.sum() >= 100
    # every label in the upscaled frame, with a real size
    x1, y1, x2, y2 = ds.labels[:, 2:6].T
    assert (x1 >= 0.5).all() and (y1 >= 0.5).all()
    # (a blob box ends at x + width: half a source pixel past the last pixel centre)
    assert (x2 <= 640.5 + 1e-9).all() and (y2 <= 480.5 + 1e-9).all()
    assert (x2 - x1 >= 2).all() and (y2 - y1 >= 2).all()
    # labels are the pseudo-labels scaled by 2 (pixel centres: u' = 2 u + 0.5)
    first = min(pl.boxes)
    row = pl.boxes[first][0]
    k = int(np.flatnonzero(np.isin(ds.labels[:, 1], [row[0]]) & positive)[0])
    assert ds.labels[k, 2:6] == pytest.approx([2 * v + 0.5 for v in row[1:]])
    # pairs are 1-3 frames apart and name the same vehicle alike: a shared id's box moves by
    # less than its own size (a blob cut by the image edge changes shape, so not always by
    # little), and typically by a few pixels
    shifts = []
    for a, b in ds.pairs:
        la, lb = ds.labels_of(int(a)), ds.labels_of(int(b))
        la, lb = la[la[:, 6] == 1.0], lb[lb[:, 6] == 1.0]
        for r in la:
            m = lb[lb[:, 1] == r[1]]
            if len(m):
                ca = (r[2:4] + r[4:6]) / 2
                cb = (m[0, 2:4] + m[0, 4:6]) / 2
                shifts.append(float(np.linalg.norm(ca - cb)))
                side = max(r[4] - r[2], r[5] - r[3], m[0, 4] - m[0, 2], m[0, 5] - m[0, 3])
                assert shifts[-1] < side, (a, b, r, m)
        assert len(set(la[:, 1])) == len(la)  # one box per id and frame
    assert len(shifts) >= 2 * len(ds.pairs)
    assert np.median(shifts) < 20.0
    # the 'don't care' rows are interpolated inside their own track's span
    table = pseudo_label_table(pl.boxes, N_FRAMES)
    for f, rows in table.items():
        for r in rows[rows[:, 5] == 0.0]:
            frames_of = [g for g, rs in pl.boxes.items() if any(q[0] == r[0] for q in rs)]
            assert min(frames_of) < f < max(frames_of)


@needs_clip
def test_unsure_foreground_is_dont_care_and_not_a_kept_box(clip_part, site_ds):
    from services.perception.bootstrap import UNSURE_IOU
    from services.perception.core import iou_xyxy

    frames, pl = clip_part
    # a busy motorway: groups of touching cars, short and still tracks
    assert sum(len(v) for v in pl.unsure.values()) >= 50
    for k, boxes in pl.unsure.items():
        kept = np.array([r[1:] for r in pl.boxes.get(k, [])]).reshape(-1, 4)
        if len(kept):
            assert iou_xyxy(np.array(boxes), kept).max() < UNSURE_IOU, k
    ds = Dataset.from_pseudo_labels(frames, pl.boxes, width_px=640, unsure=pl.unsure)
    extra = ds.labels[ds.labels[:, 1] == -1]
    kept_frames = {int(f) for f in site_ds.labels[:, 0]}
    assert len(extra) >= 50
    assert (extra[:, 6] == 0.0).all()  # 'don't care', never a positive or an identity
    # the positives are the same with or without them
    assert (ds.labels[ds.labels[:, 1] != -1] == site_ds.labels).all()
    assert {int(f) for f in ds.labels[:, 0]} >= kept_frames


def test_a_dont_care_box_over_a_vehicle_keeps_that_vehicles_centre():
    from services.perception.train import _heat_target

    boxes = np.array([[40.0, 40.0, 72.0, 64.0],    # a vehicle
                      [20.0, 20.0, 120.0, 90.0],   # a blob over it and its neighbours
                      [150.0, 20.0, 200.0, 60.0]])  # unsure foreground elsewhere
    positive = np.array([True, False, False])
    heat, weight = _heat_target(boxes, positive, ~positive, (32, 64), 4, 1)
    r, c = np.unravel_index(np.argmax(heat[0]), heat[0].shape)
    assert heat[0, r, c] == 1.0 and weight[0, r, c] == 1.0
    assert weight[0, r - 1:r + 2, c - 1:c + 2].min() == 1.0
    assert weight[0, 6, 6] == 0.0  # the rest of the blob is 'don't care'
    assert weight[0, 10, 45] == 0.0  # and so is the other unsure box
    assert weight[0, 28, 10] == 1.0  # the road is background


def test_a_vehicle_cut_by_the_crop_is_a_positive_only_from_min_kept():
    from services.perception.train import TrainConfig, make_batch

    # a frame as wide as the crop and three crops tall, one vehicle as tall as the frame: at
    # zoom 1 every crop keeps a third of its box (the frame's bottom padding aside)
    frame = np.full((1, 960, 384, 3), 90, np.uint8)
    labels = np.array([[0, 1, 142.0, 0.0, 242.0, 959.0, 1.0, 1.0]])
    ds = Dataset(frame, labels, np.array([[0, 0]]))
    for share, centres in ((0.3, 2), (0.6, 0)):
        tcfg = TrainConfig(crop_w_px=384, crop_h_px=320, scale_range=(1.0, 1.0),
                           positive_min_kept=share)
        for seed in range(5):
            batch = make_batch(ds, np.array([0]), np.random.default_rng(seed), tcfg, 4)
            assert len(batch.centre_index) == centres, (share, seed)
            if centres:   # its box is the part inside the crop, centred in it
                cell_y = batch.centre_index[0, 1].item()
                assert 0 <= cell_y < 80
                assert abs(batch.size_target[0, 0].item() - np.log(100.0)) < 0.05
            else:         # not background either: 'don't care' under the box
                assert batch.neg_weight[0, 0, 40, 48].item() == 0.0
                assert batch.neg_weight[0, 0, 40, 10].item() == 1.0


@needs_clip
def test_fine_tune_from_the_committed_weights_is_reproducible(site_ds):
    tcfg = dataclasses.replace(finetune.FINETUNE, steps=4, warmup_steps=2, seed=3)
    init = WEIGHTS_DIR / WEIGHTS_FILE
    a = train(site_ds, tcfg, init=init)
    b = train(site_ds, tcfg, init=init)
    start = load_model(init).state_dict()
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert a.history == b.history
    assert all(np.isfinite(h["total"]) for h in a.history)
    # it did start from the committed weights and moved from them
    assert any(not torch.equal(sa[k], start[k]) for k in sa)
    drift = max(float((sa[k].float() - start[k].float()).abs().max()) for k in sa
                if sa[k].is_floating_point() and "running" not in k)
    assert drift < 0.2


@needs_clip
def test_site_command_writes_loadable_weights_and_a_report(tmp_path, capsys):
    out = tmp_path / "site"
    # one hand-boxed frame in the training part, one in the held-out part (a made-up box: this
    # checks the plumbing, not the boxes)
    boxes = tmp_path / "boxes.toml"
    boxes.write_text(f'clip = "{CLIP.name}"\n[[frame]]\nindex = 40\nboxes = [[1, 100, 100, '
                     '130, 120]]\n[[frame]]\nindex = 120\nboxes = [[1, 100, 100, 130, 120]]\n'
                     'ignore = [[250, 0, 320, 30]]\n')
    bad = tmp_path / "bad.toml"
    bad.write_text('[[frame]]\nindex = 40\nboxes = [[1, 300, 100, 330, 120]]\n')
    assert finetune.main(["--clip", str(CLIP), "--out", str(out), "--max-frames", "150",
                          "--boxes", str(bad)]) == 2
    assert f"{bad}: frame 40: box [300.0, 100.0, 330.0, 120.0] lies outside the 320x240 frame" \
        in capsys.readouterr().err
    assert not out.exists()
    rc = finetune.main(["--clip", str(CLIP), "--out", str(out), "--steps", "3",
                        "--max-frames", "150", "--seed", "1", "--boxes", str(boxes)])
    assert rc == 0
    det = Detector(out / WEIGHTS_FILE)
    assert len(det.detect(np.zeros((96, 160, 3), np.uint8)).scores) >= 0
    report = json.loads((out / "site.json").read_text())
    assert report["frames"] == 150 and report["heldout_frames"] == [105, 149]
    assert report["heldout_frame_count"] == 45 and report["steps_done"] == 3
    for side in ("before", "after"):
        d = report[side]["detector"]["iou_0.5"]
        assert 0.0 <= d["precision"] <= 1.0 and 0.0 <= d["recall"] <= 1.0
        assert report[side]["frames"] == 45
    assert "not ground truth" in report["note"]
    assert report["hand_boxes"]["trained_on"] == [40]
    assert report["hand_boxes"]["held_out"] == [120]
    for side in ("before", "after"):
        h = report[side]["hand_boxes"]
        assert h["frames"] == [120] and h["boxes"] == 1
        d = h["iou_0.5"]
        assert d["true_positives"] + d["false_negatives"] == 1
    text = capsys.readouterr().out
    assert "NOT ground truth" in text and "before" in text and "after" in text
    assert "hand boxes" in text and "1 frames trained on, 1 held out" in text


@needs_clip
def test_site_command_uses_the_clips_own_hand_boxes_within_the_frames_read(tmp_path):
    from services.perception.handboxes import load_hand_boxes

    out = tmp_path / "site"
    # 120 frames: the default held-out part is 84-119; the committed hand frames before it are
    # trained on, those in it scored, the rest lie past the frames read
    own = sorted(load_hand_boxes(finetune.clip_hand_boxes(CLIP.name)).frames)
    trained, scored = [k for k in own if k < 84], [k for k in own if 84 <= k < 120]
    assert trained and scored
    assert finetune.main(["--clip", str(CLIP), "--out", str(out), "--steps", "1",
                          "--max-frames", "120"]) == 0
    report = json.loads((out / "site.json").read_text())
    assert report["hand_boxes"]["file"].endswith("highway_cctv_320x240_25fps.boxes.toml")
    assert report["hand_boxes"]["trained_on"] == trained
    assert report["hand_boxes"]["held_out"] == scored
    assert report["after"]["hand_boxes"]["frames"] == scored
    assert finetune.main(["--clip", str(CLIP), "--out", str(out), "--steps", "1",
                          "--max-frames", "120", "--no-boxes"]) == 0
    report = json.loads((out / "site.json").read_text())
    assert report["hand_boxes"] is None and "hand_boxes" not in report["after"]


OVERPASS = CLIP.parent / "highway_overpass_320x240.avi"


@needs_clip
def test_site_command_trains_on_another_clips_hand_frames_too(tmp_path, capsys):
    import cv2

    from services.perception.handboxes import load_hand_boxes

    if not OVERPASS.is_file():
        pytest.skip(f"shared clip {OVERPASS} is absent")
    out = tmp_path / "site"
    assert finetune.main(["--clip", str(CLIP), "--out", str(out), "--steps", "1",
                          "--max-frames", "120", "--no-boxes"]) == 0
    alone = json.loads((out / "site.json").read_text())
    assert alone["other_clips"] == []
    assert finetune.main(["--clip", str(CLIP), "--out", str(out), "--steps", "1",
                          "--max-frames", "120", "--no-boxes", "--boxes-repeat", "2",
                          "--other-clip", str(OVERPASS)]) == 0
    report = json.loads((out / "site.json").read_text())
    hb = load_hand_boxes(finetune.clip_hand_boxes(OVERPASS.name))
    (o,) = report["other_clips"]
    assert o["clip"] == OVERPASS.name and o["frames"] == sorted(hb.frames)
    assert o["boxes"] == hb.boxes_total() and o["pairs"] == 2 * len(hb.frames)
    # the site's own dataset is the same; the other clip's pairs come on top of it
    assert report["dataset"] == alone["dataset"]
    assert f"other clip {OVERPASS.name}: {len(hb.frames)} hand-boxed frames" \
        in capsys.readouterr().out
    # an other clip without hand boxes, a missing one, the site's own clip: exit code 2
    plain = tmp_path / "plain_camera.avi"
    vw = cv2.VideoWriter(str(plain), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for _ in range(3):
        vw.write(np.zeros((48, 64, 3), np.uint8))
    vw.release()
    for other, says in ((plain, "no hand boxes for it"),
                        (tmp_path / "nowhere.avi", "no such clip"),
                        (CLIP, "the site's own clip")):
        assert finetune.main(["--clip", str(CLIP), "--out", str(tmp_path / "x"), "--steps",
                              "1", "--max-frames", "120", "--other-clip", str(other)]) == 2
        assert f"--other-clip {other}: " in (err := capsys.readouterr().err) and says in err
    assert not (tmp_path / "x").exists()


def test_a_missing_clip_or_weights_is_exit_code_2_naming_the_file(tmp_path, capsys):
    missing = tmp_path / "no_such_clip.avi"
    assert finetune.main(["--clip", str(missing), "--out", str(tmp_path / "o")]) == 2
    assert str(missing) in capsys.readouterr().err
    clip = tmp_path / "clip.avi"
    clip.write_bytes(b"not a video")
    weights = tmp_path / "none.pt"
    assert finetune.main(["--clip", str(clip), "--init", str(weights)]) == 2
    assert str(weights) in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not weights")
    assert finetune.main(["--clip", str(clip), "--init", str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err
    # an unreadable video
    assert finetune.main(["--clip", str(clip), "--out", str(tmp_path / "o")]) == 2
    assert str(clip) in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_bad_labeller_options_are_exit_code_2_before_any_clip_is_read(tmp_path, capsys):
    clip = tmp_path / "never_read.avi"  # does not exist: the options are checked first
    for opt, msg in ((["--carry-frames", "-1"], "--carry-frames"),
                     (["--max-gap-frames", "-5"], "--max-gap-frames"),
                     (["--max-size-ratio", "-0.5"], "--max-size-ratio"),
                     (["--carry-perspective", "--carry-frames", "0"], "--carry-perspective"),
                     (["--boxes-repeat", "0"], "--boxes-repeat"),
                     (["--boxes", str(tmp_path / "none.toml")], "none.toml"),
                     (["--boxes", "b.toml", "--no-boxes"], "--no-boxes")):
        assert finetune.main(["--clip", str(clip), *opt]) == 2
        err = capsys.readouterr().err
        assert msg in err and str(clip) not in err


def test_the_help_of_train_site_and_site_folds_prints(capsys):
    from services.perception import sitefolds

    # a bare % in a help string once made --help itself raise
    for main in (finetune.main, sitefolds.main):
        with pytest.raises(SystemExit) as done:
            main(["--help"])
        assert done.value.code == 0
    out = capsys.readouterr().out
    assert "30 %" in out and "--no-boxes" in out and "--score-boxes" in out


# -- rehearsal: rendered pairs mixed into the site's ---------------------------------------------

TINY_RENDERED = dataclasses.replace(finetune.REHEARSAL, train_seeds=(1,), cameras_per_seed=3,
                                    pairs_per_camera=2)


@pytest.fixture(scope="module")
def rendered_ds(tmp_path_factory) -> tuple[Dataset, Path]:
    """Six rendered pairs (lorries; the site's camera and two turned round), cached where the
    rehearsal tests look for them."""
    from services.perception.train import load_or_render

    cache = tmp_path_factory.mktemp("perception-data")
    return load_or_render(TINY_RENDERED, cache, lambda msg: None), cache


def test_a_subset_keeps_its_pairs_frames_and_labels(rendered_ds):
    ds, _ = rendered_ds
    assert len(ds.pairs) == 6
    sub = ds.subset([4, 1])
    assert len(sub.pairs) == 2 and len(sub.frames) == 4
    for (a, b), (sa, sb) in zip(ds.pairs[[4, 1]], sub.pairs, strict=True):
        for k, sk in ((a, sa), (b, sb)):
            assert np.array_equal(np.asarray(ds.frames[k]), sub.frames[sk])
            want, got = ds.labels_of(int(k)), sub.labels_of(int(sk))
            assert len(want) > 0 and np.array_equal(want[:, 1:], got[:, 1:])
            assert (got[:, 0] == sk).all()


@needs_clip
def test_concat_of_site_and_rendered_pairs_keeps_sizes_apart_and_ids_distinct(site_ds,
                                                                              rendered_ds,
                                                                              tmp_path):
    from services.perception.model import load_model
    from services.perception.train import make_batch

    rendered, _ = rendered_ds
    both = Dataset.concat([site_ds, rendered])
    n_site = len(site_ds.frames)
    assert isinstance(both.frames, list)  # 640x480 and 640x360 frames side by side
    assert both.frames[0].shape == (480, 640, 3) and both.frames[-1].shape == (360, 640, 3)
    with pytest.raises(ValueError, match="differing sizes"):
        both.save(tmp_path / "mixed")
    assert len(both.pairs) == len(site_ds.pairs) + len(rendered.pairs)
    assert np.array_equal(both.pairs[len(site_ds.pairs):], rendered.pairs + n_site)
    for k in (0, n_site - 1):
        assert np.array_equal(both.labels_of(k), site_ds.labels_of(k))
    for k in range(len(rendered.frames)):
        got, want = both.labels_of(n_site + k), rendered.labels_of(k)
        assert np.array_equal(got[:, 2:], want[:, 2:]) and (got[:, 0] == n_site + k).all()
    site_ids = {int(v) for v in site_ds.labels[:, 1] if v >= 0}
    moved = both.labels[both.labels[:, 0] >= n_site, 1]
    assert site_ids and not site_ids & {int(v) for v in moved if v >= 0}
    # a vehicle keeps one id across its pair's two frames
    a, b = both.pairs[-1]
    assert set(both.labels_of(int(a))[:, 1]) & set(both.labels_of(int(b))[:, 1])
    # ids move past the previous parts' largest by exactly that; 'don't care' (-1) stays
    tiny = Dataset(np.zeros((2, 48, 64, 3), np.uint8),
                   np.array([[0, -1, 1, 1, 9, 9, 0, 1], [1, 7, 2, 2, 8, 8, 1, 1]], float),
                   np.array([[0, 1]]))
    mixed = Dataset.concat([tiny, rendered])
    assert mixed.labels_of(0)[:, 1].tolist() == [-1.0] and mixed.labels_of(1)[0, 1] == 7
    assert np.array_equal(mixed.labels[mixed.labels[:, 0] >= 2, 1],
                          rendered.labels[:, 1] + 8)
    # a batch of a site pair and a rendered pair, each cropped from its own frame
    model = load_model(WEIGHTS_DIR / WEIGHTS_FILE)
    batch = make_batch(both, np.array([0, len(both.pairs) - 1]), np.random.default_rng(0),
                       finetune.FINETUNE, model.stride)
    assert batch.images.shape == (4, 3, finetune.FINETUNE.crop_h_px,
                                  finetune.FINETUNE.crop_w_px)
    assert len(batch.centre_index) > 0


def test_rehearsal_pairs_are_drawn_by_seed_and_bounded(rendered_ds):
    from services.perception.train import rehearsal_dataset

    ds, cache = rendered_ds
    a = rehearsal_dataset(TINY_RENDERED, 3, 5, cache, lambda msg: None)
    b = rehearsal_dataset(TINY_RENDERED, 3, 5, cache, lambda msg: None)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.frames, b.frames)
    assert len(a.pairs) == 3 and len(a.frames) == 6
    # the drawn pairs' frames are the rendered ones, and another seed draws other pairs
    for f in a.frames:
        assert any(np.array_equal(f, g) for g in ds.frames)
    draws = [rehearsal_dataset(TINY_RENDERED, 3, s, cache, lambda msg: None).frames
             for s in (6, 7, 8)]
    assert any(not np.array_equal(a.frames, d) for d in draws)
    with pytest.raises(ValueError, match="--rehearse-pairs 7: the rendered data have 6 "
                                         "pairs"):
        rehearsal_dataset(TINY_RENDERED, 7, 5, cache, lambda msg: None)


@needs_clip
def test_site_command_mixes_in_rendered_pairs(tmp_path, rendered_ds, monkeypatch, capsys):
    _, cache = rendered_ds
    monkeypatch.setattr(finetune, "REHEARSAL", TINY_RENDERED)
    monkeypatch.setattr(finetune, "DATA_CACHE", cache)
    out = tmp_path / "site"
    assert finetune.main(["--clip", str(CLIP), "--out", str(out), "--steps", "2",
                          "--max-frames", "120", "--rehearse-pairs", "4",
                          "--crop", "384x192", "--scale-range", "0.67:1.5",
                          "--min-kept", "0.35"]) == 0
    report = json.loads((out / "site.json").read_text())
    t = report["train_config"]  # the options, not the defaults (384x320, 0.5-2)
    assert (t["crop_w_px"], t["crop_h_px"], t["scale_range"]) == (384, 192, [0.67, 1.5])
    assert t["positive_min_kept"] == 0.35 and finetune.FINETUNE.positive_min_kept == 0.6
    assert (finetune.FINETUNE.crop_h_px, finetune.FINETUNE.scale_range) == (320, (0.5, 2.0))
    r = report["rehearsal"]
    assert r["pairs"] == 4 and r["site_pairs"] == report["dataset"]["pairs"]
    assert r["data_config"]["heavy_share"] == TINY_RENDERED.heavy_share
    assert r["data_key"] == TINY_RENDERED.key()
    assert "from the cache" in capsys.readouterr().out  # the fixture's frames, not rendered
    assert finetune.main(["--clip", str(CLIP), "--out", str(out), "--steps", "2",
                          "--max-frames", "120", "--rehearse-pairs", "9"]) == 2
    assert "--rehearse-pairs 9: the rendered data have 6 pairs" in capsys.readouterr().err


def test_bad_rehearsal_options_are_exit_code_2_before_any_clip_is_read(tmp_path, capsys):
    clip = tmp_path / "never_read.avi"
    for opt, msg in ((["--rehearse-pairs", "-1"], "--rehearse-pairs must be >= 0"),
                     (["--rehearse-heavy-share", "0.9"], "--rehearse-heavy-share 0.9: must "
                                                         "be in 0..0.5"),
                     (["--rehearse-reversed-cameras", "8"], "must be in 0..7"),
                     (["--rehearse-near-cameras", "6"], "--rehearse-near-cameras 6: must be "
                                                        "in 0..5 (with 2 turned round")):
        assert finetune.main(["--clip", str(clip), "--rehearse-pairs", "10", *opt]) == 2
        err = capsys.readouterr().err
        assert msg in err and str(clip) not in err


def test_bad_crop_or_zoom_is_an_error_naming_the_option(tmp_path, capsys):
    clip = tmp_path / "never_read.avi"
    for opt, msg in ((["--crop", "384x200"], "multiples of 16"),
                     (["--crop", "99984x320"], "at most 1280"),
                     (["--crop", "big"], "expected WxH"),
                     (["--scale-range", "2:1"], "need 0.1 <= LO <= HI <= 10"),
                     (["--scale-range", "0:1"], "need 0.1 <= LO <= HI <= 10"),
                     (["--scale-range", "1:inf"], "need 0.1 <= LO <= HI <= 10"),
                     (["--min-kept", "0"], "need 0 < SHARE <= 1"),
                     (["--min-kept", "1.5"], "need 0 < SHARE <= 1"),
                     (["--min-kept", "half"], "expected a share")):
        with pytest.raises(SystemExit) as done:
            finetune.main(["--clip", str(clip), *opt])
        assert done.value.code == 2
        err = capsys.readouterr().err
        assert opt[0] in err and msg in err
