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
    # most plain pseudo-labels are on a real vehicle (loosely: a blob box is not a tight box)
    assert tp + fp > 200
    assert tp / (tp + fp) >= 0.7, (tp, fp)
    # and so are the boxes carried through merges (the labels the plain run does not have)
    carry = pseudo_label((f.image for f in frames), BootstrapParams(carry_frames=25,
                                                                    max_gap_frames=50),
                         fps=setup.frame_rate_hz)
    plain = {(k, tuple(np.round(r[1:], 3))) for k, rows in pl.boxes.items() for r in rows}
    on = off = 0
    for k, rows in carry.boxes.items():
        gt = np.array([v.box_px for v in frames[k].truth if v.visibility > 0.5]).reshape(-1, 4)
        for r in rows:
            if (k, tuple(np.round(r[1:], 3))) in plain:
                continue
            hit = bool(gt.size) and iou_xyxy(np.array([r[1:]]), gt).max() >= 0.3
            on, off = on + hit, off + (not hit)
    assert on + off == carry.carried >= 20
    assert on / (on + off) >= 0.8, (on, off)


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


def _moving(start, velocity, size, frames):
    x, y = start
    return [(k, np.array([x + velocity * k, y, x + velocity * k + size[0], y + size[1]],
                         dtype=float)) for k in frames]


def _joining_pair(b_frames=range(0, 10)):
    """Car A drives right at 2 px/frame, car B stands just ahead in the next lane's image
    position; from frame 10 their blobs touch: the labeller's tracker loses A and follows the
    joined blob as B (a 'steady' box twice B's size). (A, B alone, B joined, blobs)."""
    a = _moving((0, 100), 2.0, (20, 14), range(0, 10))
    b_alone = _moving((40, 100), 0.2, (20, 14), b_frames)
    merged = [(k, np.array([2.0 * k, 100, 40 + 0.2 * k + 20, 114], dtype=float))
              for k in range(10, 20)]
    blobs = {k: np.array([box for _, box in (a + b_alone) if _ == k]) for k in range(10)}
    blobs.update({k: box[None] for k, box in merged})
    return a, b_alone, merged, blobs


def test_a_label_that_holds_a_merged_neighbour_becomes_a_group_and_both_are_carried():
    from services.perception.bootstrap import carry_through_merges

    a, b_alone, merged, blobs = _joining_pair()
    p = BootstrapParams(carry_frames=6, max_gap_frames=0)
    good, extra, groups = carry_through_merges({1: a, 2: b_alone + merged}, blobs, (240, 320), p)
    # B's joined boxes that hold A's carried box are groups, out of B's labels
    assert sorted(groups) == list(range(10, 16))
    assert all(t == 2 for rows in groups.values() for t, _ in rows)
    # A is carried 6 frames on, where it would be: inside the blob, at 2 px/frame
    carried_a = {k: box for k, box in good[1] if k >= 10}
    assert sorted(carried_a) == list(range(10, 16))
    for k, box in carried_a.items():
        np.testing.assert_allclose(box, [2.0 * k, 100, 2.0 * k + 20, 114], atol=1e-6)
    # B, out of its group frames, is carried forward from its own last box too
    carried_b = {k: box for k, box in good[2] if 10 <= k < 16}
    assert sorted(carried_b) == list(range(10, 16))
    assert all(box[2] - box[0] == pytest.approx(20.0) for box in carried_b.values())
    # past the carry, B's joined boxes stay its labels (nothing says they are groups)
    assert [k for k, _ in good[2] if k >= 16] == [16, 17, 18, 19]
    assert sum(len(v) for v in extra.values()) == 12


def test_gaps_are_interpolated_only_where_short_and_inside_the_foreground():
    from services.perception.bootstrap import carry_through_merges

    track = _moving((0, 50), 3.0, (16, 12), [*range(0, 5), *range(9, 14), *range(30, 35)])
    whole = _moving((0, 50), 3.0, (16, 12), range(0, 35))
    blobs = {k: box[None] for k, box in whole}
    del blobs[6]  # no foreground there: the vehicle is not labelled where it cannot be seen
    p = BootstrapParams(carry_frames=0, max_gap_frames=5)
    good, extra, groups = carry_through_merges({7: track}, blobs, (240, 320), p)
    assert sorted(extra) == [5, 7, 8]  # the 4-frame gap, less frame 6; not the 15-frame one
    for k, box in good[7]:
        np.testing.assert_allclose(box, dict(whole)[k], atol=1e-6)
    assert groups == {}


def test_carrying_stops_where_the_box_leaves_the_foreground_or_the_image():
    from services.perception.bootstrap import carry_through_merges

    track = _moving((250, 80), 10.0, (30, 20), range(0, 5))  # drives out of a 320-px frame
    blobs = {k: np.array([[0.0, 0.0, 320.0, 240.0]]) for k in range(0, 20)}
    p = BootstrapParams(carry_frames=10, max_gap_frames=0)
    good, extra, _ = carry_through_merges({1: track}, blobs, (240, 320), p)
    # frame 5's box (300-330) is clipped to 320 with two thirds of it inside; frame 6's has
    # one third inside, less than half: the carry ends there
    assert sorted(extra) == [5]
    # and with no foreground after its last box, nothing is carried at all
    blobs = {k: (np.array([[0.0, 0.0, 320.0, 240.0]]) if k < 5 else np.zeros((0, 4)))
             for k in range(0, 20)}
    good, extra, _ = carry_through_merges({1: track}, blobs, (240, 320), p)
    assert extra == {} and len(good[1]) == 5
    # frames before the first box: carried backwards the same way
    late = _moving((0, 80), 4.0, (30, 20), range(10, 15))
    blobs = {k: np.array([[0.0, 0.0, 320.0, 240.0]]) for k in range(5, 20)}
    _, extra, _ = carry_through_merges({1: late}, blobs, (240, 320), p)
    assert sorted(extra) == [*range(5, 10), *range(15, 20)]


@pytest.mark.shared_data
def test_on_the_cctv_clip_carrying_splits_groups_of_touching_vehicles():
    from services.perception.bootstrap import CARRY_INSIDE, _inside
    from services.perception.finetune import read_clip

    frames, fps = read_clip(VIDEO / "highway_cctv_320x240_25fps.avi")
    plain = pseudo_label(iter(frames), BootstrapParams(mask_boxes=(OVERLAY,)), fps=fps)
    carry = pseudo_label(iter(frames), BootstrapParams(mask_boxes=(OVERLAY,), carry_frames=25,
                                                       max_gap_frames=50), fps=fps)
    assert BootstrapParams().carry_frames == 0 and BootstrapParams().max_gap_frames == 0
    assert plain.carried == 0 and plain.groups == {}
    assert carry.tracks_kept == plain.tracks_kept
    n_plain = sum(len(v) for v in plain.boxes.values())
    n_carry = sum(len(v) for v in carry.boxes.values())
    n_groups = sum(len(v) for v in carry.groups.values())
    assert carry.carried >= 100 and n_groups >= 50
    assert n_carry == n_plain + carry.carried - n_groups
    # every group holds a label of its own vehicles, and is no longer a label itself
    for k, groups in carry.groups.items():
        labels = np.array([r[1:] for r in carry.boxes.get(k, [])], dtype=float).reshape(-1, 4)
        for g in groups:
            assert any(_inside(b, np.array([g])) >= CARRY_INSIDE for b in labels), (k, g)
            # and no label is a copy of it
            assert not len(labels) or iou_xyxy(np.array([g]), labels).max() < 0.9, (k, g)
    # frame 700, left carriageway: a white car, a van and a dark car touching (L19, L20 of the
    # count reference) are one label without carrying, two inside the group with it
    region = np.array([[60.0, 45.0, 145.0, 95.0]])

    def inside(pl):
        return [r for r in pl.boxes[700] if _inside(np.array(r[1:]), region) >= 0.9]

    assert len(inside(plain)) == 1
    assert len(inside(carry)) == 2


def test_ids_do_not_matter_and_short_tracks_are_not_extrapolated():
    from services.perception.bootstrap import MIN_FIT_OBS, carry_through_merges

    a, b_alone, merged, blobs = _joining_pair()
    p = BootstrapParams(carry_frames=6, max_gap_frames=0)

    def labels(good):
        return sorted((k, tuple(np.round(box, 6))) for g in good.values() for k, box in g)

    one, _, groups_one = carry_through_merges({1: a, 2: b_alone + merged}, blobs, (240, 320), p)
    two, _, groups_two = carry_through_merges({2: a, 1: b_alone + merged}, blobs, (240, 320), p)
    assert labels(one) == labels(two) and sorted(groups_one) == sorted(groups_two)
    # a track seen in fewer than MIN_FIT_OBS boxes has no motion to carry
    short = a[:MIN_FIT_OBS - 1]
    good, extra, _ = carry_through_merges({1: short}, blobs, (240, 320), p)
    assert extra == {} and len(good[1]) == MIN_FIT_OBS - 1


def test_a_group_whose_vehicle_could_not_be_labelled_inside_it_stays_a_label():
    from services.perception.bootstrap import carry_through_merges

    # as above, A's blob joins B's at frame 10, but B was seen alone for 3 frames only (too few
    # to carry it), and a third car C drives half a car left of where A would be carried, so
    # A's carried box is C's double and is no label; B carried back from its joined boxes is a
    # copy of the group. So B's joined box holds no vehicle's label: it is given back as B's
    # label, not left as 'don't care'
    a, b_alone, merged, blobs = _joining_pair(b_frames=range(7, 10))
    c = [(k, np.array([2.0 * k - 10, 100, 2.0 * k + 10, 114])) for k in range(10, 20)]
    blobs.update({k: np.array([box, c[k - 10][1]]) for k, box in merged})
    p = BootstrapParams(carry_frames=6, max_gap_frames=0)
    good, extra, groups = carry_through_merges({1: a, 2: b_alone + merged, 3: c}, blobs,
                                               (240, 320), p)
    assert groups == {}
    assert [k for k, _ in good[1]] == list(range(10))  # A not carried: its box was C's
    assert [k for k, _ in good[2]] == list(range(7, 20))  # B keeps its joined boxes
    for k, box in merged:
        np.testing.assert_allclose(dict(good[2])[k], box)
    assert extra == {}
    # without C, A's carried box is the label inside the group, and the group stays out
    blobs.update({k: box[None] for k, box in merged})
    good, extra, groups = carry_through_merges({1: a, 2: b_alone + merged}, blobs,
                                               (240, 320), p)
    assert sorted(groups) == sorted(extra) == list(range(10, 16))
    assert all(t == 1 for rows in extra.values() for t, _ in rows)


def test_perspective_motion_follows_a_vehicle_at_constant_speed_away_from_the_camera():
    from services.perception.bootstrap import SizeModel, _motion

    horizon = -15.0

    def box(k):  # depth in rows below the horizon: 1 / depth linear in time (constant speed)
        d = 1.0 / (1 / 200.0 + 0.0004 * k)
        x, y2 = 160.0 + 0.3 * d, horizon + d
        return np.array([x - 0.1 * d, y2 - 0.075 * d, x + 0.1 * d, y2])

    fit = [(k, box(k)) for k in range(8)]
    motion = _motion(fit, horizon, 400)
    for k in (-5, 20, 30):
        np.testing.assert_allclose(motion(k), box(k), atol=1e-6)
    # a straight line in time falls behind: the vehicle slows in the image as it recedes
    line = _motion(fit, None, 400)
    assert abs(line(30)[3] - box(30)[3]) > 5.0
    assert SizeModel((0.1, 1.5), (0.075, 1.125)).horizon() == pytest.approx(-15.0)
