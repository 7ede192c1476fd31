"""The messages of the live system: the one place where their fields, units and limits are declared.

Every process of the live system (perception, denoise, guidance, the RSU gateway, the recorder and
the SUMO bridge) exchanges these messages over Zenoh, and the recorder stores them, so the wire
format has to outlive any one version of any one service. Hence the rules below.

* msgpack maps, not arrays. A map carries its field names, so a reader can skip fields it does not
  know and fill fields the writer did not know with their defaults. That is what makes evolution
  additive: a new field is always given a default, a field is never renamed, retyped or removed
  (`schema_version` is raised only if a change cannot be made additively). Unknown fields are
  therefore ignored on decode, never rejected.
* Units are in the field names (`speed_mps`, `gap_m`, `t_ns`, `x1_px`), so a value read out of a
  recording or a debugger needs no documentation to be understood.
* Validation happens at both ends: `encode` checks a message before it leaves a producer (a bug is
  reported where it is made) and `decode` checks it again at every consumer (a message from an
  older, newer or broken producer never reaches service code half-valid). The limits are type
  limits only: floats finite, speeds, lengths and deviations non-negative, road parts from a fixed
  set. Plausibility (a 90 m/s car, a box the size of the image) is left to the services, because a
  schema that rejected one implausible vehicle would drop the whole snapshot it arrived in.
* Every message that travels on its own carries the same header (`Message`). The items inside a
  message's list (`Detection`, `Track`, `Trajectory`, `AdviceMsg`) carry none: they share their
  container's time and origin.

`t_ns` is the time the content refers to (frame capture time, snapshot time), in nanoseconds since
the Unix epoch, so latency can be measured downstream; the bus fills in the current time only when
a producer leaves it at 0. `seq` and `source` are set by the bus on publication.
"""

from __future__ import annotations

import sys
from typing import Annotated, Any, Literal, TypeVar

import msgspec

__all__ = [
    "SCHEMA_VERSION",
    "AdviceMsg",
    "CameraFrameMeta",
    "CameraTracks",
    "Control",
    "Detection",
    "Detections",
    "Guidance",
    "Heartbeat",
    "Item",
    "Message",
    "ObuBinding",
    "ObuBindings",
    "ObuInstruction",
    "Part",
    "Role",
    "SchemaError",
    "SimClock",
    "Track",
    "Trajectories",
    "Trajectory",
    "MESSAGE_TYPES",
    "decode",
    "encode",
    "json_schema",
]

SCHEMA_VERSION = 1

_FMAX = sys.float_info.max

# The bounds of a finite float: msgspec rejects NaN against any bound, and +-inf lie outside these.
Finite = Annotated[float, msgspec.Meta(ge=-_FMAX, le=_FMAX)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=_FMAX)]
Unit = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Count = Annotated[int, msgspec.Meta(ge=0)]
# Times, ns since the Unix epoch, and cycle numbers fit a signed 64-bit integer (times reach 2^63
# in 2262); msgpack would carry up to 2^64 - 1, which no clock here can mean.
Nanos = Annotated[int, msgspec.Meta(ge=0, le=2 ** 63 - 1)]
Name = Annotated[str, msgspec.Meta(min_length=1)]
Pixels = Annotated[int, msgspec.Meta(ge=1)]

# Road parts, as in services/guidance/core.py (Part): the mainline and the three ramp segments.
Part = Literal["mainline", "r1", "r2", "r3"]
# Failover role of a service instance; '' for services that have no standby.
Role = Literal["primary", "standby", ""]


class SchemaError(ValueError):
    """Bytes that are not a valid message of the expected type, or a message that is not valid.

    The one exception the schema layer raises for bad data, so a consumer can drop a bad message
    with one `except` and a bug in the schema layer still surfaces as something else."""


class Item(msgspec.Struct, kw_only=True, frozen=True):
    """Base of everything on the wire: keyword-only (field order never matters, so fields can be
    added anywhere) and frozen (a received message is a value; a service that wants to change one
    makes a copy with msgspec.structs.replace)."""


class Message(Item, kw_only=True, frozen=True):
    """The header every message published on its own carries.

    t_ns: the time the content refers to, ns since the Unix epoch (0: let the bus stamp it).
    seq: per-key sequence number set by the publishing bus, from 1 (0: never published), so a
        consumer can count what it missed.
    source: the producing service instance, 'service/instance', set by the bus.
    schema_version: raised only for a change that cannot be made additively.
    replay: true when the message is re-published from a recording rather than live.
    """

    t_ns: Nanos = 0
    seq: Count = 0
    source: str = ""
    schema_version: Annotated[int, msgspec.Meta(ge=1)] = SCHEMA_VERSION
    replay: bool = False


# ---------------------------------------------------------------------------------------------
# Perception


class CameraFrameMeta(Message, kw_only=True, frozen=True):
    """That a camera took a frame, without the pixels: lets perception latency and dropped frames
    be measured and lets the recorder line detections up with a separately stored video."""

    camera_id: Name
    frame_index: Count
    width_px: Pixels
    height_px: Pixels
    exposure_us: NonNegative | None = None
    encoding: str = ""


def _check_box(x1: float, y1: float, x2: float, y2: float, what: str) -> None:
    # msgspec turns a ValueError raised in __post_init__ into a validation error on decode.
    if x2 < x1 or y2 < y1:
        raise ValueError(f"{what} box has x2 < x1 or y2 < y1: ({x1}, {y1}, {x2}, {y2})")


class Detection(Item, kw_only=True, frozen=True):
    """One detector box in image pixels, (x1, y1) the top-left and (x2, y2) the bottom-right
    corner. Corners may lie outside the image: detectors extrapolate cut-off vehicles."""

    x1_px: Finite
    y1_px: Finite
    x2_px: Finite
    y2_px: Finite
    class_name: Name
    score: Unit

    def __post_init__(self) -> None:
        _check_box(self.x1_px, self.y1_px, self.x2_px, self.y2_px, "detection")


class Detections(Message, kw_only=True, frozen=True):
    """Everything the detector found in one frame."""

    camera_id: Name
    frame_index: Count
    detections: list[Detection]


class Track(Item, kw_only=True, frozen=True):
    """One tracked vehicle in one camera: its box and where the site calibration puts it on the
    road. distance_m is along the road part from that part's start and lane counts mainline lanes
    from the outer one (0), as in services/guidance/core.py; x_m, y_m are site ground coordinates.
    """

    track_id: Count
    x1_px: Finite
    y1_px: Finite
    x2_px: Finite
    y2_px: Finite
    class_name: Name
    score: Unit
    part: Part
    distance_m: Finite
    lane: Count
    x_m: Finite
    y_m: Finite

    def __post_init__(self) -> None:
        _check_box(self.x1_px, self.y1_px, self.x2_px, self.y2_px, f"track {self.track_id}")


class CameraTracks(Message, kw_only=True, frozen=True):
    """The tracks of one camera after one frame."""

    camera_id: Name
    frame_index: Count
    tracks: list[Track]


# ---------------------------------------------------------------------------------------------
# Fused state


class Trajectory(Item, kw_only=True, frozen=True):
    """One vehicle's fused state in road coordinates (the input of the guidance core), with the
    estimator's standard deviations so consumers can tell a confident estimate from a guess."""

    vehicle_id: Name
    part: Part
    distance_m: Finite
    lane: Count
    speed_mps: NonNegative
    accel_mps2: Finite
    length_m: NonNegative
    equipped: bool
    pos_std_m: NonNegative
    speed_std_mps: NonNegative


class Trajectories(Message, kw_only=True, frozen=True):
    """A snapshot of every vehicle at a site. sim_time_s is set when the snapshot comes from
    SUMO, so replay and evaluation can relate it to simulation time."""

    site: Name
    trajectories: list[Trajectory]
    sim_time_s: NonNegative | None = None


# ---------------------------------------------------------------------------------------------
# Guidance and its delivery


class AdviceMsg(Item, kw_only=True, frozen=True):
    """The advice for one vehicle in one guidance cycle (services/guidance/core.py: Advice).

    state is a string, not an enumeration, so a new guidance state does not make older consumers
    drop whole cycles. valid_until_ns: after this time the advice must not be applied."""

    vehicle_id: Name
    accel_mps2: Finite
    speed_mps: NonNegative
    leader_id: str | None
    gap_m: Finite | None  # negative: the virtual vehicle overlaps its leader
    state: Name
    reason: str
    valid_until_ns: Nanos
    valid: bool = True


class Guidance(Message, kw_only=True, frozen=True):
    """The result of one guidance cycle. inputs_stale is set when the cycle ran on trajectories
    older than allowed, so the gateway can hold advice back instead of sending it."""

    site: Name
    cycle: Nanos
    target_id: str | None
    advice: list[AdviceMsg]
    inputs_stale: bool


class ObuInstruction(Message, kw_only=True, frozen=True):
    """What the RSU gateway sends one vehicle's on-board unit. withdraw cancels the previous
    instruction (the vehicle left guidance, or the inputs went stale).

    obu_id: the OBU the vehicle is bound to (its own id when it has no binding).
    radio: what the gateway's radio did with it: '' (no radio), 'sent' (a datagram left for
        obu_id), 'unbound' (no OBU is bound to the vehicle), 'unreachable' (the OBU is not in
        range), 'unencodable', 'send_error', or for a withdrawal 'nothing_shown' (no OBU shows
        that vehicle's advice, so there is nothing to withdraw)."""

    vehicle_id: Name
    obu_id: Name
    speed_mps: NonNegative
    accel_mps2: Finite
    reason: str
    valid_until_ns: Nanos
    withdraw: bool = False
    radio: str = ""


class ObuBinding(Item, kw_only=True, frozen=True):
    """One OBU bound to one perceived vehicle. how: 'track' (its position reports matched the
    trajectory), 'operator' (pinned by a command) or 'identity' (the twin: OBU id = vehicle id)."""

    vehicle_id: Name
    obu_id: Name
    how: str = "track"


class ObuBindings(Message, kw_only=True, frozen=True):
    """Every binding the RSU gateway holds now: which perceived vehicles carry a reachable OBU,
    i.e. which ones guidance may advise (the denoise service marks them equipped)."""

    bindings: list[ObuBinding]


# ---------------------------------------------------------------------------------------------
# Operation


class Heartbeat(Message, kw_only=True, frozen=True):
    """A service instance's periodic sign of life, with its counters (messages published,
    received, dropped): a supervisor sees not only that a service runs but whether it works.
    reason: why it is not healthy ('' when it is)."""

    service: Name
    instance: Name
    pid: Count
    role: Role
    healthy: bool
    counters: dict[str, int]
    reason: str = ""


class Control(Message, kw_only=True, frozen=True):
    """A command to the instances of one service. command 'swap': an operator asks the primary
    to hand over to a standby; 'handover': the primary announces that from cycle at_cycle on,
    to_instance publishes and it does not (both compute the same cycles from the same inputs).

    To the RSU gateway: 'bind' (obu_id rides in vehicle_id) and 'unbind' (obu_id is not in the
    vehicle it is bound to), from an operator instance (from_instance); the gateway answers
    each with 'binding' to that instance (to_instance), ok and detail saying what it did."""

    service: Name
    command: Literal["swap", "handover", "bind", "unbind", "binding"]
    from_instance: str = ""
    to_instance: str = ""
    at_cycle: Nanos = 0
    obu_id: str = ""
    vehicle_id: str = ""
    ok: bool = True
    detail: str = ""


class SimClock(Message, kw_only=True, frozen=True):
    """Simulation time published by the SUMO bridge, so services driven by SUMO can run on
    simulated rather than wall-clock time. real_time_factor: simulated s per wall-clock s."""

    sim_time_s: NonNegative
    real_time_factor: NonNegative


MESSAGE_TYPES: tuple[type[Message], ...] = (
    CameraFrameMeta,
    Detections,
    CameraTracks,
    Trajectories,
    Guidance,
    ObuInstruction,
    ObuBindings,
    Heartbeat,
    SimClock,
    Control,
)

# ---------------------------------------------------------------------------------------------
# Wire functions

_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type, msgspec.msgpack.Decoder[Any]] = {}

M = TypeVar("M", bound=Item)


def _decoder(type_: type[M]) -> msgspec.msgpack.Decoder[M]:
    dec = _DECODERS.get(type_)
    if dec is None:
        if not (isinstance(type_, type) and issubclass(type_, msgspec.Struct)):
            raise TypeError(f"{type_!r} is not a message type")
        dec = _DECODERS[type_] = msgspec.msgpack.Decoder(type_)
    return dec


def decode(data: bytes | bytearray | memoryview, type_: type[M]) -> M:
    """Bytes from the wire as a validated message of type_, or SchemaError naming the type."""
    dec = _decoder(type_)
    if not isinstance(data, bytes | bytearray | memoryview):
        raise SchemaError(f"invalid {type_.__name__} message: expected bytes, got "
                          f"{type(data).__name__}")
    try:
        return dec.decode(data)
    except (msgspec.DecodeError, ValueError, TypeError, RecursionError) as e:
        raise SchemaError(f"invalid {type_.__name__} message: {e}") from e


def encode(msg: Item) -> bytes:
    """A message as msgpack bytes, after the same validation every consumer applies.

    Struct constructors do not check their constraints, so the check is a decode of the encoded
    bytes: what passes here is exactly what passes at the receiver."""
    if not isinstance(msg, Item):
        raise TypeError(f"{type(msg).__name__} is not a message")
    try:
        data = _ENCODER.encode(msg)
    except (TypeError, ValueError, OverflowError) as e:
        raise SchemaError(f"invalid {type(msg).__name__} message: {e}") from e
    decode(data, type(msg))
    return data


def json_schema(type_: type[Item]) -> dict[str, Any]:
    """The JSON Schema of a message type, stored by the recorder next to the data it records so a
    recording can be read without this code."""
    return msgspec.json.schema(type_)
