"""MOT metrics (MOTA, IDF1, HOTA and their parts) by the maintained `trackeval` package.

trackeval's own entry point wants the MOTChallenge folder layout (seqmaps, seqinfo.ini,
tracker folders); here its metric classes are fed directly with what its MOTChallenge loader
would hand them for a 2-D box benchmark without distractor classes (MOT15 rules): ids per frame
relabelled to 0..n-1 and the IoU of every gt box with every tracker box. The wrapper is checked
against the known answer in ../shared/data/mot-reference/ (tests/test_tracking.py).

Files are MOTChallenge text: frame, id, left, top, width, height, conf, ... (1-based frames;
the box convention does not matter here, only that gt and tracker use the same one).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np

__all__ = ["MotFileError", "evaluate", "iou_xywh", "read_mot"]


class MotFileError(ValueError):
    """A MOT text file that cannot be read; the message names the file and line."""


Rows = dict[int, list[tuple[int, float, float, float, float]]]  # frame -> [(id, x, y, w, h)]


def read_mot(path: Path, min_conf: float | None = None) -> Rows:
    """frame -> [(id, left, top, width, height)]; rows with conf < min_conf are dropped (for
    gt: MOTChallenge marks ignored boxes with conf 0)."""
    rows: Rows = defaultdict(list)
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            line = line.strip()
            if not line:
                continue
            parts = line.split(",")
            try:
                frame, tid = int(float(parts[0])), int(float(parts[1]))
                x, y, w, h = (float(v) for v in parts[2:6])
                conf = float(parts[6]) if len(parts) > 6 else 1.0
            except (ValueError, IndexError) as err:
                raise MotFileError(f"{path}:{n}: not a MOT row ({err}): {line[:80]!r}") from None
            if not all(np.isfinite([x, y, w, h])) or w < 0 or h < 0:
                raise MotFileError(f"{path}:{n}: bad box {x}, {y}, {w}, {h}")
            if min_conf is not None and conf < min_conf:
                continue
            rows[frame].append((tid, x, y, w, h))
    return dict(rows)


def iou_xywh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of a (n, 4) with every box of b (m, 4), boxes as left, top, w, h."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    ax1, ay1 = a[:, 0:1], a[:, 1:2]
    ax2, ay2 = ax1 + a[:, 2:3], ay1 + a[:, 3:4]
    bx1, by1 = b[:, 0], b[:, 1]
    bx2, by2 = bx1 + b[:, 2], by1 + b[:, 3]
    iw = np.clip(np.minimum(ax2, bx2) - np.maximum(ax1, bx1), 0, None)
    ih = np.clip(np.minimum(ay2, by2) - np.maximum(ay1, by1), 0, None)
    inter = iw * ih
    union = a[:, 2:3] * a[:, 3:4] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _data(gt: Rows, tr: Rows, frames: Iterable[int]) -> dict:
    frames = sorted(frames)
    gt_map: dict[int, int] = {}
    tr_map: dict[int, int] = {}
    data: dict = {"gt_ids": [], "tracker_ids": [], "similarity_scores": [],
                  "num_timesteps": len(frames)}
    n_gt = n_tr = 0
    for f in frames:
        g = gt.get(f, [])
        t = tr.get(f, [])
        gi = np.array([gt_map.setdefault(r[0], len(gt_map)) for r in g], dtype=int)
        ti = np.array([tr_map.setdefault(r[0], len(tr_map)) for r in t], dtype=int)
        gb = np.array([r[1:] for r in g], dtype=float).reshape(-1, 4)
        tb = np.array([r[1:] for r in t], dtype=float).reshape(-1, 4)
        data["gt_ids"].append(gi)
        data["tracker_ids"].append(ti)
        data["similarity_scores"].append(iou_xywh(gb, tb))
        n_gt += len(gi)
        n_tr += len(ti)
    data.update(num_gt_ids=len(gt_map), num_tracker_ids=len(tr_map), num_gt_dets=n_gt,
                num_tracker_dets=n_tr)
    return data


def evaluate(gt: Rows, tracker: Rows, frames: Iterable[int] | None = None) -> dict[str, float]:
    """MOTA, IDF1, HOTA (with DetA, AssA, LocA), ID switches, recall, precision, counts."""
    from trackeval.metrics import CLEAR, HOTA, Identity

    if frames is None:
        frames = set(gt) | set(tracker)
    data = _data(gt, tracker, frames)
    clear = CLEAR({"PRINT_CONFIG": False}).eval_sequence(data)
    ident = Identity({"PRINT_CONFIG": False}).eval_sequence(data)
    hota = HOTA().eval_sequence(data)
    return {
        "MOTA": float(clear["MOTA"]), "MOTP": float(clear["MOTP"]),
        "IDF1": float(ident["IDF1"]), "HOTA": float(np.mean(hota["HOTA"])),
        "DetA": float(np.mean(hota["DetA"])), "AssA": float(np.mean(hota["AssA"])),
        "LocA": float(np.mean(hota["LocA"])), "IDSW": int(clear["IDSW"]),
        "recall": float(clear["CLR_Re"]), "precision": float(clear["CLR_Pr"]),
        "FP": int(clear["CLR_FP"]), "FN": int(clear["CLR_FN"]),
        "gt_ids": data["num_gt_ids"], "tracker_ids": data["num_tracker_ids"],
        "frames": data["num_timesteps"],
    }
