"""Sweeps: the paper's figures as named presets, any config key as an axis, resumable.

A sweep is a list of series (e.g. non-cooperative / cooperative) times a list of values of one
swept key, each point run over N seeds. Every finished pair is appended to runs.jsonl in the
output folder at once, with its seed's free flow (sim/freeflow.py), so a re-run skips what is
done (a line without the free flow counts as not done); summaries take each seed's free flow
as measured now, from its cache. Outputs: runs.csv (one row per arm and
seed), summary.csv (one row per point; an interval [lo, hi] as two columns _lo and _hi),
fuel_saving.png (median and interquartile band over seeds, and the ramp recovery pooled with its
bootstrap interval) and table.md (beside the paper's reported values).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

from rampguide.config import Config, ConfigError
from sim.compare import MIN_AVOIDABLE_SHARE, fmt_pct, run_pairs, saving, summarise
from sim.freeflow import free_flow


@dataclasses.dataclass(frozen=True)
class Series:
    label: str
    overrides: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class Sweep:
    name: str
    title: str
    axis_key: str
    axis_label: str
    values: tuple[float, ...]
    series: tuple[Series, ...]
    # What the paper reports for this figure, in words and numbers read off its text.
    paper: dict[str, str]
    fixed: dict[str, Any] = dataclasses.field(default_factory=dict)


PRESETS: dict[str, Sweep] = {
    "fig9": Sweep(
        name="fig9",
        title="Fuel saving by ramp demand, mainline 2000 veh/h/lane (paper Figure 9)",
        axis_key="sim.ramp_vph", axis_label="ramp demand (veh/h)",
        values=(100, 200, 300, 400, 500, 600, 700, 800),
        series=(Series("non-cooperative", {"sim.cooperative": False}),
                Series("cooperative", {"sim.cooperative": True})),
        fixed={"sim.mainline_vph": 2000.0},
        paper={
            "non-cooperative": "18% at 100 veh/h rising to nearly 90%; the baseline ramp "
                               "congests from 300-400 veh/h",
            "cooperative": "a stable 10%-20%, falling beyond 600 veh/h",
        },
    ),
    "fig10": Sweep(
        name="fig10",
        title="Fuel saving by mainline demand, ramp 200 veh/h (paper Figure 10)",
        axis_key="sim.mainline_vph", axis_label="mainline demand (veh/h/lane)",
        values=(400, 800, 1200, 1600, 2000, 2400, 2800, 3000),
        series=(Series("R2 = 100 m", {"site.ramp.r2.length_m": 100.0}),
                Series("R2 = 50 m", {"site.ramp.r2.length_m": 50.0})),
        fixed={"sim.ramp_vph": 200.0},
        paper={
            "R2 = 100 m": "over 25% at low mainline demand, falling beyond 1600 veh/h/lane, "
                          "sometimes negative at 3000",
            "R2 = 50 m": "better than R2 = 100 m at high mainline demand",
        },
    ),
    "r3": Sweep(
        name="r3", title="Fuel saving by R3 (merge lane) length",
        axis_key="site.ramp.r3.length_m", axis_label="R3 length (m)",
        values=(75, 100, 150, 200, 300), series=(Series("non-cooperative", {}),),
        paper={"non-cooperative": "examined in the paper, no figure given"},
    ),
    "start-speed": Sweep(
        name="start-speed", title="Fuel saving by start speed at the R2 entry",
        axis_key="site.ramp.r1.speed_limit_kmh", axis_label="speed entering R2 (km/h)",
        values=(20, 30, 40, 50, 60, 70), series=(Series("non-cooperative", {}),),
        paper={"non-cooperative": "examined in the paper, no figure given"},
    ),
    "penetration": Sweep(
        name="penetration", title="Fuel saving by share of equipped ramp vehicles",
        axis_key="sim.penetration", axis_label="penetration rate",
        values=(0.0, 0.25, 0.5, 0.75, 1.0), series=(Series("non-cooperative", {}),),
        paper={"non-cooperative": "not examined in the paper"},
    ),
    "horizon": Sweep(
        name="horizon", title="Does the measured window change the result? (window length)",
        axis_key="sim.window_s", axis_label="measured window (s)",
        values=(300, 600, 1200),
        series=(Series("fig9: ramp 400, non-coop.", {"sim.mainline_vph": 2000.0,
                                                       "sim.ramp_vph": 400.0}),
                Series("fig9: ramp 600, coop.", {"sim.mainline_vph": 2000.0,
                                                  "sim.ramp_vph": 600.0,
                                                  "sim.cooperative": True}),
                Series("fig10: mainline 1600", {"sim.mainline_vph": 1600.0,
                                                "sim.ramp_vph": 200.0})),
        paper={},
    ),
    "modes": Sweep(
        name="modes", title="Guidance modes against each other by ramp demand, mainline "
                            "2000 veh/h/lane",
        axis_key="sim.ramp_vph", axis_label="ramp demand (veh/h)",
        values=(100, 200, 300, 400, 600),
        series=(Series("paper", {"guidance.mode": "paper"}),
                Series("paper, mapping 50 m", {"guidance.mode": "paper",
                                               "guidance.mapping_window_m": 50.0}),
                Series("all", {"guidance.mode": "all"}),
                Series("gap", {"guidance.mode": "gap"}),
                Series("gap, advising R3", {"guidance.mode": "gap",
                                            "guidance.advise_in_r3": "always"}),
                Series("plan", {"guidance.mode": "plan"})),
        fixed={"sim.mainline_vph": 2000.0},
        paper={},
    ),
    "perception": Sweep(
        name="perception", title="What denoising is worth to guidance: guided arm fed through "
                                 "a camera noise model (0.5 m, 2 % outliers) and each denoiser",
        axis_key="sim.ramp_vph", axis_label="ramp demand (veh/h)",
        values=(200, 300, 400),
        series=(Series("ground truth", {"sim.perception.pos_noise_m": 0.0,
                                        "sim.perception.outlier_rate": 0.0}),)
        + tuple(Series(label, {"sim.perception.pos_noise_m": 0.5,
                               "sim.perception.outlier_rate": 0.02,
                               "sim.perception.denoise": mode})
                for label, mode in (("stream (live service)", "stream"),
                                    ("kalman_rts", "kalman_rts"), ("robust", "robust"),
                                    ("no denoising", "none"), ("paper wavelet", "paper")))
        + (Series("stream, 10 Hz camera", {"sim.perception.pos_noise_m": 0.5,
                                           "sim.perception.outlier_rate": 0.02,
                                           "sim.perception.denoise": "stream",
                                           "sim.perception.rate_hz": 10.0}),),
        fixed={"sim.mainline_vph": 2000.0},
        paper={},
    ),
    "camera-rate": Sweep(
        name="camera-rate", title="Guidance through the live denoiser when the camera samples "
                                  "at 25 Hz (0.5 m, 2 % outliers), independent or correlated "
                                  "noise",
        axis_key="sim.ramp_vph", axis_label="ramp demand (veh/h)",
        values=(200, 300, 400),
        series=(Series("ground truth", {"sim.perception.pos_noise_m": 0.0,
                                        "sim.perception.outlier_rate": 0.0}),
                Series("stream, 25 Hz camera", {"sim.perception.pos_noise_m": 0.5,
                                                "sim.perception.outlier_rate": 0.02,
                                                "sim.perception.rate_hz": 25.0}),
                Series("stream, 25 Hz, noise correlated 0.2 s",
                       {"sim.perception.pos_noise_m": 0.5,
                        "sim.perception.outlier_rate": 0.02,
                        "sim.perception.rate_hz": 25.0,
                        "sim.perception.noise_corr_s": 0.2})),
        fixed={"sim.mainline_vph": 2000.0, "sim.perception.denoise": "stream"},
        paper={},
    ),
    "noise-where": Sweep(
        name="noise-where", title="Where perception noise costs guidance its saving: only the "
                                  "ramp vehicles or only the mainline vehicles seen through the "
                                  "camera noise model and the live denoiser",
        axis_key="sim.ramp_vph", axis_label="ramp demand (veh/h)",
        values=(300,),
        series=(Series("ramp vehicles only", {"sim.perception.apply_to": "ramp"}),
                Series("mainline vehicles only", {"sim.perception.apply_to": "mainline"})),
        fixed={"sim.mainline_vph": 2000.0, "sim.perception.denoise": "stream",
               "sim.perception.pos_noise_m": 0.5, "sim.perception.outlier_rate": 0.02},
        paper={},
    ),
    "noise": Sweep(
        name="noise", title="Guidance through the live denoiser by camera noise level, ramp "
                            "300 veh/h (2 % outliers of 2-4 m on top)",
        axis_key="sim.perception.pos_noise_m", axis_label="camera position noise std (m)",
        values=(0.0, 0.25, 0.5, 1.0, 2.0),
        series=(Series("stream (live service)", {"sim.perception.denoise": "stream"}),
                Series("no denoising", {"sim.perception.denoise": "none"})),
        fixed={"sim.mainline_vph": 2000.0, "sim.ramp_vph": 300.0,
               "sim.perception.outlier_rate": 0.02},
        paper={},
    ),
}


def point_key(series: Series, axis_key: str, value: float) -> str:
    return json.dumps({"series": series.label, axis_key: value}, sort_keys=True)


Arm = dict[str, Any]
Done = dict[tuple[str, int], tuple[Arm, Arm]]   # (point, seed) -> (baseline, guided)


def _load_done(path: Path) -> Done:
    """The finished pairs of a store. A line cut short by an interrupted run, or one written
    without the free flow (by a measurement older than the arms' present fields), is left out:
    that pair is simply run again."""
    done: Done = {}
    if not path.exists():
        return done
    with open(path) as fh:
        for line in fh:
            try:
                row = json.loads(line)
                key = (row["point"], int(row["seed"]))
                pair = (row["baseline"], row["guided"])
            except (ValueError, KeyError, TypeError):
                continue
            if "free" in row:
                done[key] = pair
    return done


class SweepResult(NamedTuple):
    rows: list[dict[str, Any]]  # one summary per (series, value)
    kept: list[dict[str, Any]]  # kept_rows: the share of the ground truth's saving kept


def run_sweep(cfg: Config, sweep: Sweep, seeds: int, out_dir: Path, workers: int,
              values: Sequence[float] | None = None, progress: bool = True,
              first_seed: int = 1) -> SweepResult:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.toml").write_text(cfg.to_toml())
    store = out_dir / "runs.jsonl"
    done = _load_done(store)
    values = tuple(values) if values is not None else sweep.values
    base_cfg = cfg.with_overrides(sweep.fixed) if sweep.fixed else cfg
    tasks = []
    configs: dict[str, Config] = {}
    for series in sweep.series:
        for value in values:
            key = point_key(series, sweep.axis_key, value)
            try:
                pc = base_cfg.with_overrides({**series.overrides, sweep.axis_key: value})
            except ConfigError as err:
                raise ConfigError(f"sweep '{sweep.name}', point {key}: {err}") from None
            configs[key] = pc
            for seed in range(first_seed, first_seed + seeds):
                if (key, seed) not in done:
                    tasks.append((key, pc, seed))

    if store.exists() and store.stat().st_size:
        with open(store, "rb") as fh:
            fh.seek(-1, 2)
            cut_short = fh.read(1) != b"\n"
        if cut_short:  # an interrupted run left half a line: start the next one on its own
            with open(store, "a") as fh:
                fh.write("\n")
    with open(store, "a") as fh:
        def on_done(key: str, seed: int, b: Arm, g: Arm, f: Arm) -> None:
            fh.write(json.dumps({"point": key, "seed": seed, "baseline": b, "guided": g,
                                 "free": f}) + "\n")
            fh.flush()
            done[(key, seed)] = (b, g)

        run_pairs(tasks, workers, on_done, progress=progress, label=f"sweep {sweep.name}")

    rows = []
    for series in sweep.series:
        for value in values:
            key = point_key(series, sweep.axis_key, value)
            seed_range = range(first_seed, first_seed + seeds)
            # The free flow as measured today (from its cache): a stored one may be older.
            summary = summarise([done[(key, s)] for s in seed_range],
                                [free_flow(configs[key], s) for s in seed_range])
            rows.append({"series": series.label, "value": value, **summary})
    kept = kept_rows(sweep, done, range(first_seed, first_seed + seeds), values)
    _write_outputs(sweep, rows, kept, done, out_dir, seeds, first_seed, values)
    return SweepResult(rows, kept)


def csv_row(row: dict[str, Any]) -> dict[str, Any]:
    """A summary row for a CSV file: an interval [lo, hi] under key becomes key_lo, key_hi."""
    out: dict[str, Any] = {}
    for k, v in row.items():
        if isinstance(v, list | tuple):
            out[f"{k}_lo"], out[f"{k}_hi"] = v
        else:
            out[k] = v
    return out


def _write_outputs(sweep: Sweep, rows: list[dict[str, Any]], kept: list[dict[str, Any]],
                   done: Done, out_dir: Path, seeds: int, first_seed: int,
                   values: Sequence[float]) -> None:
    flat = [csv_row(r) for r in rows]
    with open(out_dir / "summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(flat[0].keys()))
        w.writeheader()
        w.writerows(flat)
    with open(out_dir / "runs.csv", "w", newline="") as fh:
        writer = None
        for series in sweep.series:
            for value in values:
                key = point_key(series, sweep.axis_key, value)
                for seed in range(first_seed, first_seed + seeds):
                    b, g = done[(key, seed)]
                    for arm in (b, g):
                        row = {"series": series.label, sweep.axis_key: value,
                               "arm": "guided" if arm["guided"] else "baseline", **arm}
                        if writer is None:
                            writer = csv.DictWriter(fh, fieldnames=list(row.keys()))
                            writer.writeheader()
                        writer.writerow(row)
    plot_sweep(sweep, rows, out_dir / "fuel_saving.png")
    table = markdown_table(sweep, rows, seeds)
    if kept:
        table += "\n" + kept_table(kept)
    (out_dir / "table.md").write_text(table)


REFERENCE = "ground truth"


def kept_rows(sweep: Sweep, done: Done, seeds: Sequence[int],
              values: Sequence[float]) -> list[dict[str, Any]]:
    """Share of the reference series' saving ("ground truth": guidance seeing the simulation's
    exact states) that each other series keeps, paired seed by seed: pooled over seeds (total
    fuel) for the fleet and the ramp vehicles, and the mean per-seed saving with a 95 % interval
    from the spread of the per-seed differences. Empty when the sweep has no reference series."""
    labels = [s.label for s in sweep.series]
    if REFERENCE not in labels or len(labels) < 2 or len(seeds) < 2:
        return []
    ref_series = sweep.series[labels.index(REFERENCE)]

    def pooled(pairs: list[tuple[dict[str, Any], dict[str, Any]]], what: str) -> float:
        return saving(sum(b[what] for b, _ in pairs), sum(g[what] for _, g in pairs))

    def per_seed(pairs: list[tuple[dict[str, Any], dict[str, Any]]]) -> list[float]:
        return [saving(b["fuel_g"], g["fuel_g"]) for b, g in pairs]

    def share(x: float, of: float) -> float:
        return x / of if of > 0 else math.nan

    out = []
    for value in values:
        ref = [done[(point_key(ref_series, sweep.axis_key, value), s)] for s in seeds]
        theirs = per_seed(ref)
        ref_mean = sum(theirs) / len(theirs)
        ref_fleet, ref_ramp = pooled(ref, "fuel_g"), pooled(ref, "fuel_g_ramp")
        for series in sweep.series:
            if series.label == REFERENCE:
                continue
            got = [done[(point_key(series, sweep.axis_key, value), s)] for s in seeds]
            diff = [a - b for a, b in zip(per_seed(got), theirs, strict=True)]
            n = len(diff)
            mean_d = sum(diff) / n
            sd_d = math.sqrt(sum((d - mean_d) ** 2 for d in diff) / (n - 1))
            half = 1.96 * sd_d / math.sqrt(n)
            fleet, ramp = pooled(got, "fuel_g"), pooled(got, "fuel_g_ramp")
            out.append({
                "series": series.label, "value": value, "seeds": n,
                "fleet_pooled": fleet, "ref_fleet_pooled": ref_fleet,
                "ramp_pooled": ramp, "ref_ramp_pooled": ref_ramp,
                "mean_saving": ref_mean + mean_d, "ref_mean_saving": ref_mean,
                "kept_fleet_pooled": share(fleet, ref_fleet),
                "kept_ramp_pooled": share(ramp, ref_ramp),
                "kept_mean": share(ref_mean + mean_d, ref_mean),
                "kept_mean_lo": share(ref_mean + mean_d - half, ref_mean),
                "kept_mean_hi": share(ref_mean + mean_d + half, ref_mean),
                "diff_sd": sd_d,
                "collisions": sum(g["collisions"] for _, g in got),
            })
    return out


def kept_table(rows: list[dict[str, Any]]) -> str:
    out = [f"Share of the {REFERENCE} saving kept, paired seed by seed (pooled: total fuel over "
           "the seeds; mean: the mean per-seed saving, with a 95 % interval from the spread of "
           "the per-seed differences).", "",
           "| series | value | seeds | fleet pooled (reference) | ramp pooled (reference) | "
           "kept, pooled fleet / ramp | mean per-seed saving (reference) | kept, mean (95 % "
           "interval) | SD of per-seed difference | collisions guided |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(
            f"| {r['series']} | {r['value']:g} | {r['seeds']} | "
            f"{100 * r['fleet_pooled']:+.2f} % ({100 * r['ref_fleet_pooled']:+.2f} %) | "
            f"{100 * r['ramp_pooled']:+.1f} % ({100 * r['ref_ramp_pooled']:+.1f} %) | "
            f"{100 * r['kept_fleet_pooled']:.0f} % / {100 * r['kept_ramp_pooled']:.0f} % | "
            f"{100 * r['mean_saving']:+.2f} % ({100 * r['ref_mean_saving']:+.2f} %) | "
            f"{100 * r['kept_mean']:.0f} % ({100 * r['kept_mean_lo']:.0f}-"
            f"{100 * r['kept_mean_hi']:.0f} %) | {100 * r['diff_sd']:.1f} points | "
            f"{r['collisions']} |")
    return "\n".join(out) + "\n"


RECOVERY_AXIS_PCT = (-100.0, 150.0)


def plot_sweep(sweep: Sweep, rows: list[dict[str, Any]], path: Path) -> None:
    """Fleet fuel saving (eq. 7, all vehicles of the set) and the ramp vehicles' own saving,
    median and interquartile band over seeds, with the paper's reported values in words; and
    the ramp vehicles' recovery (share of their avoidable fuel saved), pooled over the seeds
    with its paired bootstrap 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 4.6), dpi=110)
    for ax, prefix, what in ((axes[0], "fuel_saving", "fleet (all vehicles of the set)"),
                             (axes[1], "ramp_fuel_saving", "ramp vehicles only")):
        for series in sweep.series:
            pts = [r for r in rows if r["series"] == series.label]
            x = [r["value"] for r in pts]
            med = [100 * r[f"{prefix}_median"] for r in pts]
            (line,) = ax.plot(x, med, marker="o", label=f"{series.label} (median)")
            if f"{prefix}_p25" in pts[0]:
                ax.fill_between(x, [100 * r[f"{prefix}_p25"] for r in pts],
                                [100 * r[f"{prefix}_p75"] for r in pts], alpha=0.2,
                                color=line.get_color(), label=f"{series.label} (25-75%)")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xlabel(sweep.axis_label)
        ax.set_ylabel("fuel saving, eq. 7 (%)")
        ax.set_title(what, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[2]
    for series in sweep.series:
        pts = [r for r in rows if r["series"] == series.label]
        x = [r["value"] for r in pts]
        (line,) = ax.plot(x, [100 * r["ramp_recovery_pooled"] for r in pts], marker="o",
                          label=f"{series.label} (pooled)")
        ax.fill_between(x, [100 * r["ramp_recovery_ci95"][0] for r in pts],
                        [100 * r["ramp_recovery_ci95"][1] for r in pts], alpha=0.2,
                        color=line.get_color(), label=f"{series.label} (95 % interval)")
        # Recoveries far outside [-100 %, 150 %] (guidance losing many times what was
        # avoidable) are written at the panel's edge instead of squashing the rest.
        for r in pts:
            y = 100 * r["ramp_recovery_pooled"]
            if y == y and not RECOVERY_AXIS_PCT[0] <= y <= RECOVERY_AXIS_PCT[1]:
                edge = min(max(y, RECOVERY_AXIS_PCT[0]), RECOVERY_AXIS_PCT[1])
                ax.annotate(f"{y:+.0f} %", (r["value"], edge), fontsize=7, ha="center",
                            va="bottom" if y < 0 else "top", color=line.get_color())
    ax.axhline(0, color="k", lw=0.8)
    ax.axhline(50, color="k", lw=0.6, ls=":")
    ax.set_ylim(*RECOVERY_AXIS_PCT)
    xs = [r["value"] for r in rows]
    if xs:
        pad = 0.05 * (max(xs) - min(xs) or 1.0)
        ax.set_xlim(min(xs) - pad, max(xs) + pad)
    if not any(r["ramp_recovery_pooled"] == r["ramp_recovery_pooled"] for r in rows):
        ax.text(0.5, 0.5, "free flow leaves nothing to recover\nat any point of this sweep",
                transform=ax.transAxes, ha="center", va="center", fontsize=9)
    ax.set_xlabel(sweep.axis_label)
    ax.set_ylabel("ramp recovery: saving / avoidable fuel (%)")
    ax.set_title("ramp vehicles: share of the fuel above free flow saved\n"
                 f"(no point where under {MIN_AVOIDABLE_SHARE:.0%} of it is avoidable)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    n = rows[0]["runs"] if rows else 0
    fig.suptitle(f"{sweep.title}; {n} seeds per point", fontsize=10)
    if sweep.paper:
        fig.text(0.01, 0.01, "the paper reports (text only): " + "; ".join(
            f"{k}: {v}" for k, v in sweep.paper.items()), fontsize=7, wrap=True)
    fig.tight_layout(rect=(0, 0.06 if sweep.paper else 0, 1, 1))
    fig.savefig(path)
    plt.close(fig)


def markdown_table(sweep: Sweep, rows: list[dict[str, Any]], seeds: int) -> str:
    out = [f"### {sweep.title}", "",
           f"{seeds} seeds per point; fuel saving by equation 7 over the same vehicle set; "
           "median with the interquartile range over seeds; pooled: total fuel over the seeds, "
           "with a paired bootstrap 95 % interval. Avoidable: baseline fuel above free flow (the "
           "same vehicles with the other stream off the road); recovery: the saving's share of "
           "it. Stops: vehicles that came to a halt, total over the seeds.", ""]
    if sweep.paper:
        out.append("The paper reports (text of section 4.2; its figures carry no numbers): ")
        out += [f"- {k}: {v}" for k, v in sweep.paper.items()]
        out.append("")
    out.append(f"| series | {sweep.axis_label} | fuel saving median | IQR | ramp vehicles' "
               "saving | fleet saving pooled (95 % interval) | avoidable ramp g/veh | ramp "
               "recovery pooled | ramp stops (base / guided) | baseline g/veh | "
               "guided g/veh | ramp travel s (base / guided) | mainline time loss s "
               "(base / guided) | hard brakes (base / guided) | collisions (base / guided) | "
               "teleports (base / guided) |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        lo, hi = r["fuel_saving_ci95"]
        out.append(
            f"| {r['series']} | {r['value']:g} | {100 * r['fuel_saving_median']:+.1f}% | "
            f"{100 * r['fuel_saving_p25']:+.1f}% .. {100 * r['fuel_saving_p75']:+.1f}% | "
            f"{100 * r['ramp_fuel_saving_median']:+.1f}% | "
            f"{fmt_pct(r['fuel_saving_pooled'])} ({fmt_pct(lo)} .. {fmt_pct(hi)}) | "
            f"{r['ramp_avoidable_fuel_g_per_veh']:.1f} | {fmt_pct(r['ramp_recovery_pooled'], 0)} | "
            f"{r['ramp_stops_baseline']} / {r['ramp_stops_guided']} | "
            f"{r['baseline_fuel_g_per_veh']:.1f} | {r['guided_fuel_g_per_veh']:.1f} | "
            f"{r['ramp_travel_time_s_baseline']:.1f} / {r['ramp_travel_time_s_guided']:.1f} | "
            f"{r['mainline_time_loss_s_baseline']:.2f} / {r['mainline_time_loss_s_guided']:.2f}"
            f" | {r['hard_brakes_baseline']} / {r['hard_brakes_guided']} | "
            f"{r['collisions_baseline']} / {r['collisions_guided']} | "
            f"{r['teleports_baseline']} / {r['teleports_guided']} |")
    return "\n".join(out) + "\n"
