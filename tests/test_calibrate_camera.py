"""`rampguide calibrate-camera`: the fit of surveyed pairs and its reprojection error."""

from __future__ import annotations

import numpy as np

from rampguide import config
from services.perception import calibrate
from services.perception.camera import CameraSetup


def _write(path, img, road):
    lines = ["u_px,v_px,x_m,y_m"] + [f"{u},{v},{x},{y}" for (u, v), (x, y) in zip(img, road,
                                                                                  strict=True)]
    path.write_text("\n".join(lines) + "\n")


def test_surveyed_pairs_fit_and_a_misclicked_point_stands_out(tmp_path, capsys):
    cam = CameraSetup.from_site_values(config.load().site_values).camera
    road = np.array([[-90.0, 0.0], [-60.0, -3.5], [-30.0, 0.0], [0.0, -7.0], [20.0, -3.5],
                     [-75.0, -10.0]])
    img, _ = cam.project_road(road)
    _write(tmp_path / "good.csv", img, road)
    assert calibrate.main(["--pairs", str(tmp_path / "good.csv")]) == 0
    out = capsys.readouterr().out
    assert "rms 0.00" in out and "[camera.calibration]" in out
    bad = img.copy()
    bad[2] += (6.0, 0.0)  # one point clicked 6 px off
    _write(tmp_path / "bad.csv", bad, road)
    assert calibrate.main(["--pairs", str(tmp_path / "bad.csv")]) == 0
    rows = [ln.split() for ln in capsys.readouterr().out.splitlines()
            if ln.strip()[:1].isdigit()]
    err_px = [float(r[5]) for r in rows]
    assert int(np.argmax(err_px)) == 2 and err_px[2] > 2.0


def test_degenerate_pairs_are_refused_with_a_reason(tmp_path, capsys):
    road = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])  # all on one line
    img = np.array([[10.0, 10.0], [20.0, 12.0], [30.0, 14.0], [40.0, 16.0]])
    _write(tmp_path / "line.csv", img, road)
    assert calibrate.main(["--pairs", str(tmp_path / "line.csv")]) == 2
    assert "on one line" in capsys.readouterr().err
    (tmp_path / "cols.csv").write_text("a,b\n1,2\n")
    assert calibrate.main(["--pairs", str(tmp_path / "cols.csv")]) == 2
    assert "u_px" in capsys.readouterr().err
