"""The one `rampguide` command and its subcommands."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from rampguide import config
from rampguide.config import ConfigError


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--site", type=Path, default=None,
                   help=f"site file (default {config.DEFAULT_SITE.relative_to(config.ROOT)})")
    p.add_argument("--params", type=Path, default=None,
                   help=f"parameter file (default "
                        f"{config.DEFAULT_PARAMS.relative_to(config.ROOT)})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key of the parameters, or of the site as site.KEY "
                        "(repeatable), e.g. --set guidance.mode=gap --set site.ramp.r2.length_m=50")


def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mainline-vph", type=float, help="mainline demand per lane, veh/h")
    p.add_argument("--ramp-vph", type=float, help="ramp demand, veh/h")
    p.add_argument("--mode", help="guidance mode: " + ", ".join(config.GUIDANCE_MODES))
    p.add_argument("--cooperative", action="store_true", default=None,
                   help="cooperative mainline (SUMO's cooperative behaviour)")
    p.add_argument("--penetration", type=float, help="share of equipped ramp vehicles, 0..1")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel SUMO processes (default: all cores)")
    p.add_argument("--backend", choices=("libsumo", "traci"), default="libsumo")


def _load(args: argparse.Namespace) -> config.Config:
    extra = []
    for flag, key in (("mainline_vph", "sim.mainline_vph"), ("ramp_vph", "sim.ramp_vph"),
                      ("mode", "guidance.mode"), ("penetration", "sim.penetration")):
        value = getattr(args, flag, None)
        if value is not None:
            extra.append(f"{key}={value}")
    if getattr(args, "cooperative", None):
        extra.append("sim.cooperative=true")
    return config.load(args.site, args.params, list(args.overrides) + extra)


def cmd_compare(args: argparse.Namespace) -> int:
    from sim.compare import format_summary, run_seeds, summarise, workers_default

    cfg = _load(args)
    if args.seeds < 1:
        raise ConfigError(f"--seeds {args.seeds}: must be at least 1")
    tasks = [("compare", cfg, seed) for seed in range(args.first_seed,
                                                       args.first_seed + args.seeds)]
    pairs, free = run_seeds(tasks, args.workers or workers_default(), backend=args.backend,
                            progress=not args.json and sys.stderr.isatty())
    summary = summarise(pairs, free)
    if args.json:
        print(json.dumps(_json_safe(summary), indent=2, sort_keys=True))
    else:
        print(format_summary(cfg, summary))
    return 0


def _json_safe(d: dict[str, Any]) -> dict[str, Any]:
    """The summary with every non-finite number (also inside a list, an interval) as None."""
    def safe(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, list | tuple):
            return [safe(x) for x in v]
        return v

    return {k: safe(v) for k, v in d.items()}


def cmd_sweep(args: argparse.Namespace) -> int:
    from sim.compare import fmt_pct, workers_default
    from sim.sweep import PRESETS, REFERENCE, Series, Sweep, run_sweep

    cfg = _load(args)
    if args.preset in PRESETS:
        sweep = PRESETS[args.preset]
    elif args.preset == "custom":
        if not args.axis or not args.values:
            raise ConfigError("sweep custom needs --axis KEY and --values V1,V2,...")
        sweep = Sweep("custom", f"Fuel saving by {args.axis}", args.axis, args.axis, (),
                      (Series(cfg.params["guidance.mode"], {}),), paper={})
    else:
        raise ConfigError(f"unknown sweep preset '{args.preset}'; presets: "
                          + ", ".join(PRESETS) + ", custom")
    if args.series:
        chosen = tuple(x for x in sweep.series if x.label in args.series)
        unknown = set(args.series) - {x.label for x in sweep.series}
        if unknown:
            raise ConfigError(f"sweep '{sweep.name}': no series {sorted(unknown)}; its series: "
                              + ", ".join(repr(x.label) for x in sweep.series))
        sweep = dataclasses.replace(sweep, series=chosen)
    values = None
    if args.values:
        try:
            values = [float(v) for v in args.values.split(",")]
        except ValueError:
            raise ConfigError(f"--values {args.values!r}: expected numbers separated by "
                              "commas") from None
    out = args.out or Path("out") / "sweeps" / sweep.name
    rows, kept = run_sweep(cfg, sweep, args.seeds, out, args.workers or workers_default(),
                           values, first_seed=args.first_seed)
    for r in rows:
        print(f"{r['series']:>18} {sweep.axis_key}={r['value']:<8g} fuel saving median "
              f"{100 * r['fuel_saving_median']:+6.1f}% (IQR {100 * r['fuel_saving_p25']:+.1f} "
              f".. {100 * r['fuel_saving_p75']:+.1f}), ramp recovery pooled "
              f"{fmt_pct(r['ramp_recovery_pooled'], 0)}, collisions guided "
              f"{r['collisions_guided']}")
    for k in kept:
        print(f"{k['series']:>18} {sweep.axis_key}={k['value']:<8g} keeps "
              f"{100 * k['kept_fleet_pooled']:.0f} % of the {REFERENCE} fleet saving (pooled), "
              f"{100 * k['kept_ramp_pooled']:.0f} % of the ramp vehicles'; per seed "
              f"{100 * k['kept_mean']:.0f} % (95 % interval {100 * k['kept_mean_lo']:.0f}-"
              f"{100 * k['kept_mean_hi']:.0f} %)")
    print(f"wrote {out}/runs.csv, summary.csv, fuel_saving.png, table.md")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from sim.calibrate import calibrate, markdown
    from sim.compare import workers_default

    cfg = _load(args)
    try:
        key_values = [float(v) for v in args.key_values.split(",")]
        ramp_values = [float(v) for v in args.ramp_values.split(",")]
    except ValueError:
        raise ConfigError("--key-values and --ramp-values take numbers separated by "
                          "commas") from None
    rows = calibrate(cfg, args.key, key_values, ramp_values, args.seeds,
                     args.workers or workers_default())
    text = markdown(rows, args.key, cfg.params["sim.mainline_vph"])
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from sim.demo import run_demo

    cfg = _load(args)
    return run_demo(cfg, seeds=args.seeds, out_dir=args.out, workers=args.workers,
                    closed_loop=not args.no_loop)


def cmd_site_check(args: argparse.Namespace) -> int:
    cfg = config.load(args.file, args.params, args.overrides)
    s = cfg.site
    print(f"site '{s.name}' from {args.file}: valid")
    print(f"  mainline: {s.mainline_lanes} lane(s), {s.mainline_speed_limit_mps * 3.6:g} km/h, "
          f"{s.upstream_length_m:g} m to the gore, {s.downstream_length_m:g} m after R3")
    print(f"  R1 {s.r1_length_m:g} m at {s.r1_speed_limit_mps * 3.6:g} km/h, radius "
          f"{s.r1_curve_radius_m:g} m; R2 {s.r2_length_m:g} m at "
          f"{s.r2_speed_limit_mps * 3.6:g} km/h; R3 {s.r3_length_m:g} m, ends at station "
          f"{s.r3_end_station_m:g} m")
    return 0


# Subcommands that are whole programs with options of their own: `rampguide NAME ...` runs
# MODULE.main(argv) with the rest of the command line.
PROGRAMS: dict[str, tuple[str, str]] = {
    "twin": ("sim.twin", "the SUMO digital twin on the bus"),
    "guidance": ("services.guidance.main", "the guidance service (--standby, --take-over)"),
    "rsu-gateway": ("services.rsu_gateway.main", "the RSU gateway service (--radio-bind, "
                                                 "--key-store)"),
    "obu": ("services.rsu_gateway.operator", "an OBU client and its driver display "
                                             "(--obu ID --key FILE --rsu HOST:PORT), or the "
                                             "operator's bind OBU VEHICLE / unbind OBU"),
    "keys": ("services.rsu_gateway.keys", "OBU keys: provision --obu ID --store DIR, show; "
             "bus: the bus's TLS certificates and access control across hosts"),
    "cameras": ("sim.cameras", "N twin camera sources publishing per-camera tracks"),
    "perception": ("services.perception.main", "one camera's detector and tracker (--source "
                                               "FILE|FOLDER|rtsp://...)"),
    "render": ("sim.render", "the synthetic roadside camera: render the twin with ground truth"),
    "calibrate-camera": ("services.perception.calibrate", "fit the site camera's homography "
                                                          "and report its reprojection error"),
    "denoise": ("services.denoise.main", "the fusion stage: per-camera tracks in, trajectories "
                                         "out"),
    "router": ("rampguide.router", "a Zenoh router, for deployments over several hosts"),
    "record": ("services.recorder.main", "the MCAP recorder"),
    "replay": ("services.recorder.replay", "publish MCAP logs into the bus"),
    "log": ("services.recorder.logtools", "MCAP logs: info FILE, salvage SRC DST"),
}


def cmd_validate(args: argparse.Namespace) -> int:
    from rampguide.supervisor import main_validate

    return main_validate(args.file, check_modules=args.check_modules)


def cmd_run(args: argparse.Namespace) -> int:
    from rampguide.supervisor import main_run

    return main_run(args.file, args.log_dir, check_modules=True, deployment=args.deployment)


def cmd_swap(args: argparse.Namespace) -> int:
    """Ask the primary instance of a service to hand over to a standby."""
    import time

    from rampguide import bus as busmod
    from schemas.messages import Control

    cfg = config.load(args.site, None, [])
    bus = busmod.Bus.open(busmod.zenoh_config(args), "operator", "swap", cfg.site.name,
                          heartbeat_period_s=None)
    try:
        # A new session needs a moment to meet the others: look again until the deadline.
        deadline = time.monotonic() + args.timeout_s
        alive = [i for _s, i in bus.alive(timeout_s=1.0, service=args.service)]
        while len(alive) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [i for _s, i in bus.alive(timeout_s=0.5, service=args.service)]
        if len(alive) < 2:
            print(f"rampguide: error: swap {args.service}: {len(alive)} instance(s) alive "
                  f"({', '.join(alive) or 'none'}); a swap needs a primary and a standby",
                  file=sys.stderr)
            return 2
        handover: list[Control] = []
        bus.subscribe("control", lambda m, _k: handover.append(m) if m.command == "handover"
                      else None, service=args.service)
        deadline = time.monotonic() + args.timeout_s
        while not handover and time.monotonic() < deadline:
            # Repeated until the primary answers: the request may leave before every route
            # is in place; the primary ignores repeats once it has announced the handover.
            bus.publish("control", Control(service=args.service, command="swap",
                                           to_instance=args.to or ""), service=args.service)
            time.sleep(0.25)
        if not handover:
            print(f"rampguide: error: swap {args.service}: no primary answered within "
                  f"{args.timeout_s:g} s (instances alive: {', '.join(alive)})", file=sys.stderr)
            return 2
        h = handover[0]
        print(f"asked {args.service} to hand over: {h.from_instance} hands over to "
              f"{h.to_instance} at cycle {h.at_cycle} (instances alive: {', '.join(alive)})")
    finally:
        bus.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rampguide",
        description="Roadside speed guidance for on-ramp merging (Ji et al.) and its evaluation.",
        epilog="programs with options of their own (rampguide NAME --help): "
               + "; ".join(f"{n}: {d}" for n, (_, d) in PROGRAMS.items())
               + "; eval denoise: the denoising modes on synthetic and real trajectories"
               + "; eval tracking: the camera pipeline against rendered ground truth"
               + "; eval footage: the camera pipeline on the real highway videos"
               + "; eval site-folds: a site fine-tune cross-fitted on its clip's count lines"
               + "; train perception: train the detector and embedding networks"
               + "; train site: fine-tune the detector on a site's own unlabelled video"
               + "; sim camera: guidance fed from the rendered camera against ground truth")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="the closed loop on this machine (deploy/dataflow.toml) "
                                       "and a baseline-against-guided comparison over a few "
                                       "seeds: prints summaries and writes plots")
    _config_args(demo)
    demo.add_argument("--seeds", type=int, default=20)
    demo.add_argument("--out", type=Path, default=Path("out") / "demo")
    demo.add_argument("--workers", type=int, default=None)
    demo.add_argument("--no-loop", action="store_true",
                      help="skip the closed loop over the bus (part 1)")
    demo.set_defaults(func=cmd_demo)

    sim = sub.add_parser("sim", help="SUMO evaluation").add_subparsers(dest="sim_command",
                                                                       required=True)
    cmp_ = sim.add_parser("compare", help="baseline against guided over K seeds, one setting")
    _config_args(cmp_)
    _sim_args(cmp_)
    cmp_.add_argument("--seeds", type=int, default=10)
    cmp_.add_argument("--first-seed", type=int, default=1)
    cmp_.add_argument("--json", action="store_true", help="print one JSON object")
    cmp_.set_defaults(func=cmd_compare)

    sw = sim.add_parser("sweep", help="a preset (fig9, fig10, r3, start-speed, penetration, "
                                      "modes) or custom sweep, resumable")
    sw.add_argument("preset")
    _config_args(sw)
    _sim_args(sw)
    sw.add_argument("--seeds", type=int, default=100)
    sw.add_argument("--first-seed", type=int, default=1)
    sw.add_argument("--values", help="comma-separated values of the swept key")
    sw.add_argument("--axis", help="with preset custom: the key to sweep")
    sw.add_argument("--series", action="append", default=[], metavar="LABEL",
                    help="run only this series of the preset (repeatable)")
    sw.add_argument("--out", type=Path, default=None, help="output folder "
                                                           "(default out/sweeps/PRESET)")
    sw.set_defaults(func=cmd_sweep)

    cal = sim.add_parser("calibrate", help="baseline only: where the unguided ramp congests")
    _config_args(cal)
    _sim_args(cal)
    cal.add_argument("--key", default="sim.ramp.lc_assertive")
    cal.add_argument("--key-values", default="1,2,3,4")
    cal.add_argument("--ramp-values", default="100,200,300,400,500,600,800")
    cal.add_argument("--seeds", type=int, default=5)
    cal.add_argument("--out", type=Path, default=None, help="also write the table here")
    cal.set_defaults(func=cmd_calibrate)

    val = sub.add_parser("validate", help="check a deploy file against the topic registry")
    val.add_argument("file", type=Path)
    val.add_argument("--check-modules", action="store_true",
                     help="also check that every process's module exists")
    val.set_defaults(func=cmd_validate)

    run = sub.add_parser("run", help="start and supervise the processes of a deploy file")
    run.add_argument("file", type=Path, nargs="?", default=config.ROOT / "deploy" /
                     "dataflow.toml")
    run.add_argument("--log-dir", type=Path, default=None)
    run.add_argument("--deployment", default=None, metavar="NAME",
                     help="run it as this deployment (default: the file's `deployment`, else "
                          "its name); deployments on one bus never hear each other")
    run.set_defaults(func=cmd_run)

    from rampguide import bus as busmod

    swap = sub.add_parser("swap", help="hot-swap: ask a service's primary to hand over")
    swap.add_argument("service", choices=("guidance",))
    swap.add_argument("--to", default=None, help="the standby instance to hand over to")
    swap.add_argument("--timeout-s", type=float, default=10.0,
                      help="how long to wait for the primary's answer")
    swap.add_argument("--site", type=Path, default=None)
    busmod.add_zenoh_args(swap)
    swap.set_defaults(func=cmd_swap)

    site = sub.add_parser("site", help="site files").add_subparsers(dest="site_command",
                                                                    required=True)
    chk = site.add_parser("check", help="validate a site file and print what it describes")
    chk.add_argument("file", type=Path)
    chk.add_argument("--params", type=Path, default=None)
    chk.add_argument("--set", dest="overrides", action="append", default=[])
    chk.set_defaults(func=cmd_site_check)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The rampguide command. Output into a pipe that closes early (`rampguide ... | head`)
    ends the command quietly: the reader has what it wanted."""
    try:
        code = _main(argv)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        # Nothing more can be written; keep the interpreter's final flush from failing too.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:2] == ["eval", "denoise"]:
        from services.denoise import evaluate

        return int(evaluate.main(argv[2:]) or 0)
    if argv[:2] == ["eval", "tracking"]:
        from services.perception import evaluate as tracking

        return int(tracking.main(argv[2:]) or 0)
    if argv[:2] == ["eval", "footage"]:
        from services.perception import footage

        return int(footage.main(argv[2:]) or 0)
    if argv[:2] == ["eval", "site-folds"]:
        from services.perception import sitefolds

        return int(sitefolds.main(argv[2:]) or 0)
    if argv[:2] == ["sim", "camera"]:
        from sim import camera_arm

        return int(camera_arm.main(argv[2:]) or 0)
    if argv[:2] == ["train", "site"]:
        from services.perception import finetune

        return int(finetune.main(argv[2:]) or 0)
    if argv[:2] == ["train", "perception"]:
        from services.perception import train

        return int(train.main(argv[2:]) or 0)
    if argv and argv[0] in PROGRAMS:
        import importlib

        module = importlib.import_module(PROGRAMS[argv[0]][0])
        return int(module.main(argv[1:]) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as err:
        print(f"rampguide: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rampguide: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
