"""`rampguide demo`: a quick baseline-against-guided comparison on the default site."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rampguide.config import Config
from sim.compare import format_summary, run_seeds, summarise, workers_default
from sim.network import EDGE_MAIN_DOWN, EDGE_MAIN_UP, EDGE_MERGE, EDGE_R1, EDGE_R2
from sim.runner import run_arm


def station(cfg: Config, road: str, pos: float) -> float | None:
    """Road coordinate (m from the gore) of a SUMO position."""
    s = cfg.site
    if road in (EDGE_MERGE,):
        return pos
    if road == EDGE_MAIN_DOWN:
        return s.r3_length_m + pos
    if road == EDGE_MAIN_UP:
        return pos - s.upstream_length_m
    if road == EDGE_R2:
        return pos - s.r2_length_m
    if road == EDGE_R1:
        return pos - s.r2_length_m - s.r1_length_m
    return None


def run_demo(cfg: Config, seeds: int, out_dir: Path, workers: int | None,
             closed_loop: bool = True) -> int:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.toml").write_text(cfg.to_toml())
    if closed_loop:
        from sim.demo_loop import report_closed_loop, run_closed_loop

        res = run_closed_loop(out_dir)
        if res is None:
            return 1
        report_closed_loop(res, config_for_loop())
    print(f"Part 2: {seeds} seeds of baseline against guided merging in SUMO, in-process "
          f"(writes {out_dir}/)", flush=True)
    tasks = [("demo", cfg, seed) for seed in range(1, seeds + 1)]
    pairs, free = run_seeds(tasks, workers or workers_default())
    summary = summarise(pairs, free)
    print(format_summary(cfg, summary))
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    traces = {}
    for guided in (False, True):
        tr: dict[str, list[tuple[Any, ...]]] = {}
        run_arm(cfg, 1, guided, trace=tr)
        traces[guided] = tr
    path = out_dir / "demo.png"
    _plot(cfg, pairs, free, traces, path)
    print(f"\nplot: {path}  (left: fuel per vehicle by seed, baseline, guided and free flow; "
          "right: speed of ramp vehicles against distance to the gore, seed 1)")
    return 0


def config_for_loop() -> Config:
    """The configuration the deploy file's processes run with: the default files."""
    from rampguide import config as cfgmod

    return cfgmod.load()


def _plot(cfg: Config, pairs: list[tuple[dict[str, Any], dict[str, Any]]],
          free: list[dict[str, Any]], traces: dict[bool, dict[str, list[tuple[Any, ...]]]],
          path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4.4), dpi=100)
    seeds = [b["seed"] for b, _ in pairs]
    w = 0.27
    for k, (label, rows) in enumerate((("baseline", [b for b, _ in pairs]),
                                       ("guided", [g for _, g in pairs]),
                                       ("free flow", free))):
        ax1.bar([s + (k - 1) * w for s in seeds], [r["fuel_g"] / r["set_size"] for r in rows],
                w, label=label)
    ax1.set_xlabel("seed")
    ax1.set_ylabel("fuel per vehicle of the set (g)")
    ax1.set_title("fleet fuel, the same vehicles in both arms and in free flow", fontsize=9)
    ax1.legend(fontsize=8)
    w0 = cfg.params["sim.warmup_s"]
    w1 = w0 + cfg.params["sim.window_s"]
    for ax, guided in ((ax2, False), (ax3, True)):
        for vid, rows in traces[guided].items():
            if not vid.startswith("r."):
                continue
            pts = [(station(cfg, road, pos), v * 3.6) for t, road, pos, v, _ in rows
                   if w0 <= t < w1]
            pts = [(x, v) for x, v in pts if x is not None and x < cfg.site.r3_length_m + 100]
            if pts:
                ax.plot([x for x, _ in pts], [v for _, v in pts], lw=0.7, alpha=0.6)
        for x, name in ((-cfg.site.r2_length_m, "R2"), (0.0, "gore"),
                        (cfg.site.r3_length_m, "R3 end")):
            ax.axvline(x, color="k", lw=0.6, ls="--")
            ax.text(x, 2, name, fontsize=7)
        ax.set_ylim(0, cfg.site.mainline_speed_limit_mps * 3.6 * 1.15)
        ax.set_xlabel("distance from the gore (m)")
        ax.set_ylabel("speed (km/h)")
        ax.set_title(f"ramp vehicles, {'guided' if guided else 'baseline'} (seed 1)",
                     fontsize=9)
    fig.suptitle(f"rampguide demo: mainline {cfg.params['sim.mainline_vph']:g} veh/h/lane, ramp "
                 f"{cfg.params['sim.ramp_vph']:g} veh/h, mode {cfg.params['guidance.mode']}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
