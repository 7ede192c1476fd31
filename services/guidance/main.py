"""Guidance service: GuidanceNode on the bus, with hot-swap between a primary and standbys.

Every instance subscribes to the trajectories and computes every cycle (node.py numbers cycles
by message time, so all instances agree on them); only the primary publishes.

Failover. A standby watches the primary's liveliness token and its Guidance messages. It takes
over when the token disappears (a killed process: its session's connection closes at once) or
when the primary has published nothing for `takeover_after_s` while trajectories keep arriving
(a hung process keeps its token, so the token alone proves nothing). On taking over it publishes
the cycle it has computed if the primary has not. If several standbys run, the one with the
lowest instance name takes over. A primary that sees another instance publish a newer cycle
than its own (it was hung and came back) steps down to standby: never two advising at once.

Planned swap (`rampguide swap guidance`, or a new instance started with --take-over). The
primary, asked by a 'swap' control message, announces 'handover at cycle h' (h = its current
cycle + 2) to one standby and does not publish from cycle h on; that standby publishes from
cycle h on. No cycle is missed and none is published twice.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import logging
import threading
import time

import zenoh

from rampguide import bus as busmod
from rampguide import config, service
from schemas import topics
from schemas.messages import Control, Guidance, Trajectories
from services.guidance.node import GuidanceNode

log = logging.getLogger("rampguide.guidance")
SERVICE = "guidance"


class GuidanceService:
    def __init__(self, cfg: config.Config, bus: busmod.Bus, *, standby: bool = False,
                 takeover_after_s: float | None = None, take_over: bool = False) -> None:
        self.node = GuidanceNode(cfg)
        self.bus = bus
        self.me = bus.instance
        self.lock = threading.RLock()
        self.role = "standby" if standby or take_over else "primary"
        bus.role = self.role
        cycle_s = self.node.params.cycle_s
        self.takeover_after_s = takeover_after_s or 1.5 * cycle_s
        self.want_take_over = take_over
        self.handover_at: int | None = None
        self.takeover_at: int | None = None
        self.primary: str | None = None            # instance seen publishing
        self.primary_last_cycle = -1
        self.primary_last_mono = time.monotonic()
        self.published_cycle = -1
        self.pending: Guidance | None = None       # standby: computed, not published
        self.last_input_mono: float | None = None  # trajectories last accepted
        self.last_seen_mono: float | None = None   # trajectories last received
        self.ignored_peer_cycles = 0
        self.alive: set[str] = set()
        self.stop = threading.Event()
        self.tick_s = min(0.1, cycle_s / 4)
        self.started_mono = time.monotonic()
        self.startup_grace_s = max(2.0, 3 * cycle_s)
        self.last_tick = time.monotonic()
        self.subs = [
            bus.subscribe("trajectories", self.on_trajectories),
            bus.subscribe("guidance", self.on_guidance),
            bus.subscribe("control", self.on_control, service=SERVICE),
        ]
        self._alive_sub = bus.session.liveliness().declare_subscriber(
            topics.wildcard("alive", site=bus.site, service=SERVICE), self.on_alive,
            history=True)
        self.watchdog = threading.Thread(target=self._watch, name="guidance-watchdog",
                                         daemon=True)
        self.watchdog.start()
        bus.add_counters(self.counters)
        log.info("guidance %s started as %s", self.me, self.role)

    # -- bus callbacks -----------------------------------------------------------------------

    def on_alive(self, sample: zenoh.Sample) -> None:
        hit = topics.match(str(sample.key_expr))
        if hit is None:
            return
        instance = hit[1]["instance"]
        allowed = self.bus.publishers.get("guidance")
        if allowed is not None and not any(fnmatch.fnmatchcase(f"{SERVICE}/{instance}", p)
                                           for p in allowed):
            return  # an instance the deployment does not name is no peer to defer to
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(instance)
            else:
                self.alive.discard(instance)
                if instance == self.primary and self.role == "standby":
                    log.warning("primary %s is gone (liveliness token dropped)", instance)
                    self._maybe_promote("primary gone")

    def on_trajectories(self, msg: Trajectories, key: str) -> None:
        with self.lock:
            now_mono = time.monotonic()
            self.last_seen_mono = now_mono
            before = self.node.counters.future
            resyncs = self.node.counters.resyncs
            g = self.node.on_trajectories(msg, now_ns=time.time_ns(),
                                          mono_ns=time.monotonic_ns())
            if self.node.counters.resyncs != resyncs:
                # A new run of the stream: cycle numbers start afresh here too.
                log.warning("trajectories from %s re-synchronised at t_ns %d (a restarted "
                            "producer or a new run): cycles start afresh", msg.source, msg.t_ns)
                self.published_cycle = -1
                self.primary_last_cycle = -1
                self.pending = None
            if self.node.last_dropped is not None:
                if self.node.counters.future != before:
                    last = self.node.last_input_ns
                    self.bus.drop("future", "trajectories", key, "dropped trajectories",
                                  ValueError(f"from {msg.source}: t_ns {msg.t_ns} is beyond the "
                                             f"input bound (newest accepted {last}; "
                                             "input.max_step_s, input.clock)"))
                return
            self.last_input_mono = now_mono
            if g is None:
                return
            self._cycle(g)
            if self.want_take_over and self.role == "standby" and self.takeover_at is None:
                # Asked again every cycle until the handover is announced: the primary may not
                # have seen this instance's liveliness yet, or the request may be lost.
                self.bus.publish("control", Control(service=SERVICE, command="swap",
                                                    to_instance=self.me), service=SERVICE)

    def _cycle(self, g: Guidance) -> None:
        if self.role == "primary":
            if self.handover_at is not None and g.cycle >= self.handover_at:
                log.info("handed over at cycle %d: now standby", g.cycle)
                self.role = self.bus.role = "standby"
                self.handover_at = None
                self.pending = g
                return
            self._publish(g)
        else:
            if self.takeover_at is not None and g.cycle >= self.takeover_at:
                log.info("taking over at cycle %d as announced", g.cycle)
                self.role = self.bus.role = "primary"
                self.takeover_at = None
                self._publish(g)
            else:
                self.pending = g

    def _publish(self, g: Guidance) -> None:
        if g.cycle <= self.published_cycle:
            return
        if time.monotonic() - self.last_tick > 10 * self.tick_s + 0.5:
            # The watchdog has not run for a long time: this process was stopped (SIGSTOP, a
            # VM pause) and another instance has probably taken over. Step down and let the
            # failover rules decide again, rather than advise beside it.
            log.warning("process was suspended for %.1f s: stepping down to standby",
                        time.monotonic() - self.last_tick)
            self.role = self.bus.role = "standby"
            self.pending = g
            self.primary_last_mono = time.monotonic()
            return
        self.bus.publish("guidance", g)
        self.published_cycle = g.cycle
        self.pending = None

    def on_guidance(self, msg: Guidance, key: str) -> None:
        instance = msg.source.split("/", 1)[-1]
        if instance == self.me:
            return
        with self.lock:
            why = self._implausible(msg)
            if why:
                self.ignored_peer_cycles += 1
                self.bus.drop("ignored_peer_cycles", "guidance", key, "ignored a peer's cycle",
                              ValueError(f"from {msg.source}: {why}"))
                return
            self.primary = instance
            self.primary_last_mono = time.monotonic()
            self.primary_last_cycle = max(self.primary_last_cycle, msg.cycle)
            if self.pending is not None and self.pending.cycle <= msg.cycle:
                self.pending = None
            # Step down for a newer cycle, or for the same cycle from a lower instance name (two
            # instances that both started as primary settle on one, deterministically).
            if self.role == "primary" and self.handover_at is None and (
                    msg.cycle > self.published_cycle
                    or (msg.cycle == self.published_cycle and instance < self.me)):
                log.warning("instance %s publishes cycle %d: stepping down to standby",
                            instance, msg.cycle)
                self.role = self.bus.role = "standby"

    def _implausible(self, msg: Guidance) -> str:
        """Why a peer's cycle cannot be one this instance would compute ('' if it can): a cycle
        that does not match its time, or a time beyond this instance's input gate (the newest
        trajectories it accepted plus input.max_step_s): a forged or corrupt cycle must not make
        the primary step down."""
        if self.node.cycle_of(msg.t_ns) != msg.cycle:
            return f"cycle {msg.cycle} is not that of its time t_ns {msg.t_ns}"
        last = self.node.last_input_ns
        # A stale cycle's time runs on with the silence: only a cycle from input is bounded.
        if not msg.inputs_stale and last is not None \
                and msg.t_ns > last + self.node.gate.max_step_ns:
            return (f"t_ns {msg.t_ns} is {(msg.t_ns - last) / 1e9:.0f} s past the newest "
                    "trajectories here")
        return ""

    def counters(self) -> dict[str, int]:
        out = {f"guidance.{k}": v for k, v in dataclasses.asdict(self.node.counters).items()}
        out["guidance.ignored_peer_cycles"] = self.ignored_peer_cycles
        return out

    def on_control(self, msg: Control, _key: str) -> None:
        with self.lock:
            if msg.command == "swap" and self.role == "primary" and self.handover_at is None:
                others = sorted(self.alive - {self.me})
                # A named requester is alive (it just spoke) even if its token is not seen yet.
                to = msg.to_instance if msg.to_instance and msg.to_instance != self.me else (
                    others[0] if others else "")
                if not to:
                    log.warning("swap requested but no standby is alive: staying primary")
                    return
                at = (self.node.last_cycle or 0) + 2
                self.handover_at = at
                self.bus.publish("control", Control(service=SERVICE, command="handover",
                                                    from_instance=self.me, to_instance=to,
                                                    at_cycle=at), service=SERVICE)
                log.info("handing over to %s at cycle %d", to, at)
            elif msg.command == "handover" and msg.to_instance == self.me \
                    and self.role == "standby":
                self.want_take_over = False
                self.primary = msg.from_instance
                if self.pending is not None and self.pending.cycle >= msg.at_cycle:
                    # The announcement came late: the handover cycle is already computed.
                    log.info("taking over from %s at cycle %d (announced late)",
                             msg.from_instance, self.pending.cycle)
                    self.role = self.bus.role = "primary"
                    self._publish(self.pending)
                else:
                    self.takeover_at = msg.at_cycle
                    log.info("will take over from %s at cycle %d", msg.from_instance,
                             msg.at_cycle)

    # -- failover ----------------------------------------------------------------------------

    def _maybe_promote(self, why: str) -> None:
        candidates = sorted((self.alive | {self.me}) - ({self.primary} if self.primary else set()))
        if candidates and candidates[0] != self.me:
            return  # another standby comes first
        log.warning("taking over as primary: %s", why)
        self.role = self.bus.role = "primary"
        self.primary = None
        if self.pending is not None and self.pending.cycle > self.primary_last_cycle:
            self._publish(self.pending)

    def _watch(self) -> None:
        while not self.stop.wait(self.tick_s):
            with self.lock:
                now = time.monotonic()
                suspended = now - self.last_tick > 10 * self.tick_s + 0.5
                self.last_tick = now
                if suspended and self.role == "primary":
                    log.warning("process was suspended: stepping down to standby")
                    self.role = self.bus.role = "standby"
                    self.primary_last_mono = now
                    continue
                fresh = (self.last_input_mono is not None
                         and now - self.last_input_mono < 2 * self.node.params.cycle_s)
                # With no primary seen yet, wait out a start-up grace first: the primary may
                # simply not have been heard from yet.
                grace_ok = (self.primary is not None
                            or now - self.started_mono > self.startup_grace_s)
                if self.role == "standby" and fresh and self.takeover_at is None and grace_ok \
                        and now - self.primary_last_mono > self.takeover_after_s:
                    self._maybe_promote(f"no guidance from {self.primary or 'any instance'} "
                                        f"for {now - self.primary_last_mono:.1f} s")
                if self.role == "primary" and self.last_input_mono is not None \
                        and self.node.last_input_ns is not None:
                    silent_ns = int((now - self.last_input_mono) * 1e9)
                    g = self.node.stale(self.node.last_input_ns + silent_ns)
                    if g is not None:
                        log.warning("no trajectories for %.1f s: withdrawing advice",
                                    silent_ns / 1e9)
                        self._publish(g)
                seen = (self.last_seen_mono is not None
                        and now - self.last_seen_mono < 2 * self.node.params.cycle_s)
                if seen and not fresh:
                    src, t_ns = self.node.last_dropped or ("", 0)
                    self.bus.unhealthy_reason = (
                        f"dropping all trajectories: the last from {src or 'its source'} at "
                        f"t_ns {t_ns} is outside the input bound")
                else:
                    self.bus.unhealthy_reason = "no trajectories for two cycles"
                self.bus.healthy = fresh or self.last_seen_mono is None

    def close(self) -> None:
        self.stop.set()
        for s in self.subs:
            s.close()
        try:
            self._alive_sub.undeclare()
        except zenoh.ZError:
            pass


def main(argv: list[str] | None = None) -> int:
    ap = service.parser("rampguide guidance", __doc__.splitlines()[0], instance="a")
    ap.add_argument("--standby", action="store_true", help="start as a standby")
    ap.add_argument("--take-over", action="store_true",
                    help="start as a standby and ask the primary to hand over (a new version)")
    ap.add_argument("--takeover-after-s", type=float, default=None,
                    help="a standby takes over after this long without guidance from the "
                         "primary (default 1.5 cycles)")
    args = service.parse(ap, argv)
    started = service.start(args, log)
    if started is None:
        return 2
    cfg, stop = started
    bus = service.open_bus(args, SERVICE, cfg, heartbeat_period_s=0.25, announce=False)
    svc = GuidanceService(cfg, bus, standby=args.standby, takeover_after_s=args.takeover_after_s,
                          take_over=args.take_over)
    bus.announce()  # alive once subscribed
    try:
        while not stop.wait(0.5):
            pass
    finally:
        svc.close()
        bus.close()
        c = svc.node.counters
        log.info("guidance %s stopped: %d cycles, %d stale, %d rejected, %d out of order",
                 args.instance, c.cycles, c.stale_cycles, c.rejected_inputs, c.out_of_order)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
