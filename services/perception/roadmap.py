"""Road-plane point (x, y m) -> the site's road coordinates (part, lane, distance along the part).

The one map from the road plane to road coordinates: the camera pipeline places its boxes' contact
points with it, and the RSU gateway's OBU binder (services/rsu_gateway/binding.py) places OBUs
that report site x/y rather than a road position.

The lanes are the site's network (the SUMO net file that sim/network.py builds from the site
file, the same one the twin drives on, so the map and the twin agree to the centimetre; x along
the mainline, 0 at the gore, the frame the site file's camera pose is given in): each lane a
centre line in driving direction. A point is matched to the lane whose centre line is nearest,
if it lies within that lane's half width plus a margin (a box's contact point is a little
noisy), or, with max_offset_m, within that distance of it whatever the lane's width (an OBU's
GNSS position is noisier); its distance is the arc length to the foot of the perpendicular,
scaled to SUMO's nominal lane length. Parts and distances follow the same rule as the twin's
snapshot (sim/arm.py): the merge edge's lane 0 is R3, its other lanes are the mainline.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from services.guidance.core import Geometry, Part
from sim.network import EDGE_MAIN_DOWN, EDGE_MAIN_UP, EDGE_MERGE, EDGE_R1, EDGE_R2

__all__ = ["LaneShape", "RoadMap", "RoadPoint", "road_coordinates"]


def road_coordinates(edge: str, lane: int, pos_m: float, geo: Geometry
                     ) -> tuple[Part, float, int] | None:
    """(part, distance along the part m, lane within the part) of a position on an edge's lane,
    or None for an edge that is not part of the site."""
    if edge == EDGE_MAIN_UP:
        return Part.MAINLINE, pos_m, lane
    if edge == EDGE_MERGE:
        if lane == 0:
            return Part.R3, pos_m, 0
        return Part.MAINLINE, geo.upstream_length_m + pos_m, lane - 1
    if edge == EDGE_MAIN_DOWN:
        return Part.MAINLINE, geo.upstream_length_m + geo.r3_length_m + pos_m, lane
    if edge == EDGE_R1:
        return Part.R1, pos_m, 0
    if edge == EDGE_R2:
        return Part.R2, pos_m, 0
    return None


@dataclasses.dataclass(frozen=True)
class LaneShape:
    edge: str
    index: int
    shape: np.ndarray  # (n, 2) centre line, m
    width_m: float
    # SUMO measures positions along a lane by the edge's nominal length, which can differ from
    # the drawn centre line where junctions cut it short: along = arc length * this
    length_scale: float = 1.0


@dataclasses.dataclass(frozen=True)
class RoadPoint:
    part: Part
    distance_m: float
    lane: int
    lateral_m: float  # signed offset from the lane's centre line (left positive)


class RoadMap:
    """margin_m: how far outside a lane's edge a point still counts as on it; max_offset_m, if
    given, replaces that rule: a point is on a lane within this distance of its centre line."""

    def __init__(self, lanes: list[LaneShape], geo: Geometry, margin_m: float = 0.75,
                 max_offset_m: float | None = None) -> None:
        if not lanes:
            raise ValueError("a road map needs at least one lane")
        self.lanes = lanes
        self.geo = geo
        self.margin_m = margin_m
        self.max_offset_m = max_offset_m
        self._seg = []
        for ln in lanes:
            a, b = ln.shape[:-1], ln.shape[1:]
            d = b - a
            seg_len = np.linalg.norm(d, axis=1)
            keep = seg_len > 1e-9
            a, d, seg_len = a[keep], d[keep], seg_len[keep]
            s0 = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
            self._seg.append((a, d, seg_len, s0))

    @classmethod
    def from_net_file(cls, path: Path | str, geo: Geometry, **kw: float | None) -> RoadMap:
        """The lanes of a SUMO network file (plain XML, read without SUMO); junction internals
        are left out. kw: RoadMap's margin_m, max_offset_m."""
        root = ET.parse(path).getroot()
        lanes = []
        for edge in root.iter("edge"):
            if edge.get("function"):
                continue  # internal junction edges
            for ln in edge.iter("lane"):
                pts = np.array([[float(c) for c in p.split(",")[:2]]
                                for p in ln.get("shape", "").split()])
                if len(pts) >= 2:
                    arc = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
                    nominal = float(ln.get("length", arc))
                    lanes.append(LaneShape(edge.get("id", ""), int(ln.get("index", "0")), pts,
                                           float(ln.get("width", "3.2")),
                                           nominal / arc if arc > 0 else 1.0))
        return cls(lanes, geo, **kw)

    @classmethod
    def from_site(cls, site, geo: Geometry, **kw: float | None) -> RoadMap:
        """Build the site's network (netconvert, about a second) and read its lanes."""
        import tempfile

        from sim.network import build_network

        with tempfile.TemporaryDirectory(prefix="rampguide-roadmap-") as tmp:
            return cls.from_net_file(build_network(site, Path(tmp) / "site.net.xml"), geo, **kw)

    def locate(self, xy_m: np.ndarray) -> list[RoadPoint | None]:
        """Road coordinates of each point (n, 2), None where no lane is near enough."""
        pts = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        best_lat = np.full(len(pts), np.inf)
        out: list[RoadPoint | None] = [None] * len(pts)
        for ln, (a, d, seg_len, s0) in zip(self.lanes, self._seg, strict=True):
            # foot of the perpendicular on every segment, for every point
            rel = pts[:, None, :] - a[None, :, :]
            u = np.clip(np.einsum("nsk,sk->ns", rel, d) / (seg_len ** 2)[None, :], 0.0, 1.0)
            foot = a[None, :, :] + u[:, :, None] * d[None, :, :]
            dist = np.linalg.norm(pts[:, None, :] - foot, axis=2)
            k = np.argmin(dist, axis=1)
            rows = np.arange(len(pts))
            dmin = dist[rows, k]
            cross = d[k, 0] * rel[rows, k, 1] - d[k, 1] * rel[rows, k, 0]
            lateral = np.sign(cross) * dmin
            along = (s0[k] + u[rows, k] * seg_len[k]) * ln.length_scale
            reach = (ln.width_m / 2 + self.margin_m if self.max_offset_m is None
                     else self.max_offset_m)
            ok = (dmin <= reach) & (dmin < np.abs(best_lat))
            for i in np.flatnonzero(ok):
                rc = road_coordinates(ln.edge, ln.index, float(along[i]), self.geo)
                if rc is None:
                    continue
                best_lat[i] = lateral[i]
                out[i] = RoadPoint(rc[0], rc[1], rc[2], float(lateral[i]))
        return out

    def locate_one(self, x_m: float, y_m: float) -> RoadPoint | None:
        """Road coordinates of one point, None off the road (or for a point that is not finite)."""
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            return None
        return self.locate(np.array([[x_m, y_m]]))[0]
