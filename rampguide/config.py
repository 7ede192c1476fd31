"""Site and parameter files: TOML in, validated typed objects out.

A site file describes one merge area (deploy/sites/*.toml); a parameter file holds the guidance and
simulation settings (deploy/params/*.toml). Every key is declared once below with its type, unit
and allowed values; a file with an unknown, missing or out-of-range key is rejected with an error
that names the file, the key, the value and what is allowed. `--set KEY=VALUE` overrides one key:
keys that start with `site.` address the site file, all others the parameter file.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SITE = ROOT / "deploy" / "sites" / "default.toml"
DEFAULT_PARAMS = ROOT / "deploy" / "params" / "default.toml"


class ConfigError(ValueError):
    """A site file, parameter file or override that does not validate."""


@dataclasses.dataclass(frozen=True)
class Key:
    name: str
    kind: type
    help: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None

    def allowed(self) -> str:
        if self.kind is list:
            span = f" in [{self.lo:g}, {self.hi:g}]" if self.lo is not None else ""
            return f"a list of [a, b] number pairs, every number{span}"
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind is bool:
            return "true or false"
        span = f" in [{self.lo:g}, {self.hi:g}]" if self.lo is not None else ""
        return f"a {'whole number' if self.kind is int else 'number'}{span}"

    def check(self, value: Any, where: str) -> Any:
        bad = ConfigError(f"{where}: key '{self.name}' = {value!r} is not allowed: expected "
                          f"{self.allowed()} ({self.help})")
        if self.kind is bool:
            if not isinstance(value, bool):
                raise bad
            return value
        if self.kind is str:
            if not isinstance(value, str) or (self.choices is not None
                                              and value not in self.choices):
                raise bad
            return value
        if self.kind is list:
            return self._check_pairs(value, bad)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad
        if self.kind is int and (not isinstance(value, int)):
            raise bad
        if isinstance(value, float) and not math.isfinite(value):
            raise bad
        if self.lo is not None and not (self.lo <= value <= self.hi):
            raise bad
        return self.kind(value)

    def _check_pairs(self, value: Any, bad: ConfigError) -> list[list[float]]:
        """A list of point pairs (calibration points), as a list of [float, float]."""
        if not isinstance(value, list):
            raise bad
        out = []
        for pair in value:
            if not isinstance(pair, list) or len(pair) != 2:
                raise bad
            for number in pair:
                if (isinstance(number, bool) or not isinstance(number, int | float)
                        or not math.isfinite(number)
                        or (self.lo is not None and not self.lo <= number <= self.hi)):
                    raise bad
            out.append([float(pair[0]), float(pair[1])])
        return out

    def parse(self, text: str, where: str) -> Any:
        """Parse a command-line override value."""
        if self.kind is list:
            # A TOML inline array, as in the file: [[1, 2], [3, 4]]
            try:
                value: Any = tomllib.loads(f"v = {text}")["v"]
            except tomllib.TOMLDecodeError:
                value = text
            return self.check(value, where)
        if self.kind is bool:
            low = text.strip().lower()
            if low in ("true", "1", "yes"):
                return self.check(True, where)
            if low in ("false", "0", "no"):
                return self.check(False, where)
            return self.check(text, where)
        if self.kind is str:
            return self.check(text, where)
        try:
            number: Any = int(text) if self.kind is int else float(text)
        except ValueError:
            number = text
        return self.check(number, where)


SITE_KEYS: tuple[Key, ...] = (
    Key("name", str, "short name of the merge area"),
    Key("mainline.lanes", int, "through lanes of the mainline", 1, 4),
    Key("mainline.speed_limit_kmh", float, "mainline speed limit, km/h", 30, 150),
    Key("mainline.upstream_length_m", float,
        "mainline length from where traffic enters to the gore, where the ramp meets the "
        "mainline (station 0 of the road coordinates), m", 200, 5000),
    Key("mainline.downstream_length_m", float, "mainline length after the end of R3, m",
        100, 5000),
    Key("ramp.r1.length_m", float, "R1: curved entry from the local road, m", 20, 2000),
    Key("ramp.r1.speed_limit_kmh", float, "R1 speed limit, km/h (sets the R2 entry speed)",
        10, 130),
    Key("ramp.r1.curve_radius_m", float, "R1 curve radius, m (curvature 1/R)", 20, 10000),
    Key("ramp.r2.length_m", float, "R2: straight acceleration segment before the gore, m",
        10, 1000),
    Key("ramp.r2.speed_limit_kmh", float, "R2 speed limit, km/h", 10, 150),
    Key("ramp.r3.length_m", float,
        "R3: merge lane beside the outer mainline lane, from the gore to where it ends, m",
        20, 1000),
    # The roadside camera (services/perception/camera.py): pose in the network's x, y frame.
    Key("camera.id", str, "camera name, unique on the site"),
    Key("camera.x_m", float, "camera pole position x in the network frame, m", -10000, 10000),
    Key("camera.y_m", float, "camera pole position y in the network frame, m", -10000, 10000),
    Key("camera.mount_height_m", float, "camera height above the road, m", 1, 100),
    Key("camera.yaw_deg", float,
        "direction of the optical axis seen from above, counterclockwise from +x, deg",
        -360, 360),
    Key("camera.pitch_deg", float, "optical axis below the horizontal (down is positive), deg",
        -30, 89),
    Key("camera.roll_deg", float, "turn about the optical axis, clockwise seen from behind, deg",
        -45, 45),
    Key("camera.hfov_deg", float, "horizontal field of view, deg", 5, 150),
    Key("camera.image_width_px", int, "image width, px", 16, 8192),
    Key("camera.image_height_px", int, "image height, px", 16, 8192),
    Key("camera.frame_rate_hz", float, "frames per second", 1, 240),
    Key("camera.max_range_m", float,
        "tracks farther than this from the pole are not published: the camera's useful range "
        "(far off a box is a few pixels and a false positive on a marking stands still), m",
        10, 5000),
    Key("camera.point_offset_m", float,
        "added to the distance along the road of a track's position point (the box's ground "
        "contact point, perception.position_point) to give the front bumper, the position the "
        "rest of the system uses; it depends on the pole's pose (rampguide eval tracking "
        "measures it), m", -20, 20),
    Key("camera.calibration.image_px", list,
        "calibration points in the image, [u, v] px (pixel centres; (0, 0) is the top-left "
        "pixel), paired in order with camera.calibration.road_m", -100000, 100000),
    Key("camera.calibration.road_m", list,
        "the calibration points' road positions, [x, y] m in the network frame", -100000,
        100000),
)

GUIDANCE_MODES = ("paper", "all", "gap", "plan")

PARAM_KEYS: tuple[Key, ...] = (
    Key("guidance.mode", str, "named guidance algorithm", choices=GUIDANCE_MODES),
    Key("guidance.cycle_s", float, "guidance cycle, s (the paper: 1 s)", 0.1, 10),
    Key("guidance.idm.a_max_mps2", float, "IDM a_m, maximum acceleration, m/s^2", 0.1, 5),
    Key("guidance.idm.b_comf_mps2", float, "IDM b_n, desired deceleration, m/s^2", 0.1, 9),
    Key("guidance.idm.s_min_m", float, "IDM s_min, minimum spacing, m", 0, 20),
    Key("guidance.idm.t_headway_s", float, "IDM T_s, desired time headway, s", 0.1, 5),
    Key("guidance.idm.delta", float, "IDM delta, free-drive exponent", 1, 10),
    Key("guidance.idm.v_max_kmh", float,
        "IDM v_max, km/h; 0 takes the site's mainline speed limit", 0, 150),
    Key("guidance.mapping_window_m", float,
        "R2 vehicles are mapped onto the mainline only within this distance of the gore "
        "(clipped to R2's length; the paper maps from the R2 entry)", 1, 5000),
    Key("guidance.virtual_position", str,
        "how the target is placed on the mainline: same distance to the gore, or same time to "
        "the gore at the mainline vehicle speed", choices=("distance", "time")),
    Key("guidance.leader_range_m", float,
        "a mainline vehicle farther ahead of the virtual vehicle than this is no leader "
        "(free road)", 10, 2000),
    Key("guidance.eligible.min_lead_gap_s", float,
        "R3 lane-change eligibility: time gap to the mainline leader at least, s", 0, 5),
    Key("guidance.eligible.min_lag_gap_s", float,
        "R3 lane-change eligibility: time gap of the mainline follower at least, s", 0, 5),
    Key("guidance.eligible.max_speed_diff_mps", float,
        "R3 lane-change eligibility: |speed - target lane speed| at most, m/s", 0, 30),
    Key("guidance.advise_in_r3", str,
        "advise R3 vehicles that are not yet eligible to change lanes: 'mode' = as the mode "
        "says (paper and all: yes, as the paper does; gap: no, R3 is left to the driver), "
        "'always' or 'never'", choices=("mode", "always", "never")),
    Key("guidance.gap.horizon_s", float,
        "mode gap: how far ahead candidate gaps are predicted, s", 1, 60),
    Key("guidance.gap.candidates", int, "mode gap: mainline gaps considered per vehicle", 1, 10),
    Key("guidance.gap.sigma_k", float,
        "mode gap: margin in standard deviations of the estimated gap length (a new gap must "
        "fit with k of them to spare, a chosen one is kept until it is k of them short); 0: "
        "the estimates are taken as exact", 0, 10),
    Key("guidance.plan.window_m", float,
        "mode plan: ramp vehicles this close to the gore are planned (clipped to R1 + R2: the "
        "ramp's entry), m", 10, 5000),
    Key("guidance.plan.merge_station_m", float,
        "mode plan: the first merge point planned, m into R3", 0, 1000),
    Key("guidance.plan.merge_step_m", float, "mode plan: further merge points this far apart, m",
        1, 500),
    Key("guidance.plan.merge_points", int, "mode plan: merge points tried per slot", 1, 10),
    Key("guidance.plan.end_margin_m", float,
        "mode plan: no merge is planned in the last this many metres of R3, m", 0, 500),
    Key("guidance.plan.delay_weight", float,
        "mode plan: cost of one second of delay against the integral of a^2 (m^2/s^3)", 0, 1000),
    Key("guidance.plan.tight_weight", float,
        "mode plan: cost of a slot entered at the drivers' accepted gap, short of the "
        "comfortable spacing (units of the integral of a^2)", 0, 10000),
    Key("guidance.plan.comfort_gap_s", float,
        "mode plan: time gap a merging car leaves ahead and behind it for no one to brake, s",
        0, 5),
    Key("guidance.plan.switch_cost", float,
        "mode plan: a slot planned last cycle costs this much less (keeps plans steady)",
        0, 1000),
    Key("guidance.plan.max_delay_s", float,
        "mode plan: slots reached more than this after the vehicle's natural arrival are not "
        "considered, s", 1, 120),
    Key("guidance.plan.accel_sd_mps2", float,
        "mode plan: spread of mainline accelerations over a prediction, m/s^2 (the predicted "
        "position's uncertainty grows as 0.5 sd t^2)", 0, 5),
    Key("guidance.plan.sigma_k", float,
        "mode plan: slots must fit with this many predicted standard deviations to spare", 0, 10),
    Key("guidance.plan.driver.accel_mps2", float,
        "mode plan, the drivers as planned for: natural acceleration, m/s^2 (SUMO vType accel)",
        0.1, 10),
    Key("guidance.plan.driver.decel_mps2", float,
        "mode plan, the drivers: deceleration in their secure gap, m/s^2 (SUMO vType decel)",
        0.1, 10),
    Key("guidance.plan.driver.tau_s", float,
        "mode plan, the drivers: headway in their secure gap, s (SUMO vType tau)", 0.1, 5),
    Key("guidance.plan.driver.min_gap_m", float,
        "mode plan, the drivers: standstill gap, m (SUMO vType minGap)", 0, 10),
    Key("guidance.plan.driver.assertive", float,
        "mode plan, the ramp drivers' gap acceptance: the secure gap is divided by this "
        "(SUMO lcAssertive; the simulation's is sim.ramp.lc_assertive)", 0.1, 10),
    Key("sim.step_s", float, "SUMO step length, s", 0.05, 1),
    Key("sim.warmup_s", float, "simulated time before the measured window, s", 0, 3600),
    Key("sim.window_s", float,
        "measured window: the vehicle set is every vehicle scheduled to depart in it, s", 10, 7200),
    Key("sim.drain_max_s", float,
        "after the window the run goes on until every vehicle of the set has arrived, at most "
        "this long, s", 0, 7200),
    Key("sim.mainline_vph", float, "mainline demand per lane, veh/h", 0, 4000),
    Key("sim.ramp_vph", float, "ramp demand, veh/h", 0, 2000),
    Key("sim.penetration", float, "share of ramp vehicles that are equipped (OBU)", 0, 1),
    Key("sim.cooperative", bool, "mainline drivers cooperate (SUMO's cooperative changes)"),
    Key("sim.emission_class", str, "SUMO emission class of every vehicle"),
    Key("sim.vtype.accel_mps2", float, "vehicle max acceleration, m/s^2", 0.1, 10),
    Key("sim.vtype.decel_mps2", float, "vehicle comfortable deceleration, m/s^2", 0.1, 10),
    Key("sim.vtype.emergency_decel_mps2", float, "vehicle emergency deceleration, m/s^2", 0.1, 15),
    Key("sim.vtype.tau_s", float, "SUMO car-following headway tau, s", 0.1, 5),
    Key("sim.vtype.min_gap_m", float, "standstill gap, m", 0, 10),
    Key("sim.vtype.length_m", float,
        "vehicle length, m (below 7: the synthetic camera draws 7 m or more as a lorry)", 2,
        6.9),
    Key("sim.vtype.sigma", float, "driver imperfection (0 for IDM as in the paper)", 0, 1),
    Key("sim.vtype.speed_dev", float, "spread of desired speeds (speedFactor deviation)", 0, 0.5),
    Key("sim.heavy.share", float,
        "share of mainline vehicles that are heavy goods vehicles (lorries; 0: passenger cars "
        "only, as the paper's evaluation)", 0, 0.5),
    Key("sim.heavy.length_m", float,
        "heavy goods vehicle length, m (the synthetic camera draws a vehicle of 7 m or more "
        "as a lorry)", 7, 20),
    Key("sim.heavy.max_speed_mps", float, "heavy goods vehicle top speed, m/s", 10, 40),
    Key("sim.heavy.accel_mps2", float, "heavy goods vehicle max acceleration, m/s^2", 0.1, 5),
    Key("sim.ramp.lc_assertive", float,
        "ramp drivers' lcAssertive: willingness to accept small gaps (SUMO default 1)", 0.1, 10),
    Key("sim.hard_brake_mps2", float, "a deceleration beyond this counts as hard braking", 1, 10),
    Key("sim.perception.pos_noise_m", float,
        "guided arm: std of the camera's position noise added to the true station, m "
        "(0: guidance sees ground truth)", 0, 5),
    Key("sim.perception.outlier_rate", float,
        "guided arm: probability per sample of a 2-4 m position outlier", 0, 0.5),
    Key("sim.perception.denoise", str,
        "guided arm: denoising mode between the noisy camera and guidance ('none': raw "
        "positions, speed by differencing; 'stream': the live denoise service's smoother)",
        choices=("none", "paper", "kalman_rts", "robust", "stream")),
    Key("sim.perception.rate_hz", float,
        "guided arm: camera frame rate, Hz; frames between two simulation steps see the "
        "truth interpolated along the step (0: one sample per simulation step)", 0, 100),
    Key("sim.perception.noise_corr_s", float,
        "guided arm: correlation time of the position noise from frame to frame, s (AR(1); "
        "0: independent per sample)", 0, 10),
    Key("sim.perception.apply_to", str,
        "guided arm: which vehicles guidance sees through the camera noise and the denoiser "
        "('all'; 'ramp' or 'mainline': the others as they are, to find where the loss arises)",
        choices=("all", "ramp", "mainline")),
    Key("sim.perception.q", float,
        "guided arm, mode 'stream': white-jerk spectral density of the smoother, m^2/s^5",
        0.001, 100),
    Key("sim.perception.q_mainline", float,
        "guided arm, mode 'stream': the smoother's white-jerk density for mainline vehicles, "
        "m^2/s^5 (0: the same as sim.perception.q)", 0, 100),
    Key("denoise.meas_std_m", float, "one camera's position error along the road, m", 0.01, 10),
    Key("denoise.q", float,
        "white-jerk spectral density of each vehicle's smoother, m^2/s^5 (how fast drivers "
        "change acceleration)", 0.001, 100),
    Key("denoise.lag_s", float,
        "the smoothed trajectory lags by lag_s to 2 * lag_s; guidance gets the filter's "
        "present estimate, s", 0.05, 5),
    Key("denoise.gate_m", float,
        "a new camera track this close to a known vehicle's predicted station is that "
        "vehicle, m", 0.1, 50),
    Key("denoise.jump_m", float,
        "a known camera track this far from its vehicle's prediction (and 5 sigma) is "
        "another vehicle, m", 1, 500),
    Key("denoise.lost_after_s", float, "a vehicle no camera has seen for this long is dropped, s",
        0.1, 60),
    Key("denoise.min_travel_m", float,
        "a vehicle is published once its estimate has moved this far from where a camera first "
        "saw it (a false positive on a sign stands still), m; 0 publishes at once", 0, 50),
    Key("perception.tracker_mode", str,
        "camera tracker: 'paper' (cosine + Hungarian only) or 'default' (measured better)",
        choices=("paper", "default")),
    Key("perception.position_point", str,
        "the image point of a box that stands for the vehicle: 'contact' (bottom centre) or "
        "'centre' (the paper); the site's camera.point_offset_m goes with it",
        choices=("contact", "centre")),
    Key("perception.stabilize", bool,
        "undo the pole's sway before the homography: each frame's shift against the scene at "
        "rest (services/perception/stabilize.py)"),
    Key("perception.second_scale", float,
        "0: the detector sees each frame at its own size only; a share of the frame's height: "
        "it also sees the frame at half the size, and its boxes at least that tall are taken in "
        "(vehicles that fill much of a low pole's view; services/perception/scales.py)", 0, 1),
    # Time-ordered inputs (rampguide/timegate.py): guidance's trajectories, the gateway's guidance
    Key("input.clock", str,
        "what bounds the times of a time-ordered input: 'stream' its own recent times (a "
        "simulation or a replay, whose times need not be the wall clock's); 'wall' also the "
        "wall clock (a real site)", choices=("stream", "wall")),
    Key("input.max_step_s", float,
        "a message more than this past the newest accepted time of its input is dropped and "
        "never adopted, s", 0.5, 3600),
    Key("input.ahead_s", float,
        "input.clock wall: a message more than this past the wall clock is dropped, s", 0, 60),
    Key("input.resync_after", int,
        "this many consecutive dropped messages that agree with each other re-synchronise the "
        "input where their producer restarted or the stream went back in time", 1, 100),
    # The RSU gateway (services/rsu_gateway, docs/LIVE.md and docs/OBU_PROTOCOL.md)
    Key("rsu_gateway.clock", str,
        "the gateway's clock for the radio: 'wall' on a real site; 'sim' follows the twin's "
        "simulated time (sim.clock), which the twin's OBUs keep too",
        choices=("wall", "sim")),
    Key("rsu_gateway.stats_log_s", float,
        "how often the gateway logs its delivery counters, s (wall clock)", 1, 3600),
    Key("rsu_gateway.radio.bind", str,
        "UDP address HOST:PORT the radio listens on for OBUs; '' for no radio (instructions "
        "on the bus only)"),
    Key("rsu_gateway.radio.key_store", str,
        "directory of the RSU key store (rsu.keys, from `rampguide keys provision`); re-read "
        "when it changes, and waited for if it does not exist yet"),
    Key("rsu_gateway.radio.key_reload_s", float,
        "how often the key store is checked for changes, s", 0.1, 3600),
    Key("rsu_gateway.radio.ack_timeout_s", float,
        "a datagram not acknowledged within this is counted lost, s", 0.01, 10),
    Key("rsu_gateway.radio.obu_timeout_s", float,
        "an OBU not heard for this long has left (it sends a heartbeat a second), s", 0.5, 600),
    Key("rsu_gateway.radio.withdraw_retries", int,
        "how often an unacknowledged withdrawal is sent again", 0, 10),
    Key("rsu_gateway.radio.max_skew_s", float,
        "how far a datagram's timestamp may be from the receiver's clock, s", 0.05, 60),
    Key("rsu_gateway.radio.source_rate_per_s", float,
        "datagrams per second one source address may send (token bucket rate)", 1, 100000),
    Key("rsu_gateway.radio.source_burst", float,
        "datagrams one source address may send at once (token bucket size)", 1, 100000),
    Key("rsu_gateway.radio.obu_rate_per_s", float,
        "authentic datagrams per second one OBU may send (it needs about 11 at 10 Hz advice)",
        1, 10000),
    Key("rsu_gateway.radio.obu_burst", float,
        "authentic datagrams one OBU may send at once", 1, 10000),
    Key("rsu_gateway.binding.mode", str,
        "how OBUs are bound to perceived vehicles: 'track' by the positions they report, "
        "'identity' OBU id = vehicle id (the twin)", choices=("track", "identity")),
    Key("rsu_gateway.binding.gate_m", float,
        "an OBU's reported position must be this close to a track's to be that vehicle, m",
        0.5, 100),
    Key("rsu_gateway.binding.speed_gate_mps", float,
        "and its reported speed this close to the track's, m/s", 0.1, 50),
    Key("rsu_gateway.binding.margin_m", float,
        "a pair counts only if every other assignment costs this much more, m", 0, 50),
    Key("rsu_gateway.binding.confirm_reports", int,
        "consecutive OBU reports that must agree before a binding is made", 1, 20),
    Key("rsu_gateway.binding.release_reports", int,
        "consecutive OBU reports against a binding that end it", 1, 20),
    Key("rsu_gateway.binding.max_report_age_s", float,
        "an OBU position report older than this is not compared, s", 0.1, 60),
    Key("rsu_gateway.binding.rebind_window_s", float,
        "for this long after its track vanished an OBU rebinds to a new track at once, s",
        0, 60),
)

_SITE_INDEX = {k.name: k for k in SITE_KEYS}
_PARAM_INDEX = {k.name: k for k in PARAM_KEYS}


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _validate(flat: Mapping[str, Any], index: Mapping[str, Key], where: str) -> dict[str, Any]:
    unknown = sorted(set(flat) - set(index))
    if unknown:
        raise ConfigError(f"{where}: unknown key '{unknown[0]}'; allowed keys: "
                          + ", ".join(sorted(index)))
    missing = [name for name in index if name not in flat]
    if missing:
        raise ConfigError(f"{where}: missing key '{missing[0]}' ({index[missing[0]].help}; "
                          f"expected {index[missing[0]].allowed()})")
    return {name: index[name].check(flat[name], where) for name in index}


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None


@dataclasses.dataclass(frozen=True)
class Site:
    """One merge area. Road coordinates: station 0 is the gore (start of R3); ramp vehicles on R1
    and R2 have negative stations (minus their distance to the gore along the ramp)."""

    name: str
    mainline_lanes: int
    mainline_speed_limit_mps: float
    upstream_length_m: float
    downstream_length_m: float
    r1_length_m: float
    r1_speed_limit_mps: float
    r1_curve_radius_m: float
    r2_length_m: float
    r2_speed_limit_mps: float
    r3_length_m: float

    @property
    def r3_end_station_m(self) -> float:
        return self.r3_length_m


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated site plus parameters, kept also as flat key -> value maps for saving."""

    site: Site
    site_values: dict[str, Any]
    params: dict[str, Any]
    sources: tuple[str, ...]

    def __getitem__(self, key: str) -> Any:
        if key.startswith("site."):
            return self.site_values[key[5:]]
        return self.params[key]

    def with_overrides(self, overrides: Mapping[str, Any]) -> Config:
        """A copy with typed values replaced (used by sweeps)."""
        site_values = dict(self.site_values)
        params = dict(self.params)
        for key, value in overrides.items():
            if key.startswith("site."):
                spec = _SITE_INDEX.get(key[5:])
                if spec is None:
                    raise ConfigError(f"override: unknown site key '{key}'")
                site_values[key[5:]] = spec.check(value, "override")
            else:
                spec = _PARAM_INDEX.get(key)
                if spec is None:
                    raise ConfigError(f"override: unknown parameter key '{key}'")
                params[key] = spec.check(value, "override")
        return _build(site_values, params, self.sources + ("overrides",))

    def to_toml(self) -> str:
        """The exact configuration in use, to save beside a run's outputs."""
        lines = [f"# rampguide configuration from {', '.join(self.sources)}", "[site]"]
        lines += [f'"{k}" = {_toml_value(v)}' for k, v in self.site_values.items()]
        lines.append("[params]")
        lines += [f'"{k}" = {_toml_value(v)}' for k, v in self.params.items()]
        return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def _kmh(v: float) -> float:
    return v / 3.6


def _check_camera(s: Mapping[str, Any], sources: tuple[str, ...]) -> None:
    """The calibration pairs match up, are enough for a homography and lie in the image."""
    where = ", ".join(sources)
    image, road = s["camera.calibration.image_px"], s["camera.calibration.road_m"]
    if len(image) != len(road):
        raise ConfigError(f"{where}: key 'camera.calibration.image_px' has {len(image)} points "
                          f"but 'camera.calibration.road_m' has {len(road)}: they are pairs")
    if len(image) < 4:
        raise ConfigError(f"{where}: key 'camera.calibration.image_px' has {len(image)} points; "
                          "a homography needs at least 4 pairs")
    w, h = s["camera.image_width_px"], s["camera.image_height_px"]
    for i, (u, v) in enumerate(image):
        if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            raise ConfigError(f"{where}: key 'camera.calibration.image_px' point {i} = "
                              f"[{u:g}, {v:g}] is outside the {w}x{h} image")


def _check_rsu_gateway(p: Mapping[str, Any], sources: tuple[str, ...]) -> None:
    """The radio address parses and a radio has keys to work with."""
    where = ", ".join(sources)
    bind = p["rsu_gateway.radio.bind"]
    if bind:
        host, sep, port = bind.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
            raise ConfigError(f"{where}: key 'rsu_gateway.radio.bind' = {bind!r} is not "
                              "allowed: expected HOST:PORT, e.g. 0.0.0.0:4780 or "
                              "127.0.0.1:4780, or '' for no radio")
        if not p["rsu_gateway.radio.key_store"]:
            raise ConfigError(f"{where}: key 'rsu_gateway.radio.key_store' is empty but the "
                              f"radio is on (rsu_gateway.radio.bind = {bind!r}): give the "
                              "directory of the key store (`rampguide keys provision --store "
                              "DIR --obu ID`)")
    if p["rsu_gateway.radio.ack_timeout_s"] >= p["rsu_gateway.radio.obu_timeout_s"]:
        raise ConfigError(f"{where}: key 'rsu_gateway.radio.ack_timeout_s' = "
                          f"{p['rsu_gateway.radio.ack_timeout_s']!r} must be below "
                          "'rsu_gateway.radio.obu_timeout_s' = "
                          f"{p['rsu_gateway.radio.obu_timeout_s']!r}")


def _build(site_values: dict[str, Any], params: dict[str, Any],
           sources: tuple[str, ...]) -> Config:
    s = site_values
    site = Site(
        name=s["name"],
        mainline_lanes=s["mainline.lanes"],
        mainline_speed_limit_mps=_kmh(s["mainline.speed_limit_kmh"]),
        upstream_length_m=s["mainline.upstream_length_m"],
        downstream_length_m=s["mainline.downstream_length_m"],
        r1_length_m=s["ramp.r1.length_m"],
        r1_speed_limit_mps=_kmh(s["ramp.r1.speed_limit_kmh"]),
        r1_curve_radius_m=s["ramp.r1.curve_radius_m"],
        r2_length_m=s["ramp.r2.length_m"],
        r2_speed_limit_mps=_kmh(s["ramp.r2.speed_limit_kmh"]),
        r3_length_m=s["ramp.r3.length_m"],
    )
    _check_camera(site_values, sources)
    _check_rsu_gateway(params, sources)
    if params["sim.vtype.emergency_decel_mps2"] < params["sim.vtype.decel_mps2"]:
        raise ConfigError(
            f"{', '.join(sources)}: key 'sim.vtype.emergency_decel_mps2' = "
            f"{params['sim.vtype.emergency_decel_mps2']!r} must be at least "
            f"'sim.vtype.decel_mps2' = {params['sim.vtype.decel_mps2']!r}")
    return Config(site=site, site_values=dict(site_values), params=dict(params), sources=sources)


def parse_overrides(items: Iterable[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        key = key.strip()
        if key.startswith("site."):
            if key[5:] not in _SITE_INDEX:
                raise ConfigError(f"--set {item!r}: unknown site key '{key}'; site keys: "
                                  + ", ".join("site." + k for k in _SITE_INDEX))
        elif key not in _PARAM_INDEX:
            raise ConfigError(f"--set {item!r}: unknown key '{key}'; keys: "
                              + ", ".join(_PARAM_INDEX) + ", or site.<key>")
        out[key] = value
    return out


def load(site_path: Path | str | None = None, params_path: Path | str | None = None,
         overrides: Iterable[str] = ()) -> Config:
    """Read, validate and override a site and a parameter file."""
    site_path = Path(site_path) if site_path else DEFAULT_SITE
    params_path = Path(params_path) if params_path else DEFAULT_PARAMS
    site_values = _validate(_flatten(_read_toml(site_path)), _SITE_INDEX, str(site_path))
    params = _validate(_flatten(_read_toml(params_path)), _PARAM_INDEX, str(params_path))
    for key, text in parse_overrides(overrides).items():
        where = f"--set {key}={text}"
        if key.startswith("site."):
            site_values[key[5:]] = _SITE_INDEX[key[5:]].parse(text, where)
        else:
            params[key] = _PARAM_INDEX[key].parse(text, where)
    return _build(site_values, params, (str(site_path), str(params_path)))


def with_camera(cfg: Config, camera_path: Path | str) -> Config:
    """cfg with its site's camera replaced by another pole of the same site, described by a
    camera file: the site file's camera.* keys alone (deploy/sites/cameras/). Every camera key
    is required; any other key is refused."""
    path = Path(camera_path)
    index = {k: v for k, v in _SITE_INDEX.items() if k.startswith("camera.")}
    values = _validate(_flatten(_read_toml(path)), index, str(path))
    site_values = {**cfg.site_values, **values}
    _check_camera(site_values, (str(path),))
    return dataclasses.replace(cfg, site_values=site_values, sources=(*cfg.sources, str(path)))


def site_keys() -> dict[str, Key]:
    return dict(_SITE_INDEX)


def param_keys() -> dict[str, Key]:
    return dict(_PARAM_INDEX)
