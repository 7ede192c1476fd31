"""Cross-fitted site fine-tunes (services/perception/sitefolds.py) and the held-out part of
`rampguide train site` (--heldout, --buffer-frames)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from services.perception import finetune, sitefolds
from services.perception.train import Dataset


def test_fold_windows_cover_the_clip_in_order_without_overlap():
    w = sitefolds.fold_windows(748, 3)
    assert w == [(0, 248), (249, 498), (499, 747)]
    covered = [k for a, b in w for k in range(a, b + 1)]
    assert covered == list(range(748))
    with pytest.raises(ValueError, match="folds"):
        sitefolds.fold_windows(748, 1)


def test_scores_of_disjoint_windows_add_up():
    def s(counted, matched, one, vehicles):
        return {"totals": {"counted": counted, "matched": matched, "missed": counted - matched,
                           "track_crossings": matched, "doubles": 0, "false": 1,
                           "tracks_on_two_vehicles": 0},
                "through": {"vehicles": 2, "one_track": one, "split": 0, "missed": 2 - one},
                "vehicles": vehicles}

    total = sitefolds.add_scores([s(5, 4, 1, {"A": "one_track", "B": "missed"}),
                                  s(3, 3, 2, {"C": "one_track", "D": "one_track"})])
    assert total["totals"]["counted"] == 8 and total["totals"]["matched"] == 7
    assert total["totals"]["false"] == 2
    assert total["through"] == {"vehicles": 4, "one_track": 3, "split": 0, "missed": 1}
    assert set(total["vehicles"]) == {"A", "B", "C", "D"}


def test_training_segments_leave_out_the_heldout_part_and_its_buffer():
    assert finetune.training_segments(748, (524, 747)) == [(0, 524)]
    assert finetune.training_segments(748, (249, 498), 50) == [(0, 199), (549, 748)]
    assert finetune.training_segments(748, (0, 248), 50) == [(299, 748)]
    for bad in ((500, 400), (0, 748), (-1, 10)):
        with pytest.raises(ValueError, match="do not fit"):
            finetune.training_segments(748, bad)


def test_a_dataset_keeps_only_pairs_of_allowed_frames():
    frames = [np.full((24, 32, 3), 100, np.uint8) for _ in range(40)]
    boxes = {k: [(1, 4.0 + k * 0.2, 4.0, 12.0 + k * 0.2, 10.0)] for k in range(40)}
    allowed = [not 10 <= k < 30 for k in range(40)]
    ds = Dataset.from_pseudo_labels(frames, boxes, width_px=64, allowed=allowed)
    full = Dataset.from_pseudo_labels(frames, boxes, width_px=64)
    assert 0 < len(ds.pairs) < len(full.pairs)
    # every frame kept is an allowed one: the box's x tells which frame it came from
    # (x1 = 4 + 0.2 k in the clip's pixels, 2 x1 + 0.5 in the detector's)
    ks = np.round(((ds.labels[:, 2] - 0.5) / 2 - 4.0) / 0.2).astype(int)
    assert len(set(ks)) == len(ds.frames)
    assert all(allowed[k] for k in ks)
    assert any(k > 30 for k in ks) and any(k < 10 for k in ks)
    with pytest.raises(ValueError, match="flags"):
        Dataset.from_pseudo_labels(frames, boxes, width_px=64, allowed=allowed[:5])


def test_site_folds_command_errors_name_the_problem(tmp_path, capsys):
    assert sitefolds.main(["--clip", str(tmp_path / "none.avi")]) == 2
    assert "no such clip" in capsys.readouterr().err
    clip = tmp_path / "other.avi"
    clip.write_bytes(b"not a video")
    assert sitefolds.main(["--clip", str(clip)]) == 2
    assert "no count reference" in capsys.readouterr().err


def test_train_site_rejects_a_heldout_part_outside_the_clip(tmp_path, capsys):
    clip = _cctv_clip()
    code = finetune.main(["--clip", str(clip), "--max-frames", "120", "--heldout", "100:500",
                          "--out", str(tmp_path)])
    assert code == 2
    assert "do not fit a clip of 120 frames" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        finetune.main(["--clip", str(clip), "--heldout", "abc"])


def test_reuse_keeps_only_weights_that_held_out_the_same_frames(tmp_path):
    import json

    fold = tmp_path / "fold-1"
    assert "no weights" in sitefolds.reusable(fold, (249, 498), 50)
    fold.mkdir()
    (fold / "perception.pt").write_bytes(b"weights")
    (fold / "site.json").write_text(json.dumps({"heldout_frames": [249, 498],
                                                "buffer_frames": 50}))
    assert sitefolds.reusable(fold, (249, 498), 50) is None
    assert "not [249, 498] with 20" in sitefolds.reusable(fold, (249, 498), 20)
    assert "held out [249, 498]" in sitefolds.reusable(fold, (250, 499), 50)
    # hand-boxed frames: weights trained without them are not those of a recipe with them, and
    # the other way round
    assert "hand-boxed frames none, not [15, 45]" in sitefolds.reusable(
        fold, (249, 498), 50, [15, 45])
    (fold / "site.json").write_text(json.dumps({"heldout_frames": [249, 498],
                                                "buffer_frames": 50,
                                                "hand_boxes": {"trained_on": [15, 45]}}))
    assert sitefolds.reusable(fold, (249, 498), 50, [15, 45]) is None
    assert "[15, 45], not none" in sitefolds.reusable(fold, (249, 498), 50)
    assert "[15, 45], not [15]" in sitefolds.reusable(fold, (249, 498), 50, [15])
    (fold / "site.json").write_text("{")
    assert "unreadable" in sitefolds.reusable(fold, (249, 498), 50)


def test_reuse_keeps_only_weights_of_the_same_recipe_and_capped_folds_are_named(tmp_path):
    import json
    from types import SimpleNamespace

    from services.perception import finetune

    fold = tmp_path / "fold-0"
    fold.mkdir()
    (fold / "perception.pt").write_bytes(b"weights")
    report = {"heldout_frames": [0, 248], "buffer_frames": 50, "rehearsal": None,
              "train_config": {"steps": 1000, "seed": 0, "crop_w_px": 384, "crop_h_px": 192,
                               "scale_range": [0.67, 1.5]},
              "capped_by_minutes": False, "steps_done": 1000}
    (fold / "site.json").write_text(json.dumps(report))
    rehearse = finetune.REHEARSAL
    old = SimpleNamespace(crop=(384, 192), scale_range=(0.67, 1.5), rehearse_pairs=0,
                          other_clip=[], min_kept=0.6)
    assert sitefolds.reusable(fold, (0, 248), 50, None,
                              sitefolds.recipe_of(old, rehearse, 1000, 0)) is None
    # the default crop and zoom of today, another seed, rehearsal: each named
    new = SimpleNamespace(crop=(384, 320), scale_range=(0.5, 2.0),
                          rehearse_pairs=0, other_clip=[], min_kept=0.6)
    why = sitefolds.reusable(fold, (0, 248), 50, None,
                             sitefolds.recipe_of(new, rehearse, 1000, 0))
    assert "crop_h_px 192, not 320" in why and "scale_range [0.67, 1.5], not [0.5, 2.0]" in why
    assert "seed 0, not 1" in sitefolds.reusable(fold, (0, 248), 50, None,
                                                 sitefolds.recipe_of(old, rehearse, 1000, 1))
    reh = SimpleNamespace(crop=(384, 192), scale_range=(0.67, 1.5), rehearse_pairs=100,
                          other_clip=[], min_kept=0.6)
    assert f"rehearsal None, not [100, '{rehearse.key()}']" in sitefolds.reusable(
        fold, (0, 248), 50, None, sitefolds.recipe_of(reh, rehearse, 1000, 0))
    # a report from before --min-kept was trained with 0.6: reusable for 0.6 (above), not 0.3
    cut = SimpleNamespace(**{**vars(old), "min_kept": 0.3})
    assert "positive_min_kept 0.6, not 0.3" in sitefolds.reusable(
        fold, (0, 248), 50, None, sitefolds.recipe_of(cut, rehearse, 1000, 0))
    # other clips' hand frames trained on: a report without them (older ones too) differs
    other = SimpleNamespace(**{**vars(old), "other_clip": [Path("/v/highway_overpass.avi")]})
    assert "other_clips [], not ['highway_overpass.avi']" in sitefolds.reusable(
        fold, (0, 248), 50, None, sitefolds.recipe_of(other, rehearse, 1000, 0))
    (fold / "site.json").write_text(json.dumps(
        {**report, "other_clips": [{"clip": "highway_overpass.avi", "frames": [160]}]}))
    assert sitefolds.reusable(fold, (0, 248), 50, None,
                              sitefolds.recipe_of(other, rehearse, 1000, 0)) is None
    assert "other_clips ['highway_overpass.avi'], not []" in sitefolds.reusable(
        fold, (0, 248), 50, None, sitefolds.recipe_of(old, rehearse, 1000, 0))
    (fold / "site.json").write_text(json.dumps(report))
    assert sitefolds.capped_folds(tmp_path, 3) == {}
    (fold / "site.json").write_text(json.dumps({**report, "capped_by_minutes": True,
                                                "steps_done": 812}))
    assert sitefolds.capped_folds(tmp_path, 3) == {0: 812}


def test_site_folds_checks_the_options_it_passes_on_before_any_fold_starts(tmp_path, capsys):
    clip = _cctv_clip()
    out = tmp_path / "folds"
    assert sitefolds.main(["--clip", str(clip), "--out", str(out), "--no-such-option"]) == 2
    assert "not options of `rampguide train site`" in capsys.readouterr().err
    assert sitefolds.main(["--clip", str(clip), "--out", str(out), "--heldout", "0:10"]) == 2
    assert "--heldout is set by site-folds" in capsys.readouterr().err
    assert sitefolds.main(["--clip", str(clip), "--out", str(out), "--other-clip",
                           str(tmp_path / "nowhere.avi")]) == 2
    assert f"--other-clip {tmp_path / 'nowhere.avi'}: no such clip" in capsys.readouterr().err
    assert not out.exists()  # nothing was started


def test_site_folds_passes_other_clips_on_as_absolute_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert sitefolds._absolute_other_clips(
        ["--crop", "384x320", "--other-clip", "v/a.avi", "--other-clip=b.avi"]) == [
        "--crop", "384x320", "--other-clip", str(tmp_path / "v" / "a.avi"),
        "--other-clip=" + str(tmp_path / "b.avi")]


def test_site_folds_names_a_bad_hand_box_file_before_any_fold_starts(tmp_path, capsys):
    clip = _cctv_clip()
    bad = tmp_path / "boxes.toml"
    bad.write_text('[[frame]]\nindex = 10\nboxes = [[1, 300, 100, 330, 120]]\n')
    out = tmp_path / "folds"
    assert sitefolds.main(["--clip", str(clip), "--score-boxes", str(bad),
                           "--out", str(out)]) == 2
    assert f"{bad}: frame 10: box [300.0, 100.0, 330.0, 120.0] lies outside the 320x240" \
        in capsys.readouterr().err
    assert not out.exists()
    # the same file passed on to train site, for training
    assert sitefolds.main(["--clip", str(clip), "--boxes", str(bad), "--out", str(out)]) == 2
    assert f"{bad}: frame 10" in capsys.readouterr().err
    assert not out.exists()


def test_site_folds_renders_the_rehearsal_data_once_and_checks_its_size_first(tmp_path,
                                                                            monkeypatch,
                                                                            capsys):
    import dataclasses

    clip = _cctv_clip()
    # 3 cameras (the site's and two turned round), 1 pair each
    tiny = dataclasses.replace(finetune.REHEARSAL, train_seeds=(2,), cameras_per_seed=3,
                               pairs_per_camera=1)
    monkeypatch.setattr(finetune, "REHEARSAL", tiny)
    monkeypatch.setattr(sitefolds, "DATA_CACHE", tmp_path / "cache")
    out = tmp_path / "folds"
    assert sitefolds.main(["--clip", str(clip), "--out", str(out), "--rehearse-pairs",
                           "4"]) == 2
    captured = capsys.readouterr()
    assert "--rehearse-pairs 4: the rendered data have 3 pairs" in captured.err
    assert "rendering training data" in captured.out
    assert (tmp_path / "cache" / tiny.key() / "labels.npz").is_file()  # for the folds to read
    assert not out.exists()  # no fold was started
    assert sitefolds.main(["--clip", str(clip), "--out", str(out), "--rehearse-pairs", "-2"]) \
        == 2
    assert "--rehearse-pairs must be >= 0" in capsys.readouterr().err


def _cctv_clip():
    """The shared CCTV clip, or the test is skipped."""
    from pathlib import Path

    clip = Path(__file__).resolve().parents[2] / "shared" / "data" / "video" / \
        "highway_cctv_320x240_25fps.avi"
    if not clip.is_file():
        pytest.skip("the shared CCTV clip is absent")
    return clip


def test_the_second_scale_is_a_share_of_the_frame_height(capsys):
    from services.perception import evaluate, footage, scales

    for main in (footage.main, sitefolds.main, evaluate.main):
        with pytest.raises(SystemExit) as stop:
            main(["--second-scale", "1.5"])
        assert stop.value.code == 2
        assert "--second-scale: '1.5': a share of the frame's height, 0 to 1" in \
            capsys.readouterr().err
    ap = argparse.ArgumentParser()
    scales.add_second_scale_arg(ap)
    assert ap.parse_args([]).second_scale is None
    assert ap.parse_args(["--second-scale"]).second_scale == scales.SECOND_SCALE_MIN_HEIGHT
    assert ap.parse_args(["--second-scale", "0.4"]).second_scale == 0.4
