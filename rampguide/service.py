"""What every service process of the live system shares: its common options, logging, the
validated configuration, the stop signal, and waiting for the services it needs.

Each service's main.py stays a thin shell: build the parser here, add its own options, then
`start()`; everything it does after that is its own.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from pathlib import Path

from rampguide import bus as busmod
from rampguide import config


def parser(prog: str, description: str, instance: str = "1") -> argparse.ArgumentParser:
    """--site, --params, --set and --instance; the Zenoh options are added by start()."""
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--site", type=Path, default=None, help="site file (default: the default "
                                                             "site)")
    ap.add_argument("--params", type=Path, default=None, help="parameter file")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="override one key (repeatable)")
    ap.add_argument("--instance", default=instance, help=f"instance name (default {instance})")
    return ap


def parse(ap: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    busmod.add_zenoh_args(ap)
    return ap.parse_args(argv)


def start(args: argparse.Namespace, log: logging.Logger
          ) -> tuple[config.Config, threading.Event] | None:
    """Logging, configuration and a stop event set by SIGINT/SIGTERM; None (after logging why)
    when the configuration does not validate."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        cfg = config.load(args.site, args.params, args.overrides)
    except config.ConfigError as err:
        log.error("%s", err)
        return None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return cfg, stop


def open_bus(args: argparse.Namespace, service: str, cfg: config.Config,
             **kw: object) -> busmod.Bus:
    return busmod.Bus.open(busmod.zenoh_config(args), service, args.instance, cfg.site.name,
                           **kw)  # type: ignore[arg-type]


def add_wait_for(ap: argparse.ArgumentParser, example: str) -> None:
    ap.add_argument("--wait-for", default="",
                    help="comma-separated services whose instances must be alive before "
                         f"starting (e.g. {example})")
    ap.add_argument("--wait-for-s", type=float, default=30.0,
                    help="how long to wait for them at most (s)")


def wait_for(bus: busmod.Bus, services: str, timeout_s: float, stop: threading.Event,
             log: logging.Logger) -> bool:
    """Until an instance of each named service is alive (liveliness), stop is set, or the
    timeout passes (logged; the caller starts anyway)."""
    wanted = {w.strip() for w in services.split(",") if w.strip()}
    deadline = time.monotonic() + timeout_s
    while wanted and not stop.is_set():
        missing = wanted - {svc for svc, _ in bus.alive(timeout_s=0.5)}
        if not missing:
            return True
        if time.monotonic() > deadline:
            log.error("services not alive after %.0f s: %s; starting anyway", timeout_s,
                      ", ".join(sorted(missing)))
            return False
        time.sleep(0.2)
    return True
