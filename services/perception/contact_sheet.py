"""A contact sheet: chosen frames in a grid, each with its boxes, ids and frame number drawn."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

__all__ = ["colour_of", "contact_sheet", "draw_boxes"]


def colour_of(track_id: int) -> tuple[int, int, int]:
    """A stable, well-separated BGR colour per id (golden-ratio hues)."""
    hue = int((track_id * 0.618033988749895 % 1.0) * 179)
    hsv = np.uint8([[[hue, 220, 255]]])
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


def draw_boxes(image: np.ndarray, boxes: Sequence[tuple[int, float, float, float, float]],
               label: str = "") -> np.ndarray:
    """A copy of image with (id, x1, y1, x2, y2) boxes and their ids drawn."""
    out = image.copy()
    for tid, x1, y1, x2, y2 in boxes:
        c = colour_of(tid)
        cv2.rectangle(out, (int(round(x1)), int(round(y1))), (int(round(x2)), int(round(y2))),
                      c, 1)
        cv2.putText(out, str(tid), (int(x1), max(int(y1) - 2, 8)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35, c, 1, cv2.LINE_AA)
    if label:
        cv2.rectangle(out, (0, out.shape[0] - 14), (8 * len(label), out.shape[0]), (0, 0, 0), -1)
        cv2.putText(out, label, (2, out.shape[0] - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.38,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def contact_sheet(frames: Mapping[int, np.ndarray],
                  boxes: Mapping[int, Sequence[tuple[int, float, float, float, float]]],
                  path: Path, columns: int = 4, title: str = "") -> Path:
    """Write the frames (index -> image) as a grid PNG with their boxes; returns the path."""
    keys = sorted(frames)
    if not keys:
        raise ValueError("a contact sheet needs at least one frame")
    tiles = [draw_boxes(frames[k], boxes.get(k, []), f"frame {k}") for k in keys]
    h, w = tiles[0].shape[:2]
    rows = (len(tiles) + columns - 1) // columns
    top = 22 if title else 0
    sheet = np.full((top + rows * (h + 4), columns * (w + 4), 3), 255, np.uint8)
    if title:
        cv2.putText(sheet, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        y, x = top + r * (h + 4) + 2, c * (w + 4) + 2
        sheet[y:y + h, x:x + w] = cv2.resize(tile, (w, h)) if tile.shape[:2] != (h, w) else tile
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), sheet):
        raise OSError(f"cannot write {path}")
    return path
