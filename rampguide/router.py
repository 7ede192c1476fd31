"""A Zenoh router for deployments that span more than one machine.

On one machine the services need no router: they meet over the loopback rendezvous of
rampguide/bus.py. Across machines (cameras with their own perception boxes, a guidance host and
an RSU on a site network), or for client-mode processes, which listen on nothing and need a
fixed point to connect to, a router is that point: it routes between the hosts, so no host has
to know the others' addresses. This one is the Python binding in router mode, the same Rust
router as Zenoh's zenohd, so that it comes with the project's own dependency and runs as one more
process of a deploy file instead of a separate binary to install and keep in step.

Loopback by default: it listens on tcp/127.0.0.1:7447 (Zenoh's usual port, apart from the
rendezvous port 7450 so the two never meet by accident) with multicast scouting off, so starting
it exposes nothing. To open it to a site network, listen on the interface of that network and
point the other hosts at it::

    python -m rampguide.router --listen tcp/10.0.0.1:7447             # on the router host
    python -m services.guidance.main --mode client --connect tcp/10.0.0.1:7447   # elsewhere

(or, in a deploy file, `[defaults.zenoh] mode = "client"`, `connect = ["tcp/10.0.0.1:7447"]`).
`tcp/0.0.0.0:7447` listens on every interface, which is rarely what a roadside cabinet with an
uplink wants. Zenoh here is neither authenticated nor encrypted: on a network that is not the
site's own, give --zenoh-config a file with TLS or QUIC endpoints and access control. --connect
links this router to others (one per site, joined to a central one, for instance).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from collections.abc import Sequence

import zenoh

__all__ = ["DEFAULT_LISTEN", "main", "router_config", "serve"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
POLL_S = 0.1

log = logging.getLogger("rampguide.router")


def _insert(cfg: zenoh.Config, path: str, value: object) -> None:
    try:
        cfg.insert_json5(path, json.dumps(value))
    except zenoh.ZError as err:
        raise ValueError(f"zenoh configuration: {path} = {value!r} is not valid: {err}") from err


def router_config(listen: Sequence[str] = (DEFAULT_LISTEN,), connect: Sequence[str] = (), *,
                  config_file: str | None = None) -> zenoh.Config:
    """Router mode on these endpoints. With a file, the file is the base (its scouting and
    security settings stand) and only the endpoints given here replace its own."""
    for e in (*listen, *connect):
        if "/" not in e:
            raise ValueError(f"endpoint {e!r} is not of the form <protocol>/<address>, e.g. "
                             f"{DEFAULT_LISTEN}")
    if config_file:
        try:
            cfg = zenoh.Config.from_file(config_file)
        except zenoh.ZError as err:
            raise ValueError(f"zenoh configuration file {config_file}: {err}") from err
    else:
        cfg = zenoh.Config()
        _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "mode", "router")
    if listen:
        _insert(cfg, "listen/endpoints", list(listen))
    if connect:
        _insert(cfg, "connect/endpoints", list(connect))
    return cfg


def serve(config: zenoh.Config, stop: threading.Event | None = None) -> None:
    """Run the router until stop is set or, in the main thread, SIGINT or SIGTERM arrives."""
    stop = stop or threading.Event()
    signalled = False

    def on_signal(signum: int, _frame: object) -> None:
        nonlocal signalled
        signalled = True  # only a flag: Event.set() here could deadlock the waiting thread

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        session = zenoh.open(config)
        try:
            listen = json.loads(config.get_json("listen/endpoints"))
            log.info("zenoh router %s listening on %s", session.info.zid(),
                     ", ".join(listen) if isinstance(listen, list) else listen)
            while not signalled and not stop.wait(POLL_S):
                pass
            log.info("zenoh router %s stopping", session.info.zid())
        finally:
            session.close()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rampguide.router",
                                 description="A Zenoh router (loopback only by default).")
    ap.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN})")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="another router to link to (repeatable)")
    ap.add_argument("--zenoh-config", default=None, metavar="FILE",
                    help="Zenoh JSON5 configuration file as the base")
    args = ap.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
    listen = args.listen or ([] if args.zenoh_config else [DEFAULT_LISTEN])
    try:
        serve(router_config(listen, args.connect, config_file=args.zenoh_config))
    except (ValueError, zenoh.ZError) as err:
        log.error("%s", err)
        return 2 if isinstance(err, ValueError) else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
