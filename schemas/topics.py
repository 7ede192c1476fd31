"""The one registry of Zenoh key expressions: every key the live system uses is built here.

Keys are hierarchical, `rampguide/<site>/...`, so one wildcard selects a site (`rampguide/a12/**`
for the recorder), a kind of data across cameras (`rampguide/a12/cam/*/tracks`) or a service
across sites. A key is never written out anywhere else in the project: services name a topic and
give its fields, and this module fills the pattern and checks the values, so that a typo in a key
is an error at the call site instead of a subscriber that silently never hears anything, and so
that the recorder can tell from a key alone which topic, message type and fields it carries.

Field values are single key chunks. They may not be empty and may not contain '/', the Zenoh
wildcard and selector characters ('*', '$', '#', '?'), whitespace or control characters, nor '@'
(Zenoh treats chunks that start with '@' as verbatim: wildcards do not match them, so such a
camera would be invisible to a subscriber on all cameras).
"""

from __future__ import annotations

import dataclasses
import re
import string
from typing import Any

from schemas import messages as m

__all__ = ["LIVELINESS", "PREFIX", "TOPICS", "Topic", "bad_chunk", "key", "match", "site_wildcard",
           "wildcard"]

PREFIX = "rampguide"

_FORBIDDEN = frozenset("/*$#?@")


@dataclasses.dataclass(frozen=True)
class Topic:
    """One key-expression pattern and what travels on it.

    type: the message type on the key (None for liveliness tokens, which carry no payload).
    rate_hz: the nominal publication rate per concrete key, for staleness checks and sizing the
        recorder (None: irregular).
    recorded: whether the recorder stores it by default.
    """

    name: str
    pattern: str
    type: type[m.Message] | None
    rate_hz: float | None
    recorded: bool
    doc: str

    @property
    def fields(self) -> tuple[str, ...]:
        """The placeholders of the pattern, in order."""
        return tuple(f for _, f, _, _ in string.Formatter().parse(self.pattern) if f)


def _topics(*topics: Topic) -> dict[str, Topic]:
    return {t.name: t for t in topics}


TOPICS: dict[str, Topic] = _topics(
    Topic("cam.frame", PREFIX + "/{site}/cam/{camera}/frame", m.CameraFrameMeta, 30.0, True,
          "that a camera took a frame (metadata only, no pixels)"),
    Topic("cam.detections", PREFIX + "/{site}/cam/{camera}/detections", m.Detections, 30.0, True,
          "detector boxes of one frame"),
    Topic("cam.tracks", PREFIX + "/{site}/cam/{camera}/tracks", m.CameraTracks, 30.0, True,
          "tracks of one camera in image and road coordinates"),
    Topic("trajectories", PREFIX + "/{site}/trajectories", m.Trajectories, 10.0, True,
          "fused vehicle states of the whole site: the input of guidance"),
    Topic("guidance", PREFIX + "/{site}/guidance", m.Guidance, 10.0, True,
          "the advice of one guidance cycle"),
    Topic("obu.instruction", PREFIX + "/{site}/obu/{vehicle}/instruction", m.ObuInstruction,
          10.0, True, "the instruction the RSU gateway sends one vehicle"),
    Topic("obu.bindings", PREFIX + "/{site}/obu/bindings", m.ObuBindings, 1.0, True,
          "which perceived vehicles carry which OBU (the RSU gateway's bindings)"),
    Topic("sim.clock", PREFIX + "/{site}/sim/clock", m.SimClock, 10.0, True,
          "simulation time, when the site is driven by SUMO"),
    Topic("control", PREFIX + "/{site}/control/{service}", m.Control, None, True,
          "operator and handover commands to the instances of one service"),
    Topic("health", PREFIX + "/{site}/health/{service}/{instance}", m.Heartbeat, 1.0, True,
          "heartbeats of one service instance"),
)

LIVELINESS: dict[str, Topic] = _topics(
    Topic("alive", PREFIX + "/{site}/alive/{service}/{instance}", None, None, False,
          "liveliness token of one service instance: present while its session lives"),
)

_ALL: dict[str, Topic] = {**TOPICS, **LIVELINESS}
if len(_ALL) != len(TOPICS) + len(LIVELINESS):
    raise RuntimeError("topic names must be unique across TOPICS and LIVELINESS")


def _topic(name: str) -> Topic:
    try:
        return _ALL[name]
    except KeyError:
        raise ValueError(f"unknown topic {name!r}; known: {', '.join(sorted(_ALL))}") from None


def bad_chunk(value: Any) -> str | None:
    """Why value cannot be a key chunk, or None if it can."""
    if not isinstance(value, str):
        return f"must be a str, not {type(value).__name__}"
    if not value:
        return "must not be empty"
    for ch in value:
        if ch in _FORBIDDEN or ch.isspace() or not ch.isprintable():
            return f"must not contain {ch!r}"
    return None


def _fill(name: str, fields: dict[str, Any], default: str | None) -> str:
    topic = _topic(name)
    wanted = topic.fields
    unknown = sorted(set(fields) - set(wanted))
    if unknown:
        raise ValueError(f"topic {name!r}: unknown field(s) {', '.join(unknown)}; "
                         f"its fields are {', '.join(wanted) or 'none'}")
    values: dict[str, str] = {}
    for f in wanted:
        if f not in fields:
            if default is None:
                raise ValueError(f"topic {name!r}: field {f!r} is missing")
            values[f] = default
            continue
        why = bad_chunk(fields[f])
        if why:
            raise ValueError(f"topic {name!r}: field {f!r} = {fields[f]!r} {why}")
        values[f] = fields[f]
    return topic.pattern.format(**values)


def key(topic_name: str, **fields: str) -> str:
    """The concrete key of a topic for these field values (all fields required)."""
    return _fill(topic_name, fields, None)


def wildcard(topic_name: str, **fields: str) -> str:
    """A key expression for the topic with the given fields fixed and every other one '*'."""
    return _fill(topic_name, fields, "*")


def site_wildcard(site: str | None = None) -> str:
    """Every key of one site, or of every site when site is None (for the recorder)."""
    if site is None:
        return PREFIX + "/*/**"
    why = bad_chunk(site)
    if why:
        raise ValueError(f"site {site!r} {why}")
    return f"{PREFIX}/{site}/**"


def _regex(topic: Topic) -> re.Pattern[str]:
    out = []
    for literal, field, _, _ in string.Formatter().parse(topic.pattern):
        out.append(re.escape(literal))
        if field:
            out.append(f"(?P<{field}>[^/]+)")
    return re.compile("".join(out))


_MATCHERS: tuple[tuple[Topic, re.Pattern[str]], ...] = tuple((t, _regex(t)) for t in _ALL.values())


def match(key_expr: str) -> tuple[Topic, dict[str, str]] | None:
    """Which registered topic a concrete key belongs to, and its field values; None for a key
    that is not one of ours or is not concrete (contains a wildcard)."""
    for topic, rx in _MATCHERS:
        hit = rx.fullmatch(key_expr)
        if hit and all(bad_chunk(v) is None for v in hit.groupdict().values()):
            return topic, dict(hit.groupdict())
    return None
