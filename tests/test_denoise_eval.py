"""The denoising evaluation: end to end in quick mode, its data readers, its claims at 25 Hz.

The 25 Hz claim is the reason the robust mode is the default: the paper's differentiated
wavelet output has acceleration errors an order of magnitude above the signal, robust does not.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.denoise import evaluate as ev


@pytest.mark.shared_data
def test_quick_run_writes_outputs(tmp_path, capsys):
    assert ev.main(["--quick", "--out", str(tmp_path)]) == 0
    table = (tmp_path / "table.md").read_text()
    for mode in ev.MODES:
        assert f"| {mode} |" in table
    assert "tuned on separate synthetic seeds" in table
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert set(data["metrics"]) >= {"synthetic 25 Hz", "drone 10 Hz + noise"}
    png = (tmp_path / "track_25hz.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert "| robust-streaming |" in capsys.readouterr().out


def _metrics_25hz(seeds, shake_std_m=0.2, modes=("paper", "robust")):
    cams = [ev.synthetic_camera(s, 25.0, 3, 40.0, shake_std_m) for s in seeds]
    return ev.evaluate_tracks(cams, {"kalman_rts": {"q": 0.2}}, modes=modes)


def test_robust_beats_paper_at_25hz():
    m = _metrics_25hz(range(3))
    assert m["robust"]["accel_rmse_mps2"] * 20 <= m["paper"]["accel_rmse_mps2"]
    assert m["paper"]["jerk_windows_pct"] > 90.0


def test_robust_jerk_windows_without_shake():
    m = _metrics_25hz(range(5), shake_std_m=0.0)
    assert m["robust"]["jerk_windows_pct"] < 5.0


def test_robust_jerk_windows_with_shake():
    # With the camera-wide shake (0.2 m): q 0.5 gave 6.2 % on these seeds, the default 0.2 1.8 %.
    m = _metrics_25hz(range(5, 10))
    assert m["robust"]["jerk_windows_pct"] < 5.0


def test_synthetic_noise_model():
    a, b = ev.synthetic_camera(4, 25.0, 2, 30.0)
    err_a, err_b = a.z - a.pos, b.z - b.pos
    assert 1.5 < np.max(np.abs(err_a)) < 5.0  # outliers of 2-4 m on top of the noise
    assert np.max(np.diff(a.t)) >= 0.5 - 1e-9  # a dropout
    common, ia, ib = np.intersect1d(a.t, b.t, return_indices=True)
    # shared shake: the two tracks' errors correlate although their white noise does not
    assert np.corrcoef(err_a[ia], err_b[ib])[0, 1] > 0.05


@pytest.mark.shared_data
def test_drone_csv_read():
    tracks = ev.load_drone()
    assert len(tracks) > 10
    for tr in tracks:
        assert tr.pos[-1] - tr.pos[0] > 0
        assert np.all(np.diff(tr.t) > 0)
        assert len(tr.speed) == len(tr.t)


@pytest.mark.shared_data
def test_pixel_boxes_frame_segmentation(tmp_path):
    # the first 17 rows of the real file are one frame, vehicle 4753 opens the second
    ids = [ln.split(",")[0] for ln in ev.HIGHSIM_CSV.read_text().splitlines()[1:41]]
    frames = ev.segment_frames(ids)
    assert list(frames[:17]) == [0] * 17 and frames[17] == 1
    assert ids[17] == ids[0] == "4753"
    f = tmp_path / "boxes.csv"
    body = ["1,10,100,5,40", "2,10,300,5,40", "1,10,102,5,40", "1,10,104,5,40",
            "2,10,303,5,40", "3,10,500,5,40"]
    assert list(ev.segment_frames([r.split(",")[0] for r in body])) == [0, 0, 1, 2, 2, 2]
    f.write_text("vehicle ID,pixel location x,pixel location y,Pixel width,Pixel length\n"
                 + "\n".join(body) + "\n")
    tracks, info = ev.load_highsim(f, min_samples=2)
    assert info["n_frames"] == 3
    by_name = {tr.name: tr for tr in tracks}
    np.testing.assert_allclose(by_name["highsim-1"].t, [0, 1 / 30, 2 / 30])


@pytest.mark.shared_data
def test_real_pixel_boxes_loaded():
    tracks, info = ev.load_highsim()
    assert info["n_rows"] == 22256
    assert info["n_frames"] > 1000
    assert tracks and all(tr.z[-1] > 0 for tr in tracks)


@pytest.mark.shared_data
@pytest.mark.parametrize("flag", ["--drone-csv", "--highsim-csv"])
def test_missing_file_clear_error(tmp_path, capsys, flag):
    missing = tmp_path / "nope.csv"
    assert ev.main(["--quick", "--out", str(tmp_path), flag, str(missing)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "Traceback" not in err


def test_bad_file_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("track_id,timestamp_ms,x,y,vx,vy\n1,100,abc,0,0,0\n")
    assert ev.main(["--quick", "--out", str(tmp_path), "--drone-csv", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "row 2" in err


def test_robust_camera_beats_the_tuned_kalman_anchor_at_25hz():
    # the target, on seeds 20-24 (the evaluation table uses 0-19, tuning 10000+)
    m = _metrics_25hz(range(20, 25), modes=("kalman_rts", "robust_camera"))
    cam, anchor = m["robust_camera"], m["kalman_rts"]
    assert cam["speed_rmse_mps"] < anchor["speed_rmse_mps"]
    assert cam["accel_rmse_mps2"] < anchor["accel_rmse_mps2"]
    assert cam["jerk_windows_pct"] < 5.0


def test_camera_shake_is_recovered_and_harmless_when_absent():
    from services.denoise.core import remove_camera_shake

    rate, n = 25.0, int(40 * 25) + 1
    errs, stds = [], []
    for seed in range(3):
        shake = ev.camera_shake(np.random.default_rng([seed, int(rate)]), n, rate)
        cam = ev.synthetic_camera(seed, rate, 3, 40.0)  # draws the same shake first
        corr, model = remove_camera_shake([(tr.t, tr.z) for tr in cam], q=0.5)
        stds.append(model.std_m)
        for tr, c in zip(cam, corr, strict=True):
            k = np.round(tr.t * rate).astype(int)
            errs.append((tr.z - c) - shake[k])
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert rms < 0.75 * 0.2  # the shake's std is 0.2 m: most of it is removed
    assert all(0.1 < s < 0.3 for s in stds)
    # no shake at all: almost nothing is attributed to it
    cam = ev.synthetic_camera(0, rate, 3, 40.0, shake_std_m=0.0)
    _, model = remove_camera_shake([(tr.t, tr.z) for tr in cam], q=0.5)
    assert model.std_m < 0.06
