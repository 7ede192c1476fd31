"""Hand-drawn boxes of a site camera's frames: a few frames boxed by a person, every vehicle in
them, for `rampguide train site --boxes FILE` (services/perception/finetune.py).

The automatic labeller (services/perception/bootstrap.py: background subtraction and tracking)
boxes a vehicle well only while it is alone: vehicles whose blobs touch come out as one box or
none, dark vehicles on a grey road as loose fragments. A few frames boxed by hand teach the
detector exactly those cases, and, where they lie in a held-out part of the clip, are the only
ground truth a detector can be scored against on real footage.

The file (TOML), one table per boxed frame:

    clip = "highway_cctv_320x240_25fps.avi"   # optional: the clip the boxes are of
    [[frame]]
    index = 15                                # frame number in the clip, from 0
    boxes = [[1, 136, 30, 158, 55], ...]      # id, x1, y1, x2, y2 in the clip's own pixels
    ignore = [[250, 0, 320, 20], ...]         # x1, y1, x2, y2: vehicles too small to box

Within a boxed frame the hand boxes are complete: every vehicle is a box, except in the ignore
areas ('don't care' in training and in scoring). Ids name vehicles within one frame only.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["MAX_ID", "FrameBoxes", "HandBoxError", "HandBoxes", "load_hand_boxes"]

MAX_ID = 9999  # box ids are 0..MAX_ID (they name vehicles within one frame)


class HandBoxError(ValueError):
    """A hand-box file that cannot be used; the message names the file and the entry."""


@dataclass(frozen=True)
class FrameBoxes:
    boxes: np.ndarray   # (n, 4) x1, y1, x2, y2, frame pixels
    ids: np.ndarray     # (n,) int, unique within the frame
    ignore: np.ndarray  # (m, 4) x1, y1, x2, y2


@dataclass(frozen=True)
class HandBoxes:
    source: str
    clip: str | None
    frames: Mapping[int, FrameBoxes]

    def boxes_total(self) -> int:
        return sum(len(f.boxes) for f in self.frames.values())

    @classmethod
    def from_doc(cls, doc: Mapping[str, Any], source: str = "<doc>",
                 frame_hw: tuple[int, int] | None = None, n_frames: int | None = None
                 ) -> HandBoxes:
        """frame_hw (height, width) and n_frames, when given, bound the boxes and indices."""
        clip = doc.get("clip")
        if clip is not None and not isinstance(clip, str):
            raise HandBoxError(f"{source}: 'clip' must be a file name, not {clip!r}")
        tables = doc.get("frame")
        if not isinstance(tables, list) or not tables:
            raise HandBoxError(f"{source}: no [[frame]] tables")
        frames: dict[int, FrameBoxes] = {}
        for n, t in enumerate(tables):
            where = f"{source}: [[frame]] #{n + 1}"
            if not isinstance(t, Mapping):
                raise HandBoxError(f"{where}: not a table")
            unknown = set(t) - {"index", "boxes", "ignore"}
            if unknown:
                raise HandBoxError(f"{where}: unknown key(s) {sorted(unknown)}")
            k = t.get("index")
            if not isinstance(k, int) or isinstance(k, bool) or k < 0:
                raise HandBoxError(f"{where}: 'index' must be a frame number >= 0, not {k!r}")
            where = f"{source}: frame {k}"
            if n_frames is not None and k >= n_frames:
                raise HandBoxError(f"{where}: the clip has {n_frames} frames")
            if k in frames:
                raise HandBoxError(f"{where}: boxed twice")
            rows = _rows(t.get("boxes", []), 5, f"{where}: boxes")
            ign = _rows(t.get("ignore", []), 4, f"{where}: ignore")
            if not len(rows) and not len(ign):
                raise HandBoxError(f"{where}: no boxes and no ignore areas")
            ids = rows[:, 0]
            if np.any(ids != np.round(ids)) or np.any(ids < 0) or np.any(ids > MAX_ID):
                raise HandBoxError(f"{where}: box ids must be whole numbers from 0 to {MAX_ID}")
            if len(set(ids.tolist())) != len(ids):
                raise HandBoxError(f"{where}: box ids repeat")
            for what, arr in (("box", rows[:, 1:5]), ("ignore area", ign)):
                for b in arr:
                    if not (b[2] > b[0] and b[3] > b[1]):
                        raise HandBoxError(f"{where}: {what} {b.tolist()} has x2 <= x1 or "
                                           f"y2 <= y1")
                    if frame_hw is not None and (b[0] < 0 or b[1] < 0 or b[2] > frame_hw[1]
                                                 or b[3] > frame_hw[0]):
                        raise HandBoxError(f"{where}: {what} {b.tolist()} lies outside the "
                                           f"{frame_hw[1]}x{frame_hw[0]} frame")
            frames[k] = FrameBoxes(rows[:, 1:5].copy(), ids.astype(np.int64), ign)
        return cls(source, clip, dict(sorted(frames.items())))


def _rows(value: Any, width: int, where: str) -> np.ndarray:
    if not isinstance(value, list):
        raise HandBoxError(f"{where}: must be a list of [{width} numbers]")
    out = []
    for i, r in enumerate(value):
        if not (isinstance(r, list) and len(r) == width
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r)):
            raise HandBoxError(f"{where}[{i}]: expected {width} numbers, not {r!r}")
        try:
            row = [float(v) for v in r]
        except OverflowError:  # TOML integers have no size limit
            row = [math.inf]
        if not all(math.isfinite(v) and abs(v) < 1e9 for v in row):
            raise HandBoxError(f"{where}[{i}]: not a finite pixel number: {r!r}")
        out.append(row)
    return np.asarray(out, dtype=np.float64).reshape(-1, width)


def load_hand_boxes(path: Path, frame_hw: tuple[int, int] | None = None,
                    n_frames: int | None = None, clip_name: str | None = None) -> HandBoxes:
    """Read and check a hand-box file; clip_name, when given, must match its 'clip'."""
    try:
        doc = tomllib.loads(Path(path).read_text())
    except OSError as err:
        raise HandBoxError(f"{path}: cannot read ({err})") from err
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise HandBoxError(f"{path}: not TOML ({err})") from err
    hb = HandBoxes.from_doc(doc, str(path), frame_hw, n_frames)
    if clip_name is not None and hb.clip is not None and hb.clip != clip_name:
        raise HandBoxError(f"{path}: boxes of {hb.clip}, not of {clip_name}")
    return hb
