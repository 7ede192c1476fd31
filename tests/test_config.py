"""Site and parameter files: validation errors name the file, key, value and what is allowed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rampguide import config
from rampguide.config import ConfigError

DEFAULT_SITE_TEXT = config.DEFAULT_SITE.read_text()


def write(tmp_path: Path, text: str, name: str = "site.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_default_site_and_params_load():
    cfg = config.load()
    assert cfg.site.name == "paper-single-lane"
    assert cfg.site.r2_length_m == 100.0  # the paper's R2
    assert cfg.site.mainline_lanes == 1
    assert cfg.params["guidance.cycle_s"] == 1.0  # the paper: advice every second


def test_out_of_range_value_names_key_value_and_range(tmp_path):
    bad = write(tmp_path, DEFAULT_SITE_TEXT.replace("length_m = 100.0", "length_m = -5.0"))
    with pytest.raises(ConfigError) as err:
        config.load(bad)
    msg = str(err.value)
    assert str(bad) in msg and "'ramp.r2.length_m'" in msg and "-5.0" in msg
    assert "in [10, 1000]" in msg


def test_wrong_type_rejected(tmp_path):
    bad = write(tmp_path, DEFAULT_SITE_TEXT.replace("lanes = 1", 'lanes = "one"'))
    with pytest.raises(ConfigError, match="'mainline.lanes' = 'one'.*whole number"):
        config.load(bad)


def test_unknown_key_rejected_with_the_allowed_keys(tmp_path):
    bad = write(tmp_path, DEFAULT_SITE_TEXT + "\n[ramp.r4]\nlength_m = 3.0\n")
    with pytest.raises(ConfigError, match="unknown key 'ramp.r4.length_m'; allowed keys: "):
        config.load(bad)


def test_missing_key_rejected(tmp_path):
    bad = write(tmp_path, DEFAULT_SITE_TEXT.replace("curve_radius_m = 80.0", ""))
    with pytest.raises(ConfigError, match="missing key 'ramp.r1.curve_radius_m'"):
        config.load(bad)


CAM2 = config.ROOT / "deploy" / "sites" / "cameras" / "cam2.toml"


def test_a_camera_file_replaces_the_site_camera_and_nothing_else():
    base = config.load()
    cfg = config.with_camera(base, CAM2)
    assert cfg.site_values["camera.id"] == "cam2" and base.site_values["camera.id"] == "cam1"
    assert cfg.site_values["camera.x_m"] != base.site_values["camera.x_m"]
    assert cfg.site == base.site and cfg.params == base.params
    assert {k: v for k, v in cfg.site_values.items() if not k.startswith("camera.")} == \
        {k: v for k, v in base.site_values.items() if not k.startswith("camera.")}
    assert cfg.sources[-1] == str(CAM2)


def test_a_camera_file_with_road_keys_or_missing_camera_keys_is_refused(tmp_path):
    text = CAM2.read_text()
    road = write(tmp_path, text + "\n[ramp.r2]\nlength_m = 50.0\n", "road.toml")
    with pytest.raises(ConfigError, match="road.toml: unknown key 'ramp.r2.length_m'"):
        config.with_camera(config.load(), road)
    short = write(tmp_path, text.replace("pitch_deg = 10.0", ""), "short.toml")
    with pytest.raises(ConfigError, match="short.toml: missing key 'camera.pitch_deg'"):
        config.with_camera(config.load(), short)
    few = text[:text.index("[camera.calibration]")] + (
        "[camera.calibration]\nimage_px = [[1, 1], [2, 2], [3, 3]]\n"
        "road_m = [[1, 1], [2, 2], [3, 3]]\n")
    with pytest.raises(ConfigError, match="few.toml: .*a homography needs at least 4 pairs"):
        config.with_camera(config.load(), write(tmp_path, few, "few.toml"))


def test_not_toml_rejected(tmp_path):
    bad = write(tmp_path, "name = [unclosed")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(bad)


def test_missing_file_rejected(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        config.load(tmp_path / "nope.toml")


def test_set_overrides_site_and_params():
    cfg = config.load(overrides=["site.ramp.r2.length_m=50", "guidance.mode=gap",
                                 "sim.cooperative=true"])
    assert cfg.site.r2_length_m == 50.0
    assert cfg.params["guidance.mode"] == "gap"
    assert cfg.params["sim.cooperative"] is True


@pytest.mark.parametrize("item, needle", [
    ("guidance.mode=fastest", "'guidance.mode' = 'fastest'.*one of 'paper', 'all', 'gap'"),
    ("sim.ramp_vph=-10", r"'sim.ramp_vph' = -10.0.*in \[0, 2000\]"),
    ("sim.ramp_vph=lots", "'sim.ramp_vph' = 'lots'"),
    ("site.nope=1", "unknown site key 'site.nope'"),
    ("guidance.idm.a=1", "unknown key 'guidance.idm.a'"),
    ("guidance.mode", "expected KEY=VALUE"),
])
def test_bad_overrides_rejected(item, needle):
    with pytest.raises(ConfigError, match=needle):
        config.load(overrides=[item])


def test_cross_key_check():
    with pytest.raises(ConfigError, match="emergency_decel_mps2"):
        config.load(overrides=["sim.vtype.emergency_decel_mps2=2"])


def test_saved_configuration_reloads_identically(tmp_path):
    import tomllib

    cfg = config.load(overrides=["site.ramp.r3.length_m=120"])
    saved = tomllib.loads(cfg.to_toml())
    assert saved["site"]["ramp.r3.length_m"] == 120.0
    assert saved["params"] == cfg.params


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rampguide.cli", *args], capture_output=True,
                          text=True, cwd=config.ROOT, timeout=120)


@pytest.mark.parametrize("args, needle", [
    (["sim", "compare", "--ramp-vph", "-5"], "'sim.ramp_vph' = -5.0"),
    (["sim", "compare", "--seeds", "0"], "--seeds 0: must be at least 1"),
    (["sim", "compare", "--mode", "magic"], "'guidance.mode' = 'magic'"),
    (["sim", "sweep", "fig11"], "unknown sweep preset 'fig11'"),
    (["sim", "sweep", "fig9", "--values", "1,x"], "--values '1,x'"),
    (["site", "check", "/nonexistent/site.toml"], "no such file"),
])
def test_cli_bad_options_give_clear_errors(args, needle):
    res = run_cli(*args)
    assert res.returncode == 2, res.stderr
    assert needle in res.stderr
    assert "Traceback" not in res.stderr


def test_cli_site_check_prints_the_site():
    res = run_cli("site", "check", str(config.DEFAULT_SITE))
    assert res.returncode == 0, res.stderr
    assert "valid" in res.stdout and "R2 100 m" in res.stdout
