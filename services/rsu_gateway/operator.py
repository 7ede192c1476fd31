"""`rampguide obu`: the OBU display, and the operator's binding commands to the RSU gateway.

    rampguide obu --obu ID --key FILE --rsu HOST:PORT [--once | --seconds N]
    rampguide obu show ...                       the same (services/rsu_gateway/obu.py)
    rampguide obu bind OBU VEHICLE [--site FILE] [zenoh options]
    rampguide obu unbind OBU [--site FILE] [zenoh options]

bind pins an OBU to a perceived vehicle (a vehicle id of the `trajectories` topic) until it is
unbound, the OBU leaves or the track disappears; unbind removes a binding and keeps that pair
from being made again automatically while the track lives. The command is a `control` message
to the gateway, repeated until the gateway answers (its answer says what it did); exit 0 when
done, 1 when the gateway refused (the OBU is not in range, no such vehicle ...), 2 when no
gateway answered.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main"]


def _command(argv: Sequence[str]) -> int:
    from rampguide import bus as busmod
    from rampguide import config
    from schemas.messages import Control

    ap = argparse.ArgumentParser(prog="rampguide obu",
                                 description="bind or unbind an OBU at the RSU gateway")
    sub = ap.add_subparsers(dest="command", required=True)
    b = sub.add_parser("bind", help="pin an OBU to a perceived vehicle")
    b.add_argument("obu")
    b.add_argument("vehicle")
    u = sub.add_parser("unbind", help="remove an OBU's binding (and keep it from coming back)")
    u.add_argument("obu")
    for p in (b, u):
        p.add_argument("--site", type=Path, default=None, help="site file (default: the "
                                                                "default site)")
        p.add_argument("--timeout-s", type=float, default=10.0,
                       help="how long to wait for the gateway's answer")
        busmod.add_zenoh_args(p)
    args = ap.parse_args(argv)
    try:
        cfg = config.load(args.site, None, [])
    except config.ConfigError as e:
        print(f"rampguide: error: {e}", file=sys.stderr)
        return 2
    me = f"obu-cli-{os.getpid()}"
    vehicle = getattr(args, "vehicle", "")
    bus = busmod.Bus.open(busmod.zenoh_config(args), "operator", me, cfg.site.name,
                          heartbeat_period_s=None)
    answers: list[Control] = []
    heard = threading.Event()

    def on_control(msg: Control, _key: str) -> None:
        if msg.command == "binding" and msg.to_instance == me:
            answers.append(msg)
            heard.set()

    try:
        bus.subscribe("control", on_control, service="rsu_gateway")
        deadline = time.monotonic() + args.timeout_s
        request = Control(service="rsu_gateway", command=args.command, from_instance=me,
                          obu_id=args.obu, vehicle_id=vehicle)
        while not heard.is_set() and time.monotonic() < deadline:
            # repeated until answered: the first may leave before the routes to the gateway are
            # in place; the gateway answers a repeat with its first answer
            bus.publish("control", request, service="rsu_gateway")
            heard.wait(0.25)
        if not answers:
            alive = [i for _s, i in bus.alive(timeout_s=0.5, service="rsu_gateway")]
            print(f"rampguide: error: obu {args.command}: no RSU gateway answered within "
                  f"{args.timeout_s:g} s (gateway instances alive: {', '.join(alive) or 'none'})",
                  file=sys.stderr)
            return 2
        a = answers[0]
        print(f"gateway {a.from_instance}: {a.detail}")
        return 0 if a.ok else 1
    finally:
        bus.close()


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("bind", "unbind"):
        return _command(argv)
    from services.rsu_gateway import obu

    if argv and argv[0] == "show":
        argv = argv[1:]
    return obu.main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
