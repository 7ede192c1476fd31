"""The perception networks (services/perception/model.py: RoI Align on grid_sample, peak
decoding, DNN1 and DNN2), their export, their training (train.py) and the committed weights on
frames of a seed they were not trained on."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from services.perception.model import (
    SCORE_THRESHOLD,
    WEIGHTS_DIR,
    Detector,
    ModelConfig,
    PerceptionModel,
    decode_peaks,
    export_torchscript,
    load_model,
    roi_align,
)
from services.perception.train import (
    DataConfig,
    Dataset,
    TrainConfig,
    evaluate,
    heldout_frames,
    match_detections,
    train,
)

# The committed weights on seed 1002 (6 pairs of consecutive frames, 1.5 s apart, from 100 s; the
# site's camera and effects), at the default score threshold 0.4: precision 0.95, recall 0.91
# (81 hits, 4 false alarms, 8 misses: far cars of 4-5 px and a van cut by the image corner);
# cosine similarity of the same vehicle in consecutive frames 0.93, of different vehicles
# -0.03. The margins are for retraining noise, not for a broken detector.
TEST_SEED = 1002
TEST_PAIRS = 6
MIN_RECALL = 0.80
MIN_PRECISION = 0.85


def bilinear(fmap: np.ndarray, x: float, y: float) -> np.ndarray:
    """The value of fmap (C, H, W) at index coordinates (x, y), clamped to the border, by the
    textbook formula."""
    h, w = fmap.shape[1:]
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0, y0 = int(math.floor(x)), int(math.floor(y))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    return ((1 - ax) * (1 - ay) * fmap[:, y0, x0] + ax * (1 - ay) * fmap[:, y0, x1]
            + (1 - ax) * ay * fmap[:, y1, x0] + ax * ay * fmap[:, y1, x1])


def roi_align_reference(fmap: np.ndarray, box_px, stride: int, out: int, sr: int) -> np.ndarray:
    """RoI Align by loops: bin (i, j) is the mean of sr x sr bilinear samples at the centres of
    its subdivision; image pixel u sits at index coordinate (u + 0.5) / stride - 0.5."""
    x1, y1, x2, y2 = ((v + 0.5) / stride for v in box_px)
    bw, bh = (x2 - x1) / out, (y2 - y1) / out
    res = np.zeros((fmap.shape[0], out, out))
    for i in range(out):
        for j in range(out):
            acc = np.zeros(fmap.shape[0])
            for a in range(sr):
                for b in range(sr):
                    yy = y1 + (i + (a + 0.5) / sr) * bh - 0.5
                    xx = x1 + (j + (b + 0.5) / sr) * bw - 0.5
                    acc += bilinear(fmap, xx, yy)
            res[:, i, j] = acc / (sr * sr)
    return res


# -- RoI Align ------------------------------------------------------------------------------------


def test_roi_align_of_a_linear_map_is_its_value_at_the_bin_centres():
    # f = 3 x + 2 y + 1 over index coordinates: bilinear interpolation of a linear function is
    # exact and the mean of a bin's samples is the value at the bin's centre.
    h, w, stride = 10, 12, 4
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    fmap = torch.tensor(3 * xs + 2 * ys + 1, dtype=torch.float64)[None, None]
    box = [9.5, 5.5, 29.5, 21.5]  # image pixels -> index x 2.0 .. 7.0, y 1.0 .. 5.0
    got = roi_align(fmap, torch.tensor([box], dtype=torch.float64), torch.tensor([0]),
                    stride, out_size=2, sampling=2)
    # Bins of 2.5 x 2.0 index units: centres x = 3.25, 5.75; y = 2.0, 4.0.
    expect = np.array([[3 * 3.25 + 2 * 2.0 + 1, 3 * 5.75 + 2 * 2.0 + 1],
                       [3 * 3.25 + 2 * 4.0 + 1, 3 * 5.75 + 2 * 4.0 + 1]])
    assert got.shape == (1, 1, 2, 2)
    assert np.allclose(got[0, 0].numpy(), expect, atol=1e-9)


def test_roi_align_matches_direct_bilinear_sampling_including_the_border():
    rng = np.random.default_rng(3)
    fmaps = rng.normal(size=(2, 3, 9, 11))
    boxes = np.array([[3.2, 1.7, 25.9, 20.4],     # inside
                      [-0.5, -0.5, 7.0, 5.0],      # at the top-left corner
                      [30.0, 20.0, 43.5, 35.5],    # past the bottom-right edge: clamped
                      [12.0, 12.0, 13.0, 12.6]])   # smaller than a cell
    batch = np.array([1, 0, 1, 0])
    got = roi_align(torch.tensor(fmaps), torch.tensor(boxes), torch.tensor(batch), 4,
                    out_size=3, sampling=2).numpy()
    for k in range(len(boxes)):
        ref = roi_align_reference(fmaps[batch[k]], boxes[k], 4, 3, 2)
        assert np.allclose(got[k], ref, atol=1e-9), k


def test_roi_align_with_no_boxes():
    out = roi_align(torch.zeros(1, 5, 4, 4), torch.zeros(0, 4), torch.zeros(0, dtype=torch.long),
                    4)
    assert out.shape == (0, 5, 7, 7)


# -- decoding and embeddings ----------------------------------------------------------------------


def test_peaks_decode_to_boxes_in_image_pixels():
    h, w, stride = 20, 30, 4
    heat = torch.full((1, 1, h, w), -10.0)
    heat[0, 0, 5, 7] = 3.0     # sigmoid 0.953
    heat[0, 0, 5, 8] = 1.0     # next to a higher one: not a peak
    heat[0, 0, 12, 20] = 0.0   # 0.5
    heat[0, 0, 2, 2] = -2.0    # 0.12, below the threshold
    log_size = torch.zeros(1, 2, h, w)
    log_size[0, :, 5, 7] = torch.log(torch.tensor([10.0, 6.0]))
    log_size[0, :, 12, 20] = torch.log(torch.tensor([4.0, 4.0]))
    offset = torch.full((1, 2, h, w), 0.5)
    offset[0, :, 5, 7] = torch.tensor([0.25, 0.75])
    boxes, scores, classes = decode_peaks(heat, log_size, offset, stride, 0.3, 10, (80, 120))
    assert scores.tolist() == pytest.approx([1 / (1 + math.exp(-3)), 0.5])
    assert classes.tolist() == [0, 0]
    # Centre of the first: x = (7 + 0.25) * 4 - 0.5 = 28.5, y = (5 + 0.75) * 4 - 0.5 = 22.5.
    assert boxes[0].tolist() == pytest.approx([23.5, 19.5, 33.5, 25.5])
    assert boxes[1].tolist() == pytest.approx([79.5, 47.5, 83.5, 51.5])


def test_embeddings_have_the_configured_size_and_unit_length():
    torch.manual_seed(0)
    model = PerceptionModel(ModelConfig()).eval()
    image = torch.rand(1, 3, 96, 160)
    with torch.no_grad():
        _, _, _, feat = model.dnn1(image)
        boxes = torch.tensor([[10.0, 10.0, 40.0, 30.0], [100.0, 50.0, 104.0, 53.0],
                              [0.0, 0.0, 159.0, 95.0]])
        emb = model.dnn2(feat, boxes, torch.zeros(3, dtype=torch.long))
        none = model.dnn2(feat, torch.zeros(0, 4), torch.zeros(0, dtype=torch.long))
    assert feat.shape == (1, model.cfg.feature_channels, 24, 40)
    assert emb.shape == (3, model.cfg.embedding_dim)
    assert np.allclose(emb.norm(dim=1).numpy(), 1.0, atol=1e-5)
    assert none.shape == (0, model.cfg.embedding_dim)


def test_matching_counts_hits_false_alarms_and_dont_cares():
    gt = np.array([[0, 0, 10, 10], [20, 0, 30, 10], [50, 50, 53, 53]], dtype=float)
    required = np.array([True, True, False])
    det = np.array([[1, 0, 11, 10], [0, 0, 10, 10], [48, 48, 56, 56], [80, 80, 90, 90],
                    [21, 0, 31, 10]], dtype=float)
    matched, counts = match_detections(det, np.array([0.9, 0.8, 0.7, 0.6, 0.5]), gt, required)
    # The best-scored takes the first car; the duplicate finds no free required car (a false
    # alarm: a car already found is not 'don't care'); the box around the 3 px car (IoU 0.14,
    # centre inside it) is neither hit nor false alarm; the fourth is a false alarm; the last
    # finds the second car (IoU 9 / 11).
    assert matched.tolist() == [0, -1, 2, -1, 1]
    assert counts.tolist() == [True, True, False, True, True]


# -- the committed weights on a held-out seed -----------------------------------------------------


@pytest.fixture(scope="module")
def heldout_pairs():
    return heldout_frames(DataConfig(), seed=TEST_SEED, n_pairs=TEST_PAIRS)


@pytest.fixture(scope="module")
def committed_model():
    return load_model()


@pytest.fixture(scope="module")
def scores(committed_model, heldout_pairs):
    return evaluate(committed_model, heldout_pairs)


@pytest.mark.sumo
@pytest.mark.slow
def test_committed_weights_find_the_vehicles_of_a_seed_never_trained_on(scores):
    n_required = scores["true_positives"] + scores["false_negatives"]
    assert n_required >= 40, "the held-out frames should show traffic"
    assert scores["recall"] >= MIN_RECALL, scores
    assert scores["precision"] >= MIN_PRECISION, scores


@pytest.mark.sumo
@pytest.mark.slow
def test_the_same_vehicle_in_the_next_frame_is_more_similar_than_other_vehicles(scores):
    emb = scores["embedding"]
    assert emb["same_vehicle_pairs"] >= 25
    assert emb["same_vehicle_cos_mean"] > emb["other_vehicle_cos_mean"] + 0.5, emb
    # Nearly every vehicle's nearest embedding in the next frame is its own.
    assert emb["top1_share"] >= 0.9, emb


@pytest.mark.sumo
@pytest.mark.slow
def test_torchscript_export_and_the_detector_give_the_eager_outputs(committed_model,
                                                                     heldout_pairs, tmp_path):
    frame = heldout_pairs[0][0].image
    with torch.inference_mode():
        eager = committed_model(torch.from_numpy(frame), SCORE_THRESHOLD)
    export_torchscript(committed_model, tmp_path / "model.ts")
    candidates = {
        "exported here": Detector(backend="torchscript", torchscript_file=tmp_path / "model.ts"),
        "committed file": Detector(backend="torchscript",
                                   torchscript_file=WEIGHTS_DIR / "perception.ts"),
        "detector (batch norm folded)": Detector(),
    }
    assert len(eager[0]) >= 5
    for name, det in candidates.items():
        got = det.detect(frame)
        assert len(got) == len(eager[0]), name
        assert np.allclose(got.boxes, eager[0].numpy(), atol=1e-3), name
        assert np.allclose(got.scores, eager[1].numpy(), atol=1e-5), name
        assert (got.classes == eager[2].numpy()).all(), name
        assert np.allclose(got.embeddings, eager[3].numpy(), atol=1e-4), name
        assert got.embeddings.dtype == np.float32


# -- training -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_dataset() -> Dataset:
    """Two pairs of frames of hand-placed cars on the ramp (no SUMO, no effects)."""
    from rampguide import config
    from services.perception.camera import CameraSetup
    from sim.render import Effects, Renderer, RenderVehicle, RoadScene

    cfg = config.load()
    setup = CameraSetup.from_site_values(cfg.site_values)
    renderer = Renderer(setup.camera, RoadScene.from_site(cfg.site), effects=Effects.none(),
                        supersample=1)
    heading = math.atan2(6.87, 98.14)

    def cars(t_s: float) -> list:
        out = []
        for k, x0 in enumerate((-85.0, -65.0, -45.0)):
            x = x0 + 20.0 * t_s * math.cos(heading)
            y = -12.23 + (x + 99.64) * (6.87 / 98.14)
            out.append(RenderVehicle(f"r.{k}", x, y, heading, 20.0, part="r2"))
        return out

    pairs = [(renderer.render(cars(t)), renderer.render(cars(t + 0.04))) for t in (0.0, 0.5)]
    return Dataset.from_frame_pairs(pairs)


def test_training_a_few_steps_is_reproducible(tiny_dataset):
    tcfg = TrainConfig(steps=3, pairs_per_batch=1, crop_w_px=192, crop_h_px=128, warmup_steps=1,
                       seed=5)
    a = train(tiny_dataset, tcfg).history
    b = train(tiny_dataset, tcfg).history
    other = train(tiny_dataset, dataclasses.replace(tcfg, seed=6)).history
    assert len(a) == 3 and all(math.isfinite(h["total"]) for h in a)
    assert a == b
    assert [h["total"] for h in other] != [h["total"] for h in a]


def test_a_stride_64_stage_trains_saves_and_exports_and_older_weights_load_without_it(
        tiny_dataset, tmp_path):
    from services.perception.model import save_model

    assert load_model().cfg.s64_channels == 0  # the committed weights have none
    older = {k: v for k, v in ModelConfig().to_dict().items() if k != "s64_channels"}
    assert ModelConfig.from_dict(older) == ModelConfig()
    cfg = ModelConfig(s64_channels=32)
    tcfg = TrainConfig(steps=2, pairs_per_batch=1, crop_w_px=192, crop_h_px=128,
                       warmup_steps=1, seed=5)
    res = train(tiny_dataset, tcfg, cfg)
    assert res.model.cfg == cfg and all(math.isfinite(h["total"]) for h in res.history)
    plain = sum(p.numel() for p in PerceptionModel().parameters())
    assert sum(p.numel() for p in res.model.parameters()) > plain
    save_model(res.model, tmp_path / "p.pt")
    back = load_model(tmp_path / "p.pt").eval()
    assert back.cfg == cfg
    script = export_torchscript(back, tmp_path / "p.ts")
    image = torch.from_numpy(tiny_dataset.frames[0])
    x = back.prepare(image)
    with torch.inference_mode():
        eager = back.dnn1(x)
        # the stage is used: without its merge the heatmap differs
        stage = back.dnn1.merge32
        back.dnn1.merge32 = torch.nn.Identity()
        without = back.dnn1(x)
        back.dnn1.merge32 = stage
        outputs = [o.numpy() for o in back(image, 0.0)], [o.numpy() for o in script(image, 0.0)]
    assert not torch.allclose(eager[0], without[0])
    assert all(np.allclose(a, b, atol=1e-4) for a, b in zip(*outputs, strict=True))
    assert len(outputs[0][0]) > 0


def test_training_command_refuses_bad_arguments_by_name(tmp_path, capsys):
    from services.perception.train import main

    assert main([]) == 2
    assert "--out FOLDER is needed" in capsys.readouterr().err
    assert main(["--score", str(tmp_path / "none.pt")]) == 2
    err = capsys.readouterr().err
    assert "--score" in err and "none.pt" in err
    assert main(["--out", str(tmp_path), "--heavy-share", "0.7"]) == 2
    assert "--heavy-share 0.7" in capsys.readouterr().err
    assert main(["--out", str(tmp_path), "--near-cameras", "8"]) == 2
    assert "--near-cameras 8: must be in 0..7" in capsys.readouterr().err
    assert main(["--out", str(tmp_path), "--s64-channels", "-4"]) == 2
    assert "--s64-channels -4: must be in 0..1024" in capsys.readouterr().err
    weights = WEIGHTS_DIR / "perception.pt"
    assert main(["--out", str(tmp_path), "--s64-channels", "64", "--init", str(weights)]) == 2
    assert "--s64-channels and --init exclude each other" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_turned_round_camera_sees_the_traffic_coming():
    from rampguide import config
    from services.perception.camera import CameraSetup
    from services.perception.train import turn_round
    from sim.render import Effects, Renderer, RenderVehicle, RoadScene

    cfg = config.load()
    site = CameraSetup.from_site_values(cfg.site_values).camera
    cam = turn_round(site)
    assert cam.x_m > site.x_m + 100 and 160 < (cam.yaw_deg - site.yaw_deg) < 180
    r = Renderer(cam, RoadScene.from_site(cfg.site), effects=Effects.none(), supersample=1)
    # mainline cars upstream of the gore (heading +x): in the turned camera's view, nearer
    # ones lower in the image, all seen from the front (the camera looks along -x)
    cars = [RenderVehicle(f"m0.{i}", x, -1.75, 0.0, 25.0) for i, x in enumerate((-120.0, -70.0))]
    truth = {t.vehicle_id: t for t in r.render(cars).truth}
    assert set(truth) == {"m0.0", "m0.1"}
    assert truth["m0.1"].box_px[3] > truth["m0.0"].box_px[3]
    view = np.array([math.cos(math.radians(cam.yaw_deg)), math.sin(math.radians(cam.yaw_deg))])
    assert view @ np.array([1.0, 0.0]) < -0.9


def test_the_training_data_cache_key_changes_with_the_renderer(tmp_path, monkeypatch):
    from services.perception import train as tr

    for rel in tr.RENDER_SOURCES:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes((tr.ROOT / rel).read_bytes())
    monkeypatch.setattr(tr, "ROOT", tmp_path)
    before = DataConfig().key()
    assert DataConfig().key() == before
    assert DataConfig(heavy_share=0.12).key() != before
    with open(tmp_path / "sim/render.py", "a") as fh:
        fh.write("\n# a changed renderer\n")
    assert DataConfig().key() != before


def test_a_near_camera_sees_a_lorry_as_tall_as_the_cctv_clips_and_the_site_pole_does_not():
    from rampguide import config
    from services.perception.camera import CameraSetup
    from services.perception.train import near_camera
    from sim.render import Effects, Renderer, RenderVehicle, RoadScene

    cfg = config.load()
    scene = RoadScene.from_site(cfg.site)
    site = CameraSetup.from_site_values(cfg.site_values).camera
    rng = np.random.default_rng(3)
    cams = [near_camera(site, rng) for _ in range(40)]
    # low, a few metres off the mainline's edge (y -3.5), upstream of where the ramp's curve
    # comes near the mainline (x about -183)
    assert all(5.0 <= c.mount_height_m <= 8.0 and -9.0 <= c.y_m <= -6.0 and c.x_m <= -188.0
               for c in cams)
    heights = {}
    for name, cam in (("site", site), ("near", cams[0])):
        r = Renderer(cam, scene, effects=Effects.none(), supersample=1)
        # a 12 m lorry in the mainline lane, 20-90 m ahead of the camera, going away
        boxes = [t.box_px for x in range(20, 100, 10)
                 for t in r.render([RenderVehicle("h0.0", cam.x_m + x, -1.75, 0.0, 25.0,
                                                  length_m=12.0)]).truth
                 if t.in_image_fraction > 0.5]
        heights[name] = max(b[3] - b[1] for b in boxes)
    # (the CCTV clip's lorry: 150-300 px near its camera, in the detector's pixels)
    assert heights["near"] > 150.0 and heights["site"] < 120.0


def test_near_cameras_change_the_cache_key_and_leave_the_site_camera_first(monkeypatch):
    from rampguide import config
    from services.perception import train as tr
    from services.perception.camera import CameraSetup
    from sim.render import Effects

    assert DataConfig(near_cameras=2).key() != DataConfig().key()
    before = DataConfig().key()
    monkeypatch.setattr(tr, "CAMERA_DRAWS", (*tr.CAMERA_DRAWS[:-1], tr.heavy_share_problem))
    assert DataConfig().key() != before  # another way of drawing the cameras: rendered afresh
    monkeypatch.undo()
    assert tr.near_cameras_problem(5, 2) is None
    assert "--near-cameras 6: must be in 0..5 (with 2 turned round, of 8 cameras per seed)" \
        == tr.near_cameras_problem(6, 2)
    assert tr.near_cameras_problem(-1, 0) is not None
    with pytest.raises(ValueError, match="near or turned round, not both"):
        DataConfig(near_cameras=6, reversed_cameras=2)
    site = CameraSetup.from_site_values(config.load().site_values).camera
    # without near cameras, the draws are those made before they existed: pose, then effects
    rng = np.random.default_rng([20260, 4])
    want = [(site, Effects())]
    for _ in range(7):
        cam = tr.jitter_camera(site, rng)
        want.append((cam, tr.jitter_effects(rng)))
    want[-2:] = [(tr.turn_round(c), fx) for c, fx in want[-2:]]
    got = tr.seed_cameras(DataConfig(reversed_cameras=2), site, np.random.default_rng([20260, 4]))
    assert got == want
    got = tr.seed_cameras(DataConfig(near_cameras=3, reversed_cameras=2), site,
                          np.random.default_rng([20260, 4]))
    assert got[0] == (site, Effects())
    assert all(5.0 <= c.mount_height_m <= 8.0 and c.x_m <= -188.0 for c, _ in got[1:4])
    assert all(abs(c.yaw_deg - site.yaw_deg) < 10.0 for c, _ in got[1:6])  # looking down the road
    assert all(c.yaw_deg - site.yaw_deg > 150.0 for c, _ in got[6:])       # turned round


def test_a_lorry_filling_a_near_cameras_view_is_boxed_whole_only_at_two_sizes():
    """At the frame's full size the committed detector boxes pieces of a lorry 25-30 m from a
    low pole; run also at half the size (scales.ScaledDetector's second scale), it boxes the
    whole lorry, in the frame's own pixels."""
    from rampguide import config
    from services.perception.camera import CameraSetup
    from services.perception.core import iou_xyxy
    from services.perception.model import Detector
    from services.perception.scales import ScaledDetector
    from services.perception.train import near_camera
    from sim.render import Effects, Renderer, RenderVehicle, RoadScene

    cfg = config.load()
    site = CameraSetup.from_site_values(cfg.site_values).camera
    cam = near_camera(site, np.random.default_rng(3))
    r = Renderer(cam, RoadScene.from_site(cfg.site), effects=Effects.none(), supersample=1)
    det = Detector(score_threshold=0.2)
    for ahead_m in (25.0, 30.0):
        frame = r.render([RenderVehicle("h0.0", cam.x_m + ahead_m, -1.75, 0.0, 25.0,
                                        length_m=12.0),
                          RenderVehicle("h1.0", cam.x_m + 45.0, -5.25, 0.0, 25.0)])
        truth = {t.vehicle_id: np.array(t.box_px, float)[None] for t in frame.truth}
        width = frame.image.shape[1]
        one = ScaledDetector(det, width_px=width).detect(frame.image)
        two = ScaledDetector(det, width_px=width,
                             second_scale_min_height=0.25).detect(frame.image)
        assert iou_xyxy(truth["h0.0"], one.boxes).max() < 0.5, ahead_m
        best = int(np.argmax(iou_xyxy(truth["h0.0"], two.boxes)[0]))
        assert iou_xyxy(truth["h0.0"], two.boxes[best:best + 1])[0, 0] >= 0.5, ahead_m
        assert two.scores[best] >= 0.5, ahead_m
        # the car, short, is the first run's box in both
        car = int(np.argmax(iou_xyxy(truth["h1.0"], one.boxes)[0]))
        assert iou_xyxy(truth["h1.0"], one.boxes[car:car + 1])[0, 0] >= 0.5
        assert any(np.allclose(one.boxes[car], b) for b in two.boxes)


def test_boxes_found_on_an_upscaled_frame_come_back_by_the_inverse_of_the_truths_mapping():
    """A clip narrower than the detector's width is upscaled for it; its boxes come back to
    the clip's pixels by the exact inverse of to_detector_px (the pixel-centre convention the
    detector decodes in and its training boxes were mapped by), not by a plain division, which
    is a quarter of a pixel off at twice the size. At the frame's own width nothing moves."""
    from rampguide import config
    from services.perception.camera import CameraSetup
    from services.perception.model import Detector
    from services.perception.scales import ScaledDetector, to_detector_px, upscale_frame
    from sim.render import Effects, Renderer, RenderVehicle, RoadScene

    cfg = config.load()
    cam = CameraSetup.from_site_values(cfg.site_values).camera
    r = Renderer(cam, RoadScene.from_site(cfg.site), effects=Effects.none(), supersample=1)
    full = r.render([RenderVehicle("c0", cam.x_m + 40.0, -1.75, 0.0, 25.0),
                     RenderVehicle("c1", cam.x_m + 60.0, -5.25, 0.0, 25.0)]).image
    image = upscale_frame(full, full.shape[1] // 2)  # a clip half the detector's width
    det = Detector(score_threshold=0.2)
    big = upscale_frame(image, 2 * image.shape[1])
    raw = det.detect(big)
    assert len(raw.scores) > 0
    got = ScaledDetector(det, width_px=big.shape[1]).detect(image)
    want = to_detector_px(raw.boxes, big.shape[:2], image.shape[:2])
    np.testing.assert_allclose(got.boxes, want, atol=1e-4)
    np.testing.assert_allclose(to_detector_px(got.boxes, image.shape[:2], big.shape[:2]),
                               raw.boxes, atol=1e-4)
    assert np.abs(got.boxes - raw.boxes / 2.0).max() == pytest.approx(0.25, abs=1e-4)
    same = ScaledDetector(det, width_px=None).detect(big)
    np.testing.assert_array_equal(same.boxes, raw.boxes)


@pytest.mark.parametrize("src_hw, dst_hw", [((240, 320), (480, 640)), ((288, 352), (524, 640)),
                                            ((720, 1280), (360, 640)), ((239, 321), (478, 640))])
def test_the_mapping_of_boxes_between_frame_sizes_has_an_exact_inverse(src_hw, dst_hw):
    """to_detector_px maps boxes to a resized frame and, with the sizes swapped, back (each
    axis by its own scale, up or down, as ScaledDetector maps detections back)."""
    from services.perception.scales import to_detector_px

    boxes = np.array([[-0.5, -0.5, 40.0, 30.0], [10.2, 50.7, 99.9, 120.1],
                      [src_hw[1] - 20.0, src_hw[0] - 10.0, src_hw[1] - 0.5, src_hw[0] - 0.5]])
    there = to_detector_px(boxes, src_hw, dst_hw)
    # the frame's corners go to the resized frame's corners (pixel-centre convention)
    assert there[0, :2] == pytest.approx([-0.5, -0.5])
    assert there[2, 2:] == pytest.approx([dst_hw[1] - 0.5, dst_hw[0] - 0.5])
    np.testing.assert_allclose(to_detector_px(there, dst_hw, src_hw), boxes, atol=1e-9)
    assert to_detector_px(np.zeros((0, 4)), src_hw, dst_hw).shape == (0, 4)
