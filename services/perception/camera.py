"""Pinhole model of a pole-mounted roadside camera and the road-plane homography, pure (numpy).

World frame: the SUMO network's frame (sim/network.py): x, y on the road in metres (the mainline
runs along +x, the ramp joins from -y), z up, the road is the plane z = 0.

Camera pose: the camera centre stands at (x_m, y_m) at mount_height_m above the road.
yaw_deg is the direction of the optical axis seen from above, counterclockwise from +x;
pitch_deg is how far the axis points below the horizontal (positive looks down); roll_deg turns
the camera about its axis, clockwise as seen from behind it. Image: u to the right, v down,
pixel (0, 0) is the centre of the top-left pixel, so the image spans [-0.5, w - 0.5] x
[-0.5, h - 0.5] (the OpenCV convention).

Homographies map homogeneous road points (x, y, 1) to image points (u, v, 1) and back; a fitted
one comes from normalised DLT (Hartley) on at least four point pairs, refined on the image
reprojection error, with the reprojection error reported both in the image (pixels) and on the
road (metres).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "CalibrationError",
    "CameraError",
    "CameraSetup",
    "HomographyFit",
    "PinholeCamera",
    "apply_homography",
    "fit_homography",
]

# Points nearer than this in front of the camera are not projected: they are at the lens.
NEAR_M = 0.1


class CameraError(ValueError):
    """Camera parameters that do not describe a camera; the message names the parameter."""


class CalibrationError(ValueError):
    """Point pairs from which no homography can be fitted; the message says what is wrong."""


def _rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """World -> camera rotation; rows are the camera's right, down and forward axes in world."""
    yaw, pitch, roll = (math.radians(a) for a in (yaw_deg, pitch_deg, roll_deg))
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw),
                        -math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    right_r = right * math.cos(roll) + down * math.sin(roll)
    down_r = down * math.cos(roll) - right * math.sin(roll)
    return np.stack([right_r, down_r, forward])


@dataclasses.dataclass(frozen=True)
class PinholeCamera:
    """An ideal (distortion-free) pinhole camera above the road plane."""

    x_m: float
    y_m: float
    mount_height_m: float
    yaw_deg: float
    pitch_deg: float
    focal_px: float
    roll_deg: float = 0.0
    width_px: int = 640
    height_px: int = 360
    cx_px: float | None = None  # principal point; None: the image centre
    cy_px: float | None = None

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "mount_height_m", "yaw_deg", "pitch_deg", "roll_deg",
                     "focal_px"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise CameraError(f"camera {name} = {value!r} is not a finite number")
        if self.mount_height_m <= 0:
            raise CameraError(f"camera mount_height_m = {self.mount_height_m!r} must be > 0 "
                              "(the camera is above the road)")
        if self.focal_px <= 0:
            raise CameraError(f"camera focal_px = {self.focal_px!r} must be > 0")
        if not -90 < self.pitch_deg < 90:
            raise CameraError(f"camera pitch_deg = {self.pitch_deg!r} must be in (-90, 90)")
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise CameraError(f"camera {name} = {value!r} must be a whole number >= 1")
        object.__setattr__(self, "_R", _rotation(self.yaw_deg, self.pitch_deg, self.roll_deg))

    @classmethod
    def from_hfov(cls, hfov_deg: float, width_px: int = 640, **pose: Any) -> PinholeCamera:
        """A camera whose horizontal field of view is hfov_deg at width_px."""
        if not 0 < hfov_deg < 180:
            raise CameraError(f"camera hfov_deg = {hfov_deg!r} must be in (0, 180)")
        focal = width_px / 2.0 / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(focal_px=focal, width_px=width_px, **pose)

    # -- intrinsics and extrinsics -------------------------------------------------------------

    @property
    def principal_px(self) -> tuple[float, float]:
        cx = (self.width_px - 1) / 2.0 if self.cx_px is None else self.cx_px
        cy = (self.height_px - 1) / 2.0 if self.cy_px is None else self.cy_px
        return cx, cy

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the intrinsic matrix
        cx, cy = self.principal_px
        return np.array([[self.focal_px, 0.0, cx], [0.0, self.focal_px, cy], [0.0, 0.0, 1.0]])

    @property
    def R(self) -> np.ndarray:  # noqa: N802 - the usual name of the rotation
        """World -> camera rotation (camera axes: x right, y down, z forward)."""
        return self._R.copy()  # type: ignore[attr-defined]

    @property
    def center_m(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.mount_height_m])

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width_px / 2.0 / self.focal_px))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height_px / 2.0 / self.focal_px))

    def with_pose_offset(self, d_yaw_deg: float = 0.0, d_pitch_deg: float = 0.0,
                         d_roll_deg: float = 0.0) -> PinholeCamera:
        """The same camera turned by small angles (wind shake of the pole)."""
        return dataclasses.replace(self, yaw_deg=self.yaw_deg + d_yaw_deg,
                                   pitch_deg=self.pitch_deg + d_pitch_deg,
                                   roll_deg=self.roll_deg + d_roll_deg)

    def with_canvas(self, margin_px: int, scale: int = 1) -> PinholeCamera:
        """The same pose on a larger image: margin_px more on every side, every pixel split
        into scale x scale (to render a background once and warp or downsample it)."""
        cx, cy = self.principal_px
        return dataclasses.replace(
            self, focal_px=self.focal_px * scale,
            width_px=(self.width_px + 2 * margin_px) * scale,
            height_px=(self.height_px + 2 * margin_px) * scale,
            cx_px=(cx + margin_px + 0.5) * scale - 0.5,
            cy_px=(cy + margin_px + 0.5) * scale - 0.5)

    # -- projection ----------------------------------------------------------------------------

    def to_camera(self, points_m: np.ndarray) -> np.ndarray:
        """World points (N, 3) in camera coordinates (N, 3); z is the depth along the axis."""
        pts = _as_points(points_m, 3, "points_m")
        return (pts - self.center_m) @ self._R.T  # type: ignore[attr-defined]

    def project(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixels (N, 2) and a mask of those in front of the camera and
        inside the image. Points behind the camera get NaN pixels."""
        cam = self.to_camera(points_m)
        uv = self.camera_to_pixels(cam)
        return uv, self.inside(uv) & (cam[:, 2] > NEAR_M)

    def camera_to_pixels(self, cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> pixels (N, 2); NaN for points not in front."""
        cx, cy = self.principal_px
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.focal_px * cam[:, 0] / z + cx,
                           self.focal_px * cam[:, 1] / z + cy], axis=1)
        uv[z <= NEAR_M] = np.nan
        return uv

    def inside(self, uv_px: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv_px, dtype=float)
        with np.errstate(invalid="ignore"):
            return ((uv[:, 0] >= -0.5) & (uv[:, 0] <= self.width_px - 0.5)
                    & (uv[:, 1] >= -0.5) & (uv[:, 1] <= self.height_px - 0.5))

    def project_road(self, road_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Road points (N, 2) on z = 0 -> pixels (N, 2) and the in-front-and-inside mask."""
        xy = _as_points(road_m, 2, "road_m")
        return self.project(np.column_stack([xy, np.zeros(len(xy))]))

    def rays(self, uv_px: np.ndarray) -> np.ndarray:
        """World directions (N, 3, not normalised) of the rays through pixels (N, 2)."""
        uv = _as_points(uv_px, 2, "uv_px")
        cx, cy = self.principal_px
        cam = np.column_stack([(uv[:, 0] - cx) / self.focal_px, (uv[:, 1] - cy) / self.focal_px,
                               np.ones(len(uv))])
        return cam @ self._R  # type: ignore[attr-defined]

    def pixel_to_road(self, uv_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) -> where their rays meet the road plane (N, 2) and a mask of the pixels
        whose ray does go down to the road (those above the horizon get NaN)."""
        d = self.rays(uv_px)
        down = d[:, 2] < -1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(down, -self.mount_height_m / d[:, 2], np.nan)
        xy = np.column_stack([self.x_m + t * d[:, 0], self.y_m + t * d[:, 1]])
        return xy, down

    def horizon_v_px(self, u_px: float) -> float:
        """Image row of the horizon at column u_px (the limit of the road plane)."""
        # The horizon is the image of world directions with z = 0: rows where the ray's z is 0.
        cx, cy = self.principal_px
        r = self._R  # type: ignore[attr-defined]
        # ray_z = ((u-cx)/f) R[0,2] + ((v-cy)/f) R[1,2] + R[2,2] = 0
        if abs(r[1, 2]) < 1e-12:
            return math.nan
        return cy - self.focal_px * (((u_px - cx) / self.focal_px) * r[0, 2] + r[2, 2]) / r[1, 2]

    def homography(self) -> np.ndarray:
        """H with (u, v, 1) ~ H (x, y, 1) for road points, scaled so H[2, 2] = 1."""
        r = self._R  # type: ignore[attr-defined]
        t = -r @ self.center_m
        h = self.K @ np.column_stack([r[:, 0], r[:, 1], t])
        return h / h[2, 2]


@dataclasses.dataclass(frozen=True)
class HomographyFit:
    """A homography fitted to point pairs and how well it reproduces them.

    error_px: per pair, distance between the image point and the road point mapped into the
    image; error_m: per pair, distance between the road point and the image point mapped onto
    the road.
    """

    image_from_road: np.ndarray
    road_from_image: np.ndarray
    error_px: np.ndarray
    error_m: np.ndarray

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(self.error_px ** 2)))

    @property
    def max_px(self) -> float:
        return float(np.max(self.error_px))

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.error_m ** 2)))

    @property
    def max_m(self) -> float:
        return float(np.max(self.error_m))

    def to_road(self, uv_px: np.ndarray) -> np.ndarray:
        return apply_homography(self.road_from_image, uv_px)

    def to_image(self, road_m: np.ndarray) -> np.ndarray:
        return apply_homography(self.image_from_road, road_m)


def _as_points(points: Any, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=float)
    if arr.ndim == 1 and arr.shape == (dim,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), not {arr.shape}")
    return arr


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 2) through the 3x3 homography h; NaN where a point maps to infinity."""
    pts = _as_points(points, 2, "points")
    hom = np.column_stack([pts, np.ones(len(pts))]) @ np.asarray(h, dtype=float).T
    w = hom[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / w
    out[np.abs(w[:, 0]) < 1e-12] = np.nan
    return out


def _normaliser(pts: np.ndarray) -> np.ndarray:
    """Hartley's similarity: centroid to the origin, mean distance from it sqrt(2)."""
    mean = pts.mean(axis=0)
    spread = np.mean(np.linalg.norm(pts - mean, axis=1))
    s = math.sqrt(2.0) / spread
    return np.array([[s, 0.0, -s * mean[0]], [0.0, s, -s * mean[1]], [0.0, 0.0, 1.0]])


def _check_spread(pts: np.ndarray, name: str, unit: str) -> None:
    """Reject point sets that pin no homography down: repeated, collinear, or (with exactly
    four pairs) three of the four on one line."""
    mean = pts.mean(axis=0)
    centred = pts - mean
    spread = float(np.mean(np.linalg.norm(centred, axis=1)))
    if spread < 1e-9 * max(1.0, float(np.abs(pts).max())):
        raise CalibrationError(f"{name}: all {len(pts)} points are the same point")
    sv = np.linalg.svd(centred / spread, compute_uv=False)
    if sv[-1] / sv[0] < 1e-3:
        raise CalibrationError(f"{name}: the {len(pts)} points lie on one line ({unit}); a "
                               "homography needs points spread over the plane")
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            if np.linalg.norm(pts[i] - pts[j]) < 1e-9 * spread:
                raise CalibrationError(f"{name}: points {i} and {j} are the same point "
                                       f"{pts[i].tolist()} {unit}")
    if len(pts) == 4:
        for k in range(4):
            a, b, c = (pts[m] for m in range(4) if m != k)
            area = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) / 2.0
            if area < 1e-4 * spread ** 2:
                raise CalibrationError(
                    f"{name}: with four pairs no three points may lie on one line, but the "
                    f"points other than point {k} do ({unit})")


def _refine(h_n: np.ndarray, road_n: np.ndarray, img_n: np.ndarray,
            iterations: int = 30) -> np.ndarray:
    """Levenberg-Marquardt on the reprojection error in the (normalised) image, from the DLT
    solution: DLT minimises an algebraic error that weights far points oddly; the image error
    is what the clicked pixels are wrong by (the road points are surveyed)."""
    if abs(h_n[2, 2]) < 1e-12:
        return h_n
    h = (h_n / h_n[2, 2]).ravel()[:8].copy()
    x, y = road_n[:, 0], road_n[:, 1]

    def residuals(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        w = p[6] * x + p[7] * y + 1.0
        u = (p[0] * x + p[1] * y + p[2]) / w
        v = (p[3] * x + p[4] * y + p[5]) / w
        return np.concatenate([u - img_n[:, 0], v - img_n[:, 1]]), u, v, w

    r, u, v, w = residuals(h)
    if not np.all(np.isfinite(r)):
        return h_n
    cost = float(r @ r)
    damping = 1e-3
    zero = np.zeros_like(x)
    for _ in range(iterations):
        ju = np.column_stack([x / w, y / w, 1 / w, zero, zero, zero, -u * x / w, -u * y / w])
        jv = np.column_stack([zero, zero, zero, x / w, y / w, 1 / w, -v * x / w, -v * y / w])
        jac = np.vstack([ju, jv])
        jtj = jac.T @ jac
        grad = jac.T @ r
        while True:
            try:
                delta = np.linalg.solve(jtj + damping * np.diag(np.diag(jtj) + 1e-12), -grad)
            except np.linalg.LinAlgError:
                return np.append(h, 1.0).reshape(3, 3)
            trial = h + delta
            r_t, u_t, v_t, w_t = residuals(trial)
            cost_t = float(r_t @ r_t) if np.all(np.isfinite(r_t)) else math.inf
            if cost_t < cost:
                h, r, u, v, w, cost = trial, r_t, u_t, v_t, w_t, cost_t
                damping = max(damping / 3, 1e-9)
                break
            damping *= 4
            if damping > 1e8:
                return np.append(h, 1.0).reshape(3, 3)
        if float(np.abs(delta).max()) < 1e-12:
            break
    return np.append(h, 1.0).reshape(3, 3)


def fit_homography(image_pts: Sequence[Sequence[float]] | np.ndarray,
                   road_pts: Sequence[Sequence[float]] | np.ndarray) -> HomographyFit:
    """The road -> image homography from >= 4 pairs (image px, road m): normalised DLT, then
    (from 5 pairs on) Levenberg-Marquardt on the reprojection error in the image.

    Raises CalibrationError for fewer than four pairs, mismatched or non-finite input, points
    that do not span the plane, and pairs that no camera can produce (the road points fall on
    both sides of the fitted horizon)."""
    try:
        img = np.asarray(image_pts, dtype=float)
        road = np.asarray(road_pts, dtype=float)
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"calibration points are not numbers: {err}") from None
    for name, arr in (("image points", img), ("road points", road)):
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise CalibrationError(f"{name} must be a list of (x, y) pairs, shape (N, 2); "
                                   f"got shape {arr.shape}")
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            raise CalibrationError(f"{name}: point {int(np.argmax(bad))} is not finite "
                                   f"({arr[int(np.argmax(bad))].tolist()})")
    if len(img) != len(road):
        raise CalibrationError(f"{len(img)} image points but {len(road)} road points: every "
                               "image point needs its road point")
    if len(img) < 4:
        raise CalibrationError(f"a homography needs at least 4 point pairs, got {len(img)}")
    _check_spread(img, "image points", "px")
    _check_spread(road, "road points", "m")
    t_img, t_road = _normaliser(img), _normaliser(road)
    a_n = apply_homography(t_road, road)
    b_n = apply_homography(t_img, img)
    rows = []
    for (x, y), (u, v) in zip(a_n, b_n, strict=True):
        rows.append([-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u])
        rows.append([0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v])
    _, sv, vt = np.linalg.svd(np.asarray(rows))
    if len(sv) >= 8 and sv[7] / sv[0] < 1e-10:
        raise CalibrationError("the point pairs do not determine a unique homography "
                               "(degenerate configuration)")
    h_n = vt[-1].reshape(3, 3)
    if len(img) > 4:
        h_n = _refine(h_n, a_n, b_n)
    h = np.linalg.inv(t_img) @ h_n @ t_road
    if abs(h[2, 2]) > 1e-12 * np.abs(h).max():
        h = h / h[2, 2]
    else:
        h = h / np.linalg.norm(h)
    cond = np.linalg.cond(h)
    if not np.isfinite(cond) or cond > 1e15:
        raise CalibrationError("the fitted homography is singular: the pairs do not describe a "
                               "view of the road plane")
    w = np.column_stack([road, np.ones(len(road))]) @ h[2]
    if not (np.all(w > 0) or np.all(w < 0)):
        raise CalibrationError("the pairs put some road points in front of the camera and "
                               "others behind it: at least one pair is wrong")
    h_inv = np.linalg.inv(h)
    h_inv = h_inv / h_inv[2, 2] if abs(h_inv[2, 2]) > 1e-12 else h_inv
    err_px = np.linalg.norm(apply_homography(h, road) - img, axis=1)
    err_m = np.linalg.norm(apply_homography(h_inv, img) - road, axis=1)
    return HomographyFit(h, h_inv, err_px, err_m)


# -- the site's camera ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CameraSetup:
    """One site camera as the site file describes it (rampguide/config.py, keys camera.*)."""

    camera_id: str
    camera: PinholeCamera
    frame_rate_hz: float
    calibration_image_px: np.ndarray
    calibration_road_m: np.ndarray

    @classmethod
    def from_site_values(cls, values: Mapping[str, Any]) -> CameraSetup:
        """From a Config's site_values (flat keys without the 'site.' prefix)."""
        cam = PinholeCamera.from_hfov(
            values["camera.hfov_deg"], width_px=values["camera.image_width_px"],
            height_px=values["camera.image_height_px"], x_m=values["camera.x_m"],
            y_m=values["camera.y_m"], mount_height_m=values["camera.mount_height_m"],
            yaw_deg=values["camera.yaw_deg"], pitch_deg=values["camera.pitch_deg"],
            roll_deg=values["camera.roll_deg"])
        return cls(values["camera.id"], cam, float(values["camera.frame_rate_hz"]),
                   np.asarray(values["camera.calibration.image_px"], dtype=float),
                   np.asarray(values["camera.calibration.road_m"], dtype=float))

    def fit(self) -> HomographyFit:
        """The homography of the site's calibration pairs."""
        return fit_homography(self.calibration_image_px, self.calibration_road_m)
