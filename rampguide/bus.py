"""The message bus of the live system: typed publish and subscribe over Eclipse Zenoh.

Every service talks to the others only through a `Bus`: it publishes schema messages
(schemas.messages) on registered topics (schemas.topics) and subscribes to them with a callback
that receives validated messages only. The bus is where the guarantees the services rely on are
kept, so that no service has to repeat them:

* keys are built from the topic registry, never written by hand;
* every outgoing message is stamped (`seq` per key, `source`, `t_ns` if unset) and validated;
* every incoming message is validated; a bad one (broken msgpack, wrong type, missing field, out of
  range) is counted, reported in the log at most once per key every few seconds, and dropped. An
  exception from a service callback is handled the same way. Nothing ever propagates into Zenoh's
  callback thread, where it would be lost or, worse, stop delivery;
* each instance holds a liveliness token while its session lives (a supervisor sees a crashed
  process disappear within the Zenoh lease, without waiting for missed heartbeats) and publishes a
  `Heartbeat` with its counters once a second (whether it works, not only whether it runs).

Default network: loopback only, no router
-----------------------------------------
The services of one roadside unit run on one machine and must find each other without a router
process to operate and without touching any network but loopback. Zenoh's own default (peer mode,
multicast scouting on every interface) fails both ways: it sends UDP multicast onto the site
network, and multicast on `lo` is off on most Linux systems, so it would not even find the local
peers. The embedded default is therefore:

* peer mode, multicast scouting off, gossip scouting on (Zenoh's default);
* a well-known *rendezvous* endpoint on loopback, `tcp/127.0.0.1:7450` (DEFAULT_RENDEZVOUS, chosen
  apart from Zenoh's 7447 so that an unrelated Zenoh system on the machine is not joined by
  accident). Every process first tries to listen on it; the first one gets it and hosts the
  rendezvous, and every later one finds it taken and connects to it instead (`open_session`
  makes that switch). Every process also listens on an ephemeral loopback port
  (`tcp/127.0.0.1:0`), and gossip tells each newcomer those ports through the rendezvous, so the
  processes form a full mesh and data flows directly between any two of them;
* if the host of the rendezvous exits, the others stay connected to each other through the mesh,
  keep retrying the rendezvous in the background, and the next process that starts takes it over.

Deployments
-----------
Several deployments may share one host and one rendezvous (two `rampguide demo` runs, a test
loop beside a site's live system, two deploy files). Each process belongs to one deployment,
named by `--deployment` (default: the environment's RAMPGUIDE_DEPLOYMENT, which the supervisor
sets from the deploy file; none: the unnamed deployment). Its session puts every key it
publishes, subscribes to or declares under the Zenoh namespace `deployment/<name>` (unnamed:
no namespace), so deployments never hear each other, whatever their sites and instance names,
and each one's services and recordings see the registry's keys unchanged (a recording replays
into any deployment).

The order in which services start therefore does not matter and there is nothing to configure. A
client-mode process (`--mode client`) listens on nothing and connects to the rendezvous, so it
needs some peer to be running already. `--connect`, `--listen` and `--zenoh-config` replace this
default for multi-machine deployments.

Tests never use the rendezvous port: `loopback_config` builds a configuration for explicit ports.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import msgspec
import zenoh

from schemas import messages, topics
from schemas.messages import Heartbeat, Message, SchemaError

__all__ = [
    "ANY_LOOPBACK_PORT",
    "DEFAULT_RENDEZVOUS",
    "DEPLOYMENT_ENV",
    "PUBLISHERS_ENV",
    "MODES",
    "Bus",
    "Subscription",
    "add_zenoh_args",
    "loopback_config",
    "deployment_of",
    "namespace",
    "open_session",
    "zenoh_config",
]

_BLOCK = zenoh.CongestionControl.BLOCK
_DROP = zenoh.CongestionControl.DROP

RENDEZVOUS_PORT = 7450
DEFAULT_RENDEZVOUS = f"tcp/127.0.0.1:{RENDEZVOUS_PORT}"
ANY_LOOPBACK_PORT = "tcp/127.0.0.1:0"
MODES = ("peer", "client", "router")
DEPLOYMENT_ENV = "RAMPGUIDE_DEPLOYMENT"
PUBLISHERS_ENV = "RAMPGUIDE_PUBLISHERS"
_NAMESPACE_ROOT = "deployment"
ROLES = ("primary", "standby", "")

# A dropped message is reported at most once per key and kind of error in this many seconds; the
# report says how many were dropped in between. Enough to notice, not enough to flood the log.
LOG_INTERVAL_S = 5.0
_MAX_LOG_KEYS = 1024

_ENCODING = zenoh.Encoding("application/msgpack")
_log = logging.getLogger("rampguide.bus")

M = TypeVar("M", bound=Message)


# ---------------------------------------------------------------------------------------------
# Configuration


def add_zenoh_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The Zenoh options every service takes, so all services are configured the same way."""
    g = parser.add_argument_group("zenoh", "how this process joins the bus (default: loopback "
                                  f"only, via the local rendezvous {DEFAULT_RENDEZVOUS})")
    g.add_argument("--mode", choices=MODES, default=None,
                   help="Zenoh mode (default: peer, or the mode in --zenoh-config)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7451 (repeatable)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 configuration file; --mode/--connect/--listen override it")
    g.add_argument("--deployment", default=None, metavar="NAME",
                   help=f"the deployment to join (default: ${DEPLOYMENT_ENV}, which the "
                        "supervisor sets; unset: the unnamed deployment); deployments on one "
                        "bus never hear each other")
    return parser


def namespace(deployment: str) -> str | None:
    """The Zenoh namespace of a deployment's keys (None for the unnamed deployment, ""); a
    ValueError for a name that cannot be a key chunk."""
    if not deployment:
        return None
    why = topics.bad_chunk(deployment)
    if why:
        raise ValueError(f"deployment {deployment!r} {why} (it becomes a key chunk)")
    return f"{_NAMESPACE_ROOT}/{deployment}"


def _deployment(v: Mapping[str, Any]) -> str:
    dep = v.get("deployment")
    if dep is None:
        dep = os.environ.get(DEPLOYMENT_ENV, "")
    return str(dep)


def deployment_of(config: zenoh.Config) -> str:
    """The deployment a configuration joins ("" for the unnamed one)."""
    try:
        ns = json.loads(config.get_json("namespace"))
    except (zenoh.ZError, ValueError):
        return ""
    if isinstance(ns, str) and ns.startswith(_NAMESPACE_ROOT + "/"):
        return ns[len(_NAMESPACE_ROOT) + 1:]
    return ""


def _values(args_or_values: argparse.Namespace | Mapping[str, Any] | None) -> dict[str, Any]:
    if args_or_values is None:
        return {}
    if isinstance(args_or_values, argparse.Namespace):
        return vars(args_or_values)
    return dict(args_or_values)


def _insert(cfg: zenoh.Config, path: str, value: Any, what: str) -> None:
    try:
        cfg.insert_json5(path, json.dumps(value))
    except zenoh.ZError as e:
        raise ValueError(f"zenoh configuration: {what} = {value!r} is not valid: {e}") from e


def _endpoint_list(value: Any, what: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        value = [value]
    out = list(value)
    for e in out:
        if not isinstance(e, str) or "/" not in e:
            raise ValueError(f"zenoh configuration: {what} endpoint {e!r} is not of the form "
                             "<protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    return out


def zenoh_config(args_or_values: argparse.Namespace | Mapping[str, Any] | None = None, *,
                 rendezvous: str = DEFAULT_RENDEZVOUS) -> zenoh.Config:
    """The Zenoh configuration for parsed `add_zenoh_args` options (or a mapping with the keys
    mode, connect, listen, zenoh_config; missing keys mean not given).

    With a file, the file is the base and only the options given override it. Without one, the
    base is the loopback default of the module docstring; --listen replaces its listen endpoints
    and --connect its connect endpoints (a process that does not host the rendezvous still joins
    it unless --connect says otherwise). Either way the deployment (--deployment, else
    $RAMPGUIDE_DEPLOYMENT) sets the namespace."""
    v = _values(args_or_values)
    ns = namespace(_deployment(v))
    mode = v.get("mode")
    if mode is not None and mode not in MODES:
        raise ValueError(f"zenoh configuration: mode {mode!r} is not one of {', '.join(MODES)}")
    connect = _endpoint_list(v.get("connect"), "connect")
    listen = _endpoint_list(v.get("listen"), "listen")
    path = v.get("zenoh_config")
    if path:
        try:
            cfg = zenoh.Config.from_file(str(Path(path)))
        except zenoh.ZError as e:
            raise ValueError(f"zenoh configuration file {path}: {e}") from e
        if mode is not None:
            _insert(cfg, "mode", mode, "mode")
        if listen:
            _insert(cfg, "listen/endpoints", listen, "listen")
        if connect:
            _insert(cfg, "connect/endpoints", connect, "connect")
        if ns is not None:
            _insert(cfg, "namespace", ns, "namespace")
        return cfg

    mode = mode or "peer"
    if not listen and mode != "client":
        listen = [rendezvous, ANY_LOOPBACK_PORT]
    if not connect and rendezvous not in listen:
        connect = [rendezvous]
    cfg = zenoh.Config()
    _insert(cfg, "mode", mode, "mode")
    _insert(cfg, "scouting/multicast/enabled", False, "scouting/multicast/enabled")
    _insert(cfg, "listen/endpoints", listen, "listen")
    _insert(cfg, "connect/endpoints", connect, "connect")
    if ns is not None:
        _insert(cfg, "namespace", ns, "namespace")
    return cfg


def loopback_config(listen_port: int | None, connect_ports: Iterable[int] = (), *,
                    mode: str = "peer", deployment: str = "") -> zenoh.Config:
    """A configuration that reaches nothing but the given loopback ports: for tests, which must
    neither use the network nor meet the services running on the machine (no multicast scouting,
    and the rendezvous is not involved); in the given deployment (default the unnamed one)."""
    if mode not in MODES:
        raise ValueError(f"zenoh configuration: mode {mode!r} is not one of {', '.join(MODES)}")
    ns = namespace(deployment)
    cfg = zenoh.Config()
    if ns is not None:
        _insert(cfg, "namespace", ns, "namespace")
    _insert(cfg, "mode", mode, "mode")
    _insert(cfg, "scouting/multicast/enabled", False, "scouting/multicast/enabled")
    _insert(cfg, "listen/endpoints",
            [f"tcp/127.0.0.1:{listen_port}"] if listen_port is not None else [], "listen")
    _insert(cfg, "connect/endpoints", [f"tcp/127.0.0.1:{p}" for p in connect_ports], "connect")
    return cfg


def _configured_endpoints(cfg: zenoh.Config, section: str) -> list[str]:
    """The endpoints of listen or connect for the configured mode (Zenoh allows a list or a
    per-mode mapping)."""
    raw = json.loads(cfg.get_json(f"{section}/endpoints"))
    if isinstance(raw, dict):
        mode = json.loads(cfg.get_json("mode")) or "peer"
        raw = raw.get(mode) or []
    return list(raw or [])


def open_session(config: zenoh.Config, *, rendezvous: str = DEFAULT_RENDEZVOUS) -> zenoh.Session:
    """Open a Zenoh session; if it cannot listen on the rendezvous endpoint because another
    process hosts it, join that process instead (the election of the module docstring; config
    is changed to the joining configuration). Logs which bus and deployment it joined."""
    try:
        session = zenoh.open(config)
    except zenoh.ZError as first:
        listen = _configured_endpoints(config, "listen")
        if rendezvous not in listen:
            raise
        connect = _configured_endpoints(config, "connect")
        listen = [e for e in listen if e != rendezvous] or [ANY_LOOPBACK_PORT]
        if rendezvous not in connect:
            connect.append(rendezvous)
        _insert(config, "listen/endpoints", listen, "listen")
        _insert(config, "connect/endpoints", connect, "connect")
        _log.info("rendezvous %s is hosted by another process (%s): joining it", rendezvous,
                  str(first).split(" at ")[0])
        try:
            session = zenoh.open(config)
        except zenoh.ZError as second:
            raise second from first
    _joined(config)
    return session


def _joined(config: zenoh.Config) -> None:
    dep = deployment_of(config)
    try:
        mode = json.loads(config.get_json("mode")) or "peer"
    except (zenoh.ZError, ValueError):
        mode = "peer"
    _log.info("joined the bus as %s: listening on %s, connecting to %s; deployment %s", mode,
              ", ".join(_configured_endpoints(config, "listen")) or "nothing",
              ", ".join(_configured_endpoints(config, "connect")) or "nothing",
              repr(dep) if dep else "unnamed (no namespace)")



# ---------------------------------------------------------------------------------------------
# Bus


class Subscription:
    """A live subscription; `close` ends it (closing the bus ends all of them)."""

    def __init__(self, bus: Bus, topic: topics.Topic, key_expr: str,
                 subscriber: zenoh.Subscriber[Any]) -> None:
        self.bus = bus
        self.topic = topic
        self.key_expr = key_expr
        self._subscriber: zenoh.Subscriber[Any] | None = subscriber

    def close(self) -> None:
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass  # the session is already closed, which undeclared it
            self.bus._forget(self)


class Bus:
    """One service instance's connection to the bus. Thread-safe: publish from any thread;
    callbacks run on Zenoh's threads and should hand long work to a queue.

    role and healthy are reported in every heartbeat; the service sets them as it sees fit."""

    def __init__(self, session: zenoh.Session, service: str, instance: str, site: str, *,
                 heartbeat_period_s: float | None = 1.0, role: str = "",
                 owns_session: bool = True, announce: bool = True,
                 publishers: Mapping[str, Iterable[str]] | None = None) -> None:
        _check_identity(service, instance, site, role)
        self.publishers = _publishers(publishers)
        if heartbeat_period_s is not None and not (math.isfinite(heartbeat_period_s)
                                                   and heartbeat_period_s >= 0):
            raise ValueError(f"heartbeat_period_s must be >= 0 (0 or None: no heartbeat), "
                             f"not {heartbeat_period_s!r}")
        self.session = session
        self.service = service
        self.instance = instance
        self.site = site
        self.source = f"{service}/{instance}"
        self.role = role
        self.healthy = True
        self.unhealthy_reason = ""  # what the heartbeat says while healthy is False
        self.log = logging.getLogger(f"rampguide.{service}")
        self._owns_session = owns_session
        self._lock = threading.Lock()          # counters, log throttling, subscriptions
        self._publish_lock = threading.Lock()  # seq numbers leave in the order they are given
        self._counters: dict[str, int] = {}
        self._counter_sources: list[Callable[[], Mapping[str, int]]] = []
        self._seq: dict[str, int] = {}
        self._reported: dict[tuple[str, str], tuple[float, int]] = {}
        self._subscriptions: list[Subscription] = []
        self._closed = False
        self._stop = threading.Event()
        self._token: Any = None
        if announce:
            self.announce()
        self._heartbeat: threading.Thread | None = None
        if heartbeat_period_s:
            self._heartbeat = threading.Thread(
                target=self._heartbeat_loop, args=(heartbeat_period_s,),
                name=f"heartbeat-{self.source}", daemon=True)
            self._heartbeat.start()

    def announce(self) -> None:
        """Declare this instance's liveliness token. A service that subscribes opens its bus
        with announce=False and announces once its subscriptions are declared: declarations
        travel in order, so a peer that sees the token can rely on being heard."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(
                topics.key("alive", site=self.site, service=self.service,
                           instance=self.instance))

    @classmethod
    def open(cls, config: zenoh.Config | None, service: str, instance: str, site: str, *,
             heartbeat_period_s: float | None = 1.0, role: str = "",
             rendezvous: str = DEFAULT_RENDEZVOUS, announce: bool = True) -> Bus:
        """Open a session (config None: the loopback default) and the bus on it."""
        _check_identity(service, instance, site, role)
        if config is None:
            config = zenoh_config(rendezvous=rendezvous)
        session = open_session(config, rendezvous=rendezvous)
        try:
            return cls(session, service, instance, site, heartbeat_period_s=heartbeat_period_s,
                       role=role, announce=announce)
        except BaseException:
            session.close()
            raise

    # -- counters and reports --------------------------------------------------------------

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot: totals (published, received, decode_errors, callback_errors,
        heartbeat_errors) and the same per topic as '<counter>.<topic>'."""
        with self._lock:
            return dict(self._counters)

    def add_counters(self, source: Callable[[], Mapping[str, int]]) -> None:
        """Have every heartbeat also carry the service's own counters: source() is called
        from the heartbeat thread once a period and returns name -> count (it must be
        thread-safe; names should be prefixed, e.g. 'radio.sent', so they cannot shadow the
        bus's own). A source that fails is counted as a heartbeat error and skipped."""
        with self._lock:
            self._counter_sources.append(source)

    def heartbeat_counters(self) -> dict[str, int]:
        """What the next heartbeat carries: the bus counters and those of every source."""
        out = self.counters
        with self._lock:
            sources = list(self._counter_sources)
        for source in sources:
            try:
                extra = {str(k): int(v) for k, v in source().items()}
            except Exception as e:
                self.drop("heartbeat_errors", None, "heartbeat", "counter source failed", e)
                continue
            for k, v in extra.items():
                out.setdefault(k, v)
        return out

    def _count(self, counter: str, topic_name: str | None) -> None:
        with self._lock:
            self._bump(counter, topic_name)

    def _bump(self, counter: str, topic_name: str | None) -> None:
        self._counters[counter] = self._counters.get(counter, 0) + 1
        if topic_name is not None:
            per = f"{counter}.{topic_name}"
            self._counters[per] = self._counters.get(per, 0) + 1

    def drop(self, counter: str, topic_name: str | None, key_expr: str, what: str,
             error: BaseException) -> None:
        """Count a dropped message or failed call (`counter`, and `counter.topic`) and report
        it in the log, throttled per counter and key: for the bus's own drops and a service's
        (a message it refuses after the bus has delivered it)."""
        now = time.monotonic()
        with self._lock:
            self._bump(counter, topic_name)
            last, suppressed = self._reported.get((counter, key_expr), (-math.inf, 0))
            if now - last < LOG_INTERVAL_S:
                self._reported[(counter, key_expr)] = (last, suppressed + 1)
                return
            if len(self._reported) >= _MAX_LOG_KEYS:
                self._reported = {k: v for k, v in self._reported.items()
                                  if now - v[0] < LOG_INTERVAL_S}
            self._reported[(counter, key_expr)] = (now, 0)
        more = f" ({suppressed} more since the last report)" if suppressed else ""
        self.log.warning("%s on %s: %s%s", what, key_expr, error, more,
                         exc_info=error if counter == "callback_errors" else None)

    # -- publish -----------------------------------------------------------------------------

    def _data_topic(self, topic_name: str) -> topics.Topic:
        topic = topics.TOPICS.get(topic_name)
        if topic is None or topic.type is None:
            raise ValueError(f"unknown topic {topic_name!r}; known: "
                             f"{', '.join(sorted(topics.TOPICS))}")
        return topic

    def publish(self, topic_name: str, msg: M, *, keep_header: bool = False,
                block: bool | None = None, **fields: str) -> M:
        """Publish msg on the topic's key for these fields (site defaults to the bus's site) and
        return the message as sent.

        The bus sets seq (per key, from 1), source and, if 0, t_ns. keep_header=True sends the
        header unchanged: for replaying a recording, where the original stamps must survive.
        An invalid message raises SchemaError here, in the producer, not at the consumers.

        block: under back-pressure, wait (True) rather than drop (False). By default only the
        camera topics may drop (a late frame is worthless); trajectories, guidance and
        instructions are few and must all arrive."""
        if self._closed:
            raise RuntimeError(f"bus {self.source} is closed")
        topic = self._data_topic(topic_name)
        if type(msg) is not topic.type:
            raise TypeError(f"topic {topic_name!r} carries {topic.type.__name__}, "
                            f"not {type(msg).__name__}")
        fields.setdefault("site", self.site)
        key_expr = topics.key(topic_name, **fields)
        with self._publish_lock:
            if not keep_header:
                seq = self._seq.get(key_expr, 0) + 1
                msg = msgspec.structs.replace(msg, seq=seq, source=self.source,
                                              t_ns=msg.t_ns or time.time_ns())
            data = messages.encode(msg)
            if block is None:
                block = not topic_name.startswith("cam.")
            self.session.put(key_expr, data, encoding=_ENCODING,
                             congestion_control=_BLOCK if block else _DROP)
            if not keep_header:
                self._seq[key_expr] = seq
        self._count("published", topic_name)
        return msg

    # -- subscribe ---------------------------------------------------------------------------

    def subscribe(self, topic_name: str, callback: Callable[[Any, str], object],
                  **fields: str | None) -> Subscription:
        """Call callback(msg, key) for every valid message on the topic.

        Fields that are omitted or None match any value, except site, which defaults to the
        bus's site (site=None: every site). Invalid messages never reach the callback; each
        subscription decodes and counts on its own."""
        if self._closed:
            raise RuntimeError(f"bus {self.source} is closed")
        topic = self._data_topic(topic_name)
        type_ = topic.type
        assert type_ is not None
        fields.setdefault("site", self.site)
        key_expr = topics.wildcard(topic_name,
                                   **{f: v for f, v in fields.items() if v is not None})

        def on_sample(sample: zenoh.Sample) -> None:
            # Runs on a Zenoh thread: nothing may escape.
            key = "?"
            try:
                key = str(sample.key_expr)
                if sample.kind != zenoh.SampleKind.PUT:
                    return
                try:
                    msg = messages.decode(sample.payload.to_bytes(), type_)
                except SchemaError as e:
                    self.drop("decode_errors", topic_name, key, "dropped an invalid message", e)
                    return
                allowed = self.publishers.get(topic_name) if self.publishers else None
                if allowed is not None and not any(fnmatch.fnmatchcase(msg.source, pattern)
                                                   for pattern in allowed):
                    self.drop("unauthorised", topic_name, key, "dropped a message",
                               PermissionError(f"{msg.source or 'no source'} may not publish "
                                               f"{topic_name} in this deployment (deploy "
                                               "file: outputs, [publishers])"))
                    return
                self._count("received", topic_name)
                try:
                    callback(msg, key)
                except Exception as e:
                    self.drop("callback_errors", topic_name, key, "callback failed", e)
            except Exception as e:  # a bug in the bus itself; still never into Zenoh
                self.drop("callback_errors", topic_name, key, "bus delivery failed", e)

        subscriber = self.session.declare_subscriber(key_expr, on_sample)
        sub = Subscription(self, topic, key_expr, subscriber)
        with self._lock:
            self._subscriptions.append(sub)
        return sub

    def _forget(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subscriptions:
                self._subscriptions.remove(sub)

    # -- liveliness and heartbeats -------------------------------------------------------

    def alive(self, *, timeout_s: float = 1.0, **fields: str | None) -> list[tuple[str, str]]:
        """(service, instance) of every live instance, from the liveliness tokens. Fields
        (service, instance, site) as in subscribe: omitted or None match anything, except site,
        which defaults to the bus's site."""
        fields.setdefault("site", self.site)
        key_expr = topics.wildcard("alive", **{f: v for f, v in fields.items() if v is not None})
        found = set()
        for reply in self.session.liveliness().get(key_expr, timeout=timeout_s):
            if reply.ok is None:
                continue
            hit = topics.match(str(reply.ok.key_expr))
            if hit is not None and hit[0].name == "alive":
                found.add((hit[1]["service"], hit[1]["instance"]))
        return sorted(found)

    def _heartbeat_loop(self, period_s: float) -> None:
        while True:
            try:
                self.publish("health", Heartbeat(
                    service=self.service, instance=self.instance, pid=os.getpid(),
                    role=self.role, healthy=bool(self.healthy),
                    counters=self.heartbeat_counters(),
                    reason="" if self.healthy else str(self.unhealthy_reason)),
                    service=self.service, instance=self.instance)
            except Exception as e:
                if self._closed:
                    return
                self.drop("heartbeat_errors", None, "heartbeat", "heartbeat failed", e)
            if self._stop.wait(period_s):
                return

    # -- lifetime --------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop the heartbeat, end the subscriptions, withdraw the liveliness token and close
        the session (if the bus opened it). Safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs = list(self._subscriptions)
        self._stop.set()
        if self._heartbeat is not None and self._heartbeat is not threading.current_thread():
            self._heartbeat.join(timeout=5.0)
        for sub in subs:
            sub.close()
        try:
            if self._token is not None:
                self._token.undeclare()
        except zenoh.ZError:
            pass
        if self._owns_session:
            self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"Bus({self.source!r}, site={self.site!r}, {state})"


def _publishers(given: Mapping[str, Iterable[str]] | None) -> dict[str, tuple[str, ...]]:
    """Who may publish each topic: given, else $RAMPGUIDE_PUBLISHERS (JSON, set by the
    supervisor from the deploy file), else nobody is checked ({}). Topics not named are open."""
    if given is None:
        raw = os.environ.get(PUBLISHERS_ENV, "")
        if not raw:
            return {}
        try:
            given = json.loads(raw)
        except ValueError as e:
            raise ValueError(f"${PUBLISHERS_ENV} is not JSON: {e}") from None
        if not isinstance(given, dict):
            raise ValueError(f"${PUBLISHERS_ENV} must map topic names to lists of sources")
    out = {}
    for name, sources in given.items():
        if name not in topics.TOPICS:
            raise ValueError(f"publishers: unknown topic {name!r}")
        if isinstance(sources, str) or not all(isinstance(x, str) for x in sources):
            raise ValueError(f"publishers: {name} must be a list of 'service/instance' "
                             "patterns")
        out[name] = tuple(sources)
    return out


def _check_identity(service: str, instance: str, site: str, role: str) -> None:
    """Service, instance and site become key chunks: check them before anything is opened."""
    topics.key("health", site=site, service=service, instance=instance)
    if role not in ROLES:
        raise ValueError(f"role {role!r} is not one of {', '.join(repr(r) for r in ROLES)}")
