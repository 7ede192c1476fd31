"""`rampguide calibrate-camera`: fit the image <-> road homography and report how well it fits.

Without --pairs: the site file's calibration pairs (camera.calibration.image_px / road_m).
With --pairs FILE: a CSV of surveyed points (columns u_px, v_px, x_m, y_m; one point per row, at
least four, not collinear), e.g. lane-marking corners measured on the road and clicked in a
frame; the command then also prints the TOML to paste into the site file.

Reports the reprojection error per pair, in pixels (road point mapped into the image) and in
metres (image point mapped onto the road), with the RMS and maximum. A pair whose error stands
far above the others is usually a mistyped or misclicked point.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from services.perception.camera import CalibrationError, CameraSetup, fit_homography


def read_pairs(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise CalibrationError(f"{path}: {err.strerror or err}") from None
    need = ("u_px", "v_px", "x_m", "y_m")
    if not rows or any(c not in rows[0] for c in need):
        raise CalibrationError(f"{path}: needs the columns {', '.join(need)}")
    img, road = [], []
    for n, r in enumerate(rows, 2):
        try:
            img.append((float(r["u_px"]), float(r["v_px"])))
            road.append((float(r["x_m"]), float(r["y_m"])))
        except ValueError:
            raise CalibrationError(f"{path}:{n}: not a number in {dict(r)}") from None
    return np.array(img), np.array(road)


def main(argv: list[str] | None = None) -> int:
    from rampguide import config

    ap = argparse.ArgumentParser(prog="rampguide calibrate-camera",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--site", type=Path, default=None)
    ap.add_argument("--pairs", type=Path, default=None, help="CSV u_px,v_px,x_m,y_m")
    args = ap.parse_args(argv)
    try:
        cfg = config.load(args.site)
        setup = CameraSetup.from_site_values(cfg.site_values)
        if args.pairs is None:
            img, road, where = (setup.calibration_image_px, setup.calibration_road_m,
                                "the site file")
        else:
            img, road = read_pairs(args.pairs)
            where = str(args.pairs)
        fit = fit_homography(img, road)
    except (config.ConfigError, CalibrationError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"camera {setup.camera_id}: homography from {len(img)} pairs of {where}")
    print("  pair      u_px     v_px        x_m        y_m   error px   error m")
    for i, ((u, v), (x, y), ep, em) in enumerate(zip(img, road, fit.error_px, fit.error_m,
                                                     strict=True)):
        print(f"  {i + 1:4d} {u:9.1f} {v:8.1f} {x:10.2f} {y:10.2f} {ep:10.3f} {em:9.3f}")
    print(f"  reprojection error: rms {fit.rms_px:.3f} px (max {fit.max_px:.3f}), "
          f"rms {fit.rms_m:.3f} m (max {fit.max_m:.3f}) on the road")
    pose = np.linalg.norm(fit.to_image(road) - setup.camera.project_road(road)[0], axis=1)
    print(f"  against the site's camera pose: {float(np.max(pose)):.3f} px at most")
    if args.pairs is not None:
        print("\n[camera.calibration]")
        print("image_px = [" + ", ".join(f"[{u:.1f}, {v:.1f}]" for u, v in img) + "]")
        print("road_m = [" + ", ".join(f"[{x:.2f}, {y:.2f}]" for x, y in road) + "]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
