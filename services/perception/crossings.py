"""Count lines: does each vehicle that crosses a real camera's view get one track of its own?

A real clip has no box labels, but a traffic engineer's oldest measurement needs none: count the
vehicles crossing a line drawn across the carriageway. services/perception/reference/ holds, per
clip, count lines (two per carriageway, near and far) and the hand-counted crossings of every
vehicle (frame and lane), paired across a carriageway's two lines. This module (pure) finds
where the tracker's tracks cross the same lines and scores them against that count:

* per line: each counted crossing is matched to at most one track crossing (Hungarian on the
  frame difference, lane disagreement penalised, gated at ``gate_frames``; of two tracks on one
  vehicle, the one that also crosses the vehicle's other line is preferred); what is left over is
  a miss, and each unmatched track crossing is a *double* (within the gate of a counted
  crossing: a second track on a vehicle already crossed) or a *false* crossing;
* per vehicle that crosses both lines of its carriageway inside the clip: *one track* if the
  same track id is matched at both lines, *split* if both are matched by different ids (a lost
  and reborn track, or an identity switch), *missed* if either line has no match;
* tracks matched to two different vehicles (a track that jumped from one vehicle to another).

A track's point is its box centre; a track crosses a line where the segment between two of its
consecutive observations meets it (observations up to ``max_gap_frames`` apart), once per line.
Crossings in the clip's first and last ``margin_frames`` are neither required nor counted
false: a vehicle there may be half out of the clip in time.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["REFERENCE_DIR", "CountLine", "Crossing", "Reference", "ReferenceError",
           "line_scan", "reference_for", "score", "track_crossings"]

REFERENCE_DIR = Path(__file__).resolve().parent / "reference"
GATE_FRAMES = 8.0
LANE_PENALTY = 4.0  # frames a lane disagreement costs in the matching
ALONE_PENALTY = 3.0  # ... and a track not seen at the vehicle's other line too
MARGIN_FRAMES = 8
MAX_GAP_FRAMES = 25


class ReferenceError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class CountLine:
    name: str
    carriageway: str
    p0: tuple[float, float]
    p1: tuple[float, float]
    split: float  # where along p0 -> p1 (0..1) the lane marking crosses
    lane1_at_p0: bool

    def lane(self, u: float) -> int:
        """1 (beside the median) or 2, from the position u (0 at p0, 1 at p1)."""
        return 1 if (u < self.split) == self.lane1_at_p0 else 2

    def meet(self, a: Sequence[float], b: Sequence[float]) -> tuple[float, float] | None:
        """Where the segment a -> b meets the line: (s along a -> b in [0, 1), u along the
        line in [0, 1]), or None."""
        px, py = self.p0
        rx, ry = self.p1[0] - px, self.p1[1] - py
        sx, sy = b[0] - a[0], b[1] - a[1]
        den = rx * sy - ry * sx
        if abs(den) < 1e-12:
            return None
        qx, qy = a[0] - px, a[1] - py
        u = (qx * sy - qy * sx) / den
        s = (qx * ry - qy * rx) / den
        if 0.0 <= s < 1.0 and 0.0 <= u <= 1.0:
            return s, u
        return None


@dataclasses.dataclass(frozen=True)
class Crossing:
    line: str
    frame: float
    lane: int
    who: str  # a vehicle id of the reference, or a track id as text


@dataclasses.dataclass(frozen=True)
class Reference:
    clip: str
    frames: int
    fps: float
    lines: dict[str, CountLine]
    vehicles: dict[str, tuple[Crossing, ...]]
    source: str = ""

    @classmethod
    def load(cls, path: Path) -> Reference:
        try:
            doc = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise ReferenceError(f"{path}: cannot read the count reference ({err})") from err
        return cls.from_doc(doc, str(path))

    @classmethod
    def from_doc(cls, doc: Mapping[str, Any], source: str = "<doc>") -> Reference:
        def need(mapping: Mapping[str, Any], key: str, where: str) -> Any:
            if key not in mapping:
                raise ReferenceError(f"{source}: {where}{key} is missing")
            return mapping[key]

        def number(value: Any, what: str, kind: type = float) -> Any:
            # TOML gives ints and floats; a string, a bool or 1.9 for a lane is an error
            if isinstance(value, bool) or not isinstance(value, int | float) or (
                    kind is int and value != int(value)):
                want = "an integer" if kind is int else "a number"
                raise ReferenceError(f"{source}: {what} must be {want}, not {value!r}")
            return kind(value)

        def point(value: Any, what: str) -> tuple[float, float]:
            if not isinstance(value, list | tuple) or len(value) != 2:
                raise ReferenceError(f"{source}: {what} must be a point [x, y], not {value!r}")
            return number(value[0], what), number(value[1], what)

        try:
            frames = number(need(doc, "frames", ""), "frames", int)
            if frames <= 0:
                raise ReferenceError(f"{source}: frames must be > 0, not {frames}")
            fps = number(need(doc, "fps", ""), "fps")
            clip = str(need(doc, "clip", ""))
            lines: dict[str, CountLine] = {}
            for name, spec in dict(need(doc, "lines", "")).items():
                where = f"lines.{name}."
                p0 = point(need(spec, "p0", where), where + "p0")
                p1 = point(need(spec, "p1", where), where + "p1")
                side = need(spec, "lane1", where)
                split = number(need(spec, "split", where), where + "split")
                if p0 == p1:
                    raise ReferenceError(f"{source}: {where}p0 and p1 are the same point")
                if side not in ("p0", "p1"):
                    raise ReferenceError(f"{source}: {where}lane1 must be 'p0' or 'p1', not "
                                         f"{side!r}")
                if not 0.0 < split < 1.0:
                    raise ReferenceError(f"{source}: {where}split must be in (0, 1), not "
                                         f"{split:g}")
                lines[name] = CountLine(name, str(need(spec, "carriageway", where)),
                                        p0, p1, split, side == "p0")
            vehicles: dict[str, tuple[Crossing, ...]] = {}
            for vid, row in dict(need(doc, "vehicles", "")).items():
                where = f"vehicles.{vid}"
                if not isinstance(row, list) or not row or len(row) % 3:
                    raise ReferenceError(f"{source}: {where} must be [line, frame, lane, ...]")
                xs = []
                for k in range(0, len(row), 3):
                    line = str(row[k])
                    frame = number(row[k + 1], f"{where}: a frame")
                    lane = number(row[k + 2], f"{where}: a lane", int)
                    if line not in lines:
                        raise ReferenceError(f"{source}: {where}: no line {line!r}")
                    if lane not in (1, 2) or not 0 <= frame < frames:
                        raise ReferenceError(f"{source}: {where}: lane {lane} / frame "
                                             f"{frame:g} out of range")
                    xs.append(Crossing(line, frame, lane, str(vid)))
                if len({c.line for c in xs}) != len(xs):
                    raise ReferenceError(f"{source}: {where} crosses one line twice")
                if len({lines[c.line].carriageway for c in xs}) != 1:
                    raise ReferenceError(f"{source}: {where} crosses lines of two "
                                         f"carriageways")
                if any(b.frame <= a.frame for a, b in zip(xs, xs[1:], strict=False)):
                    raise ReferenceError(f"{source}: {where}: crossings must be in time order")
                vehicles[str(vid)] = tuple(xs)
        except (TypeError, ValueError, AttributeError) as err:
            if isinstance(err, ReferenceError):
                raise
            raise ReferenceError(f"{source}: malformed count reference ({err})") from err
        return cls(clip, frames, fps, lines, vehicles, source)

    def crossings(self) -> list[Crossing]:
        return [c for xs in self.vehicles.values() for c in xs]


def reference_for(clip_name: str, directory: Path | None = None) -> Reference | None:
    """The count reference of a clip, by its file name (in REFERENCE_DIR by default), or None
    when there is none."""
    path = (REFERENCE_DIR if directory is None else directory) / (Path(clip_name).stem + ".toml")
    return Reference.load(path) if path.is_file() else None


def track_crossings(rows: Mapping[int, Iterable[Sequence[float]]],
                    lines: Mapping[str, CountLine],
                    max_gap_frames: int = MAX_GAP_FRAMES) -> list[Crossing]:
    """Where tracks cross the lines. rows: frame -> [(track id, x1, y1, x2, y2), ...]."""
    paths: dict[int, list[tuple[int, float, float]]] = {}
    for f in sorted(rows):
        for r in rows[f]:
            tid, x1, y1, x2, y2 = r[:5]
            paths.setdefault(int(tid), []).append((f, (x1 + x2) / 2.0, (y1 + y2) / 2.0))
    out: list[Crossing] = []
    for tid, pts in paths.items():
        for line in lines.values():
            for (fa, xa, ya), (fb, xb, yb) in zip(pts, pts[1:], strict=False):
                if fb - fa > max_gap_frames:
                    continue
                hit = line.meet((xa, ya), (xb, yb))
                if hit is not None:
                    s, u = hit
                    out.append(Crossing(line.name, fa + s * (fb - fa), line.lane(u), str(tid)))
                    break  # a track crosses a line once
    out.sort(key=lambda c: (c.line, c.frame))
    return out


def _match(ref: list[Crossing], got: list[Crossing], gate: float,
           elsewhere: Mapping[str, set[str]]) -> list[tuple[int, int]]:
    """elsewhere: vehicle -> the tracks crossing its other lines near its times there."""
    if not ref or not got:
        return []
    cost = np.full((len(ref), len(got)), 1e6)
    for i, r in enumerate(ref):
        seen = elsewhere.get(r.who, set())
        for j, g in enumerate(got):
            dt = abs(r.frame - g.frame)
            if dt <= gate:
                cost[i, j] = dt + (LANE_PENALTY if r.lane != g.lane else 0.0) + (
                    0.0 if g.who in seen else ALONE_PENALTY)
    rows, cols = linear_sum_assignment(cost)
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if cost[i, j] < 1e6]


def score(ref: Reference, got: Sequence[Crossing], gate_frames: float = GATE_FRAMES,
          margin_frames: int = MARGIN_FRAMES, frames: int | None = None,
          window: tuple[float, float] | None = None) -> dict[str, Any]:
    """The tracks' crossings against the counted ones (see the module's docstring). frames:
    how many frames of the clip were run (default the reference's). window: (first, last)
    frame: only crossings inside it are scored (a detector's held-out part of the clip; the
    tracker still ran on the whole clip)."""
    n = ref.frames if frames is None else frames
    lo, hi = (0.0, float(n - 1)) if window is None else window

    def inside(f: float) -> bool:
        # a window of whole frames [lo, hi] holds the crossings from lo up to (not including)
        # hi + 1, so that consecutive windows share none and miss none
        return margin_frames <= f <= n - 1 - margin_frames and lo <= f < hi + 1

    matched: dict[tuple[str, str], str] = {}  # (vehicle, line) -> track id
    per_line: dict[str, dict[str, Any]] = {}
    for name in ref.lines:
        r_all = [c for c in ref.crossings() if c.line == name and c.frame < n]
        g_all = [c for c in got if c.line == name]
        elsewhere = {r.who: {g.who for c in ref.vehicles[r.who] if c.line != name
                             for g in got if g.line == c.line
                             and abs(g.frame - c.frame) <= gate_frames}
                     for r in r_all}
        pairs = _match(r_all, g_all, gate_frames, elsewhere)
        hit_r = {i for i, _ in pairs}
        hit_g = {j for _, j in pairs}
        for i, j in pairs:
            matched[(r_all[i].who, name)] = g_all[j].who
        required = [i for i, c in enumerate(r_all) if inside(c.frame)]
        doubles = false = 0
        for j, g in enumerate(g_all):
            if j in hit_g or not inside(g.frame):
                continue
            # a second track on a vehicle found: near a matched crossing, in its lane
            if any(abs(r_all[i].frame - g.frame) <= gate_frames and r_all[i].lane == g.lane
                   for i in hit_r):
                doubles += 1
            else:
                false += 1
        per_line[name] = {
            "counted": len(required),
            "matched": sum(1 for i in required if i in hit_r),
            "missed": sum(1 for i in required if i not in hit_r),
            "track_crossings": sum(1 for g in g_all if inside(g.frame)),
            "doubles": doubles, "false": false,
            "lane_disagreements": sum(1 for i, j in pairs
                                      if inside(r_all[i].frame) and r_all[i].lane != g_all[j].lane),
            "frame_error_median": float(np.median([abs(r_all[i].frame - g_all[j].frame)
                                                   for i, j in pairs])) if pairs else None,
        }
    through = {"vehicles": 0, "one_track": 0, "split": 0, "missed": 0}
    status: dict[str, str] = {}
    for vid, xs in ref.vehicles.items():
        if len(xs) < 2 or not all(inside(c.frame) for c in xs):
            continue
        through["vehicles"] += 1
        ids = [matched.get((vid, c.line)) for c in xs]
        if any(t is None for t in ids):
            s = "missed"
        elif len(set(ids)) == 1:
            s = "one_track"
        else:
            s = "split"
        through[s] += 1
        status[vid] = s
    totals = {k: sum(v[k] for v in per_line.values())
              for k in ("counted", "matched", "missed", "track_crossings", "doubles", "false")}
    # an identity switch the other way round: one track matched to two vehicles (it jumped
    # from one to the next between the lines)
    carried: dict[str, set[str]] = {}
    for (vid, line), tid in matched.items():
        if all(inside(c.frame) for c in ref.vehicles[vid] if c.line == line):
            carried.setdefault(tid, set()).add(vid)
    totals["tracks_on_two_vehicles"] = sum(1 for v in carried.values() if len(v) > 1)
    return {"lines": per_line, "totals": totals, "through": through, "vehicles": status,
            "gate_frames": gate_frames, "margin_frames": margin_frames,
            "window": [lo, hi]}


def line_scan(frames: Sequence[np.ndarray], line: CountLine) -> np.ndarray:
    """The pixels along a line, frame after frame: (frames, length, channels), time down. A
    vehicle crossing the line is one streak; how the reference counts were read."""
    import cv2

    if not len(frames):
        raise ValueError("a line scan needs at least one frame")
    (x0, y0), (x1, y1) = line.p0, line.p1
    n = int(math.hypot(x1 - x0, y1 - y0)) + 1
    xs = np.linspace(x0, x1, n, dtype=np.float32)[None, :]
    ys = np.linspace(y0, y1, n, dtype=np.float32)[None, :]
    return np.stack([cv2.remap(f, xs, ys, cv2.INTER_LINEAR)[0] for f in frames])
