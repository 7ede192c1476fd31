"""Synthetic roadside camera: frames of the SUMO twin as the site camera sees them, with ground
truth for training and scoring detectors and trackers (issue 5, perception).

The camera is the site file's (keys camera.*, services/perception/camera.py). The road comes
from the SUMO network of the site (lane shapes and junctions as netconvert built them, plus the
markings a motorway merge has: edge lines, dashed lane lines, the wide dashed line between the
merge lane and the mainline, the hatched gore nose, a median guardrail), with a mown verge and
farmland beside it, under a sky with a tree line.
It is rendered once per camera, supersampled; each frame warps it by the camera's shake and
draws the vehicles over it as shaded solids (underbody, body, cabin with windows, lights) in
painter's order, farthest first.

Realism effects (Effects; each off with 0 / False, all seeded): wind shake of the pole (small
pan, tilt and roll, AR(1) in time; the background is warped by the rotation's homography, which
is exact for a rotating camera), slow global illumination change (gain and offset, AR(1)), soft
vehicle shadows, motion blur along each vehicle's image-plane velocity over the exposure, lens
blur, Gaussian sensor noise (cut at a random offset from one of four pre-drawn noise fields:
drawing 700 000 normals a frame would take longer than the rest of the frame).

Ground truth per frame and visible vehicle (VehicleTruth): the tight box of the projected solids
clipped to the image, the visibility (share of the vehicle's in-image silhouette not hidden by
nearer vehicles, counted on a per-frame id buffer), the share of the silhouette inside the image,
and the true road position: (x_m, y_m) is the centre of the vehicle's footprint (the centre of
the bottom face of its box, also the centre of SUMO's vehicle), contact_px its projection.
Pixel coordinates follow services/perception/camera.py (pixel centres, (0, 0) top-left); the
MOTChallenge file converts to its 1-based convention.

`python -m sim.render --seed 1 --frames 100 --out out/render` runs a short twin, renders
frames at the camera's frame rate and writes a MOTChallenge sequence: img1/000001.png ...,
gt/gt.txt, seqinfo.ini, plus positions.csv (true road positions per frame and id) and
camera.json (pose, homography, id map); --video FILE.mp4 writes a video as well or instead.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import statistics
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
import zlib
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.perception.camera import NEAR_M, CameraSetup, PinholeCamera, apply_homography

__all__ = [
    "Effects",
    "Frame",
    "GroundTruthWriter",
    "Look",
    "RenderVehicle",
    "Renderer",
    "RoadScene",
    "TwinFeed",
    "VehicleTruth",
    "look_for",
    "main",
]

MOT_CLASS_CAR = 3  # MOTChallenge class ids: 1 pedestrian, 3 car

# Road markings (German motorway practice, RMS): edge lines 0.30 m, lane lines 0.15 m dashed
# 6 m / 12 m gap, the line between an acceleration lane and the mainline 0.30 m dashed 6 m / 6 m.
EDGE_LINE_M = 0.25
LANE_LINE_M = 0.15
BLOCK_LINE_M = 0.30
DASH_M, GAP_M = 6.0, 12.0
BLOCK_DASH_M, BLOCK_GAP_M = 6.0, 6.0
SHOULDER_M = 1.0            # paved strip outside the edge lines
GORE_PAVED_WIDTH_M = 3.0    # the gore is painted up to this width, grass beyond
EXTEND_M = 3000.0           # the mainline is drawn on past the network's ends, to the horizon
GUARDRAIL_OFFSET_M = 1.6    # median guardrail, left of the mainline's left edge
LANE_JUMP_M = 1.5           # a sideways jump this large between SUMO steps is a lane change
VERGE_M = 18.0              # mown grass each side of the road, farmland beyond
FIELD_ANGLE_DEG = 17.0      # the field grid is not aligned with the road
FIELD_SIZE_M = (180.0, 110.0)

# Colours, BGR 0-255.
ASPHALT = np.array([92.0, 92.0, 95.0])
PAINT = np.array([214.0, 218.0, 220.0])
GRASS = np.array([58.0, 112.0, 96.0])
GRASS_DRY = np.array([88.0, 138.0, 140.0])
SKY_HORIZON = np.array([222.0, 214.0, 204.0])
SKY_ZENITH = np.array([205.0, 160.0, 112.0])
TREES = np.array([44.0, 70.0, 52.0])
# Fields: meadow, young crop, ripe crop, bare soil, and how common each is.
FIELD_COLOURS = np.array([[62.0, 118.0, 100.0], [62.0, 122.0, 98.0], [92.0, 160.0, 178.0],
                          [62.0, 86.0, 108.0]])
FIELD_CUMULATIVE = np.cumsum([0.35, 0.25, 0.25, 0.15])
HAZE = np.array([205.0, 200.0, 192.0])
GLASS = np.array([52.0, 44.0, 40.0])
UNDERBODY = np.array([26.0, 26.0, 28.0])
TAIL_LIGHT = np.array([38.0, 34.0, 150.0])
HEAD_LIGHT = np.array([200.0, 205.0, 205.0])
PLATE = np.array([225.0, 228.0, 228.0])

# Car colours and how common they are (roughly the European fleet).
PALETTE: tuple[tuple[tuple[float, float, float], float], ...] = (
    ((232.0, 232.0, 228.0), 0.22),  # white
    ((30.0, 30.0, 32.0), 0.20),     # black
    ((105.0, 106.0, 108.0), 0.17),  # grey
    ((172.0, 172.0, 175.0), 0.14),  # silver
    ((120.0, 58.0, 28.0), 0.09),    # blue
    ((36.0, 36.0, 165.0), 0.07),    # red
    ((45.0, 70.0, 40.0), 0.03),     # green
    ((140.0, 170.0, 190.0), 0.04),  # beige
    ((30.0, 105.0, 200.0), 0.02),   # orange
    ((25.0, 25.0, 90.0), 0.02),     # dark red
)

# Lorries (a cab ahead of a box body on a dark chassis): box colours and how common they are, and
# the ranges of their shape. A SUMO vehicle at least HEAVY_MIN_LENGTH_M long is drawn as one.
CARGO_PALETTE: tuple[tuple[tuple[float, float, float], float], ...] = (
    ((236.0, 238.0, 236.0), 0.40),  # white
    ((190.0, 222.0, 232.0), 0.15),  # cream
    ((150.0, 150.0, 152.0), 0.15),  # grey
    ((140.0, 70.0, 30.0), 0.10),    # blue
    ((40.0, 40.0, 170.0), 0.08),    # red
    ((50.0, 90.0, 45.0), 0.07),     # green
    ((35.0, 35.0, 38.0), 0.05),     # black
)
HEAVY_MIN_LENGTH_M = 7.0
HEAVY_WIDTH_M = (2.45, 2.55)
HEAVY_BOX_TOP_M = (3.3, 4.0)
HEAVY_CAB_LENGTH_M = (2.1, 2.5)
HEAVY_CAB_TOP_M = (2.8, 3.3)
HEAVY_CHASSIS_TOP_M = 1.05

# Vehicle kinds: (name, share, length, width, height, body top, cabin start and end as shares of
# the length from the rear, windscreen and rear window inset at the roof, m).
KINDS: tuple[tuple[str, float, tuple[float, float], tuple[float, float], tuple[float, float],
                   float, tuple[float, float], float, float], ...] = (
    ("hatchback", 0.30, (3.9, 4.3), (1.70, 1.80), (1.42, 1.52), 0.56, (0.05, 0.72), 0.55, 0.20),
    ("sedan", 0.32, (4.4, 4.9), (1.76, 1.86), (1.40, 1.48), 0.54, (0.22, 0.70), 0.60, 0.45),
    ("suv", 0.25, (4.3, 4.85), (1.80, 1.95), (1.60, 1.75), 0.58, (0.06, 0.74), 0.50, 0.15),
    ("van", 0.13, (4.7, 4.98), (1.90, 2.00), (1.85, 2.05), 0.50, (0.02, 0.82), 0.45, 0.04),
)


# -- inputs and outputs ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class RenderVehicle:
    """One vehicle at one instant: the centre of its footprint in the network frame, direction
    of travel (counterclockwise from +x), speed, SUMO length; road coordinates ride along for
    the ground truth. sumo_x_m, sumo_y_m: where SUMO has it (interpolated between its steps;
    differs from x_m, y_m only while a lane change is drawn out, see TwinFeed)."""

    vehicle_id: str
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float = 0.0
    length_m: float = 5.0
    part: str = ""
    distance_m: float = math.nan
    lane: int = -1
    sumo_x_m: float = math.nan
    sumo_y_m: float = math.nan


@dataclasses.dataclass(frozen=True)
class VehicleTruth:
    """Ground truth of one visible vehicle in one frame (pixels: camera.py convention)."""

    vehicle_id: str
    kind: str
    box_px: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max, clipped to image
    visibility: float        # in-image silhouette not hidden by nearer vehicles, 0..1
    in_image_fraction: float  # silhouette area inside the image over all of it
    x_m: float               # footprint centre (centre of the box's bottom face)
    y_m: float
    contact_px: tuple[float, float]  # projection of (x_m, y_m, 0)
    range_m: float           # camera centre to the vehicle's centre
    speed_mps: float
    heading_rad: float
    part: str
    distance_m: float
    lane: int
    sumo_x_m: float
    sumo_y_m: float


@dataclasses.dataclass
class Frame:
    index: int
    t_s: float
    image: np.ndarray          # H x W x 3 uint8 BGR
    truth: list[VehicleTruth]
    camera: PinholeCamera      # the pose this frame was taken with (after shake)
    render_ms: float


@dataclasses.dataclass(frozen=True)
class Effects:
    """Realism effects; a magnitude of 0 (or False) turns one off."""

    shake_std_deg: float = 0.03         # pan and tilt of the pole in wind, std
    shake_roll_std_deg: float = 0.01
    shake_corr_s: float = 0.5           # AR(1) correlation time of the shake
    gain_std: float = 0.05              # global illumination gain (clouds), std around 1
    offset_std_dn: float = 3.0          # global brightness offset, std, digital numbers
    illumination_corr_s: float = 20.0   # AR(1) correlation time of gain and offset
    shadows: bool = True
    sun_azimuth_deg: float = 150.0      # direction to the sun, counterclockwise from +x
    sun_elevation_deg: float = 40.0
    exposure_s: float = 0.006           # shutter time for motion blur
    lens_blur_px: float = 0.5           # Gaussian point spread of the optics, sigma
    noise_std_dn: float = 2.0           # Gaussian sensor noise, std, digital numbers

    @classmethod
    def none(cls) -> Effects:
        return cls(shake_std_deg=0.0, shake_roll_std_deg=0.0, gain_std=0.0, offset_std_dn=0.0,
                   shadows=False, exposure_s=0.0, lens_blur_px=0.0, noise_std_dn=0.0)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "shadows":
                continue
            if not math.isfinite(value) or (value < 0 and f.name != "sun_azimuth_deg"):
                raise ValueError(f"effect {f.name} = {value!r} must be a finite number >= 0")
        for name in ("shake_corr_s", "illumination_corr_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"effect {name} must be > 0")
        if not 0 < self.sun_elevation_deg < 90:
            raise ValueError("effect sun_elevation_deg must be in (0, 90)")


# -- vehicle looks --------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Look:
    """How one vehicle looks: its size, shape and colour. Local frame: x forward, y left, z up,
    origin at the centre of the footprint."""

    kind: str
    length_m: float
    width_m: float
    height_m: float
    body_top_m: float
    cabin_rear_m: float      # local x where the cabin starts (rear) and ends (front)
    cabin_front_m: float
    windscreen_m: float      # how far the roof edge sits behind the cabin's front, m
    rear_window_m: float
    colour_bgr: tuple[float, float, float]
    # A lorry: the body is its box (chassis top to height_m, behind the cab), the cabin its cab
    # (cab_length_m long at the front, up to cab_top_m, in colour_bgr), the box in box_colour_bgr.
    heavy: bool = False
    cab_length_m: float = 0.0
    cab_top_m: float = 0.0
    box_colour_bgr: tuple[float, float, float] | None = None

    @property
    def shadow_top_m(self) -> float:
        """The height whose shadow the renderer casts (a car's body, a lorry's box)."""
        return self.height_m if self.heavy else self.body_top_m

    def solids(self) -> np.ndarray:
        """(3, 8, 3) vertices of underbody, body and cabin: bottom face 0-3 (rear-right,
        front-right, front-left, rear-left), top face 4-7 in the same order."""
        half_l, half_w = self.length_m / 2, self.width_m / 2
        if self.heavy:
            cab0 = half_l - self.cab_length_m
            chassis = _hexahedron(-half_l + 0.3, half_l - 0.3, half_w - 0.1, 0.0,
                                  HEAVY_CHASSIS_TOP_M, 0.0, 0.0, 0.0)
            box = _hexahedron(-half_l, cab0 - 0.3, half_w, HEAVY_CHASSIS_TOP_M - 0.05,
                              self.height_m, 0.0, 0.0, 0.02)
            cab = _hexahedron(cab0, half_l, half_w - 0.05, 0.45, self.cab_top_m, 0.0, 0.25, 0.08)
            return np.stack([chassis, box, cab])
        clearance = 0.30
        under = _hexahedron(-half_l + 0.55, half_l - 0.55, half_w - 0.06, 0.0, clearance + 0.05,
                            0.0, 0.0, 0.0)
        body = _hexahedron(-half_l, half_l, half_w, clearance, self.body_top_m, 0.05, 0.10, 0.06)
        cab_w = half_w - 0.06
        cabin = _hexahedron(self.cabin_rear_m, self.cabin_front_m, cab_w, self.body_top_m,
                            self.height_m, self.rear_window_m, self.windscreen_m, 0.16)
        return np.stack([under, body, cabin])

    def lights(self) -> np.ndarray:
        """(5, 4, 3) quads: two tail lights and the rear plate on the rear face, two head
        lights on the front face (just outside the faces, so they are drawn over them). A
        lorry's tail lights and plate sit low on its box's rear, its head lights low on the
        cab's front."""
        half_l, half_w = self.length_m / 2 + 0.01, self.width_m / 2
        if self.heavy:
            z0 = HEAVY_CHASSIS_TOP_M
            quads = [[[-half_l, s * (half_w - 0.08), z0 + 0.05],
                      [-half_l, s * (half_w - 0.45), z0 + 0.05],
                      [-half_l, s * (half_w - 0.45), z0 + 0.25],
                      [-half_l, s * (half_w - 0.08), z0 + 0.25]] for s in (-1.0, 1.0)]
            quads.append([[-half_l, -0.26, z0 + 0.08], [-half_l, 0.26, z0 + 0.08],
                          [-half_l, 0.26, z0 + 0.21], [-half_l, -0.26, z0 + 0.21]])
            quads += [[[half_l, s * (half_w - 0.12), 0.70], [half_l, s * (half_w - 0.50), 0.70],
                       [half_l, s * (half_w - 0.50), 0.86], [half_l, s * (half_w - 0.12), 0.86]]
                      for s in (-1.0, 1.0)]
            return np.asarray(quads, dtype=float)
        top = self.body_top_m
        quads = []
        for side in (-1.0, 1.0):
            y0, y1 = side * (half_w - 0.08), side * (half_w - 0.38)
            quads.append([[-half_l, y0, top - 0.30], [-half_l, y1, top - 0.30],
                          [-half_l, y1, top - 0.08], [-half_l, y0, top - 0.08]])
        quads.append([[-half_l, -0.26, 0.42], [-half_l, 0.26, 0.42], [-half_l, 0.26, 0.55],
                      [-half_l, -0.26, 0.55]])
        for side in (-1.0, 1.0):
            y0, y1 = side * (half_w - 0.10), side * (half_w - 0.42)
            quads.append([[half_l, y0, top - 0.22], [half_l, y1, top - 0.22],
                          [half_l, y1, top - 0.08], [half_l, y0, top - 0.08]])
        return np.asarray(quads, dtype=float)


def _hexahedron(x0: float, x1: float, half_w: float, z0: float, z1: float, inset_rear: float,
                inset_front: float, inset_side: float) -> np.ndarray:
    """A box whose top face is inset (a frustum with planar faces, since every top edge is
    parallel to its bottom edge): 8 vertices."""
    bottom = [[x0, -half_w, z0], [x1, -half_w, z0], [x1, half_w, z0], [x0, half_w, z0]]
    tw = half_w - inset_side
    tx0, tx1 = x0 + inset_rear, x1 - inset_front
    top = [[tx0, -tw, z1], [tx1, -tw, z1], [tx1, tw, z1], [tx0, tw, z1]]
    return np.asarray(bottom + top, dtype=float)


# Faces of a hexahedron (vertex indices, counterclockwise seen from outside) and their roles.
FACES = ((4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
FACE_TOP, FACE_RIGHT, FACE_FRONT, FACE_LEFT, FACE_REAR = range(5)


def look_for(vehicle_id: str, seed: int, max_length_m: float = 5.0) -> Look:
    """The look of one vehicle, the same every frame: drawn from an RNG seeded by the seed and
    a stable hash of the id. The body fits inside SUMO's length (so cars never overlap)."""
    rng = np.random.default_rng([seed, zlib.crc32(vehicle_id.encode())])
    if max_length_m >= HEAVY_MIN_LENGTH_M:
        return _lorry_look(rng, max_length_m)
    shares = np.array([k[1] for k in KINDS])
    kind = KINDS[int(rng.choice(len(KINDS), p=shares / shares.sum()))]
    name, _, length_r, width_r, height_r, body_share, cabin_r, wind_m, rear_m = kind
    length = min(float(rng.uniform(*length_r)), max_length_m)
    width = float(rng.uniform(*width_r))
    height = float(rng.uniform(*height_r))
    body_top = 0.30 + body_share * (height - 0.30) * float(rng.uniform(0.92, 1.05))
    cab0 = -length / 2 + cabin_r[0] * length
    cab1 = -length / 2 + cabin_r[1] * length
    colour = _tint(rng, _pick_colour(rng, PALETTE), 1.06)
    return Look(name, length, width, height, body_top, cab0, cab1, wind_m, rear_m, colour)


def _lorry_look(rng: np.random.Generator, sumo_length_m: float) -> Look:
    length = sumo_length_m - float(rng.uniform(0.0, 0.3))
    cab = _pick_colour(rng, PALETTE)
    box = _pick_colour(rng, CARGO_PALETTE)
    cab_colour, box_colour = _tint(rng, cab, 1.06), _tint(rng, box, 1.04)
    return Look("lorry", length, float(rng.uniform(*HEAVY_WIDTH_M)),
                float(rng.uniform(*HEAVY_BOX_TOP_M)), 1.25, 0.0, 0.0, 0.25, 0.0, cab_colour,
                heavy=True, cab_length_m=float(rng.uniform(*HEAVY_CAB_LENGTH_M)),
                cab_top_m=float(rng.uniform(*HEAVY_CAB_TOP_M)), box_colour_bgr=box_colour)


def _pick_colour(rng: np.random.Generator,
                 palette: tuple[tuple[tuple[float, float, float], float], ...]) -> np.ndarray:
    """One colour of a palette of (colour, how common) pairs, drawn by how common it is."""
    weights = np.array([w for _, w in palette])
    return np.array(palette[int(rng.choice(len(palette), p=weights / weights.sum()))][0])


def _tint(rng: np.random.Generator, base: np.ndarray, brightest: float
          ) -> tuple[float, float, float]:
    """A colour varied about base: its brightness by 0.9..brightest, each channel by noise."""
    tint = base * float(rng.uniform(0.9, brightest)) + rng.normal(0.0, 4.0, 3)
    r, g, b = (float(c) for c in np.clip(tint, 8, 250))
    return r, g, b


# -- the road -------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Lane:
    lane_id: str
    edge_id: str
    index: int
    shape: np.ndarray  # (N, 2) centre line in driving direction
    width_m: float


def _left_normals(poly: np.ndarray) -> np.ndarray:
    """Per-vertex unit left normals, mitred at the joints."""
    seg = np.diff(poly, axis=0)
    seg = seg / np.linalg.norm(seg, axis=1, keepdims=True)
    n_seg = np.column_stack([-seg[:, 1], seg[:, 0]])
    normals = np.empty_like(poly)
    normals[0], normals[-1] = n_seg[0], n_seg[-1]
    if len(poly) > 2:
        mid = n_seg[:-1] + n_seg[1:]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        cos_half = np.sum(mid * n_seg[1:], axis=1, keepdims=True)
        normals[1:-1] = mid / np.maximum(cos_half, 0.3)
    return normals


def _offset(poly: np.ndarray, d_m: float) -> np.ndarray:
    return poly + _left_normals(poly) * d_m


def _cut(poly: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of a polyline between arc lengths s0 and s1."""
    seg_len = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg_len)])
    s0, s1 = max(s0, 0.0), min(s1, s[-1])
    inner = poly[(s > s0) & (s < s1)]
    a = np.array([np.interp(s0, s, poly[:, 0]), np.interp(s0, s, poly[:, 1])])
    b = np.array([np.interp(s1, s, poly[:, 0]), np.interp(s1, s, poly[:, 1])])
    return np.vstack([a, inner, b])


def _strip(poly: np.ndarray, d_right_m: float, d_left_m: float) -> np.ndarray:
    """Polygon between two offsets of a polyline (left positive)."""
    return np.vstack([_offset(poly, d_right_m), _offset(poly, d_left_m)[::-1]])


def _length(poly: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(poly, axis=0), axis=1)))


def _dashes(poly: np.ndarray, centre_m: float, width_m: float, dash_m: float,
            gap_m: float) -> list[np.ndarray]:
    total = _length(poly)
    out = []
    s = gap_m / 2
    while s < total:
        piece = _cut(poly, s, min(s + dash_m, total))
        if _length(piece) > 0.2:
            out.append(_strip(piece, centre_m - width_m / 2, centre_m + width_m / 2))
        s += dash_m + gap_m
    return out


class RoadScene:
    """The static road of a site: paved areas and painted markings as world polygons (m)."""

    def __init__(self, lanes: Sequence[Lane], junctions: Sequence[np.ndarray],
                 mainline_edges: Sequence[str], merge_edge: str, ramp_edge: str) -> None:
        """mainline_edges in driving order (the first one meets the ramp at the gore);
        merge_edge: the edge whose lane 0 is the merge lane; ramp_edge: the ramp's last edge."""
        self.lanes = list(lanes)
        self.junctions = [np.asarray(j, dtype=float) for j in junctions]
        self.mainline_edges = tuple(mainline_edges)
        self.mainline_in_edge = self.mainline_edges[0]
        self.merge_edge, self.ramp_edge = merge_edge, ramp_edge
        self.paved: list[np.ndarray] = []
        self.paint: list[np.ndarray] = []
        self.centre_lines: list[np.ndarray] = []
        self.guardrail: np.ndarray | None = None
        self.verges: list[tuple[np.ndarray, float]] = []  # (centre line, half width) mown
        self._build()

    @classmethod
    def from_net_file(cls, path: Path | str) -> RoadScene:
        from sim.network import EDGE_MAIN_DOWN, EDGE_MAIN_UP, EDGE_MERGE, EDGE_R2

        root = ET.parse(path).getroot()
        lanes = []
        for edge in root.iter("edge"):
            if edge.get("function"):
                continue
            eid = edge.get("id", "")
            for ln in edge.iter("lane"):
                pts = np.array([[float(c) for c in p.split(",")[:2]]
                                for p in ln.get("shape", "").split()])
                shape = pts
                # The mainline goes on beyond the modelled stretch (drawing only), so the
                # camera sees a road to the horizon rather than a road that stops.
                if eid == EDGE_MAIN_UP:
                    d = (pts[1] - pts[0]) / np.linalg.norm(pts[1] - pts[0])
                    shape = np.vstack([pts[0] - d * EXTEND_M, pts])
                elif eid == EDGE_MAIN_DOWN:
                    d = (pts[-1] - pts[-2]) / np.linalg.norm(pts[-1] - pts[-2])
                    shape = np.vstack([pts, pts[-1] + d * EXTEND_M])
                lanes.append(Lane(ln.get("id", ""), eid, int(ln.get("index", "0")), shape,
                                  float(ln.get("width", "3.2"))))
        junctions = []
        for j in root.iter("junction"):
            if j.get("type") == "internal" or not j.get("shape"):
                continue
            pts = np.array([[float(c) for c in p.split(",")[:2]]
                            for p in j.get("shape", "").split()])
            if len(pts) >= 3:
                junctions.append(pts)
        return cls(lanes, junctions, (EDGE_MAIN_UP, EDGE_MERGE, EDGE_MAIN_DOWN), EDGE_MERGE,
                   EDGE_R2)

    @classmethod
    def from_site(cls, site: Any) -> RoadScene:
        from sim.network import build_network

        with tempfile.TemporaryDirectory(prefix="rampguide-render-") as tmp:
            return cls.from_net_file(build_network(site, Path(tmp) / "site.net.xml"))

    def _lanes_of(self, edge_id: str) -> list[Lane]:
        return sorted((ln for ln in self.lanes if ln.edge_id == edge_id), key=lambda ln: ln.index)

    def _build(self) -> None:
        edges = sorted({ln.edge_id for ln in self.lanes})
        for eid in edges:
            lanes = self._lanes_of(eid)
            top = len(lanes) - 1
            for ln in lanes:
                half = ln.width_m / 2
                right = -half - (SHOULDER_M if ln.index == 0 else 0.0)
                left = half + (SHOULDER_M if ln.index == top else 0.0)
                self.paved.append(_strip(ln.shape, right, left))
                self.centre_lines.append(ln.shape)
                self.verges.append((ln.shape, half + VERGE_M))
                if ln.index == 0:
                    c = -half + EDGE_LINE_M / 2 + 0.05
                    self.paint.append(_strip(ln.shape, c - EDGE_LINE_M / 2, c + EDGE_LINE_M / 2))
                if ln.index == top:
                    c = half - EDGE_LINE_M / 2 - 0.05
                    self.paint.append(_strip(ln.shape, c - EDGE_LINE_M / 2, c + EDGE_LINE_M / 2))
                if ln.index < top:
                    if eid == self.merge_edge and ln.index == 0:
                        self.paint += _dashes(ln.shape, half, BLOCK_LINE_M, BLOCK_DASH_M,
                                              BLOCK_GAP_M)
                    else:
                        self.paint += _dashes(ln.shape, half, LANE_LINE_M, DASH_M, GAP_M)
        self.paved += self.junctions
        for j in self.junctions:
            self.paint += self._junction_edges(j)
        self.paint += self._gore()
        left_lanes = [max(self._lanes_of(e), key=lambda ln: ln.index)
                      for e in self.mainline_edges if self._lanes_of(e)]
        if left_lanes:
            # The median guardrail beside the mainline's left edge, edge after edge.
            pts = np.vstack([_offset(ln.shape, ln.width_m / 2 + GUARDRAIL_OFFSET_M)
                             for ln in left_lanes])
            keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1.0])
            self.guardrail = pts[keep]

    def _junction_edges(self, poly: np.ndarray) -> list[np.ndarray]:
        """Edge lines along the sides of a junction that no lane end covers (the outer sides
        of the road, e.g. the taper where the merge lane ends)."""
        out = []
        ends = []
        for ln in self.lanes:
            for p, q in ((ln.shape[0], ln.shape[1]), (ln.shape[-1], ln.shape[-2])):
                t = (q - p) / np.linalg.norm(q - p)
                ends.append((p, t, ln.width_m / 2))
        n = len(poly)
        for i in range(n):
            a, b = poly[i], poly[(i + 1) % n]
            if np.linalg.norm(b - a) < 0.5:
                continue
            mid = (a + b) / 2
            covered = any(abs(np.dot(mid - p, t)) < 0.4
                          and abs(np.dot(mid - p, np.array([-t[1], t[0]]))) <= hw + 0.2
                          for p, t, hw in ends)
            if not covered:
                out.append(_strip(np.vstack([a, b]), -EDGE_LINE_M / 2, EDGE_LINE_M / 2))
        return out

    def _gore(self) -> list[np.ndarray]:
        """The painted gore nose between the ramp and the mainline: paved where it is narrower
        than GORE_PAVED_WIDTH_M, with diagonal hatching."""
        ramp = self._lanes_of(self.ramp_edge)
        main = self._lanes_of(self.mainline_in_edge)
        if not ramp or not main:
            return []
        ramp_left = _offset(ramp[-1].shape, ramp[-1].width_m / 2)
        main_right = _offset(main[0].shape, -main[0].width_m / 2)
        total = _length(ramp_left)
        side_r, side_m = [], []
        for s in np.arange(total, 0.0, -1.0):
            p = _cut(ramp_left, 0.0, s)[-1]
            q = _closest_on(main_right, p)
            if np.linalg.norm(p - q) > GORE_PAVED_WIDTH_M:
                break
            side_r.append(p)
            side_m.append(q)
        if len(side_r) < 3:
            return []
        side_r_a, side_m_a = np.asarray(side_r), np.asarray(side_m)
        self.paved.append(np.vstack([side_r_a, side_m_a[::-1]]))
        stripes = []
        for k in range(2, len(side_r_a) - 1, 4):
            a = side_m_a[k]
            b = side_r_a[min(k + 3, len(side_r_a) - 1)]
            stripes.append(_strip(np.vstack([a, b]), -0.25, 0.25))
        return stripes


def _closest_on(poly: np.ndarray, p: np.ndarray) -> np.ndarray:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0, 1)
    cand = a + ab * t[:, None]
    return cand[int(np.argmin(np.linalg.norm(cand - p, axis=1)))]


def _distance_to_polylines(pts: np.ndarray, polys: Iterable[np.ndarray]) -> np.ndarray:
    best = np.full(len(pts), np.inf)
    for poly in polys:
        for a, b in zip(poly[:-1], poly[1:], strict=True):
            ab = b - a
            t = np.clip(((pts - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
            d = np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)
            best = np.minimum(best, d)
    return best


# -- the background -------------------------------------------------------------------------------


def _periodic_noise(rng: np.random.Generator, size: int, sigma_px: float) -> np.ndarray:
    """Tileable smooth noise, unit std: white noise low-passed in the Fourier domain."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    g = np.exp(-2 * (math.pi * sigma_px) ** 2 * (f[:, None] ** 2 + f[None, :] ** 2))
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * g))
    return (out / out.std()).astype(np.float32)


def _sample_tiled(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    size = tex.shape[0]
    mu = np.mod(u, size).astype(np.float32)
    mv = np.mod(v, size).astype(np.float32)
    return cv2.remap(tex, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


class _Background:
    """The static scene rendered once for one camera pose, supersampled, with a margin so that
    shaken frames can be warped out of it."""

    def __init__(self, camera: PinholeCamera, scene: RoadScene, seed: int, margin_px: int,
                 supersample: int, max_range_m: float) -> None:
        self.margin_px = margin_px
        canvas = camera.with_canvas(margin_px, supersample)
        rng = np.random.default_rng([seed, 17])
        self.grain = _periodic_noise(rng, 256, 1.0)
        self.patches = _periodic_noise(rng, 256, 6.0)
        self.blotches = _periodic_noise(rng, 256, 2.0)
        self._field_salt = int(rng.integers(1 << 20))
        img = self._shade(canvas, scene, rng, max_range_m)
        self._guardrail(img, canvas, scene)
        small = (camera.width_px + 2 * margin_px, camera.height_px + 2 * margin_px)
        img = cv2.resize(img, small, interpolation=cv2.INTER_AREA)
        self.image = np.clip(img + 0.5, 0, 255).astype(np.uint8)
        self.camera = camera.with_canvas(margin_px, 1)

    def _road_map(self, scene: RoadScene, bounds: tuple[float, float, float, float]
                  ) -> tuple[list[np.ndarray], float]:
        """Top-down rasters (uint8 coverage) of the paved area, the paint, the darker lane
        centres and the mown verge beside the road, and their resolution in m per pixel."""
        x0, y0, x1, y1 = bounds
        area = (x1 - x0) * (y1 - y0)
        res = max(0.04, math.sqrt(area / 16e6), (x1 - x0) / 32000, (y1 - y0) / 32000)
        w = int(math.ceil((x1 - x0) / res)) + 1
        h = int(math.ceil((y1 - y0) / res)) + 1
        shift = 4

        def px(poly: np.ndarray) -> np.ndarray:
            cols = (poly[:, 0] - x0) / res
            rows = (y1 - poly[:, 1]) / res
            return np.round(np.column_stack([cols, rows]) * (1 << shift)).astype(np.int32)

        paved, paint, wear, verge = (np.zeros((h, w), np.uint8) for _ in range(4))
        for line, width in scene.verges:
            cv2.fillPoly(verge, [px(_strip(line, -width, width))], 255, cv2.LINE_AA, shift)
        for poly in scene.paved:
            cv2.fillPoly(paved, [px(poly)], 255, cv2.LINE_AA, shift)
        for poly in scene.paint:
            cv2.fillPoly(paint, [px(poly)], 255, cv2.LINE_AA, shift)
        for line in scene.centre_lines:
            cv2.fillPoly(wear, [px(_strip(line, -0.55, 0.55))], 255, cv2.LINE_AA, shift)
        return [paved, paint, wear, verge], res

    def _shade(self, cam: PinholeCamera, scene: RoadScene, rng: np.random.Generator,
               max_range_m: float) -> np.ndarray:
        """The canvas, in bands of rows (the full canvas at once would take a gigabyte)."""
        hgt, wid = cam.height_px, cam.width_px
        road = self._road_for(cam, scene, max_range_m)
        trees = self._tree_line(cam, scene, rng)
        out = np.empty((hgt, wid, 3), np.float32)
        band = 96
        for v0 in range(0, hgt, band):
            out[v0:v0 + band] = self._shade_rows(cam, v0, min(v0 + band, hgt), road, trees,
                                                 max_range_m)
        return out

    @staticmethod
    def _rays(cam: PinholeCamera, v0: int, v1: int, step: int = 1
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cx, cy = cam.principal_px
        rot = cam.R.astype(np.float32)
        un = ((np.arange(0, cam.width_px, step, dtype=np.float32) - cx) / cam.focal_px)[None, :]
        vn = ((np.arange(v0, v1, step, dtype=np.float32) - cy) / cam.focal_px)[:, None]
        dx = rot[0, 0] * un + rot[1, 0] * vn + rot[2, 0]
        dy = rot[0, 1] * un + rot[1, 1] * vn + rot[2, 1]
        dz = rot[0, 2] * un + rot[1, 2] * vn + rot[2, 2]
        return dx, dy, dz

    def _road_for(self, cam: PinholeCamera, scene: RoadScene, max_range_m: float
                  ) -> tuple[list[np.ndarray], float, float, float] | None:
        """The road map of the paved area within sight (from a coarse grid of rays)."""
        dx, dy, dz = self._rays(cam, 0, cam.height_px, 4)
        ground = dz < -1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(ground, -cam.mount_height_m / dz, 0.0)
        near = ground & (t * np.sqrt(dx * dx + dy * dy) < max_range_m)
        if not near.any():
            return None
        vx, vy = (cam.x_m + t * dx)[near], (cam.y_m + t * dy)[near]
        allpts = np.vstack(scene.paved)
        pad = VERGE_M + 2
        bx0 = max(float(vx.min()) - 20, float(allpts[:, 0].min()) - pad)
        bx1 = min(float(vx.max()) + 20, float(allpts[:, 0].max()) + pad)
        by0 = max(float(vy.min()) - 20, float(allpts[:, 1].min()) - pad)
        by1 = min(float(vy.max()) + 20, float(allpts[:, 1].max()) + pad)
        if bx1 <= bx0 or by1 <= by0:
            return None
        maps, res = self._road_map(scene, (bx0, by0, bx1, by1))
        return maps, res, bx0, by1

    def _tree_line(self, cam: PinholeCamera, scene: RoadScene, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Distance and height of the tree line by azimuth: a few hundred metres away, open
        where a road runs."""
        bins = 4096
        trng = np.random.default_rng([int(rng.integers(1 << 30)), 3])
        f = np.fft.fftfreq(bins)

        def smooth_noise(sigma_bins: float) -> np.ndarray:
            x = np.real(np.fft.ifft(np.fft.fft(trng.standard_normal(bins))
                                    * np.exp(-2 * (math.pi * sigma_bins) ** 2 * f ** 2)))
            return x / x.std()

        phi = np.linspace(-math.pi, math.pi, bins, endpoint=False)
        tree_d = np.clip(650.0 + 150.0 * smooth_noise(120.0), 380.0, None)
        crowns = np.abs(smooth_noise(2.0))
        tree_h = np.clip(12.0 + 3.0 * smooth_noise(25.0) + 3.0 * crowns, 5.0, 24.0)
        pts = np.column_stack([cam.x_m + tree_d * np.cos(phi), cam.y_m + tree_d * np.sin(phi)])
        gap = _distance_to_polylines(pts, scene.centre_lines)
        tree_h = tree_h * np.clip((gap - 25.0) / 40.0, 0.0, 1.0)
        return tree_d.astype(np.float32), tree_h.astype(np.float32)

    def _shade_rows(self, cam: PinholeCamera, v0: int, v1: int,
                    road: tuple[list[np.ndarray], float, float, float] | None,
                    trees: tuple[np.ndarray, np.ndarray], max_range_m: float) -> np.ndarray:
        f32 = np.float32
        dx, dy, dz = self._rays(cam, v0, v1)
        dxy = np.sqrt(dx * dx + dy * dy)
        tan_elev = dz / dxy
        ground = dz < -1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(ground, -cam.mount_height_m / dz, np.inf).astype(f32)
        gx = cam.x_m + t * dx
        gy = cam.y_m + t * dy
        dist = t * dxy
        near_ground = ground & (dist < max_range_m)
        shape = dz.shape
        paved = paint = wear = verge = np.zeros(shape, f32)
        if road is not None and near_ground.any():
            maps, res, bx0, by1 = road
            mx = np.where(near_ground, (gx - bx0) / res, -10).astype(f32)
            my = np.where(near_ground, (by1 - gy) / res, -10).astype(f32)
            paved, paint, wear, verge = (
                cv2.remap(m, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0).astype(f32) * f32(1 / 255) for m in maps)

        # Textures in world units, faded with distance where pixels average them out anyway.
        gxs = np.where(ground, gx, 0.0).astype(f32)
        gys = np.where(ground, gy, 0.0).astype(f32)
        fade = np.exp(-np.where(ground, dist, 1e6) / 120.0).astype(f32)
        grain = _sample_tiled(self.grain, gxs / 0.04, gys / 0.04) * fade
        patch = _sample_tiled(self.patches, gxs / 0.6, gys / 0.6)
        blotch = _sample_tiled(self.blotches, gxs / 0.15, gys / 0.15) * np.sqrt(fade)
        dry = np.clip(0.5 + 0.35 * patch, 0, 1)[..., None]
        grass = GRASS.astype(f32) * (1 - dry) + GRASS_DRY.astype(f32) * dry
        grass *= (1 + 0.10 * blotch + 0.06 * grain)[..., None]
        vg = verge[..., None]
        grass = grass * vg + self._fields(gxs, gys, fade, patch, blotch) * (1 - vg)
        asphalt = ASPHALT.astype(f32) * (1 + 0.035 * patch + 0.05 * grain - 0.07 * wear)[..., None]
        pv = paved[..., None]
        col = grass * (1 - pv) + asphalt * pv
        pt = (paint * paved)[..., None]
        col = col * (1 - pt) + PAINT.astype(f32) * (1 + 0.03 * grain)[..., None] * pt
        haze = (1 - np.exp(-np.where(ground, dist, 1e9) / 1400.0)).astype(f32)[..., None]
        col = col * (1 - haze) + HAZE.astype(f32) * haze

        # Sky, brightest at the horizon.
        e = (np.clip(tan_elev / 0.6, 0, 1) ** 0.6)[..., None]
        sky = SKY_HORIZON.astype(f32) * (1 - e) + SKY_ZENITH.astype(f32) * e
        out = np.where(ground[..., None], col, sky)

        # The tree line: a ray passes under the tree tops at the tree line's distance.
        tree_d, tree_h = trees
        bins = len(tree_d)
        az = np.arctan2(dy, dx)
        idx = ((az + math.pi) / (2 * math.pi) * bins).astype(np.int32) % bins
        d_here, h_here = tree_d[idx], tree_h[idx]
        z_at = cam.mount_height_m + d_here * tan_elev
        hit = (z_at < h_here) & (~ground | (dist > d_here))
        if hit.any():
            leaf = _sample_tiled(self.blotches, (az * 2000).astype(f32), (z_at * 6).astype(f32))
            shade_t = (0.75 + 0.35 * np.clip(z_at / np.maximum(h_here, 1e-3), 0, 1)
                       + 0.12 * leaf)[..., None]
            th = (1 - np.exp(-d_here / 1400.0))[..., None]
            tcol = (TREES.astype(f32) * shade_t) * (1 - th) + HAZE.astype(f32) * th
            out = np.where(hit[..., None], tcol, out)
        return out.astype(f32)

    def _fields(self, gx: np.ndarray, gy: np.ndarray, fade: np.ndarray, patch: np.ndarray,
                blotch: np.ndarray) -> np.ndarray:
        """Farmland beyond the verge: a patchwork of fields (meadow, young crop, ripe crop,
        bare soil), crops in rows."""
        ang = math.radians(FIELD_ANGLE_DEG)
        a = gx * math.cos(ang) + gy * math.sin(ang)
        b = -gx * math.sin(ang) + gy * math.cos(ang)
        ia = np.floor(a / FIELD_SIZE_M[0]).astype(np.int64)
        ib = np.floor(b / FIELD_SIZE_M[1]).astype(np.int64)
        cell = ((ia * 73856093) ^ (ib * 19349663) ^ self._field_salt) % 1000
        kinds = np.searchsorted(FIELD_CUMULATIVE, cell / 1000.0, side="right")
        kinds = np.minimum(kinds, len(FIELD_COLOURS) - 1)
        base = FIELD_COLOURS[kinds]
        rows = (0.5 + 0.5 * np.sin(b * (2 * math.pi / 0.75))) * fade
        crop = (kinds == 1) | (kinds == 2)
        shade = 1 + 0.08 * patch + 0.08 * blotch - np.where(crop, 0.10 * rows, 0.0)
        return base * shade[..., None]

    def _guardrail(self, img: np.ndarray, cam: PinholeCamera, scene: RoadScene) -> None:
        """The median guardrail (posts and a W-beam) drawn into the canvas."""
        rail = scene.guardrail
        if rail is None or len(rail) < 2:
            return
        # Resample to posts every 4 m.
        total = _length(rail)
        s = np.arange(0.0, total, 4.0)
        seg = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(rail, axis=0), axis=1))])
        px_ = np.interp(s, seg, rail[:, 0])
        py_ = np.interp(s, seg, rail[:, 1])
        dist = np.hypot(px_ - cam.x_m, py_ - cam.y_m)
        keep = dist < 1500
        px_, py_, dist = px_[keep], py_[keep], dist[keep]
        order = np.argsort(-dist)
        shift = 3
        scale = 1 << shift
        for i in order[:-1]:
            j = i + 1
            if j >= len(px_):
                continue
            lo, hi = 0.50, 0.80
            quad = np.array([[px_[i], py_[i], lo], [px_[j], py_[j], lo], [px_[j], py_[j], hi],
                             [px_[i], py_[i], hi]])
            c = cam.to_camera(quad)
            if (c[:, 2] < 1.0).any():
                continue
            uv = cam.camera_to_pixels(c)
            haze = 1 - math.exp(-dist[i] / 1400.0)
            colour = np.array([168.0, 170.0, 172.0]) * (1 - haze) + HAZE * haze
            cv2.fillConvexPoly(img, np.round(uv * scale).astype(np.int32),
                               colour.tolist(), cv2.LINE_AA, shift)
            post = np.array([[px_[i], py_[i], 0.0], [px_[i], py_[i], lo]])
            pc = cam.to_camera(post)
            puv = cam.camera_to_pixels(pc)
            thick = max(1, int(round(0.12 * cam.focal_px / pc[0, 2])))
            pcol = np.array([70.0, 72.0, 75.0]) * (1 - haze) + HAZE * haze
            cv2.line(img, tuple(int(v) for v in np.round(puv[0] * scale)),
                     tuple(int(v) for v in np.round(puv[1] * scale)), pcol.tolist(), thick,
                     cv2.LINE_AA, shift)


# -- the renderer ---------------------------------------------------------------------------------


class _AR1:
    """Stationary AR(1) processes with a given std and correlation time, one per channel."""

    def __init__(self, rng: np.random.Generator, std: np.ndarray, corr_s: float, dt_s: float):
        self.rng = rng
        self.std = np.asarray(std, dtype=float)
        self.phi = math.exp(-dt_s / corr_s)
        self.state = rng.standard_normal(self.std.shape) * self.std

    def step(self) -> np.ndarray:
        innov = self.rng.standard_normal(self.std.shape) * self.std * math.sqrt(1 - self.phi ** 2)
        self.state = self.phi * self.state + innov
        return self.state


def _line_kernel(d_px: np.ndarray) -> np.ndarray:
    """A normalised line kernel along the displacement d_px (motion over the exposure)."""
    length = float(np.hypot(*d_px))
    half = int(math.ceil(length / 2)) + 1
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    c = np.array([half, half], dtype=float)
    a, b = c - d_px / 2, c + d_px / 2
    scale = 1 << 4
    cv2.line(k, tuple(int(v) for v in np.round(a * scale)),
             tuple(int(v) for v in np.round(b * scale)), 1.0, 1, cv2.LINE_AA, 4)
    total = float(k.sum())
    if total <= 0:
        k[half, half] = 1.0
        total = 1.0
    return k / total


class Renderer:
    """Frames of one camera. render() draws the vehicles of one instant over the background
    and returns the image and the ground truth; successive calls are successive frames (the
    shake and illumination processes step once per call)."""

    def __init__(self, camera: PinholeCamera, scene: RoadScene, *,
                 effects: Effects | None = None, seed: int = 0, frame_rate_hz: float = 25.0,
                 supersample: int = 3, max_range_m: float = 1200.0,
                 background: _Background | None = None) -> None:
        if frame_rate_hz <= 0:
            raise ValueError(f"frame_rate_hz must be > 0, not {frame_rate_hz!r}")
        self.camera = camera
        self.scene = scene
        self.effects = effects if effects is not None else Effects()
        self.seed = seed
        self.frame_rate_hz = frame_rate_hz
        self.max_range_m = max_range_m
        self.background = background or _Background(camera, scene, seed, 24, supersample,
                                                     max_range_m)
        fx = self.effects
        dt = 1.0 / frame_rate_hz
        self._shake = _AR1(np.random.default_rng([seed, 201]),
                           np.array([fx.shake_std_deg, fx.shake_std_deg, fx.shake_roll_std_deg]),
                           fx.shake_corr_s, dt)
        self._light = _AR1(np.random.default_rng([seed, 202]),
                           np.array([fx.gain_std, fx.offset_std_dn]), fx.illumination_corr_s, dt)
        self._noise_rng = np.random.default_rng([seed, 203])
        self._noise_bank: list[np.ndarray] = []
        if fx.noise_std_dn > 0:
            h, w = camera.height_px + 32, camera.width_px + 32
            for _ in range(4):
                n = self._noise_rng.standard_normal((h, w, 3)) * fx.noise_std_dn
                self._noise_bank.append(np.round(n).astype(np.int16))
        az, el = math.radians(fx.sun_azimuth_deg), math.radians(fx.sun_elevation_deg)
        self._sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                              math.sin(el)])
        self._models: dict[str, tuple[Look, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.frame_index = 0

    def look(self, v: RenderVehicle) -> Look:
        return self._model(v)[0]

    def _model(self, v: RenderVehicle) -> tuple[Look, np.ndarray, np.ndarray, np.ndarray]:
        """A vehicle's look, its local vertices (solids then lights), face normals and face
        colours, made once per vehicle id."""
        got = self._models.get(v.vehicle_id)
        if got is None:
            lk = look_for(v.vehicle_id, self.seed, v.length_m)
            solids = lk.solids()
            verts = np.vstack([solids.reshape(-1, 3), lk.lights().reshape(-1, 3)])
            faces = solids[:, np.array(FACES)]  # (3, 5, 4, 3)
            normals = np.cross(faces[:, :, 1] - faces[:, :, 0], faces[:, :, 3] - faces[:, :, 0])
            normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
            colours = np.empty((3, 5, 3))
            colours[0] = UNDERBODY
            colours[1:] = lk.colour_bgr
            if lk.box_colour_bgr is not None:
                colours[1] = lk.box_colour_bgr
            got = (lk, verts, normals.reshape(-1, 3), colours.reshape(-1, 3))
            self._models[v.vehicle_id] = got
        return got

    def forget(self, keep: Iterable[str]) -> None:
        """Drop the cached looks of vehicles not in keep (long runs)."""
        keep = set(keep)
        for vid in [v for v in self._models if v not in keep]:
            del self._models[vid]

    # -- one frame ------------------------------------------------------------------------------

    def render(self, vehicles: Sequence[RenderVehicle], t_s: float | None = None) -> Frame:
        t0 = time.perf_counter()
        fx = self.effects
        index = self.frame_index
        self.frame_index += 1
        t_s = index / self.frame_rate_hz if t_s is None else t_s
        d_yaw, d_pitch, d_roll = self._shake.step()
        gain_d, offset_dn = self._light.step()
        shaken = fx.shake_std_deg > 0 or fx.shake_roll_std_deg > 0
        cam = (self.camera.with_pose_offset(d_yaw, d_pitch, d_roll) if shaken else self.camera)
        img = self._background_for(cam, shaken)
        h, w = img.shape[:2]

        batch = self._place(vehicles, cam)
        truth: list[VehicleTruth] = []
        if batch is not None:
            if fx.shadows:
                self._shadows(img, cam, batch)
            idbuf = np.zeros((h, w), np.uint16)
            # Painter's order: the farthest first, so nearer vehicles cover it.
            order = np.argsort(-batch.range_m, kind="stable")
            hulls: dict[int, np.ndarray] = {}
            for rank, k in enumerate(order, start=1):
                hulls[int(k)] = self._draw_vehicle(img, idbuf, batch, int(k), rank)
            for rank, k in enumerate(order, start=1):
                t = self._truth(batch, int(k), hulls[int(k)], idbuf, rank, cam)
                if t is not None:
                    truth.append(t)
                if fx.exposure_s > 0:
                    self._motion_blur(img, idbuf, batch, int(k), cam, rank)
        if fx.lens_blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), fx.lens_blur_px)
        if fx.gain_std > 0 or fx.offset_std_dn > 0:
            img = cv2.convertScaleAbs(img, alpha=max(0.2, 1.0 + float(gain_d)),
                                      beta=float(offset_dn))
        if self._noise_bank:
            bank = self._noise_bank[int(self._noise_rng.integers(len(self._noise_bank)))]
            oy, ox = (int(v) for v in self._noise_rng.integers(0, 32, 2))
            img = cv2.add(img, bank[oy:oy + h, ox:ox + w], dtype=cv2.CV_8U)
        truth.sort(key=lambda tr: tr.vehicle_id)
        return Frame(index, t_s, img, truth, cam, (time.perf_counter() - t0) * 1e3)

    def _background_for(self, cam: PinholeCamera, shaken: bool) -> np.ndarray:
        bg = self.background
        m = bg.margin_px
        h, w = cam.height_px, cam.width_px
        if not shaken:
            return bg.image[m:m + h, m:m + w].copy()
        # A turned camera sees the same rays: frame ~ K R_shaken R_base^T K_canvas^-1 canvas.
        rel = cam.R @ self.camera.R.T
        hom = cam.K @ rel @ np.linalg.inv(bg.camera.K)
        return cv2.warpPerspective(bg.image, hom, (w, h), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)

    def _place(self, vehicles: Sequence[RenderVehicle], cam: PinholeCamera) -> _Batch | None:
        """All vehicles that may be in view, transformed and projected together."""
        centre = cam.center_m
        picked, models = [], []
        for v in vehicles:
            if math.hypot(v.x_m - centre[0], v.y_m - centre[1]) <= self.max_range_m:
                picked.append(v)
                models.append(self._model(v))
        if not picked:
            return None
        n = len(picked)
        heading = np.array([v.heading_rad for v in picked])
        c, s = np.cos(heading), np.sin(heading)
        rot = np.zeros((n, 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, -s, s, c
        rot[:, 2, 2] = 1.0
        shift = np.column_stack([[v.x_m for v in picked], [v.y_m for v in picked], np.zeros(n)])
        local = np.stack([m[1] for m in models])                      # (n, 44, 3)
        world = np.einsum("nij,nkj->nki", rot, local) + shift[:, None, :]
        cam_pts = cam.to_camera(world.reshape(-1, 3)).reshape(n, -1, 3)
        uv = cam.camera_to_pixels(cam_pts.reshape(-1, 3)).reshape(n, -1, 2)
        # A vehicle reaching the camera's plane is not in this view (pole-top cameras look
        # down on the road; nothing that close is in the image).
        keep = cam_pts[:, :24, 2].min(axis=1) > NEAR_M * 10
        solid_uv = np.where(keep[:, None, None], uv[:, :24], 0.0)
        keep &= ((solid_uv[..., 0].max(axis=1) >= -0.5)
                 & (solid_uv[..., 0].min(axis=1) <= cam.width_px - 0.5)
                 & (solid_uv[..., 1].max(axis=1) >= -0.5)
                 & (solid_uv[..., 1].min(axis=1) <= cam.height_px - 0.5))
        if not keep.any():
            return None
        idx = np.flatnonzero(keep)
        world, uv, rot = world[idx], uv[idx], rot[idx]
        normals = np.einsum("nij,nkj->nki", rot, np.stack([models[i][2] for i in idx]))
        anchors = world[:, _FACE_ANCHORS]
        visible = np.einsum("nkj,nkj->nk", normals, centre - anchors) > 0
        sun = np.clip(normals @ self._sun, 0.0, None)
        lum = 0.42 + 0.32 * (0.5 + 0.5 * normals[..., 2]) + 0.42 * sun
        lum[:, _TOP_FACES] += 0.08
        colours = np.stack([models[i][3] for i in idx]) * lum[..., None]
        range_m = np.linalg.norm(world[:, :24].mean(axis=1) - centre, axis=1)
        haze = (1 - np.exp(-range_m / 1400.0))[:, None, None]
        colours = np.clip(colours * (1 - haze) + HAZE * haze, 0, 255)
        reflect = 0.25 + 0.45 * np.clip(normals[:, _GLASS_FACES, 2], 0, None)
        glass = GLASS * (1 - reflect[..., None]) + SKY_HORIZON * 0.8 * reflect[..., None]
        glass = glass * (1 - haze) + HAZE * haze
        lights = np.array([TAIL_LIGHT, TAIL_LIGHT, PLATE, HEAD_LIGHT, HEAD_LIGHT])
        lights = lights[None] * (1 - haze) + HAZE * haze
        # Windows inside a frame of pillars (at the sides also below the roof rail and above
        # the waist): each glass face shrunk towards its centre.
        win = uv[:, _GLASS_VERTS]                                   # (n, 4, 4, 2)
        cen = win.mean(axis=2, keepdims=True)
        inset = np.array([0.16, 0.16, 0.12, 0.12])[None, :, None, None]
        shrunk = win + (cen - win) * inset
        sides = win[:, :2]
        low = sides[:, :, [0, 1]] + (sides[:, :, [3, 2]] - sides[:, :, [0, 1]]) * 0.10
        shrunk[:, :2, [0, 1]] = low + (cen[:, :2] - low) * 0.12
        for j in np.flatnonzero([models[i][0].heavy for i in idx]):
            # A lorry cab's windows, the windscreen too, are the upper half of its faces.
            w, c = win[j], cen[j]
            low = w[:, [0, 1]] + (w[:, [3, 2]] - w[:, [0, 1]]) * 0.5
            shrunk[j] = w + (c - w) * inset[0]
            shrunk[j][:, [0, 1]] = low + (c - low) * 0.12
        picked = [picked[i] for i in idx]
        ground = np.column_stack([[v.x_m for v in picked], [v.y_m for v in picked],
                                  np.zeros(len(picked))])
        contact = cam.camera_to_pixels(cam.to_camera(ground))
        blur = np.zeros((len(picked), 2))
        if self.effects.exposure_s > 0:
            # Image-plane travel of the vehicle's centre while the shutter is open.
            travel = np.array([v.speed_mps for v in picked]) * self.effects.exposure_s
            fwd = np.column_stack([np.cos(heading[idx]), np.sin(heading[idx]),
                                   np.zeros(len(picked))]) * (travel / 2)[:, None]
            mid = ground + np.array([0.0, 0.0, 0.7])
            a = cam.camera_to_pixels(cam.to_camera(mid - fwd))
            b = cam.camera_to_pixels(cam.to_camera(mid + fwd))
            blur = np.nan_to_num(b - a)
        return _Batch(picked, [models[i][0] for i in idx], rot, world, uv,
                      np.round(uv * 16).astype(np.int32), visible, colours.tolist(),
                      glass.tolist(), lights.tolist(), range_m,
                      np.ascontiguousarray(np.round(shrunk * 16), dtype=np.int32), contact,
                      blur)

    def _draw_vehicle(self, img: np.ndarray, idbuf: np.ndarray, b: _Batch, k: int,
                      rank: int) -> np.ndarray:
        """Draw vehicle k (its visible faces, windows, lights) and its silhouette into the id
        buffer; returns the silhouette (convex hull, 1/16 px fixed point)."""
        uv16 = b.uv16[k]
        vis = b.visible[k]
        colours = b.colours[k]
        glass = b.glass[k]
        # A car's cabin sits on its body: drawn last. A lorry's cab stands ahead of its box,
        # lower: seen from behind the cab's rear plane (its rear face turned to the camera),
        # the box is the nearer and goes on last. A lorry's head lights are on its cab: they
        # go on after it.
        heavy = b.looks[k].heavy
        cab_first = heavy and vis[10 + FACE_REAR]
        front_face, front_after = (10 + FACE_FRONT, 14) if heavy else (5 + FACE_FRONT, 9)
        lights = b.lights[k]
        for f in (_CAB_FIRST_ORDER if cab_first else range(15)):
            if vis[f]:
                cv2.fillConvexPoly(img, uv16[_FACE_VERTS[f]], colours[f], cv2.LINE_AA, 4)
                g = _GLASS_OF.get(f)
                if g is not None:
                    cv2.fillConvexPoly(img, b.windows16[k, g], glass[g], cv2.LINE_AA, 4)
            # Tail lights and plate (quads 0-2) on the body's rear as soon as the body is
            # drawn; head lights (3-4) on the face in front: a car's body, a lorry's cab.
            if f == 9 and vis[5 + FACE_REAR]:
                for q in range(3):
                    cv2.fillConvexPoly(img, uv16[24 + 4 * q:28 + 4 * q], lights[q],
                                       cv2.LINE_AA, 4)
            if f == front_after and vis[front_face]:
                for q in (3, 4):
                    cv2.fillConvexPoly(img, uv16[24 + 4 * q:28 + 4 * q], lights[q],
                                       cv2.LINE_AA, 4)
        hull = cv2.convexHull(uv16[:24])
        cv2.fillConvexPoly(idbuf, hull, rank, cv2.LINE_8, 4)
        return hull

    def _truth(self, b: _Batch, k: int, hull: np.ndarray, idbuf: np.ndarray, rank: int,
               cam: PinholeCamera) -> VehicleTruth | None:
        v = b.vehicles[k]
        uv = b.uv[k, :24]
        h, w = idbuf.shape
        x0, y0 = max(float(uv[:, 0].min()), -0.5), max(float(uv[:, 1].min()), -0.5)
        x1 = min(float(uv[:, 0].max()), w - 0.5)
        y1 = min(float(uv[:, 1].max()), h - 0.5)
        c0, r0 = max(int(math.floor(x0)), 0), max(int(math.floor(y0)), 0)
        c1, r1 = min(int(math.ceil(x1)) + 1, w), min(int(math.ceil(y1)) + 1, h)
        if c1 <= c0 or r1 <= r0:
            return None
        alone = np.zeros((r1 - r0, c1 - c0), np.uint8)
        cv2.fillConvexPoly(alone, hull - np.array([[[c0 * 16, r0 * 16]]], dtype=np.int32), 1,
                           cv2.LINE_8, 4)
        full = int(np.count_nonzero(alone))
        if full == 0:
            return None
        seen = int(np.count_nonzero(idbuf[r0:r1, c0:c1] == rank))
        area_all = float(cv2.contourArea(hull.reshape(-1, 2).astype(np.float32) / 16))
        in_img = min(1.0, full / area_all) if area_all > 0 else 1.0
        contact = b.contact_uv[k]
        sx = v.sumo_x_m if math.isfinite(v.sumo_x_m) else v.x_m
        sy = v.sumo_y_m if math.isfinite(v.sumo_y_m) else v.y_m
        return VehicleTruth(v.vehicle_id, b.looks[k].kind, (x0, y0, x1, y1), seen / full,
                            in_img, v.x_m, v.y_m, (float(contact[0]), float(contact[1])),
                            float(b.range_m[k]), v.speed_mps, v.heading_rad, v.part,
                            v.distance_m, v.lane, sx, sy)

    def _shadows(self, img: np.ndarray, cam: PinholeCamera, b: _Batch) -> None:
        """Soft shadows on the road: each vehicle's footprint swept away from the sun by the
        length of the shadow of its body."""
        h, w = img.shape[:2]
        n = len(b.vehicles)
        half_l = np.array([lk.length_m / 2 + 0.1 for lk in b.looks])
        half_w = np.array([lk.width_m / 2 + 0.1 for lk in b.looks])
        tops = np.array([lk.shadow_top_m for lk in b.looks])
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float)
        foot = np.zeros((n, 4, 3))
        foot[..., 0] = corners[None, :, 0] * half_l[:, None]
        foot[..., 1] = corners[None, :, 1] * half_w[:, None]
        foot = np.einsum("nij,nkj->nki", b.rot, foot)
        foot[..., 0] += np.array([v.x_m for v in b.vehicles])[:, None]
        foot[..., 1] += np.array([v.y_m for v in b.vehicles])[:, None]
        sun = self._sun
        away = -sun[:2] / max(float(np.linalg.norm(sun[:2])), 1e-9)
        reach = tops / math.tan(math.radians(self.effects.sun_elevation_deg))
        tip = foot.copy()
        tip[..., :2] += away[None, None, :] * reach[:, None, None]
        pts = np.concatenate([foot, tip], axis=1).reshape(-1, 3)
        c = cam.to_camera(pts)
        uv = cam.camera_to_pixels(c).reshape(n, 8, 2)
        ok = c[:, 2].reshape(n, 8).min(axis=1) > 1.0
        if not ok.any():
            return
        mask = np.zeros((h, w), np.uint8)
        for k in np.flatnonzero(ok):
            hull = cv2.convexHull(np.round(uv[k] * 16).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 255, cv2.LINE_AA, 4)
        r0 = max(int(np.nanmin(uv[ok, :, 1])) - 3, 0)
        r1 = min(int(np.nanmax(uv[ok, :, 1])) + 4, h)
        if r1 <= r0:
            return
        band = cv2.GaussianBlur(mask[r0:r1], (0, 0), 1.0)
        ys, xs = np.nonzero(band)
        # Shadow darkens to 45 % at its core: keep = 1 - 0.55 * coverage, in 1/256 steps.
        keep = (256 - ((band[ys, xs].astype(np.uint16) * 141) >> 8))[:, None]
        ys += r0
        img[ys, xs] = ((img[ys, xs].astype(np.uint16) * keep) >> 8).astype(np.uint8)

    def _motion_blur(self, img: np.ndarray, idbuf: np.ndarray, b: _Batch, k: int,
                     cam: PinholeCamera, rank: int) -> None:
        """Smear the vehicle along its image-plane motion over the exposure."""
        disp = b.blur_px[k]
        if float(np.hypot(*disp)) < 0.5:
            return
        kernel = _line_kernel(disp)
        pad = kernel.shape[0] // 2 + 1
        uvs = b.uv[k, :24]
        h, w = idbuf.shape
        c0 = max(int(uvs[:, 0].min()) - pad, 0)
        c1 = min(int(uvs[:, 0].max()) + pad + 2, w)
        r0 = max(int(uvs[:, 1].min()) - pad, 0)
        r1 = min(int(uvs[:, 1].max()) + pad + 2, h)
        if c1 - c0 < 2 or r1 - r0 < 2:
            return
        roi = img[r0:r1, c0:c1]
        mine = (idbuf[r0:r1, c0:c1] == rank).astype(np.float32)
        if not mine.any():
            return
        # Where the smeared vehicle covers a pixel (alpha), the pixel is the smeared ROI: the
        # vehicle's colours spread along the motion over what is behind it.
        alpha = cv2.filter2D(mine, -1, kernel, borderType=cv2.BORDER_CONSTANT)[..., None]
        smeared = cv2.filter2D(roi, cv2.CV_32F, kernel, borderType=cv2.BORDER_REPLICATE)
        out = roi.astype(np.float32) * (1 - alpha) + smeared * alpha
        img[r0:r1, c0:c1] = np.clip(out + 0.5, 0, 255).astype(np.uint8)


@dataclasses.dataclass
class _Batch:
    """The vehicles of one frame that may be in view, as arrays (index k over vehicles)."""

    vehicles: list[RenderVehicle]
    looks: list[Look]
    rot: np.ndarray       # (n, 3, 3) local -> world
    world: np.ndarray     # (n, 44, 3) solids (24) then lights (20)
    uv: np.ndarray        # (n, 44, 2) pixels
    uv16: np.ndarray      # the same in 1/16 px fixed point for cv2
    visible: np.ndarray   # (n, 15) faces facing the camera
    colours: list[Any]    # (n, 15, 3) shaded face colours, as lists for cv2
    glass: list[Any]      # (n, 4, 3) window colours: right, left, front, rear
    lights: list[Any]     # (n, 5, 3)
    range_m: np.ndarray   # (n,) camera to the vehicle's centre
    windows16: np.ndarray  # (n, 4, 4, 2) window polygons, 1/16 px
    contact_uv: np.ndarray  # (n, 2) projection of the footprint centre
    blur_px: np.ndarray   # (n, 2) image travel during the exposure


# Face bookkeeping of the three solids (underbody 0-4, body 5-9, cabin 10-14).
_FACE_VERTS = [np.array(FACES[f]) + 8 * s for s in range(3) for f in range(5)]
_FACE_ANCHORS = np.array([fv[0] for fv in _FACE_VERTS])
_TOP_FACES = np.array([5 + FACE_TOP, 10 + FACE_TOP])
_GLASS_FACES = np.array([10 + FACE_RIGHT, 10 + FACE_LEFT, 10 + FACE_FRONT, 10 + FACE_REAR])
_GLASS_OF = {int(f): g for g, f in enumerate(_GLASS_FACES)}
_GLASS_VERTS = np.stack([_FACE_VERTS[f] for f in _GLASS_FACES])
_CAB_FIRST_ORDER = (*range(5), *range(10, 15), *range(5, 10))


# -- the twin as vehicle states -------------------------------------------------------------------


def _smooth(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3 - 2 * u)


class TwinFeed:
    """Vehicle states of a running SUMO arm (sim.arm.ArmSim) at any instant.

    Exact SUMO geometry: the front bumper from traci.vehicle.getPosition and the body's angle
    from getAngle (SUMO's line from front to rear), so the footprint centre is the front minus
    half the length along that angle. Between steps positions are interpolated linearly, which
    is exact for SUMO's default Euler update (speed constant within a step).

    SUMO changes lanes within one step; drawn so, a car would jump 3.5 m sideways. With
    lane_change_s > 0 the sideways jump of the front is drawn out over that time (smoothstep,
    the car turned by the drift), starting at the step before the change; the ground truth then
    reports the drawn position (x_m, y_m) and SUMO's own (sumo_x_m, sumo_y_m)."""

    def __init__(self, sim: Any, lane_change_s: float = 3.0) -> None:
        self.sim = sim
        self.lane_change_s = lane_change_s
        self._shapes: dict[str, np.ndarray] = {}
        self._prev: dict[str, _Sample] = {}
        self._cur: dict[str, _Sample] = self._sample()
        self._t_prev = self._t_cur = sim.t
        self._changes: dict[str, tuple[float, float, np.ndarray]] = {}

    def _lane_heading(self, lane_id: str, front: np.ndarray) -> float:
        """Direction of the lane's shape where the front bumper is (network geometry)."""
        shape = self._shapes.get(lane_id)
        if shape is None:
            shape = self._shapes[lane_id] = np.asarray(
                self.sim.traci.lane.getShape(lane_id), dtype=float)
        a, b = shape[:-1], shape[1:]
        ab = b - a
        t = np.clip(np.sum((front - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1),
                                                                 1e-12), 0.0, 1.0)
        k = int(np.argmin(np.linalg.norm(a + ab * t[:, None] - front, axis=1)))
        return math.atan2(float(ab[k, 1]), float(ab[k, 0]))

    def _sample(self) -> dict[str, _Sample]:
        veh = self.sim.traci.vehicle
        out = {}
        for s in self.sim.snapshot():
            front = np.array(veh.getPosition(s.vehicle_id), dtype=float)
            heading = math.radians(90.0 - veh.getAngle(s.vehicle_id))
            half = s.length_m / 2
            x = float(front[0]) - math.cos(heading) * half
            y = float(front[1]) - math.sin(heading) * half
            state = RenderVehicle(s.vehicle_id, x, y, heading, s.speed_mps, s.length_m,
                                  s.part.value, s.distance_m, s.lane, x, y)
            out[s.vehicle_id] = _Sample(state, front,
                                        self._lane_heading(veh.getLaneID(s.vehicle_id), front))
        return out

    def step(self) -> None:
        self.sim.step()
        self._prev, self._t_prev = self._cur, self._t_cur
        self._cur, self._t_cur = self._sample(), self.sim.t
        for vid, c in self._cur.items():
            p = self._prev.get(vid)
            if p is None or self.lane_change_s <= 0:
                continue
            if (p.state.part, p.state.lane) == (c.state.part, c.state.lane):
                continue
            # A lane change is a sideways jump of the front across the lane's direction; a
            # change of road part alone (R2 into R3 at the gore) only bends the path a little.
            normal = np.array([-math.sin(c.lane_heading), math.cos(c.lane_heading)])
            lateral = float(np.dot(c.front - p.front, normal))
            if abs(lateral) > LANE_JUMP_M:
                self._changes[vid] = (self._t_prev, self._t_cur - self._t_prev, normal * lateral)
        for vid in [v for v, (t0, _, _) in self._changes.items()
                    if v not in self._cur or self._t_prev > t0 + self.lane_change_s + 1.0]:
            del self._changes[vid]

    def advance_to(self, t_s: float) -> bool:
        """Step the arm until its time is at least t_s; False if the arm is done first."""
        while self.sim.t < t_s - 1e-9:
            if self.sim.done():
                return False
            self.step()
        return True

    def states_at(self, t_s: float) -> list[RenderVehicle]:
        span = self._t_cur - self._t_prev
        a = 1.0 if span <= 0 else min(max((t_s - self._t_prev) / span, 0.0), 1.0)
        out = []
        for vid, cs in self._cur.items():
            c = cs.state
            ps = self._prev.get(vid)
            if ps is None:
                out.append(c)
                continue
            p = ps.state
            x = p.x_m + a * (c.x_m - p.x_m)
            y = p.y_m + a * (c.y_m - p.y_m)
            heading = p.heading_rad + a * math.remainder(c.heading_rad - p.heading_rad,
                                                         2 * math.pi)
            speed = p.speed_mps + a * (c.speed_mps - p.speed_mps)
            if p.part == c.part and p.lane == c.lane:
                dist = p.distance_m + a * (c.distance_m - p.distance_m)
            else:
                dist = c.distance_m if a >= 0.5 else p.distance_m
            sumo_x, sumo_y = x, y
            change = self._changes.get(vid)
            if change is not None and (t_s - change[0]) < self.lane_change_s:
                t0, step_s, jump = change
                u = (t_s - t0) / self.lane_change_s
                linear = min(max((t_s - t0) / step_s, 0.0), 1.0) if step_s > 0 else 1.0
                front = ps.front + a * (cs.front - ps.front) + jump * (_smooth(u) - linear)
                # The car points along its lane, turned by the drift of the smoothstep (SUMO's
                # own angle right after its jump is its front-to-rear line across two lanes).
                lat_v = float(np.linalg.norm(jump)) * 6 * u * (1 - u) / self.lane_change_s
                lane_dir = cs.lane_heading
                side = math.copysign(1.0, math.cos(lane_dir) * float(jump[1])
                                     - math.sin(lane_dir) * float(jump[0]))
                heading = lane_dir + side * math.atan2(lat_v, max(speed, 1.0))
                half = c.length_m / 2
                x = float(front[0]) - math.cos(heading) * half
                y = float(front[1]) - math.sin(heading) * half
            out.append(dataclasses.replace(c, x_m=x, y_m=y, heading_rad=heading,
                                           speed_mps=speed, distance_m=dist, sumo_x_m=sumo_x,
                                           sumo_y_m=sumo_y))
        return out


def twin_frames(cfg: Any, seed: int, camera: PinholeCamera, times_s: Iterable[float], *,
                effects: Effects | None = None, frame_rate_hz: float = 25.0) -> list[Frame]:
    """Frames (ground truth included) of the site's twin run with seed, seen through camera at
    each of times_s (increasing); stops early if the run ends first."""
    from sim.runner import open_arm

    renderer = Renderer(camera, RoadScene.from_site(cfg.site), effects=effects, seed=seed,
                        frame_rate_hz=frame_rate_hz)
    out = []
    with open_arm(cfg, seed) as sim:
        feed = TwinFeed(sim)
        for t in times_s:
            if not feed.advance_to(t):
                break
            out.append(renderer.render(feed.states_at(t), t))
    return out


@dataclasses.dataclass(frozen=True)
class _Sample:
    state: RenderVehicle   # SUMO's footprint centre and angle at a step
    front: np.ndarray      # SUMO's front bumper
    lane_heading: float    # direction of the vehicle's lane at the front



# -- ground truth files ---------------------------------------------------------------------------


class GroundTruthWriter:
    """A MOTChallenge sequence folder: gt/gt.txt, seqinfo.ini, positions.csv and the id map.

    gt.txt lines: frame, id, bb_left, bb_top, bb_width, bb_height, conf, class, visibility, with
    frame numbers, ids and boxes 1-based as MOTChallenge has them (the top-left pixel of the
    image is (1, 1), so bb_left = x_min + 1.5 in camera.py's pixel-centre convention); conf is 1,
    class 3 (car). positions.csv: per frame and id the true road position and its pixel."""

    def __init__(self, out_dir: Path, name: str = "rampguide") -> None:
        self.out_dir = Path(out_dir)
        (self.out_dir / "gt").mkdir(parents=True, exist_ok=True)
        self.name = name
        self.ids: dict[str, int] = {}
        self._gt = open(self.out_dir / "gt" / "gt.txt", "w")  # noqa: SIM115 - closed in close()
        self._pos_fh = open(self.out_dir / "positions.csv", "w", newline="")  # noqa: SIM115
        self._pos = csv.writer(self._pos_fh)
        self._pos.writerow(["frame", "id", "vehicle_id", "t_s", "x_m", "y_m", "u_px", "v_px",
                            "sumo_x_m", "sumo_y_m", "speed_mps", "heading_rad", "part",
                            "distance_m", "lane", "visibility", "in_image_fraction", "kind"])
        self.frames = 0
        self.size: tuple[int, int] = (0, 0)
        self.frame_rate_hz = 25.0

    def track_id(self, vehicle_id: str) -> int:
        if vehicle_id not in self.ids:
            self.ids[vehicle_id] = len(self.ids) + 1
        return self.ids[vehicle_id]

    def add(self, frame: Frame) -> None:
        n = frame.index + 1
        self.frames = max(self.frames, n)
        self.size = (frame.image.shape[1], frame.image.shape[0])
        for tr in frame.truth:
            tid = self.track_id(tr.vehicle_id)
            x0, y0, x1, y1 = tr.box_px
            self._gt.write(f"{n},{tid},{x0 + 1.5:.2f},{y0 + 1.5:.2f},{x1 - x0:.2f},"
                           f"{y1 - y0:.2f},1,{MOT_CLASS_CAR},{tr.visibility:.4f}\n")
            self._pos.writerow([n, tid, tr.vehicle_id, f"{frame.t_s:.4f}", f"{tr.x_m:.3f}",
                                f"{tr.y_m:.3f}", f"{tr.contact_px[0]:.2f}",
                                f"{tr.contact_px[1]:.2f}", f"{tr.sumo_x_m:.3f}",
                                f"{tr.sumo_y_m:.3f}", f"{tr.speed_mps:.3f}",
                                f"{tr.heading_rad:.5f}", tr.part, f"{tr.distance_m:.3f}",
                                tr.lane, f"{tr.visibility:.4f}", f"{tr.in_image_fraction:.4f}",
                                tr.kind])

    def close(self, extra: dict[str, Any] | None = None) -> None:
        self._gt.close()
        self._pos_fh.close()
        w, h = self.size
        (self.out_dir / "seqinfo.ini").write_text(
            f"[Sequence]\nname={self.name}\nimDir=img1\nframeRate={self.frame_rate_hz:g}\n"
            f"seqLength={self.frames}\nimWidth={w}\nimHeight={h}\nimExt=.png\n")
        info = {"ids": self.ids, **(extra or {})}
        (self.out_dir / "camera.json").write_text(json.dumps(info, indent=1))


def read_gt(path: Path | str) -> list[tuple[int, int, float, float, float, float, int, int,
                                             float]]:
    """The lines of a gt.txt, typed."""
    rows = []
    for line in Path(path).read_text().splitlines():
        f = line.split(",")
        rows.append((int(f[0]), int(f[1]), float(f[2]), float(f[3]), float(f[4]), float(f[5]),
                     int(f[6]), int(f[7]), float(f[8])))
    return rows


# -- calibration points ---------------------------------------------------------------------------


def calibration_landmarks(scene: RoadScene, camera: PinholeCamera, n: int = 8,
                          max_range_m: float = 250.0) -> tuple[np.ndarray, np.ndarray]:
    """Road points a surveyor would pick (points on the lane boundaries, where edge and lane
    lines are painted, every 5 m) that the camera sees well, spread over the image; their
    pixels from the pose, rounded to 0.01 px."""
    cand = []
    for ln in scene.lanes:
        for side in (-1.0, 1.0):
            line = _offset(ln.shape, side * ln.width_m / 2)
            total = _length(line)
            cand += [_cut(line, 0.0, s)[-1] for s in np.arange(0.0, total, 5.0)]
    pts = np.unique(np.round(np.asarray(cand), 3), axis=0)
    rng_m = np.hypot(pts[:, 0] - camera.x_m, pts[:, 1] - camera.y_m)
    pts = pts[rng_m <= max_range_m]
    uv, ok = camera.project_road(pts)
    margin = 12
    ok &= ((uv[:, 0] > margin) & (uv[:, 0] < camera.width_px - 1 - margin)
           & (uv[:, 1] > margin) & (uv[:, 1] < camera.height_px - 1 - margin))
    pts, uv = pts[ok], uv[ok]
    if len(pts) < 4:
        raise ValueError("the camera sees fewer than four lane-boundary points within "
                         f"{max_range_m:g} m")
    # Farthest-point sampling in the image spreads the points over the view.
    chosen = [int(np.argmax(uv[:, 1]))]
    dmin = np.linalg.norm(uv - uv[chosen[0]], axis=1)
    while len(chosen) < min(n, len(pts)):
        k = int(np.argmax(dmin))
        chosen.append(k)
        dmin = np.minimum(dmin, np.linalg.norm(uv - uv[k], axis=1))
    return np.round(uv[chosen], 2), np.round(pts[chosen], 3)


def calibration_toml(setup: CameraSetup, scene: RoadScene, n: int = 8) -> str:
    img, road = calibration_landmarks(scene, setup.camera, n)

    def fmt(pts: np.ndarray) -> str:
        return "[" + ", ".join(f"[{a:g}, {b:g}]" for a, b in pts) + "]"

    return f"[camera.calibration]\nimage_px = {fmt(img)}\nroad_m = {fmt(road)}\n"


# -- command line ---------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    from rampguide import config

    ap = argparse.ArgumentParser(prog="python -m sim.render", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", type=Path, default=Path("out/render"))
    ap.add_argument("--video", type=Path, default=None, help="write an MP4 (mp4v) too")
    ap.add_argument("--png", action="store_true",
                    help="write PNG frames to OUT/img1 (the default without --video)")
    ap.add_argument("--start-s", type=float, default=120.0,
                    help="simulated time before the first frame (traffic builds up), s")
    ap.add_argument("--no-effects", action="store_true", help="no shake, light, blur or noise")
    ap.add_argument("--lane-change-s", type=float, default=3.0,
                    help="draw SUMO's instant lane changes out over this time (0: as SUMO)")
    ap.add_argument("--print-calibration", action="store_true",
                    help="print calibration pairs generated from the site camera's pose and "
                         "the fit of the site's own pairs, then exit")
    ap.add_argument("--site", type=Path, default=None)
    ap.add_argument("--params", type=Path, default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    try:
        cfg = config.load(args.site, args.params, args.overrides)
    except config.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.frames < 1 or args.start_s < 0 or args.lane_change_s < 0:
        print("error: --frames must be >= 1, --start-s and --lane-change-s >= 0",
              file=sys.stderr)
        return 2
    setup = CameraSetup.from_site_values(cfg.site_values)
    scene = RoadScene.from_site(cfg.site)
    if args.print_calibration:
        fit = setup.fit()
        print(f"# site calibration of {setup.camera_id}: {len(setup.calibration_road_m)} pairs, "
              f"reprojection rms {fit.rms_px:.3f} px (max {fit.max_px:.3f}), on the road rms "
              f"{fit.rms_m:.3f} m (max {fit.max_m:.3f})")
        ref = setup.camera.homography()
        diff = apply_diff(ref, fit.image_from_road, setup.calibration_road_m)
        print(f"# the site pairs against the pose's homography: max {diff:.3f} px")
        print(calibration_toml(setup, scene))
        return 0
    return _run(cfg, setup, scene, args)


def apply_diff(h_a: np.ndarray, h_b: np.ndarray, road_m: np.ndarray) -> float:
    """Largest pixel distance between two homographies' images of the road points."""
    return float(np.max(np.linalg.norm(apply_homography(h_a, road_m)
                                       - apply_homography(h_b, road_m), axis=1)))


def _run(cfg: Any, setup: CameraSetup, scene: RoadScene, args: argparse.Namespace) -> int:
    from sim.runner import open_arm

    effects = Effects.none() if args.no_effects else Effects()
    t_build = time.perf_counter()
    renderer = Renderer(setup.camera, scene, effects=effects, seed=args.seed,
                        frame_rate_hz=setup.frame_rate_hz)
    build_s = time.perf_counter() - t_build
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    png = args.png or args.video is None
    if png:
        (out / "img1").mkdir(exist_ok=True)
    writer = GroundTruthWriter(out, f"{cfg.site.name}-{setup.camera_id}-seed{args.seed}")
    writer.frame_rate_hz = setup.frame_rate_hz
    video = None
    if args.video is not None:
        args.video.parent.mkdir(parents=True, exist_ok=True)
        video = cv2.VideoWriter(str(args.video), cv2.VideoWriter_fourcc(*"mp4v"),
                                setup.frame_rate_hz,
                                (setup.camera.width_px, setup.camera.height_px))
        if not video.isOpened():
            print(f"error: cannot write video {args.video}", file=sys.stderr)
            return 2
    times_ms: list[float] = []
    seen: set[str] = set()
    boxes = 0
    with open_arm(cfg, args.seed) as sim:
        feed = TwinFeed(sim, lane_change_s=args.lane_change_s)
        t0 = args.start_s
        for i in range(args.frames):
            t = t0 + i / setup.frame_rate_hz
            if not feed.advance_to(t):
                break
            frame = renderer.render(feed.states_at(t), t)
            times_ms.append(frame.render_ms)
            writer.add(frame)
            seen.update(tr.vehicle_id for tr in frame.truth)
            boxes += len(frame.truth)
            if png:
                cv2.imwrite(str(out / "img1" / f"{i + 1:06d}.png"), frame.image)
            if video is not None:
                video.write(frame.image)
            if i % 250 == 0:
                renderer.forget(v.vehicle_id for v in feed.states_at(t))
    if video is not None:
        video.release()
    fit = setup.fit()
    writer.close({
        "camera_id": setup.camera_id,
        "seed": args.seed,
        "start_s": args.start_s,
        "frame_rate_hz": setup.frame_rate_hz,
        "pose": dataclasses.asdict(setup.camera),
        "image_from_road": setup.camera.homography().tolist(),
        "calibration_fit": {"image_from_road": fit.image_from_road.tolist(),
                            "rms_px": fit.rms_px, "rms_m": fit.rms_m},
        "effects": dataclasses.asdict(effects),
        "pixel_convention": "camera.py: pixel centres, (0, 0) top-left; gt.txt is 1-based",
        "position_point": "centre of the vehicle footprint (bottom face of its box)",
    })
    n = len(times_ms)
    med = statistics.median(times_ms) if times_ms else float("nan")
    print(f"{n} frames at {setup.frame_rate_hz:g} fps from t = {args.start_s:g} s, "
          f"{setup.camera.width_px}x{setup.camera.height_px}, seed {args.seed}: "
          f"{len(seen)} vehicles seen, {boxes / max(n, 1):.1f} boxes per frame")
    print(f"render {med:.2f} ms/frame median ({1000 / med:.0f} frames/s on one core), "
          f"background built once in {build_s:.2f} s")
    print(f"wrote {out}/gt/gt.txt, {out}/positions.csv"
          + (f", {out}/img1/*.png" if png else "")
          + (f", {args.video}" if video is not None else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
