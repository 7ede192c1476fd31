"""Message schemas and the topic registry: the wire format every live service relies on."""

from __future__ import annotations

import math
import string

import msgpack
import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas import messages as m
from schemas import topics
from schemas.messages import SchemaError, decode, encode


def _det(**kw):
    base = dict(x1_px=10.0, y1_px=20.0, x2_px=50.5, y2_px=60.0, class_name="car", score=0.9)
    return m.Detection(**{**base, **kw})


def _track(**kw):
    base = dict(track_id=7, x1_px=-3.0, y1_px=20.0, x2_px=50.0, y2_px=61.0, class_name="truck",
                score=0.75, part="r2", distance_m=42.5, lane=0, x_m=-12.25, y_m=3.5)
    return m.Track(**{**base, **kw})


def _traj(**kw):
    base = dict(vehicle_id="ramp.3", part="r1", distance_m=120.0, lane=0, speed_mps=18.5,
                accel_mps2=-0.75, length_m=4.6, equipped=True, pos_std_m=0.5,
                speed_std_mps=0.25)
    return m.Trajectory(**{**base, **kw})


def _advice(**kw):
    base = dict(vehicle_id="ramp.3", accel_mps2=-1.25, speed_mps=17.0, leader_id="main.9",
                gap_m=31.5, state="follow", reason="target in R2: follow nearest mainline leader",
                valid_until_ns=1_700_000_000_500_000_000)
    return m.AdviceMsg(**{**base, **kw})


HEADER = dict(t_ns=1_700_000_000_000_000_000, seq=12, source="perception/cam1")

SAMPLES: dict[type, m.Message] = {
    m.CameraFrameMeta: m.CameraFrameMeta(**HEADER, camera_id="cam1", frame_index=1234,
                                         width_px=1920, height_px=1080, exposure_us=800.0,
                                         encoding="h264"),
    m.Detections: m.Detections(**HEADER, camera_id="cam1", frame_index=1234,
                               detections=[_det(), _det(class_name="truck", score=0.5)]),
    m.CameraTracks: m.CameraTracks(**HEADER, camera_id="cam1", frame_index=1234,
                                   tracks=[_track(), _track(track_id=8, part="mainline", lane=1)]),
    m.Trajectories: m.Trajectories(**HEADER, site="a12", sim_time_s=301.5,
                                   trajectories=[_traj(), _traj(vehicle_id="main.9",
                                                                part="mainline", lane=1,
                                                                equipped=False)]),
    m.Guidance: m.Guidance(**HEADER, site="a12", cycle=77, target_id="ramp.3",
                           advice=[_advice(), _advice(vehicle_id="ramp.4", leader_id=None,
                                                      gap_m=None, state="free", valid=False)],
                           inputs_stale=False),
    m.ObuInstruction: m.ObuInstruction(**HEADER, vehicle_id="ramp.3", obu_id="obu-0042",
                                       speed_mps=17.0, accel_mps2=-1.25, reason="follow",
                                       valid_until_ns=1_700_000_000_500_000_000, withdraw=True),
    m.ObuBindings: m.ObuBindings(**HEADER, bindings=[
        m.ObuBinding(vehicle_id="f12", obu_id="obu-0042"),
        m.ObuBinding(vehicle_id="ramp.3", obu_id="ramp.3", how="identity")]),
    m.Heartbeat: m.Heartbeat(**HEADER, service="guidance", instance="1", pid=4242,
                             role="primary", healthy=True,
                             counters={"published": 10, "decode_errors": 0}),
    m.SimClock: m.SimClock(**HEADER, sim_time_s=12.5, real_time_factor=1.0),
    m.Control: m.Control(**HEADER, service="guidance", command="handover", from_instance="a",
                         to_instance="b", at_cycle=12),
}


def _as_map(msg: m.Message) -> dict:
    return msgpack.unpackb(encode(msg))


def _names(type_: type) -> set[str]:
    return set(type_.__struct_fields__)


# ---------------------------------------------------------------------------------------------
# Round trip and wire format


def test_samples_cover_every_message_type():
    assert set(SAMPLES) == set(m.MESSAGE_TYPES)
    assert all(issubclass(t, m.Message) for t in m.MESSAGE_TYPES)


@pytest.mark.parametrize("type_", m.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_round_trip(type_):
    msg = SAMPLES[type_]
    assert decode(encode(msg), type_) == msg


@pytest.mark.parametrize("type_", m.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_encoding_is_a_msgpack_map_with_field_names(type_):
    raw = _as_map(SAMPLES[type_])
    assert isinstance(raw, dict)
    assert set(raw) == _names(type_)
    assert {"t_ns", "seq", "source", "schema_version", "replay"} <= set(raw)
    assert raw["schema_version"] == m.SCHEMA_VERSION == 1
    assert raw["replay"] is False


def test_nested_items_are_maps_too():
    raw = _as_map(SAMPLES[m.CameraTracks])
    assert isinstance(raw["tracks"][0], dict)
    assert set(raw["tracks"][0]) == _names(m.Track)
    raw = _as_map(SAMPLES[m.Guidance])
    assert set(raw["advice"][1]) == _names(m.AdviceMsg)
    assert raw["advice"][1]["leader_id"] is None


def test_header_defaults_let_the_bus_stamp():
    clock = m.SimClock(sim_time_s=0.0, real_time_factor=0.0)
    assert (clock.t_ns, clock.seq, clock.source, clock.replay) == (0, 0, "", False)
    assert decode(encode(clock), m.SimClock) == clock


def test_integers_are_accepted_for_floats():
    raw = _as_map(SAMPLES[m.SimClock])
    raw["sim_time_s"] = 3
    out = decode(msgpack.packb(raw), m.SimClock)
    assert out.sim_time_s == 3.0 and isinstance(out.sim_time_s, float)


@pytest.mark.parametrize("type_", m.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_json_schema(type_):
    schema = m.json_schema(type_)
    assert type_.__name__ in schema["$defs"]
    props = schema["$defs"][type_.__name__]["properties"]
    assert set(props) == _names(type_)


def test_json_schema_carries_the_limits():
    props = m.json_schema(m.Trajectories)["$defs"]["Trajectory"]["properties"]
    assert props["speed_mps"]["minimum"] == 0
    assert props["part"]["enum"] == ["mainline", "r1", "r2", "r3"]


# ---------------------------------------------------------------------------------------------
# Rejection


def _with(type_: type, path: list, value=..., drop: bool = False) -> bytes:
    """The sample of type_ as a map, with one value at path replaced or removed."""
    raw = _as_map(SAMPLES[type_])
    node = raw
    for step in path[:-1]:
        node = node[step]
    if drop:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return msgpack.packb(raw)


BAD = [
    ("wrong type", m.Trajectories, ["trajectories", 0, "speed_mps"], "fast"),
    ("NaN speed", m.Trajectories, ["trajectories", 0, "speed_mps"], math.nan),
    ("infinite accel", m.Trajectories, ["trajectories", 0, "accel_mps2"], math.inf),
    ("negative speed", m.ObuInstruction, ["speed_mps"], -0.1),
    ("negative length", m.Trajectories, ["trajectories", 0, "length_m"], -4.0),
    ("negative std", m.Trajectories, ["trajectories", 1, "pos_std_m"], -1.0),
    ("unknown part", m.CameraTracks, ["tracks", 0, "part"], "r4"),
    ("negative lane", m.CameraTracks, ["tracks", 1, "lane"], -1),
    ("score above 1", m.Detections, ["detections", 0, "score"], 1.5),
    ("inverted box", m.Detections, ["detections", 0, "x2_px"], 0.0),
    ("empty id", m.Trajectories, ["trajectories", 0, "vehicle_id"], ""),
    ("zero width", m.CameraFrameMeta, ["width_px"], 0),
    ("bool as int", m.CameraFrameMeta, ["frame_index"], True),
    ("unknown role", m.Heartbeat, ["role"], "boss"),
    ("counter not int", m.Heartbeat, ["counters", "published"], "ten"),
    ("negative t_ns", m.SimClock, ["t_ns"], -5),
    ("t_ns beyond 2^63 - 1", m.Trajectories, ["t_ns"], 2 ** 64 - 1),
    ("cycle beyond 2^63 - 1", m.Guidance, ["cycle"], 2 ** 63),
    ("validity beyond 2^63 - 1", m.ObuInstruction, ["valid_until_ns"], 2 ** 63),
    ("schema_version 0", m.SimClock, ["schema_version"], 0),
    ("list is not a list", m.Guidance, ["advice"], {"vehicle_id": "x"}),
]


@pytest.mark.parametrize(("what", "type_", "path", "value"), BAD, ids=[b[0] for b in BAD])
def test_invalid_values_are_rejected_naming_the_type(what, type_, path, value):
    data = _with(type_, path, value)
    with pytest.raises(SchemaError, match=f"invalid {type_.__name__} message") as e:
        decode(data, type_)
    assert isinstance(e.value, ValueError)


@pytest.mark.parametrize(("type_", "path"), [
    (m.CameraFrameMeta, ["camera_id"]),
    (m.Trajectories, ["trajectories", 0, "speed_mps"]),
    (m.Guidance, ["inputs_stale"]),
    (m.Heartbeat, ["counters"]),
])
def test_missing_field_is_rejected(type_, path):
    with pytest.raises(SchemaError, match=f"invalid {type_.__name__} message.*{path[-1]}"):
        decode(_with(type_, path, drop=True), type_)


def test_error_names_the_offending_field():
    with pytest.raises(SchemaError, match=r"\$\.trajectories\[0\]\.speed_mps"):
        decode(_with(m.Trajectories, ["trajectories", 0, "speed_mps"], math.nan), m.Trajectories)


@pytest.mark.parametrize("data", [b"", b"\xc1", b"not msgpack at all", b"\x93\x01\x02\x03",
                                  b"\xa5hello", b"\xdd\xff\xff\xff\xff", b"\x91" * 10_000],
                         ids=["empty", "bad-opcode", "text", "array", "string", "huge-array",
                              "deep-nesting"])
@pytest.mark.parametrize("type_", m.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_garbage_bytes_are_rejected(type_, data):
    with pytest.raises(SchemaError, match=f"invalid {type_.__name__} message"):
        decode(data, type_)


@pytest.mark.parametrize("type_", m.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_truncated_bytes_are_rejected(type_):
    data = encode(SAMPLES[type_])
    for cut in (1, len(data) // 2, len(data) - 1):
        with pytest.raises(SchemaError, match=f"invalid {type_.__name__} message"):
            decode(data[:cut], type_)


def test_a_message_of_another_type_is_rejected():
    with pytest.raises(SchemaError, match="invalid Guidance message"):
        decode(encode(SAMPLES[m.Trajectories]), m.Guidance)
    with pytest.raises(SchemaError, match="invalid SimClock message"):
        decode(encode(SAMPLES[m.Heartbeat]), m.SimClock)


def test_decode_wants_bytes_and_a_message_type():
    with pytest.raises(SchemaError, match="invalid SimClock message: expected bytes"):
        decode("text", m.SimClock)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        decode(b"\x80", dict)  # type: ignore[type-var]


def test_encode_validates_before_sending():
    bad = m.Trajectories(site="a12", trajectories=[_traj(speed_mps=math.nan)])
    with pytest.raises(SchemaError, match=r"invalid Trajectories message.*speed_mps"):
        encode(bad)
    with pytest.raises(SchemaError, match="invalid CameraTracks message"):
        encode(m.CameraTracks(camera_id="c", frame_index=0, tracks=[_track(part="ramp")]))
    with pytest.raises(TypeError):
        encode({"t_ns": 0})  # type: ignore[arg-type]


def test_messages_are_values():
    msg = SAMPLES[m.SimClock]
    with pytest.raises(AttributeError):
        msg.sim_time_s = 3.0  # type: ignore[misc]
    assert msgspec.structs.replace(msg, seq=13).seq == 13


# ---------------------------------------------------------------------------------------------
# Evolution


DEFAULTED = [
    (m.Trajectories, "sim_time_s", None),
    (m.AdviceMsg, "valid", True),
    (m.ObuInstruction, "withdraw", False),
    (m.CameraFrameMeta, "exposure_us", None),
    (m.SimClock, "replay", False),
    (m.SimClock, "schema_version", 1),
]


@pytest.mark.parametrize(("type_", "field", "default"), DEFAULTED,
                         ids=[f"{t.__name__}.{f}" for t, f, _ in DEFAULTED])
def test_an_older_message_without_a_newer_field_decodes(type_, field, default):
    if type_ is m.AdviceMsg:
        raw = _as_map(SAMPLES[m.Guidance])
        del raw["advice"][0][field]
        assert getattr(decode(msgpack.packb(raw), m.Guidance).advice[0], field) == default
        return
    raw = _as_map(SAMPLES[type_])
    del raw[field]
    assert getattr(decode(msgpack.packb(raw), type_), field) == default


def test_a_newer_message_with_unknown_fields_decodes():
    raw = _as_map(SAMPLES[m.Trajectories])
    raw["weather"] = {"rain_mmph": 2.5}
    raw["trajectories"][0]["yaw_rad"] = 0.1
    out = decode(msgpack.packb(raw), m.Trajectories)
    assert out == SAMPLES[m.Trajectories]


@pytest.mark.parametrize("type_", [*m.MESSAGE_TYPES, m.Detection, m.Track, m.Trajectory,
                                   m.AdviceMsg], ids=lambda t: t.__name__)
def test_struct_config_keeps_evolution_possible(type_):
    """Maps (not arrays), unknown fields ignored, omitted defaults never dropped from the wire."""
    cfg = type_.__struct_config__
    assert not cfg.array_like
    assert not cfg.forbid_unknown_fields
    assert not cfg.omit_defaults
    assert cfg.frozen


# ---------------------------------------------------------------------------------------------
# Property: nothing but SchemaError


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=512), type_=st.sampled_from(m.MESSAGE_TYPES))
def test_random_bytes_raise_only_schema_error(data, type_):
    try:
        out = decode(data, type_)
    except SchemaError:
        return
    assert isinstance(out, type_)


_scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
            | st.binary(max_size=8))
_values = st.recursive(
    _scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner,
                                                                  max_size=6),
    max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(type_=st.sampled_from(m.MESSAGE_TYPES), data=st.data())
def test_random_well_formed_maps_raise_only_schema_error(type_, data):
    """Valid msgpack with field names right and values random: the likely shape of a message
    from a broken or mismatched producer."""
    raw = _as_map(SAMPLES[type_])
    for name in data.draw(st.lists(st.sampled_from(sorted(raw)), max_size=4, unique=True)):
        raw[name] = data.draw(_values)
    try:
        out = decode(msgpack.packb(raw, use_bin_type=True), type_)
    except SchemaError:
        return
    assert isinstance(out, type_)
    assert decode(encode(out), type_) == out


# ---------------------------------------------------------------------------------------------
# Topics


FIELDS = {"site": "a12", "camera": "cam-1", "vehicle": "ramp.3", "service": "guidance",
          "instance": "1"}


def _fields(topic: topics.Topic) -> dict[str, str]:
    return {f: FIELDS[f] for f in topic.fields}


ALL_TOPICS = {**topics.TOPICS, **topics.LIVELINESS}


def test_every_topic_carries_a_schema_struct():
    for topic in topics.TOPICS.values():
        assert topic.type in m.MESSAGE_TYPES
        assert issubclass(topic.type, msgspec.Struct)
        assert topic.rate_hz is None or topic.rate_hz > 0
        assert topic.doc
    for topic in topics.LIVELINESS.values():
        assert topic.type is None and not topic.recorded


def test_required_topics_exist():
    expected = {
        "cam.tracks": "rampguide/{site}/cam/{camera}/tracks",
        "cam.detections": "rampguide/{site}/cam/{camera}/detections",
        "cam.frame": "rampguide/{site}/cam/{camera}/frame",
        "trajectories": "rampguide/{site}/trajectories",
        "guidance": "rampguide/{site}/guidance",
        "obu.instruction": "rampguide/{site}/obu/{vehicle}/instruction",
        "obu.bindings": "rampguide/{site}/obu/bindings",
        "sim.clock": "rampguide/{site}/sim/clock",
        "health": "rampguide/{site}/health/{service}/{instance}",
        "control": "rampguide/{site}/control/{service}",
        "alive": "rampguide/{site}/alive/{service}/{instance}",
    }
    assert {n: t.pattern for n, t in ALL_TOPICS.items()} == expected
    assert topics.TOPICS["health"].type is m.Heartbeat
    assert topics.TOPICS["guidance"].type is m.Guidance


@pytest.mark.parametrize("name", sorted(ALL_TOPICS))
def test_key_and_match_round_trip(name):
    topic = ALL_TOPICS[name]
    fields = _fields(topic)
    k = topics.key(name, **fields)
    assert "{" not in k and k.startswith("rampguide/a12/")
    assert topics.match(k) == (topic, fields)


@pytest.mark.parametrize("name", sorted(ALL_TOPICS))
def test_each_key_matches_only_its_own_topic(name):
    k = topics.key(name, **_fields(ALL_TOPICS[name]))
    hits = [t.name for t, rx in topics._MATCHERS if rx.fullmatch(k)]
    assert hits == [name]


def test_wildcard():
    assert topics.wildcard("cam.tracks", site="a12") == "rampguide/a12/cam/*/tracks"
    assert topics.wildcard("cam.tracks") == "rampguide/*/cam/*/tracks"
    assert topics.wildcard("health", site="a12", service="guidance") == \
        "rampguide/a12/health/guidance/*"
    assert topics.wildcard("trajectories", site="a12") == topics.key("trajectories", site="a12")
    assert topics.site_wildcard("a12") == "rampguide/a12/**"
    assert topics.site_wildcard() == "rampguide/*/**"
    with pytest.raises(ValueError, match="site"):
        topics.site_wildcard("a/b")


def test_match_rejects_foreign_and_non_concrete_keys():
    assert topics.match("rampguide/a12/cam/*/tracks") is None
    assert topics.match("rampguide/a12/cam/c1/tracks/extra") is None
    assert topics.match("rampguide/a12/cam//tracks") is None
    assert topics.match("other/a12/guidance") is None
    assert topics.match("rampguide/a12/unknown") is None
    assert topics.match("") is None


@pytest.mark.parametrize("value", ["", "a/b", "*", "**", "a*", "$*", "a#b", "a?b", "a b", "a\tb",
                                   "a\nb", "@admin", "a\x00b"])
def test_bad_field_values_are_rejected_naming_the_field(value):
    with pytest.raises(ValueError, match="field 'camera'"):
        topics.key("cam.tracks", site="a12", camera=value)
    with pytest.raises(ValueError, match="field 'site'"):
        topics.wildcard("cam.tracks", site=value)


def test_non_string_field_values_are_rejected():
    with pytest.raises(ValueError, match="field 'camera'.*must be a str"):
        topics.key("cam.tracks", site="a12", camera=3)  # type: ignore[arg-type]


def test_missing_unknown_fields_and_topics():
    with pytest.raises(ValueError, match="field 'camera' is missing"):
        topics.key("cam.tracks", site="a12")
    with pytest.raises(ValueError, match="unknown field.*lane"):
        topics.key("guidance", site="a12", lane="0")
    with pytest.raises(ValueError, match="unknown topic 'cam.track'"):
        topics.key("cam.track", site="a12", camera="c")


_chunk = st.text(alphabet=string.ascii_letters + string.digits + "-_.:+=~!%&()[],;'\"", min_size=1,
                 max_size=20)


@given(site=_chunk, camera=_chunk)
def test_valid_chunks_round_trip(site, camera):
    k = topics.key("cam.tracks", site=site, camera=camera)
    assert topics.match(k) == (topics.TOPICS["cam.tracks"], {"site": site, "camera": camera})


@given(value=st.text(max_size=12))
def test_any_text_either_round_trips_or_is_rejected(value):
    try:
        k = topics.key("obu.instruction", site="a12", vehicle=value)
    except ValueError:
        return
    assert topics.match(k) == (topics.TOPICS["obu.instruction"], {"site": "a12",
                                                                   "vehicle": value})
