"""Training of the perception networks (services/perception/model.py) on frames of the synthetic
roadside camera (sim/render.py), and the held-out detection score.

    python -m services.perception.train --out services/perception/weights/ [--minutes M] [--seed S]
        [--init WEIGHTS]   (start from trained weights; services/perception/finetune.py
                            fine-tunes them on a real site's pseudo-labelled video)
        [--heavy-share S] [--reversed-cameras N] [--near-cameras N]
                           (lorries among the mainline vehicles, default 0; cameras per
                            seed turned round to see the traffic coming, default 0; cameras
                            per seed on low poles beside the road, default 0)
    python -m services.perception.train --score WEIGHTS [--heavy-share S]
                           (score weights on the held-out seed, train nothing)

Data: for each training seed one SUMO arm (demand drawn around the site's; with
--heavy-share, a share of its mainline vehicles lorries), seen through several cameras at
once: the site's own camera and cameras whose pose, field of view, sun and realism effects
(shake, illumination, noise, blur) are drawn around it, so that the detector does not learn
one background by heart (with --reversed-cameras, the last of them turned round, turn_round,
so that it sees vehicles from the front too; with --near-cameras, the first of them on low
poles a few metres from the mainline, near_camera, where near vehicles fill the frame). Frames
come in pairs a few frames apart (for the identity loss); pairs are spaced seconds apart so the
traffic changes between them. Frames and
labels are cached under out/perception-data/ (never in the repository), keyed by the data
configuration and the source of the renderer, the demand and the network (RENDER_SOURCES) and
of the functions that place the cameras and draw their effects (CAMERA_DRAWS).

Losses: DNN1 on random crops of each pair (scaled, flipped, colour-jittered alike): the focal loss
of CenterNet on the centre heatmap (Gaussian bumps, Law and Deng's penalty reduction; vehicles
too small, too hidden or cut by the crop are neither positives nor negatives), L1 on log box
size and centre offset at the centre cells. DNN2: for every vehicle seen in both frames of a
pair, a softmax over the vehicles of the other frame on cosine similarity (temperature tau),
both ways: this is the association the tracker makes (InfoNCE across frames of one MOT id).

Seeded and reproducible: the data are a function of the data seeds, the batches of the training
seed (numpy Generator), the weights of torch.manual_seed; deterministic algorithms on a fixed
thread count. The schedule is a number of steps; --minutes caps the wall time (a capped run
says so in training.json and is no longer comparable step for step).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import inspect
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual alias

from services.perception.handboxes import MAX_ID as HAND_MAX_ID
from services.perception.model import (
    SCORE_THRESHOLD,
    SIZE_MULTIPLE_PX,
    TORCHSCRIPT_FILE,
    WEIGHTS_FILE,
    ModelConfig,
    PerceptionModel,
    count_parameters,
    export_torchscript,
    load_model,
    save_model,
)
from services.perception.scales import SITE_WIDTH_PX, to_detector_px, upscale_frame

__all__ = [
    "DataConfig",
    "Dataset",
    "TrainConfig",
    "evaluate",
    "load_or_render",
    "main",
    "match_detections",
    "pseudo_label_table",
    "rehearsal_dataset",
    "rehearsal_size_problem",
    "render_dataset",
    "to_detector_px",
    "train",
    "upscale_frame",
]

ROOT = Path(__file__).resolve().parents[2]
# What the rendered training frames are made by (their cache key includes these files).
RENDER_SOURCES = ("sim/render.py", "sim/demand.py", "sim/network.py")
DATA_CACHE = ROOT / "out" / "perception-data"

# Which ground-truth boxes teach the detector what a vehicle is. Smaller or more hidden ones are
# ignored (neither positive nor negative): a 2 px speck half behind another car is not a target
# anyone can be scored on, and penalising a peak on it would teach the net to miss real cars.
POSITIVE_MIN_VISIBILITY = 0.4
POSITIVE_MIN_SIDE_PX = 3.0
POSITIVE_MIN_IN_IMAGE = 0.5
# Share of a box left inside a training crop for it to be a positive (TrainConfig
# positive_min_kept; below it, ignored): the default of both trainings.
POSITIVE_MIN_KEPT = 0.6
IDENTITY_MIN_VISIBILITY = 0.3
# What the held-out score requires to be found (the rest may be found without counting).
EVAL_MIN_VISIBILITY = 0.5
EVAL_MIN_SIDE_PX = 4.0
EVAL_MIN_IN_IMAGE = 0.7
EVAL_IOU = 0.5
DONT_CARE_IOU = 0.25

LABEL_COLUMNS = ("frame", "id", "x1", "y1", "x2", "y2", "visibility", "in_image")
# Ids of hand-boxed vehicles in the training table (Dataset.from_pseudo_labels): apart from the
# pseudo-labels' track ids, and per frame (a hand id names a vehicle in its frame alone).
HAND_ID_BASE = 10**9
HAND_ID_STRIDE = HAND_MAX_ID + 1


# -- configuration --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What is rendered: seeds, cameras per seed, frame pairs per camera."""

    train_seeds: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    cameras_per_seed: int = 8           # the first is the site's camera, the others jittered
    # the last this many jittered cameras of a seed are turned round (turn_round): a pole
    # further down the road (still before the gore) looking back up it, so that vehicles are
    # seen coming, from the front. 0 for the committed weights: with 2 (and lorries) the
    # held-out HOTA fell from 0.780 to 0.749 (docs/PERCEPTION.md, "Lorries and oncoming
    # traffic in training").
    reversed_cameras: int = 0
    # the first this many jittered cameras of a seed are low poles close to the road
    # (near_camera), where a lorry near the camera is 150-300 px tall, as on the CCTV clip's
    # camera; the site's own pole sees nothing taller than about 180 px. 0 for the committed
    # weights.
    near_cameras: int = 0
    pairs_per_camera: int = 15
    first_pair_s: float = 100.0         # simulated time of the first pair (traffic built up)
    pair_every_s: float = 2.0
    max_pair_gap_frames: int = 3        # the second frame of a pair is 1..this frames later
    mainline_vph: tuple[float, float] = (1500.0, 2500.0)  # demand drawn per seed in this range
    ramp_vph: tuple[float, float] = (250.0, 650.0)
    # Share of mainline vehicles that are lorries (sim.heavy.share), in training and held out:
    # the site's own fleet is passenger cars, a real motorway's is not (the CCTV clip has one).
    # 0 for the committed weights: 0.12 was measured (same section of docs/PERCEPTION.md).
    heavy_share: float = 0.0
    heldout_seed: int = 1001
    heldout_pairs: int = 20
    heldout_pair_every_s: float = 1.5

    def __post_init__(self) -> None:
        why = (reversed_cameras_problem(self.reversed_cameras, self.cameras_per_seed,
                                        "reversed_cameras")
               or near_cameras_problem(self.near_cameras, self.reversed_cameras,
                                       self.cameras_per_seed, "near_cameras"))
        if why is not None:
            raise ValueError(f"{why}: the site's own camera comes first, and a camera is near "
                             "or turned round, not both")

    def key(self) -> str:
        """The cache key: this configuration and the source of what draws the frames (the
        renderer, the demand, the network), so that a changed renderer renders afresh."""
        h = hashlib.sha256(json.dumps(dataclasses.asdict(self), sort_keys=True).encode())
        for rel in RENDER_SOURCES:
            h.update((ROOT / rel).read_bytes())
        for fn in CAMERA_DRAWS:   # where this module places the cameras and draws their effects
            h.update(inspect.getsource(fn).encode())
        return h.hexdigest()[:12]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 6000
    pairs_per_batch: int = 4
    crop_w_px: int = 384
    crop_h_px: int = 192
    lr: float = 2e-3
    lr_final_share: float = 0.05
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    size_weight: float = 1.0
    offset_weight: float = 1.0
    identity_weight: float = 0.5
    temperature: float = 0.1
    scale_range: tuple[float, float] = (0.67, 1.5)
    # A vehicle cut by the crop is a positive (its box the part inside the crop) when at least
    # this share of its box is inside, 'don't care' when less (and none of it background).
    positive_min_kept: float = POSITIVE_MIN_KEPT
    # A sensor's degradation drawn per pair on top of what the renderer drew (sensor_share of
    # the pairs): Gaussian blur (sigma, px), contrast towards the crop's mean (a dull day), and
    # pixel noise (DN): a camera's lens, weather and gain are not the renderer's few settings.
    sensor_share: float = 0.5
    blur_sigma_px: tuple[float, float] = (0.3, 1.5)
    contrast: tuple[float, float] = (0.6, 1.0)
    noise_std_dn: tuple[float, float] = (0.0, 7.0)
    seed: int = 0
    threads: int = 1   # 2 threads on a machine shared with a busy sweep ran 5x slower


# -- data -----------------------------------------------------------------------------------------


@dataclasses.dataclass
class Dataset:
    """Frames (N, H, W, 3) uint8 BGR (or a list of N frames of differing sizes, concat),
    labels (M, 8) float64 in LABEL_COLUMNS order (boxes in pixels, camera.py convention; ids
    unique over the dataset) and pairs (P, 2) of frame indices showing the same traffic a few
    frames apart."""

    frames: np.ndarray | list[np.ndarray]
    labels: np.ndarray
    pairs: np.ndarray

    def __post_init__(self) -> None:
        order = np.argsort(self.labels[:, 0], kind="stable")
        self.labels = self.labels[order]
        frame_col = self.labels[:, 0].astype(np.int64)
        self._start = np.searchsorted(frame_col, np.arange(len(self.frames)), "left")
        self._end = np.searchsorted(frame_col, np.arange(len(self.frames)), "right")

    def labels_of(self, frame: int) -> np.ndarray:
        return self.labels[self._start[frame]:self._end[frame]]

    @classmethod
    def from_frame_pairs(cls, pairs: Sequence[tuple[Any, Any]]) -> Dataset:
        """From pairs of sim.render.Frame; vehicle ids are made unique per pair."""
        frames, labels, index = [], [], []
        ids: dict[tuple[int, str], int] = {}
        for p, pair in enumerate(pairs):
            idx = []
            for fr in pair:
                k = len(frames)
                frames.append(fr.image)
                labels += [_label_row(k, ids.setdefault((p, t.vehicle_id), len(ids)), t)
                           for t in fr.truth]
                idx.append(k)
            index.append(idx)
        return cls(np.stack(frames), np.asarray(labels, dtype=np.float64).reshape(-1, 8),
                   np.asarray(index, dtype=np.int64))

    @classmethod
    def from_pseudo_labels(cls, frames: Sequence[np.ndarray],
                           boxes: Mapping[int, Sequence[Sequence[float]]], *,
                           width_px: int = SITE_WIDTH_PX, pair_every: int = 2,
                           max_gap_frames: int = 3,
                           unsure: Mapping[int, Sequence[Sequence[float]]] | None = None,
                           allowed: Sequence[bool] | None = None,
                           hand: Mapping[int, Any] | None = None,
                           hand_repeat: int = 1) -> Dataset:
        """From a fixed camera's frames (frames[k] is frame k of the clip, as read) and
        pseudo-labels of them (services/perception/bootstrap.py: PseudoLabels.boxes, frame index
        -> rows of track id, x1, y1, x2, y2 in the frame's pixels).

        Frames are upscaled to width_px as the detector sees them (upscale_frame) and the boxes
        mapped with them (to_detector_px). A pseudo-labelled box is a positive (visibility and
        in-image share 1: neither is known); where a kept track has a gap between its first and
        last box (its blob merged with a neighbour's, or the tracker missed it), its box
        interpolated from the neighbouring frames is a 'don't care' row (visibility 0: neither
        positive nor negative, and not used by the identity loss), so that a vehicle known to be
        there is not taught as background. Ids are the track ids: one id is one vehicle over
        the whole clip, so both frames of a pair name it alike. unsure (PseudoLabels.unsure,
        frame -> boxes x1, y1, x2, y2) are more 'don't care' rows, with id -1: foreground the
        labeller could not box one vehicle at a time. allowed (one flag per frame): only
        frames flagged are used (a held-out part in the middle of a clip is left out).

        Pairs: from the first labelled frame on, every pair_every frames, frame i with frame
        i + 1, i + 2, ..., i + max_gap_frames in turn (within the frames given). Only frames in
        a pair are kept.

        hand (services/perception/handboxes.py: frame -> FrameBoxes): frames boxed by hand. In
        an allowed hand frame its boxes are the labels and its ignore areas the only 'don't
        care' rows (the pseudo-labels and unsure boxes of that frame are dropped). Its ids name
        vehicles in that frame alone, so it is in no pair with another frame: it is paired with
        itself, hand_repeat times, which weighs a hand frame against the many pseudo-labelled
        pairs. make_batch cuts and augments a pair's two images alike (only the sensor noise
        differs), so such a pair teaches detection and next to nothing of identity."""
        if pair_every < 1 or max_gap_frames < 1 or hand_repeat < 1:
            raise ValueError("pair_every, max_gap_frames and hand_repeat must be >= 1")
        n = len(frames)
        table = pseudo_label_table(boxes, n)
        ok = [True] * n if allowed is None else [bool(v) for v in allowed]
        if len(ok) != n:
            raise ValueError(f"allowed has {len(ok)} flags for {n} frames")
        boxed = sorted(k for k in (hand or {}) if 0 <= k < n and ok[k])
        unsure = dict(unsure or {})
        for k in boxed:
            fb = hand[k]
            table[k] = np.column_stack([HAND_ID_BASE + HAND_ID_STRIDE * k + fb.ids,
                                        fb.boxes, np.ones(len(fb.boxes))]).reshape(-1, 6)
            unsure[k] = np.asarray(fb.ignore, dtype=np.float64).reshape(-1, 4)
        own = set(boxed)
        labelled = sorted(k for k in boxes if 0 <= k < n and len(boxes[k]))
        pairs_src: list[tuple[int, int]] = []
        if labelled:
            for j, a in enumerate(range(labelled[0], n, pair_every)):
                b = a + 1 + j % max_gap_frames
                if b < n and ok[a] and ok[b] and a not in own and b not in own:
                    pairs_src.append((a, b))
        pairs_src += [(k, k) for k in boxed for _ in range(hand_repeat)]
        used = sorted({k for pr in pairs_src for k in pr})
        where = {k: i for i, k in enumerate(used)}
        images, rows = [], []
        for k in used:
            img = upscale_frame(frames[k], width_px)
            images.append(img)
            extra = np.asarray(unsure.get(k, ()), dtype=np.float64).reshape(-1, 4)
            if len(extra):
                for box in to_detector_px(extra, frames[k].shape[:2], img.shape[:2]):
                    rows.append([where[k], -1.0, *box, 0.0, 1.0])
            t = table.get(k)
            if t is None or not len(t):
                continue
            xy = to_detector_px(t[:, 1:5], frames[k].shape[:2], img.shape[:2])
            for r, box in zip(t, xy, strict=True):
                rows.append([where[k], r[0], *box, r[5], 1.0])
        if images:
            stacked = np.stack(images)
        else:
            h, w = frames[0].shape[:2] if n else (0, 0)
            stacked = np.zeros((0, int(round(h * width_px / max(w, 1))), width_px, 3), np.uint8)
        return cls(stacked, np.asarray(rows, dtype=np.float64).reshape(-1, 8),
                   np.asarray([[where[a], where[b]] for a, b in pairs_src],
                              dtype=np.int64).reshape(-1, 2))

    def subset(self, pair_indices: Sequence[int]) -> Dataset:
        """The given pairs alone, with their frames (copied into memory) and labels."""
        chosen = self.pairs[np.asarray(pair_indices, dtype=np.int64).reshape(-1)]
        used = np.unique(chosen)
        where = np.full(len(self.frames), -1, dtype=np.int64)
        where[used] = np.arange(len(used))
        rows = [self.labels_of(int(k)) for k in used]
        labels = np.vstack(rows) if rows else np.zeros((0, 8))  # a copy
        labels[:, 0] = where[labels[:, 0].astype(np.int64)]
        frames = np.stack([np.asarray(self.frames[int(k)]) for k in used]) if len(used) else \
            np.zeros((0, *np.asarray(self.frames[0]).shape), np.uint8)
        return Dataset(frames, labels, where[chosen])

    @classmethod
    def concat(cls, parts: Sequence[Dataset]) -> Dataset:
        """The parts' pairs, frames and labels in one dataset, for training. Its frames are a
        list (not copied; make_batch crops each frame on its own, so frames of differing
        sizes, a site's and rendered ones, can be trained on together). Each part's vehicle ids
        are moved past the previous parts' ('don't care' rows, id -1, stay -1), so that no two
        parts name a vehicle alike."""
        frames: list[np.ndarray] = []
        labels, pairs = [], []
        next_id = 0.0
        for part in parts:
            lab = part.labels.copy()
            lab[:, 0] += len(frames)
            named = lab[:, 1] >= 0
            if named.any():
                lab[named, 1] += next_id
                next_id = float(lab[named, 1].max()) + 1.0
            pairs.append(part.pairs + len(frames))
            labels.append(lab)
            frames.extend(np.asarray(f) for f in part.frames)
        return cls(frames, np.vstack(labels) if labels else np.zeros((0, 8)),
                   np.vstack(pairs).astype(np.int64) if pairs else np.zeros((0, 2), np.int64))

    def save(self, folder: Path) -> None:
        if isinstance(self.frames, list) and len({f.shape for f in self.frames}) > 1:
            raise ValueError("frames of differing sizes (Dataset.concat) cannot be saved as "
                             "one array")
        folder.mkdir(parents=True, exist_ok=True)
        np.save(folder / "frames.npy", np.asarray(self.frames))
        np.savez(folder / "labels.npz", labels=self.labels, pairs=self.pairs)

    @classmethod
    def load(cls, folder: Path) -> Dataset:
        meta = np.load(folder / "labels.npz")
        return cls(np.load(folder / "frames.npy", mmap_mode="r"), meta["labels"], meta["pairs"])


def pseudo_label_table(boxes: Mapping[int, Sequence[Sequence[float]]], n_frames: int | None = None
                       ) -> dict[int, np.ndarray]:
    """Pseudo-labels (frame -> rows of track id, x1, y1, x2, y2) as frame -> (n, 6) arrays of
    track id, x1, y1, x2, y2, visibility: 1 for a pseudo-labelled box, 0 for a 'don't care'
    box interpolated where a track has no box between its first and last one (see
    Dataset.from_pseudo_labels). Frames at or past n_frames are left out."""
    tracks: dict[int, list[tuple[int, np.ndarray]]] = {}
    out: dict[int, list[list[float]]] = {}
    for k in sorted(boxes):
        if n_frames is not None and not 0 <= k < n_frames:
            continue
        for r in boxes[k]:
            tid = int(r[0])
            box = np.asarray(r[1:5], dtype=np.float64)
            tracks.setdefault(tid, []).append((k, box))
            out.setdefault(k, []).append([tid, *box.tolist(), 1.0])
    for tid, obs in tracks.items():
        for (k0, b0), (k1, b1) in zip(obs, obs[1:], strict=False):
            for k in range(k0 + 1, k1):
                u = (k - k0) / (k1 - k0)
                out.setdefault(k, []).append([tid, *((1 - u) * b0 + u * b1).tolist(), 0.0])
    return {k: np.asarray(v, dtype=np.float64).reshape(-1, 6) for k, v in sorted(out.items())}


def _label_row(frame: int, track_id: int, t: Any) -> list[float]:
    x1, y1, x2, y2 = t.box_px
    return [frame, track_id, x1, y1, x2, y2, t.visibility, t.in_image_fraction]


def jitter_camera(base: Any, rng: np.random.Generator) -> Any:
    """A camera near the site's: another pole a few metres away, higher or lower, turned a few
    degrees, with another lens. Stays beside the ramp (y below the road) and looking down the
    road, so it sees the same kind of scene."""
    return dataclasses.replace(
        base,
        x_m=base.x_m + float(rng.uniform(-12.0, 12.0)),
        y_m=base.y_m + float(rng.uniform(-4.0, 2.0)),
        mount_height_m=float(np.clip(base.mount_height_m * rng.uniform(0.7, 1.3), 6.0, 25.0)),
        yaw_deg=base.yaw_deg + float(rng.uniform(-6.0, 6.0)),
        pitch_deg=float(np.clip(base.pitch_deg + rng.uniform(-3.5, 3.5), 5.0, 20.0)),
        roll_deg=base.roll_deg + float(rng.uniform(-1.5, 1.5)),
        focal_px=base.focal_px * float(rng.uniform(0.85, 1.2)))


def near_camera(base: Any, rng: np.random.Generator) -> Any:
    """A low pole close to the mainline's edge, upstream of the ramp (where no ramp is beside
    the road), looking down the road: the traffic passes a few metres from it, going away, and
    near vehicles fill much of the frame and are cut by its edges, as the CCTV clip's lorry is
    near its camera."""
    return dataclasses.replace(
        base,
        x_m=base.x_m + float(rng.uniform(-110.0, -60.0)),
        y_m=float(rng.uniform(-9.0, -6.0)),
        mount_height_m=float(rng.uniform(5.0, 8.0)),
        yaw_deg=float(rng.uniform(-2.0, 6.0)),
        pitch_deg=float(rng.uniform(8.0, 14.0)),
        roll_deg=base.roll_deg + float(rng.uniform(-1.5, 1.5)),
        focal_px=base.focal_px * float(rng.uniform(1.0, 1.3)))


def heavy_share_problem(share: float, option: str = "--heavy-share") -> str | None:
    """Why a lorry share given as option is refused (outside the range of the config key
    sim.heavy.share), or None."""
    from rampguide import config

    key = config.param_keys()["sim.heavy.share"]
    if key.lo <= share <= key.hi:
        return None
    return f"{option} {share:g}: must be in {key.lo:g}..{key.hi:g}"


def reversed_cameras_problem(n: int, cameras: int = DataConfig.cameras_per_seed,
                             option: str = "--reversed-cameras") -> str | None:
    """Why a count of turned-round cameras, of a seed's cameras, given as option is refused
    (a seed's first camera, the site's own, is never turned), or None."""
    if 0 <= n < cameras:
        return None
    return f"{option} {n}: must be in 0..{cameras - 1}"


def near_cameras_problem(n: int, reversed_cameras: int,
                         cameras: int = DataConfig.cameras_per_seed,
                         option: str = "--near-cameras") -> str | None:
    """Why a count of near cameras (near_camera) is refused: with the turned-round ones it must
    leave a seed's first camera, the site's own, as it is; or None."""
    if 0 <= n < cameras - reversed_cameras:
        return None
    return (f"{option} {n}: must be in 0..{cameras - 1 - reversed_cameras} "
            f"(with {reversed_cameras} turned round, of {cameras} cameras per seed)")


# A turned-round camera stands this much further down the road and looks back up it.
TURN_ROUND_SHIFT_M = 108.0
TURN_ROUND_YAW_DEG = 168.0   # half a turn, less the angle at which the pole beside the ramp sees
                             # the road


def turn_round(cam: Any) -> Any:
    """The camera moved down the road and turned to look back up it: the traffic comes towards
    it (a real pole may look either way, and a CCTV view often holds both carriageways)."""
    return dataclasses.replace(cam, x_m=cam.x_m + TURN_ROUND_SHIFT_M,
                               yaw_deg=cam.yaw_deg + TURN_ROUND_YAW_DEG)


def jitter_effects(rng: np.random.Generator) -> Any:
    from sim.render import Effects

    return Effects(shake_std_deg=float(rng.uniform(0.01, 0.06)),
                   shake_roll_std_deg=float(rng.uniform(0.0, 0.02)),
                   gain_std=float(rng.uniform(0.02, 0.10)),
                   offset_std_dn=float(rng.uniform(1.0, 6.0)),
                   shadows=bool(rng.random() < 0.8),
                   sun_azimuth_deg=float(rng.uniform(0.0, 360.0)),
                   sun_elevation_deg=float(rng.uniform(20.0, 65.0)),
                   exposure_s=float(rng.uniform(0.002, 0.012)),
                   lens_blur_px=float(rng.uniform(0.3, 1.0)),
                   noise_std_dn=float(rng.uniform(1.0, 4.0)))


def seed_cameras(dcfg: DataConfig, site_camera: Any, rng: np.random.Generator
                 ) -> list[tuple[Any, Any]]:
    """One seed's cameras and their effects, (camera, sim.render.Effects) each: the site's own
    first, as it is; then dcfg.near_cameras near_camera poles; then jittered ones, the last
    dcfg.reversed_cameras of them turned round. Drawn from rng in that order, a camera's pose
    before its effects."""
    from sim.render import Effects

    out = []
    for k in range(dcfg.cameras_per_seed):
        if k == 0:
            cam = site_camera
        elif k <= dcfg.near_cameras:
            cam = near_camera(site_camera, rng)
        else:
            cam = jitter_camera(site_camera, rng)
        if k > 0 and k >= dcfg.cameras_per_seed - dcfg.reversed_cameras:
            cam = turn_round(cam)
        out.append((cam, Effects() if k == 0 else jitter_effects(rng)))
    return out


# The functions whose source is part of the cache key (DataConfig.key): where a seed's cameras
# stand and what effects they have.
CAMERA_DRAWS = (seed_cameras, jitter_camera, near_camera, turn_round, jitter_effects)


def render_dataset(dcfg: DataConfig, log: Callable[[str], None] | None = None) -> Dataset:
    """The training frames of dcfg (SUMO and the renderer, in process)."""
    from services.perception.camera import CameraSetup
    from sim.render import Renderer, RoadScene

    base_cfg = _site_config()
    setup = CameraSetup.from_site_values(base_cfg.site_values)
    scene = RoadScene.from_site(base_cfg.site)
    frames: list[np.ndarray] = []
    labels: list[list[float]] = []
    pairs: list[list[int]] = []
    ids: dict[tuple[int, str], int] = {}
    for seed in dcfg.train_seeds:
        rng = np.random.default_rng([20260, seed])
        mainline = float(rng.uniform(*dcfg.mainline_vph))
        ramp = float(rng.uniform(*dcfg.ramp_vph))
        cfg = base_cfg.with_overrides({"sim.mainline_vph": round(mainline),
                                       "sim.ramp_vph": round(ramp),
                                       "sim.heavy.share": dcfg.heavy_share})
        renderers = [Renderer(cam, scene, effects=fx, seed=seed * 100 + k,
                              frame_rate_hz=setup.frame_rate_hz)
                     for k, (cam, fx) in enumerate(seed_cameras(dcfg, setup.camera, rng))]
        n0 = len(frames)
        _render_pairs(cfg, seed, renderers, setup.frame_rate_hz, dcfg.first_pair_s,
                      dcfg.pair_every_s, dcfg.pairs_per_camera, dcfg.max_pair_gap_frames, rng,
                      frames, labels, pairs, ids)
        if log:
            log(f"  seed {seed}: mainline {mainline:.0f} veh/h, ramp {ramp:.0f} veh/h, "
                f"{len(frames) - n0} frames")
    return Dataset(np.stack(frames), np.asarray(labels, dtype=np.float64).reshape(-1, 8),
                   np.asarray(pairs, dtype=np.int64))


def _site_config() -> Any:
    from rampguide import config

    return config.load()


def _render_pairs(cfg: Any, seed: int, renderers: Sequence[Any], frame_rate_hz: float,
                  first_s: float, every_s: float, n_pairs: int, max_gap: int,
                  rng: np.random.Generator, frames: list[np.ndarray], labels: list[list[float]],
                  pairs: list[list[int]], ids: dict[tuple[int, str], int]) -> None:
    from sim.render import TwinFeed
    from sim.runner import open_arm

    with open_arm(cfg, seed) as sim:
        feed = TwinFeed(sim)
        for p in range(n_pairs):
            t0 = first_s + p * every_s
            gap = int(rng.integers(1, max_gap + 1))
            shots: list[list[int]] = [[] for _ in renderers]
            for t in (t0, t0 + gap / frame_rate_hz):
                if not feed.advance_to(t):
                    return
                states = feed.states_at(t)
                for k, r in enumerate(renderers):
                    fr = r.render(states, t)
                    shots[k].append(len(frames))
                    labels.extend(_label_row(len(frames), ids.setdefault((seed, tr.vehicle_id),
                                                                         len(ids)), tr)
                                  for tr in fr.truth)
                    frames.append(fr.image)
            pairs.extend(shots)
            if p % 10 == 9:
                for r in renderers:
                    r.forget(v.vehicle_id for v in states)


def heldout_frames(dcfg: DataConfig, seed: int | None = None, n_pairs: int | None = None,
                   first_s: float = 100.0) -> list[tuple[Any, Any]]:
    """Pairs of consecutive frames of the site's own camera with its default effects, from a
    seed that is not trained on (sim.render.Frame objects, ground truth included)."""
    from services.perception.camera import CameraSetup
    from sim.render import Renderer, RoadScene, TwinFeed
    from sim.runner import open_arm

    cfg = _site_config().with_overrides({"sim.heavy.share": dcfg.heavy_share})
    setup = CameraSetup.from_site_values(cfg.site_values)
    seed = dcfg.heldout_seed if seed is None else seed
    n_pairs = dcfg.heldout_pairs if n_pairs is None else n_pairs
    renderer = Renderer(setup.camera, RoadScene.from_site(cfg.site), seed=seed,
                        frame_rate_hz=setup.frame_rate_hz)
    out = []
    with open_arm(cfg, seed) as sim:
        feed = TwinFeed(sim)
        for p in range(n_pairs):
            pair = []
            for t in (first_s + p * dcfg.heldout_pair_every_s,
                      first_s + p * dcfg.heldout_pair_every_s + 1 / setup.frame_rate_hz):
                if not feed.advance_to(t):
                    return out
                pair.append(renderer.render(feed.states_at(t), t))
            out.append((pair[0], pair[1]))
    return out


# -- batches and targets --------------------------------------------------------------------------


@dataclasses.dataclass
class Batch:
    images: torch.Tensor          # (B, 3, H, W) float BGR in [0, 1]; frames 2i and 2i+1 a pair
    heat: torch.Tensor            # (B, K, h, w) target in [0, 1], 1 at centre cells
    neg_weight: torch.Tensor      # (B, 1, h, w) 0 where an ignored vehicle is
    centre_index: torch.Tensor    # (P, 3) batch, row, col of the positives
    size_target: torch.Tensor     # (P, 2) log width, log height px
    offset_target: torch.Tensor   # (P, 2) centre offset in the cell, x and y
    roi_boxes: torch.Tensor       # (R, 4) px, for the identity loss
    roi_batch: torch.Tensor       # (R,)
    roi_ids: torch.Tensor         # (R,)


def make_batch(ds: Dataset, pair_indices: np.ndarray, rng: np.random.Generator,
               tcfg: TrainConfig, stride: int, num_classes: int = 1) -> Batch:
    cw, ch = tcfg.crop_w_px, tcfg.crop_h_px
    hw = (ch // stride, cw // stride)
    images, heats, weights = [], [], []
    centres: list[list[int]] = []
    sizes: list[list[float]] = []
    offsets: list[list[float]] = []
    rois: list[list[float]] = []
    roi_b: list[int] = []
    roi_id: list[int] = []
    for pi in pair_indices:
        a, b = (int(v) for v in ds.pairs[pi])
        lab_a = ds.labels_of(a)
        img_h, img_w = ds.frames[a].shape[:2]
        scale = 1.0
        if rng.random() < 0.5:
            lo, hi = tcfg.scale_range
            scale = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        src_w, src_h = cw / scale, ch / scale
        # Most crops are centred near a vehicle (the frame is mostly sky and grass), a large
        # one more often than a small one: near cars are few, and every crop shows the far
        # queue anyway.
        pos = lab_a[_positive_rule(lab_a)]
        if len(pos) and rng.random() < 0.85:
            weight = np.sqrt(pos[:, 5] - pos[:, 3])
            r = pos[int(rng.choice(len(pos), p=weight / weight.sum()))]
            cx = (r[2] + r[4]) / 2 + rng.uniform(-0.4, 0.4) * src_w
            cy = (r[3] + r[5]) / 2 + rng.uniform(-0.4, 0.4) * src_h
            x0, y0 = cx - src_w / 2, cy - src_h / 2
        else:
            x0 = rng.uniform(-0.5, max(img_w - src_w, 0.0) - 0.5)
            y0 = rng.uniform(-0.5, max(img_h - src_h, 0.0) - 0.5)
        # Crops may reach past the bottom and right edges by the padding that inference adds
        # (PerceptionModel.prepare), so the model sees that padding in training too.
        x0 = float(np.clip(x0, -0.5, max(img_w + _pad(img_w) - src_w - 0.5, -0.5)))
        y0 = float(np.clip(y0, -0.5, max(img_h + _pad(img_h) - src_h - 0.5, -0.5)))
        flip = bool(rng.random() < 0.5)
        gains = rng.normal(1.0, 0.08, 3).clip(0.75, 1.25)
        offset = float(rng.normal(0.0, 0.04))
        jitter = rng.normal(0.0, 1.0, (2, 64, 4))
        sensor = _draw_sensor(rng, tcfg)
        for f_idx, frame in enumerate((a, b)):
            img = _crop(ds.frames[frame], x0, y0, scale, cw, ch)
            if flip:
                img = img[:, ::-1]
            img = _degrade(img, sensor, rng)
            x = img.astype(np.float32) * (gains / 255.0).astype(np.float32) + offset
            images.append(np.clip(x, 0.0, 1.0).transpose(2, 0, 1))
            lab = ds.labels_of(frame)
            boxes, kept = _to_crop(lab[:, 2:6], x0, y0, scale, cw, ch, flip)
            positive = _positive_rule(lab) & (kept >= tcfg.positive_min_kept)
            positive &= np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]) \
                >= POSITIVE_MIN_SIDE_PX
            visible = kept > 0
            heat, weight = _heat_target(boxes, positive, visible & ~positive, hw, stride,
                                        num_classes)
            bi = len(images) - 1
            heats.append(heat)
            weights.append(weight)
            for box in boxes[positive]:
                c, s, o = _centre_target(box, stride, hw)
                centres.append([bi, *c])
                sizes.append(s)
                offsets.append(o)
            ident = (lab[:, 6] >= IDENTITY_MIN_VISIBILITY) & (kept >= POSITIVE_MIN_KEPT) & (
                np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
                >= POSITIVE_MIN_SIDE_PX)
            for j in np.nonzero(ident)[0]:
                # Detected boxes are a little off; so are the boxes the embedding learns from.
                box = boxes[j]
                w, h = box[2] - box[0], box[3] - box[1]
                d = jitter[f_idx, j % 64]
                cxj = (box[0] + box[2]) / 2 + 0.05 * w * d[0]
                cyj = (box[1] + box[3]) / 2 + 0.05 * h * d[1]
                wj, hj = w * math.exp(0.05 * d[2]), h * math.exp(0.05 * d[3])
                rois.append([cxj - wj / 2, cyj - hj / 2, cxj + wj / 2, cyj + hj / 2])
                roi_b.append(bi)
                roi_id.append(int(lab[j, 1]))
    return Batch(
        images=torch.from_numpy(np.ascontiguousarray(np.stack(images))),
        heat=torch.from_numpy(np.stack(heats)),
        neg_weight=torch.from_numpy(np.stack(weights)),
        centre_index=torch.tensor(centres, dtype=torch.long).reshape(-1, 3),
        size_target=torch.tensor(sizes, dtype=torch.float32).reshape(-1, 2),
        offset_target=torch.tensor(offsets, dtype=torch.float32).reshape(-1, 2),
        roi_boxes=torch.tensor(rois, dtype=torch.float32).reshape(-1, 4),
        roi_batch=torch.tensor(roi_b, dtype=torch.long),
        roi_ids=torch.tensor(roi_id, dtype=torch.long))


def _draw_sensor(rng: np.random.Generator, tcfg: TrainConfig
                 ) -> tuple[float, float, float] | None:
    """One pair's sensor degradation (blur sigma px, contrast, noise DN), or None for none."""
    if rng.random() >= tcfg.sensor_share:
        return None
    return (float(rng.uniform(*tcfg.blur_sigma_px)), float(rng.uniform(*tcfg.contrast)),
            float(rng.uniform(*tcfg.noise_std_dn)))


def _degrade(img: np.ndarray, sensor: tuple[float, float, float] | None,
             rng: np.random.Generator) -> np.ndarray:
    """img (H, W, 3) blurred, flattened towards its mean and noised as sensor says; float32 DN
    (0-255), or img itself when sensor is None."""
    if sensor is None:
        return img
    sigma, contrast, noise = sensor
    x = np.ascontiguousarray(img, dtype=np.float32)
    if sigma > 0.0:
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    mean = x.mean(axis=(0, 1), keepdims=True)
    x = mean + (x - mean) * contrast
    if noise > 0.0:
        x = x + rng.normal(0.0, noise, x.shape).astype(np.float32)
    return np.clip(x, 0.0, 255.0)


def _pad(n_px: int) -> int:
    return (SIZE_MULTIPLE_PX - n_px % SIZE_MULTIPLE_PX) % SIZE_MULTIPLE_PX


def _positive_rule(lab: np.ndarray) -> np.ndarray:
    side = np.minimum(lab[:, 4] - lab[:, 2], lab[:, 5] - lab[:, 3])
    return ((lab[:, 6] >= POSITIVE_MIN_VISIBILITY) & (lab[:, 7] >= POSITIVE_MIN_IN_IMAGE)
            & (side >= POSITIVE_MIN_SIDE_PX))


def _crop_matrix(x0: float, y0: float, scale: float) -> np.ndarray:
    """Frame pixel -> crop pixel (both pixel-centre coordinates): the crop's left edge (-0.5 in
    crop pixels) is the frame's coordinate x0, its top edge y0, and lengths scale by scale:
    u_crop + 0.5 = (u - x0) * scale."""
    return np.array([[scale, 0.0, -scale * x0 - 0.5], [0.0, scale, -scale * y0 - 0.5]])


def _crop(frame: np.ndarray, x0: float, y0: float, scale: float, cw: int, ch: int
          ) -> np.ndarray:
    """The cw x ch crop of _crop_matrix, bilinear, the edge pixels repeated outside the frame
    (as PerceptionModel.prepare pads)."""
    return cv2.warpAffine(np.asarray(frame), _crop_matrix(x0, y0, scale), (cw, ch),
                          flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _to_crop(boxes: np.ndarray, x0: float, y0: float, scale: float, cw: int, ch: int,
             flip: bool) -> tuple[np.ndarray, np.ndarray]:
    """Boxes in crop pixels, clipped to the crop, and the share of each box's area kept."""
    m = _crop_matrix(x0, y0, scale)
    bx = boxes[:, [0, 2]] * m[0, 0] + m[0, 2]
    by = boxes[:, [1, 3]] * m[1, 1] + m[1, 2]
    full = np.maximum(bx[:, 1] - bx[:, 0], 1e-6) * np.maximum(by[:, 1] - by[:, 0], 1e-6)
    bx = bx.clip(-0.5, cw - 0.5)
    by = by.clip(-0.5, ch - 0.5)
    kept = (bx[:, 1] - bx[:, 0]).clip(0) * (by[:, 1] - by[:, 0]).clip(0) / full
    if flip:
        bx = (cw - 1) - bx[:, ::-1]
    out = np.column_stack([bx[:, 0], by[:, 0], bx[:, 1], by[:, 1]])
    return out, kept


def _heat_target(boxes: np.ndarray, positive: np.ndarray, ignored: np.ndarray,
                 hw: tuple[int, int], stride: int, num_classes: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    h, w = hw
    heat = np.zeros((num_classes, h, w), np.float32)
    weight = np.ones((1, h, w), np.float32)
    for box in boxes[ignored]:
        c0, r0 = (int(math.floor((v + 0.5) / stride)) for v in box[:2])
        c1, r1 = (int(math.floor((v + 0.5) / stride)) for v in box[2:])
        weight[0, max(r0, 0):min(r1 + 1, h), max(c0, 0):min(c1 + 1, w)] = 0.0
    rows = np.arange(h, dtype=np.float32)[:, None]
    cols = np.arange(w, dtype=np.float32)[None, :]
    for box in boxes[positive]:
        (r, c), _, _ = _centre_target(box, stride, hw)
        # a 'don't care' box over a known vehicle (a pseudo-labeller's blob of a group) does not
        # unteach that vehicle's centre
        weight[0, max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = 1.0
        bw, bh = (box[2] - box[0]) / stride, (box[3] - box[1]) / stride
        # The bump's spread grows with the box (CenterNet's size-adaptive radius, simplified).
        sx, sy = max(0.5, 0.15 * bw), max(0.5, 0.15 * bh)
        bump = np.exp(-((cols - c) ** 2) / (2 * sx * sx) - ((rows - r) ** 2) / (2 * sy * sy))
        np.maximum(heat[0], bump.astype(np.float32), out=heat[0])
        heat[0, r, c] = 1.0
    return heat, weight


def _centre_target(box: np.ndarray, stride: int, hw: tuple[int, int]
                   ) -> tuple[tuple[int, int], list[float], list[float]]:
    """Centre cell (row, col), log size (w, h) px and offset (x, y) of a box."""
    cx = ((box[0] + box[2]) / 2 + 0.5) / stride
    cy = ((box[1] + box[3]) / 2 + 0.5) / stride
    col = min(max(int(math.floor(cx)), 0), hw[1] - 1)
    row = min(max(int(math.floor(cy)), 0), hw[0] - 1)
    size = [math.log(max(box[2] - box[0], 1.0)), math.log(max(box[3] - box[1], 1.0))]
    return (row, col), size, [cx - col, cy - row]


# -- losses ---------------------------------------------------------------------------------------


def compute_losses(model: PerceptionModel, batch: Batch, tcfg: TrainConfig
                   ) -> dict[str, torch.Tensor]:
    heat_logits, log_size, offset, features = model.dnn1(batch.images)
    n_pos = max(len(batch.centre_index), 1)
    log_p = F.logsigmoid(heat_logits)
    log_not_p = F.logsigmoid(-heat_logits)
    p = torch.sigmoid(heat_logits)
    is_centre = batch.heat >= 1.0
    pos = -((1 - p) ** 2 * log_p)[is_centre].sum()
    neg = -(((1 - batch.heat) ** 4) * p ** 2 * log_not_p * batch.neg_weight)[~is_centre].sum()
    focal = (pos + neg) / n_pos
    if len(batch.centre_index):
        b, r, c = batch.centre_index.unbind(1)
        size_l1 = F.l1_loss(log_size[b, :, r, c], batch.size_target, reduction="sum") / n_pos
        off_l1 = F.l1_loss(offset[b, :, r, c], batch.offset_target, reduction="sum") / n_pos
    else:
        size_l1 = off_l1 = heat_logits.sum() * 0.0
    ident = identity_loss(model, features, batch, tcfg.temperature)
    total = (focal + tcfg.size_weight * size_l1 + tcfg.offset_weight * off_l1
             + tcfg.identity_weight * ident)
    return {"total": total, "focal": focal, "size": size_l1, "offset": off_l1,
            "identity": ident}


def identity_loss(model: PerceptionModel, features: torch.Tensor, batch: Batch,
                  temperature: float) -> torch.Tensor:
    """Cross-entropy of finding each vehicle among the other frame's vehicles of its pair, by
    cosine similarity / temperature, both ways round; pairs are batch images (2i, 2i + 1)."""
    if len(batch.roi_boxes) == 0:
        return features.sum() * 0.0
    emb = model.dnn2(features, batch.roi_boxes, batch.roi_batch)
    losses = []
    for first in range(0, features.shape[0], 2):
        in_a = batch.roi_batch == first
        in_b = batch.roi_batch == first + 1
        for src, dst in ((in_a, in_b), (in_b, in_a)):
            ids_s, ids_d = batch.roi_ids[src], batch.roi_ids[dst]
            if len(ids_d) < 2:
                continue
            match = ids_s[:, None] == ids_d[None, :]
            has = match.any(dim=1)
            if not bool(has.any()):
                continue
            logits = emb[src][has] @ emb[dst].T / temperature
            losses.append(F.cross_entropy(logits, match[has].float().argmax(dim=1),
                                          reduction="none"))
    if not losses:
        return features.sum() * 0.0
    return torch.cat(losses).mean()


# -- training -------------------------------------------------------------------------------------


@dataclasses.dataclass
class TrainResult:
    model: PerceptionModel
    history: list[dict[str, float]]   # per step: losses and lr
    steps_done: int
    seconds: float
    capped: bool                       # stopped by max_seconds before the last step


def train(ds: Dataset, tcfg: TrainConfig, model_cfg: ModelConfig | None = None, *,
          max_seconds: float | None = None, log: Callable[[str], None] | None = None,
          log_every: int = 50, init: Path | str | None = None) -> TrainResult:
    """init: a weights file (save_model's) to start from instead of a random initialisation
    (fine-tuning); its model configuration is used, and model_cfg, if given, must equal it."""
    # Results are reproducible for a given thread count (the order of a convolution's sums
    # depends on it), so the thread count is part of the configuration.
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    threads = torch.get_num_threads()
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(tcfg.threads)
    try:
        return _train(ds, tcfg, model_cfg, max_seconds, log, log_every, init)
    finally:
        torch.use_deterministic_algorithms(was_deterministic)
        torch.set_num_threads(threads)


def _train(ds: Dataset, tcfg: TrainConfig, model_cfg: ModelConfig | None,
           max_seconds: float | None, log: Callable[[str], None] | None,
           log_every: int, init: Path | str | None = None) -> TrainResult:
    torch.manual_seed(tcfg.seed)
    rng = np.random.default_rng([tcfg.seed, 7001])
    if init is not None:
        model = load_model(init)
        if model_cfg is not None and model_cfg != model.cfg:
            raise ValueError(f"{init}: its model configuration differs from the one asked for")
    else:
        model = PerceptionModel(model_cfg or ModelConfig())
    model.train()
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": tcfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=tcfg.lr)
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()
    n_pairs = len(ds.pairs)
    order = rng.permutation(n_pairs)
    cursor = 0
    capped = False
    step = 0
    for step in range(tcfg.steps):
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            capped = True
            break
        lr = _lr_at(step, tcfg)
        for g in opt.param_groups:
            g["lr"] = lr
        if cursor + tcfg.pairs_per_batch > n_pairs:
            order = rng.permutation(n_pairs)
            cursor = 0
        chosen = order[cursor:cursor + tcfg.pairs_per_batch]
        cursor += tcfg.pairs_per_batch
        batch = make_batch(ds, chosen, rng, tcfg, model.stride, model.cfg.num_classes)
        losses = compute_losses(model, batch, tcfg)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        # A crop full of new vehicles can spike the focal loss; clipping keeps one bad batch
        # from undoing the steps before it.
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        history.append({k: float(v.detach()) for k, v in losses.items()} | {"lr": lr})
        if log and (step + 1) % log_every == 0:
            recent = _mean_losses(history[-log_every:])
            log(f"  step {step + 1:5d}/{tcfg.steps}  {time.perf_counter() - t0:6.0f} s  "
                + "  ".join(f"{k} {v:.3f}" for k, v in recent.items()) + f"  lr {lr:.2e}")
    else:
        step = tcfg.steps
    model.eval()
    return TrainResult(model, history, step if capped else tcfg.steps,
                       time.perf_counter() - t0, capped)


def _lr_at(step: int, tcfg: TrainConfig) -> float:
    if step < tcfg.warmup_steps:
        return tcfg.lr * (step + 1) / tcfg.warmup_steps
    span = max(tcfg.steps - tcfg.warmup_steps, 1)
    u = (step - tcfg.warmup_steps) / span
    final = tcfg.lr * tcfg.lr_final_share
    return final + (tcfg.lr - final) * 0.5 * (1 + math.cos(math.pi * u))


def _mean_losses(history: Sequence[dict[str, float]]) -> dict[str, float]:
    keys = [k for k in history[0] if k != "lr"]
    return {k: float(np.mean([h[k] for h in history])) for k in keys}


# -- scoring --------------------------------------------------------------------------------------


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU (len(a), len(b)) of x1, y1, x2, y2 boxes."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    iw = (np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]))
    ih = (np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]))
    inter = iw.clip(0) * ih.clip(0)
    area_a = ((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])).clip(0)
    area_b = ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])).clip(0)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def required_mask(truth: Sequence[Any]) -> np.ndarray:
    """Which ground-truth vehicles a detector is scored on (the others are 'don't care')."""
    return np.array([t.visibility >= EVAL_MIN_VISIBILITY and t.in_image_fraction
                     >= EVAL_MIN_IN_IMAGE and min(t.box_px[2] - t.box_px[0],
                                                  t.box_px[3] - t.box_px[1]) >= EVAL_MIN_SIDE_PX
                     for t in truth], dtype=bool)


def match_detections(det_boxes: np.ndarray, det_scores: np.ndarray, gt_boxes: np.ndarray,
                     gt_required: np.ndarray, iou_threshold: float = EVAL_IOU
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching, best score first (the PASCAL VOC rule). Returns per detection the index
    of the ground truth it found (-1: none) and whether it counts (False for a detection that
    matches no required vehicle but lies on a 'don't care' one: neither hit nor false
    alarm)."""
    n = len(det_scores)
    matched = np.full(n, -1, dtype=np.int64)
    counts = np.ones(n, dtype=bool)
    if n == 0 or len(gt_boxes) == 0:
        return matched, counts
    iou = box_iou(det_boxes, gt_boxes)
    taken = np.zeros(len(gt_boxes), dtype=bool)
    for i in np.argsort(-np.asarray(det_scores), kind="stable"):
        cand = np.where(gt_required & ~taken, iou[i], -1.0)
        j = int(np.argmax(cand))
        if cand[j] >= iou_threshold:
            matched[i] = j
            taken[j] = True
            continue
        # A box on a vehicle too small or too hidden to be scored is neither a hit nor a false
        # alarm. Boxes of a few pixels miss IoU 0.5 by one pixel of error, so here it is
        # enough that the detection's centre lies in the vehicle's box or overlaps it by IoU
        # DONT_CARE_IOU.
        cx = (det_boxes[i, 0] + det_boxes[i, 2]) / 2
        cy = (det_boxes[i, 1] + det_boxes[i, 3]) / 2
        inside = ((gt_boxes[:, 0] <= cx) & (cx <= gt_boxes[:, 2]) & (gt_boxes[:, 1] <= cy)
                  & (cy <= gt_boxes[:, 3]))
        dont_care = np.where(~gt_required & ((iou[i] >= DONT_CARE_IOU) | inside), iou[i] + 1.0,
                             -1.0)
        if dont_care.max() > 0:
            matched[i] = int(np.argmax(dont_care))
            counts[i] = False
    return matched, counts


def _score_frame(boxes: np.ndarray, scores: np.ndarray, truth: Sequence[Any]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per detection: matched ground truth and whether it counts; per vehicle: required,
    found, box height."""
    gt = np.array([t.box_px for t in truth], dtype=np.float64).reshape(-1, 4)
    req = required_mask(truth)
    matched, counts = match_detections(boxes, scores, gt, req)
    hits = (matched >= 0) & counts
    found = np.zeros(len(gt), dtype=bool)
    found[matched[hits]] = True
    return matched, counts, req, found, gt[:, 3] - gt[:, 1]


def evaluate(model: PerceptionModel, pairs: Sequence[tuple[Any, Any]],
             score_threshold: float = SCORE_THRESHOLD,
             sweep_thresholds: Sequence[float] = (0.2, 0.3, 0.4, 0.5)) -> dict[str, Any]:
    """Precision and recall at IoU 0.5 over all frames of the pairs (required vehicles only;
    recall also by box height; precision and recall also at other score thresholds), and how
    well the embeddings tell vehicles apart between the two frames of each pair (cosine
    similarity of detections matched to the same and to different vehicles; share of vehicles
    whose best match in the other frame is themselves; share the Hungarian assignment gets
    right)."""
    from scipy.optimize import linear_sum_assignment

    model.eval()
    lowest = min([score_threshold, *sweep_thresholds])
    counts_at = {thr: [0, 0, 0] for thr in sorted({score_threshold, *sweep_thresholds})}
    bands = {"h<8": [0, 0], "8<=h<16": [0, 0], "h>=16": [0, 0]}
    kinds = {"lorry": [0, 0], "car": [0, 0]}
    same: list[float] = []
    other: list[float] = []
    top1 = [0, 0]
    hungarian = [0, 0]
    with torch.inference_mode():
        for pair in pairs:
            per_frame = []
            for fr in pair:
                boxes, scores, _, emb = model(torch.from_numpy(fr.image), lowest)
                boxes, scores, emb = boxes.numpy(), scores.numpy(), emb.numpy()
                for thr, c in counts_at.items():
                    keep = scores >= thr
                    matched, counts, req, found, heights = _score_frame(boxes[keep],
                                                                        scores[keep], fr.truth)
                    c[0] += int(((matched >= 0) & counts).sum())
                    c[1] += int((counts & (matched < 0)).sum())
                    c[2] += int((req & ~found).sum())
                    if thr != score_threshold:
                        continue
                    lorry = np.array([t.kind == "lorry" for t in fr.truth], dtype=bool)
                    for tally, name, sel in (
                            (bands, "h<8", heights < 8),
                            (bands, "8<=h<16", (heights >= 8) & (heights < 16)),
                            (bands, "h>=16", heights >= 16),
                            (kinds, "lorry", lorry), (kinds, "car", ~lorry)):
                        tally[name][0] += int((found & req & sel).sum())
                        tally[name][1] += int((req & sel).sum())
                    hits = (matched >= 0) & counts
                    ids = np.array([fr.truth[j].vehicle_id if j >= 0 else "" for j in matched])
                    per_frame.append((emb[keep][hits], ids[hits]))
            (ea, ia), (eb, ib) = per_frame
            if len(ia) == 0 or len(ib) == 0:
                continue
            sim = ea @ eb.T
            eq = ia[:, None] == ib[None, :]
            same += sim[eq].tolist()
            other += sim[~eq].tolist()
            rows_with = eq.any(axis=1)
            top1[0] += int((eq[np.arange(len(ia)), sim.argmax(axis=1)] & rows_with).sum())
            top1[1] += int(rows_with.sum())
            r, c = linear_sum_assignment(-sim)
            hungarian[0] += int(eq[r, c].sum())
            hungarian[1] += int(min(rows_with.sum(), eq.any(axis=0).sum()))

    def pr(c: list[int]) -> tuple[float, float]:
        return c[0] / max(c[0] + c[1], 1), c[0] / max(c[0] + c[2], 1)

    tp, fp, fn = counts_at[score_threshold]
    precision, recall = pr(counts_at[score_threshold])
    return {
        "frames": 2 * len(pairs),
        "score_threshold": score_threshold,
        "iou_threshold": EVAL_IOU,
        "required": {"min_visibility": EVAL_MIN_VISIBILITY, "min_side_px": EVAL_MIN_SIDE_PX,
                     "min_in_image": EVAL_MIN_IN_IMAGE, "dont_care_iou": DONT_CARE_IOU},
        "true_positives": tp, "false_positives": fp, "false_negatives": fn,
        "precision": precision, "recall": recall,
        "by_score_threshold": {f"{thr:g}": dict(zip(("precision", "recall"), pr(c),
                                                    strict=True))
                               for thr, c in counts_at.items()},
        "recall_by_height_px": {k: (v[0] / v[1] if v[1] else None) for k, v in bands.items()},
        "vehicles_by_height_px": {k: v[1] for k, v in bands.items()},
        "recall_by_kind": {k: (v[0] / v[1] if v[1] else None) for k, v in kinds.items()},
        "vehicles_by_kind": {k: v[1] for k, v in kinds.items()},
        "embedding": {
            "same_vehicle_cos_mean": float(np.mean(same)) if same else None,
            "other_vehicle_cos_mean": float(np.mean(other)) if other else None,
            "same_vehicle_pairs": len(same), "other_vehicle_pairs": len(other),
            "top1_share": top1[0] / max(top1[1], 1),
            "hungarian_share": hungarian[0] / max(hungarian[1], 1),
        },
    }


# -- command line ---------------------------------------------------------------------------------


def load_or_render(dcfg: DataConfig, cache: Path | None, log: Callable[[str], None]
                   ) -> Dataset:
    folder = cache / dcfg.key() if cache is not None else None
    if folder is not None and (folder / "labels.npz").exists():
        log(f"training data from the cache {folder}")
        return Dataset.load(folder)
    log(f"rendering training data: seeds {list(dcfg.train_seeds)}, {dcfg.cameras_per_seed} "
        f"cameras per seed, {dcfg.pairs_per_camera} frame pairs per camera")
    ds = render_dataset(dcfg, log)
    if folder is not None:
        ds.save(folder)
        (folder / "data_config.json").write_text(json.dumps(dataclasses.asdict(dcfg), indent=1))
        log(f"cached in {folder}")
    return ds


def rehearsal_size_problem(n_pairs: int, available: int) -> str | None:
    """Why n_pairs rehearsal pairs cannot be drawn from rendered data of `available` pairs, or
    None (train site's and eval site-folds' --rehearse-pairs)."""
    if 0 < n_pairs <= available:
        return None
    return f"--rehearse-pairs {n_pairs}: the rendered data have {available} pairs"


def rehearsal_dataset(dcfg: DataConfig, n_pairs: int, seed: int, cache: Path | None,
                      log: Callable[[str], None]) -> Dataset:
    """n_pairs of dcfg's rendered training pairs (from the cache, else rendered and cached),
    drawn at random by seed: to mix into a site fine-tune's batches, so that the fine-tune
    keeps what the rendered data taught (rehearsal; services/perception/finetune.py)."""
    ds = load_or_render(dcfg, cache, log)
    if (why := rehearsal_size_problem(n_pairs, len(ds.pairs))) is not None:
        raise ValueError(why)
    rng = np.random.default_rng([seed, 7002])
    return ds.subset(np.sort(rng.choice(len(ds.pairs), n_pairs, replace=False)))


def _log_scores(log: Callable[[str], None], dcfg: DataConfig, scores: Mapping[str, Any]
                ) -> None:
    log(f"scoring on held-out seed {dcfg.heldout_seed} ({dcfg.heldout_pairs} frame pairs, "
        f"the site's camera, lorries {dcfg.heavy_share:.0%} of the mainline)")
    log(f"held-out: precision {scores['precision']:.3f}, recall {scores['recall']:.3f} at IoU "
        f"0.5 ({scores['true_positives']} hits, {scores['false_positives']} false alarms, "
        f"{scores['false_negatives']} misses); recall by height "
        + ", ".join(f"{k}: {v:.2f}" for k, v in scores["recall_by_height_px"].items()
                    if v is not None)
        + "; by kind " + ", ".join(f"{k}: {v:.2f} of {scores['vehicles_by_kind'][k]}"
                                   for k, v in scores["recall_by_kind"].items()
                                   if v is not None))
    log("  precision / recall by score threshold: "
        + ", ".join(f"{k}: {v['precision']:.3f} / {v['recall']:.3f}"
                    for k, v in scores["by_score_threshold"].items()))
    emb = scores["embedding"]
    log(f"embeddings: cos same vehicle {emb['same_vehicle_cos_mean']:.3f}, other vehicles "
        f"{emb['other_vehicle_cos_mean']:.3f}; best match is itself {emb['top1_share']:.3f}, "
        f"Hungarian right {emb['hungarian_share']:.3f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.perception.train",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for the weights (needed unless --score)")
    ap.add_argument("--minutes", type=float, default=90.0,
                    help="wall-time cap of the training steps (rendering not included)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (batches, init)")
    ap.add_argument("--steps", type=int, default=TrainConfig.steps)
    ap.add_argument("--threads", type=int, default=TrainConfig.threads)
    ap.add_argument("--init", type=Path, default=None,
                    help="start from these weights (a perception.pt) instead of random ones")
    ap.add_argument("--data-cache", type=Path, default=DATA_CACHE,
                    help="where rendered frames are cached (default out/perception-data)")
    ap.add_argument("--no-cache", action="store_true", help="render without caching")
    ap.add_argument("--heavy-share", type=float, default=DataConfig.heavy_share, metavar="S",
                    help="share of mainline vehicles that are lorries, in the training data "
                         f"and the held-out seed (default {DataConfig.heavy_share:g})")
    ap.add_argument("--reversed-cameras", type=int, default=DataConfig.reversed_cameras,
                    metavar="N", help="of each seed's cameras, this many turned round to face "
                    f"the traffic (default {DataConfig.reversed_cameras})")
    ap.add_argument("--near-cameras", type=int, default=DataConfig.near_cameras,
                    metavar="N", help="of each seed's cameras, this many low poles a few "
                    f"metres from the road (default {DataConfig.near_cameras})")
    ap.add_argument("--s64-channels", type=int, default=ModelConfig.s64_channels, metavar="C",
                    help="a stride-64 stage of C channels in DNN1, for vehicles that fill much "
                         f"of the frame (default {ModelConfig.s64_channels}: none)")
    ap.add_argument("--score", type=Path, default=None, metavar="WEIGHTS",
                    help="train nothing: score these weights (a perception.pt) on the held-out "
                         "seed and print it")
    args = ap.parse_args(argv)
    if args.minutes <= 0 or args.steps < 1 or args.threads < 1:
        print("error: --minutes must be > 0, --steps and --threads >= 1", file=sys.stderr)
        return 2
    if not 0 <= args.s64_channels <= 1024:
        print(f"error: --s64-channels {args.s64_channels}: must be in 0..1024",
              file=sys.stderr)
        return 2
    if args.init is not None and args.s64_channels != ModelConfig.s64_channels:
        print("error: --s64-channels and --init exclude each other (the weights bring "
              "their own model)", file=sys.stderr)
        return 2
    if args.out is None and args.score is None:
        print("error: --out FOLDER is needed (or --score WEIGHTS)", file=sys.stderr)
        return 2
    for why in (reversed_cameras_problem(args.reversed_cameras),
                near_cameras_problem(args.near_cameras, args.reversed_cameras),
                heavy_share_problem(args.heavy_share)):
        if why is not None:
            print(f"error: {why}", file=sys.stderr)
            return 2
    for name in ("init", "score"):
        path = getattr(args, name)
        if path is not None and not path.is_file():
            print(f"error: --{name} {path}: no such weights file", file=sys.stderr)
            return 2

    def log(msg: str) -> None:
        print(msg, flush=True)

    torch.set_num_threads(args.threads)
    dcfg = DataConfig(heavy_share=args.heavy_share, reversed_cameras=args.reversed_cameras,
                      near_cameras=args.near_cameras)
    if args.score is not None:
        _log_scores(log, dcfg, evaluate(load_model(args.score), heldout_frames(dcfg)))
        return 0
    tcfg = dataclasses.replace(TrainConfig(), steps=args.steps, seed=args.seed,
                               threads=args.threads)
    t_start = time.perf_counter()
    cache = None if args.no_cache else args.data_cache
    from_cache = cache is not None and (cache / dcfg.key() / "labels.npz").exists()
    ds = load_or_render(dcfg, cache, log)
    render_s = time.perf_counter() - t_start
    ds = Dataset(np.ascontiguousarray(ds.frames), ds.labels, ds.pairs)
    log(f"{len(ds.frames)} frames, {len(ds.pairs)} pairs, {len(ds.labels)} boxes "
        f"({int(_positive_rule(ds.labels).sum())} positive) in {render_s:.0f} s")
    model_cfg = (ModelConfig(s64_channels=args.s64_channels) if args.init is None
                 else load_model(args.init).cfg)
    log(f"training {tcfg.steps} steps of {tcfg.pairs_per_batch} frame pairs "
        f"({tcfg.crop_w_px}x{tcfg.crop_h_px} crops) on {args.threads} threads, "
        f"at most {args.minutes:g} min")
    res = train(ds, tcfg, model_cfg, max_seconds=args.minutes * 60.0, log=log, init=args.init)
    log(f"trained {res.steps_done} steps in {res.seconds:.0f} s"
        + (" (stopped by --minutes)" if res.capped else ""))
    del ds
    # the weights are written before the scoring, so that nothing after training can lose them
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    save_model(res.model, out / WEIGHTS_FILE)
    export_torchscript(res.model, out / TORCHSCRIPT_FILE)
    t_eval = time.perf_counter()
    scores = evaluate(res.model, heldout_frames(dcfg))
    _log_scores(log, dcfg, scores)
    final = _mean_losses(res.history[-100:]) if res.history else {}
    report = {
        "command": "python -m services.perception.train " + " ".join(argv or sys.argv[1:]),
        "torch": torch.__version__,
        "model_config": model_cfg.to_dict(),
        "parameters": {"dnn1": count_parameters(res.model.dnn1),
                       "dnn2": count_parameters(res.model.dnn2),
                       "total": count_parameters(res.model)},
        "train_config": dataclasses.asdict(tcfg),
        "init": str(args.init) if args.init is not None else None,
        "data_config": dataclasses.asdict(dcfg),
        "data_seeds": list(dcfg.train_seeds),
        "heldout_seed": dcfg.heldout_seed,
        "label_rules": {"positive_min_visibility": POSITIVE_MIN_VISIBILITY,
                        "positive_min_side_px": POSITIVE_MIN_SIDE_PX,
                        "positive_min_in_image": POSITIVE_MIN_IN_IMAGE},
        "steps_done": res.steps_done,
        "capped_by_minutes": res.capped,
        "data_from_cache": from_cache,
        "render_s": round(render_s, 1),
        "train_s": round(res.seconds, 1),
        "eval_s": round(time.perf_counter() - t_eval, 1),
        "final_losses_last_100_steps": final,
        "heldout": scores,
        "files": {WEIGHTS_FILE: (out / WEIGHTS_FILE).stat().st_size,
                  TORCHSCRIPT_FILE: (out / TORCHSCRIPT_FILE).stat().st_size},
    }
    (out / "training.json").write_text(json.dumps(report, indent=1) + "\n")
    log(f"wrote {out / WEIGHTS_FILE} ({report['files'][WEIGHTS_FILE] / 1e6:.2f} MB), "
        f"{out / TORCHSCRIPT_FILE} ({report['files'][TORCHSCRIPT_FILE] / 1e6:.2f} MB), "
        f"{out / 'training.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
