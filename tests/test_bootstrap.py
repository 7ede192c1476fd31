"""Site bootstrapping: pseudo-labels from background subtraction, on real and rendered video."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.perception.bootstrap import BootstrapParams, pseudo_label
from services.perception.contact_sheet import contact_sheet
from services.perception.core import iou_xyxy
from services.perception.sources import open_source

VIDEO = Path(__file__).resolve().parents[2] / "shared" / "data" / "video"
OVERLAY = (0, 0, 130, 25)  # the CCTV clip's camera text, top left


@pytest.mark.shared_data
def test_real_cctv_clip_gives_vehicle_like_tracks_and_nothing_in_the_overlay(tmp_path):
    src = open_source(str(VIDEO / "highway_cctv_320x240_25fps.avi"))
    images = {}

    def frames():
        for f in src:
            if f.index in (150, 450, 700):
                images[f.index] = f.image
            yield f.image

    pl = pseudo_label(frames(), BootstrapParams(mask_boxes=(OVERLAY,)), fps=src.fps)
    # the clip shows a busy motorway for 30 s: dozens of vehicles
    assert 30 <= pl.tracks_kept <= 150
    lengths = {}
    for rows in pl.boxes.values():
        for tid, x1, y1, x2, y2 in rows:
            lengths[tid] = lengths.get(tid, 0) + 1
            assert 0 <= x1 < x2 <= 320 and 0 <= y1 < y2 <= 240
            # nothing wholly inside the masked text overlay
            assert not (x2 <= OVERLAY[2] and y2 <= OVERLAY[3])
    assert np.median(list(lengths.values())) >= 15
    assert min(pl.boxes) >= BootstrapParams().warmup_frames  # no labels before the background
    # and the foreground that is not a kept box is returned as unsure, outside the overlay too
    unsure = [b for bs in pl.unsure.values() for b in bs]
    assert len(unsure) >= 100
    assert all(not (x2 <= OVERLAY[2] and y2 <= OVERLAY[3]) for x1, y1, x2, y2 in unsure)
    png = contact_sheet(images, pl.boxes, tmp_path / "sheet.png", columns=3)
    assert png.stat().st_size > 20_000


@pytest.mark.sumo
def test_rendered_clip_pseudo_labels_agree_with_ground_truth():
    from rampguide import config
    from services.perception.camera import CameraSetup
    from sim.render import Effects, Renderer, RoadScene, TwinFeed
    from sim.runner import open_arm

    cfg = config.load(overrides=["sim.ramp_vph=600"])
    setup = CameraSetup.from_site_values(cfg.site_values)
    fx = Effects(shake_std_deg=0.0, shake_roll_std_deg=0.0)  # a fixed camera, the rest real
    renderer = Renderer(setup.camera, RoadScene.from_site(cfg.site), effects=fx, seed=4,
                        frame_rate_hz=setup.frame_rate_hz)
    frames = []
    with open_arm(cfg, 4) as sim:
        feed = TwinFeed(sim)
        for i in range(250):
            t = 120.0 + i / setup.frame_rate_hz
            assert feed.advance_to(t)
            frames.append(renderer.render(feed.states_at(t), t))
    pl = pseudo_label((f.image for f in frames), fps=setup.frame_rate_hz)
    tp = fp = 0
    for k, rows in pl.boxes.items():
        gt = np.array([v.box_px for v in frames[k].truth if v.visibility > 0.5]).reshape(-1, 4)
        boxes = np.array([r[1:] for r in rows]).reshape(-1, 4)
        iou = iou_xyxy(boxes, gt)
        hit = (iou.max(axis=1) >= 0.3) if gt.size else np.zeros(len(boxes), dtype=bool)
        tp += int(hit.sum())
        fp += int((~hit).sum())
    # most pseudo-labels are on a real vehicle (loosely: a blob box is not a tight box)
    assert tp + fp > 200
    assert tp / (tp + fp) >= 0.7, (tp, fp)


def test_size_model_fits_the_perspective_and_flags_groups_of_touching_vehicles():
    from services.perception.bootstrap import size_model

    rng = np.random.default_rng(3)
    n = 400
    y2 = rng.uniform(40, 240, n)
    w = (0.22 * y2 + 4.0) * rng.normal(1.0, 0.08, n)
    h = (0.18 * y2 + 2.5) * rng.normal(1.0, 0.08, n)
    group = rng.random(n) < 0.15
    w[group] *= 2.2  # two cars side by side
    x1 = rng.uniform(0, 100, n)
    boxes = np.column_stack([x1, y2 - h, x1 + w, y2])
    m = size_model(boxes)
    assert m is not None
    assert m.width[0] == pytest.approx(0.22, rel=0.05)
    assert m.height[0] == pytest.approx(0.18, rel=0.05)
    big = m.ratio(boxes).max(axis=1) > 1.6
    assert big[group].mean() > 0.95 and big[~group].mean() < 0.02
    # too few boxes, or sizes that shrink down the image, are no perspective
    assert size_model(boxes[:20]) is None
    flipped = np.column_stack([x1, 240 - y2, x1 + w, 240 - y2 + h])
    assert size_model(flipped) is None
