"""`rampguide eval site-folds`: how well does a site fine-tune count the vehicles of its own
camera on footage it was not trained on?

    python -m services.perception.sitefolds --clip VIDEO [--folds K] [--buffer-frames B]
        [--steps N] [--minutes M] [--seed S] [--jobs J] [--out DIR] [--score-boxes FILE]
        [--reuse] [train site options, e.g. --boxes FILE]

A site fine-tune (`rampguide train site`) learns from the site's own unlabelled video, so
scoring it on the frames it trained on says little. This cross-fits it: the clip is cut into
K equal parts in time; for each part, the detector is fine-tuned on the rest of the clip (less
--buffer-frames on either side of the part, so that a vehicle half seen in training is not
scored) and the tracker, run on the whole clip with those weights, is scored on the part's
count-line crossings (services/perception/crossings.py, against the clip's hand-counted
reference). The parts' counts are summed: every counted crossing is scored by weights that never
saw its frames. A vehicle whose two crossings fall in different parts is scored at each line
but not as a vehicle carried from line to line.

Where the clip has hand boxes (--score-boxes, by default services/perception/reference/
<clip stem>.boxes.toml), each fold's detector is also scored against those of the frames it
held out: precision and recall against ground truth, summed over the folds. Training uses the
clip's own hand boxes too, as train site does by default (`--no-boxes`, passed on, for
pseudo-labels alone; `--boxes FILE` for other ones); each fold's held-out part and buffer leave
out the hand frames there, as they do the rest.

The initial weights (--init, by default the committed rendered-only ones) are scored on the same
parts for comparison. --second-scale scores every fold with the detector at two sizes (as `eval
footage --second-scale`); it changes no training, so --reuse re-scores folds already there.
Written to --out: fold-K/ (each fold's weights and site.json), folds.json and folds.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from services.perception import crossings as xing
from services.perception.footage import CLIPS, run_clip
from services.perception.handboxes import HandBoxError, load_hand_boxes
from services.perception.model import SCORE_THRESHOLD, WEIGHTS_DIR, WEIGHTS_FILE
from services.perception.scales import add_second_scale_arg
from services.perception.train import (
    DATA_CACHE,
    POSITIVE_MIN_KEPT,
    ROOT,
    load_or_render,
    rehearsal_size_problem,
)

__all__ = ["add_scores", "fold_windows", "main", "reusable"]

COUNT_KEYS = ("counted", "matched", "missed", "track_crossings", "doubles", "false",
              "tracks_on_two_vehicles")
THROUGH_KEYS = ("vehicles", "one_track", "split", "missed")
# Training entries a fold's site.json lacks when its weights predate the option, and the value
# those weights were trained with.
LATER_KEYS = {"positive_min_kept": POSITIVE_MIN_KEPT}


def fold_windows(n_frames: int, folds: int) -> list[tuple[int, int]]:
    """K consecutive (first, last) frame ranges covering the clip."""
    if folds < 2 or n_frames < folds:
        raise ValueError(f"{folds} folds of a clip of {n_frames} frames: need 2 <= K <= frames")
    edges = [round(i * n_frames / folds) for i in range(folds + 1)]
    return [(edges[i], edges[i + 1] - 1) for i in range(folds)]


def add_scores(scores: list[dict[str, Any]]) -> dict[str, Any]:
    """Sum the count-line scores of disjoint windows (crossings.score results)."""
    totals = {k: sum(s["totals"][k] for s in scores) for k in COUNT_KEYS}
    through = {k: sum(s["through"][k] for s in scores) for k in THROUGH_KEYS}
    vehicles: dict[str, str] = {}
    for s in scores:
        vehicles.update(s["vehicles"])
    return {"totals": totals, "through": through, "vehicles": vehicles}


def reusable(folder: Path, window: tuple[int, int], buffer_frames: int,
             hand_trained_on: list[int] | None = None,
             recipe: Mapping[str, Any] | None = None) -> str | None:
    """None when folder holds weights fine-tuned with exactly this held-out window and buffer
    and, hand_trained_on, the same hand-boxed frames in training (None: none; its site.json
    says so), and, with recipe, the same training entries (recipe's keys of its train_config,
    "rehearsal": [pairs, data key] or None, "other_clips": sorted clip names); else why not."""
    report = folder / "site.json"
    if not (folder / WEIGHTS_FILE).is_file() or not report.is_file():
        return f"no weights and report in {folder}"
    try:
        done = json.loads(report.read_text())
        held, buf = list(done["heldout_frames"]), int(done.get("buffer_frames", 0))
    except (OSError, ValueError, KeyError, TypeError) as err:
        return f"{report} unreadable ({type(err).__name__}: {err})"
    if held != list(window) or buf != buffer_frames:
        return (f"its weights held out {held} with a buffer of {buf}, not {list(window)} with "
                f"{buffer_frames}")
    hb = done.get("hand_boxes")
    had = list(hb.get("trained_on", [])) if isinstance(hb, dict) else []
    want = list(hand_trained_on or [])
    if had != want:
        return (f"its weights trained on hand-boxed frames {had or 'none'}, not "
                f"{want or 'none'}")
    if recipe is not None:
        tc = done.get("train_config") if isinstance(done.get("train_config"), dict) else {}
        reh = done.get("rehearsal")
        got = {k: tc.get(k, LATER_KEYS.get(k)) for k in recipe
               if k not in ("rehearsal", "other_clips")}
        got["rehearsal"] = ([reh.get("pairs"), reh.get("data_key")] if isinstance(reh, dict)
                            else None)
        others = done.get("other_clips")
        got["other_clips"] = sorted(o.get("clip") for o in others if isinstance(o, dict)) \
            if isinstance(others, list) else []
        diff = [f"{k} {got.get(k)!r}, not {v!r}" for k, v in recipe.items()
                if got.get(k) != v]
        if diff:
            return "its weights were fine-tuned with " + "; ".join(diff)
    return None


def capped_folds(out: Path, folds: int) -> dict[int, int]:
    """Fold -> steps done, of the folds in out whose fine-tune --minutes stopped."""
    capped = {}
    for i in range(folds):
        try:
            done = json.loads((out / f"fold-{i}" / "site.json").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(done, dict) and done.get("capped_by_minutes"):
            capped[i] = int(done.get("steps_done", 0))
    return capped


def recipe_of(passed: Any, rehearse: Any, steps: int, seed: int) -> dict[str, Any]:
    """What reusable compares of a fold's training: the options site-folds passes on."""
    return {"steps": steps, "seed": seed, "crop_w_px": passed.crop[0],
            "crop_h_px": passed.crop[1], "scale_range": [float(v) for v in passed.scale_range],
            "positive_min_kept": float(passed.min_kept),
            "rehearsal": [passed.rehearse_pairs, rehearse.key()] if passed.rehearse_pairs
            else None, "other_clips": sorted(Path(c).name for c in passed.other_clip)}


def _absolute_other_clips(extra: list[str]) -> list[str]:
    """extra with the paths of its --other-clip options made absolute."""
    out: list[str] = []
    for i, e in enumerate(extra):
        if i and extra[i - 1] == "--other-clip":
            out.append(str(Path(e).resolve()))
        elif e.startswith("--other-clip="):
            out.append("--other-clip=" + str(Path(e.split("=", 1)[1]).resolve()))
        else:
            out.append(e)
    return out


def _score_weights(weights: Path, clip: Path, ref: xing.Reference,
                   windows: list[tuple[int, int]],
                   second_scale_min_height: float | None = None) -> list[dict[str, Any]]:
    """The tracker on the whole clip with these weights, scored on each window (with
    second_scale_min_height, the detector at two sizes: scales.ScaledDetector)."""
    import torch

    from services.perception.core import TrackerParams
    from services.perception.model import Detector

    torch.set_num_threads(1)
    spec = CLIPS.get(clip.name, {})
    detector = Detector(weights, score_threshold=TrackerParams().low_score)
    r = run_clip(clip, detector, spec.get("mask", ()), spec.get("fps"), reference=ref,
                 pseudo_labels=False, second_scale_min_height=second_scale_min_height)
    got = r["count_lines"]["crossings"]
    return [xing.score(ref, got, frames=r["frames"], window=w) for w in windows]


def hand_box_totals(parts: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Detector scores against hand boxes (finetune.hand_box_scores), summed over the folds'
    held-out frames; None when there are none."""
    from services.perception.finetune import precision_recall

    parts = [p for p in parts if p and p["frames"]]
    if not parts:
        return None
    out: dict[str, Any] = {"frames": sum(len(p["frames"]) for p in parts),
                           "boxes": sum(p["boxes"] for p in parts)}
    for key in ("iou_0.5", "iou_0.3"):
        out[key] = precision_recall(*(sum(p[key][k] for p in parts) for k in
                                      ("true_positives", "false_positives", "false_negatives")))
    return out


def _shown(path: str) -> str:
    """A path as the tables show it: relative to the repository when inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def _hand_line(name: str, h: dict[str, Any]) -> str:
    a, b = h["iou_0.5"], h["iou_0.3"]
    return (f"| {name} | {h['frames']} | {h['boxes']} | {a['precision']:.2f} / {a['recall']:.2f}"
            f" | {b['precision']:.2f} / {b['recall']:.2f} |")


def _line(name: str, s: dict[str, Any]) -> str:
    t, v = s["totals"], s["through"]
    return (f"| {name} | {v['vehicles']} | {v['one_track']} | {v['split']} | {v['missed']} | "
            f"{t['matched']} / {t['counted']} | {t['doubles']} | {t['false']} | "
            f"{t['tracks_on_two_vehicles']} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="rampguide eval site-folds",
        description="Cross-fit a site fine-tune on its own clip: fine-tune on all but one part "
                    "of the clip, score that part's hand-counted count-line crossings, for "
                    "each part in turn, and sum.",
        epilog="Any other option is passed on to every fold's `rampguide train site` (e.g. "
               "--unsure, --max-size-ratio 1.6); see `rampguide train site --help`.")
    ap.add_argument("--clip", type=Path, required=True,
                    help="the site's video; it needs a count reference in "
                         "services/perception/reference/")
    ap.add_argument("--folds", type=int, default=3, help="parts of the clip (default 3)")
    ap.add_argument("--buffer-frames", type=int, default=50,
                    help="frames on either side of a part not trained on either (default 50)")
    ap.add_argument("--steps", type=int, default=1000, help="fine-tuning steps per fold")
    ap.add_argument("--minutes", type=float, default=25.0,
                    help="wall-time cap of each fold's training (default 25; a fold it "
                         "stops is warned of)")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--init", type=Path, default=WEIGHTS_DIR / WEIGHTS_FILE,
                    help="weights every fold starts from, and that are scored beside them "
                         "(default the committed ones)")
    ap.add_argument("--jobs", type=int, default=1, help="folds fine-tuned at once (one core "
                                                        "each)")
    ap.add_argument("--out", type=Path, default=None,
                    help="default out/perception-site/<clip stem>-folds")
    ap.add_argument("--score-boxes", type=Path, default=None, metavar="FILE",
                    help="hand boxes (services/perception/handboxes.py) the folds' detectors "
                         "are scored against in the frames they hold out (default: the clip's "
                         "<stem>.boxes.toml in services/perception/reference/, if there is "
                         "one); training uses the clip's own by default too, as train site "
                         "does (pass on --no-boxes for pseudo-labels alone)")
    ap.add_argument("--reuse", action="store_true",
                    help="keep the folds' weights already in --out whose site.json holds out "
                         "the same frames with the same buffer and hand frames, fine-tuned "
                         "with the same steps, seed, crop, zoom, rehearsal and other clips, "
                         "and only score "
                         "them (after a change to the count reference, say); others are "
                         "fine-tuned again")
    add_second_scale_arg(ap)  # how the folds are scored, not trained: not passed on
    args, extra = ap.parse_known_args(argv)
    clip: Path = args.clip.resolve()
    if not clip.is_file():
        print(f"error: {args.clip}: no such clip", file=sys.stderr)
        return 2
    # the rest goes to every fold's `train site`: checked here, before any fold starts
    from services.perception.finetune import (
        ClipError,
        build_parser,
        clip_hand_boxes,
        hand_box_scores,
        other_clip_problem,
        read_clip,
        rehearsal_config,
        training_segments,
    )

    try:
        passed = build_parser().parse_args(["--clip", str(clip), *extra])
    except SystemExit:
        # argparse has named the option; this says where it was going
        print(f"error: {' '.join(extra)}: not options of `rampguide train site` or not valid "
              "there (above)", file=sys.stderr)
        return 2
    try:
        rehearse = rehearsal_config(passed)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for other in passed.other_clip:
        if (why := other_clip_problem(other, clip)) is not None:
            print(f"error: {why}", file=sys.stderr)
            return 2
    extra = _absolute_other_clips(extra)  # the folds run in the project's folder
    for flag in ("--heldout", "--buffer-frames", "--out", "--steps", "--minutes", "--seed",
                 "--init", "--max-frames"):
        if any(e == flag or e.startswith(flag + "=") for e in extra):
            print(f"error: {flag} is set by site-folds itself (or not allowed here)",
                  file=sys.stderr)
            return 2
    try:
        ref = xing.reference_for(clip.name)
    except xing.ReferenceError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if ref is None:
        print(f"error: {clip.name}: no count reference in {xing.REFERENCE_DIR}",
              file=sys.stderr)
        return 2
    if args.jobs < 1 or args.buffer_frames < 0:
        print("error: --jobs must be >= 1 and --buffer-frames >= 0", file=sys.stderr)
        return 2
    try:
        frames = read_clip(clip, CLIPS.get(clip.name, {}).get("fps"))[0]
    except ClipError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    n_frames = len(frames)
    # the hand boxes scored against, and those the folds train on (train site's default: the
    # clip's own), both checked before any fold starts
    boxes_file = args.score_boxes or clip_hand_boxes(clip.name)
    train_file = None if passed.no_boxes else (passed.boxes or clip_hand_boxes(clip.name))
    hand = train_hand = None
    try:
        if boxes_file is not None:
            hand = load_hand_boxes(boxes_file, frames[0].shape[:2], n_frames, clip.name)
        if train_file is not None:
            train_hand = hand if train_file == boxes_file else load_hand_boxes(
                train_file, frames[0].shape[:2], n_frames, clip.name)
    except HandBoxError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if n_frames != ref.frames:
        print(f"error: {clip}: {n_frames} readable frames, but its count reference "
              f"{ref.source} is for {ref.frames}", file=sys.stderr)
        return 2
    try:
        windows = fold_windows(ref.frames, args.folds)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if passed.rehearse_pairs:
        # rendered (and cached) once here, so that folds fine-tuned at once do not each render
        # it and write the same cache
        rendered = load_or_render(rehearse, DATA_CACHE, lambda msg: print(msg, flush=True))
        if (why := rehearsal_size_problem(passed.rehearse_pairs,
                                          len(rendered.pairs))) is not None:
            print(f"error: {why}", file=sys.stderr)
            return 2
        del rendered
    init: Path = args.init.resolve()
    out: Path = (args.out or ROOT / "out" / "perception-site" / f"{clip.stem}-folds").resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    recipe = recipe_of(passed, rehearse, args.steps, args.seed) if args.reuse else None

    def fine_tune(i: int) -> int:
        a, b = windows[i]
        folder = out / f"fold-{i}"
        if args.reuse:
            trained_on = None if train_hand is None else sorted(
                k for k in train_hand.frames
                if any(s <= k < e for s, e in training_segments(n_frames, (a, b),
                                                                 args.buffer_frames)))
            why = reusable(folder, (a, b), args.buffer_frames, trained_on, recipe)
            if why is None:
                return 0
            print(f"fold {i}: {why}; fine-tuning it again", flush=True)
        cmd = [sys.executable, "-m", "services.perception.finetune", "--clip", str(clip),
               "--heldout", f"{a}:{b}", "--buffer-frames", str(args.buffer_frames),
               "--steps", str(args.steps), "--minutes", str(args.minutes),
               "--seed", str(args.seed), "--init", str(init), "--out", str(folder), *extra]
        with open(out / f"fold-{i}.log", "w") as log:
            code = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                  check=False).returncode
        if code == 0 and not (folder / WEIGHTS_FILE).is_file():
            code = 1  # it said it was done and wrote nothing
        return code

    print(f"{clip.name}: {args.folds} folds {windows}, buffer {args.buffer_frames} frames; "
          f"fine-tuning {args.jobs} at a time (logs in {out})", flush=True)
    with ThreadPoolExecutor(args.jobs) as pool:
        codes = list(pool.map(fine_tune, range(args.folds)))
    if any(codes):
        bad = [i for i, c in enumerate(codes) if c]
        print(f"error: fine-tune of fold(s) {bad} failed: see {out}/fold-N.log",
              file=sys.stderr)
        return 2
    print(f"fine-tuned in {time.perf_counter() - t0:.0f} s; scoring", flush=True)
    capped = capped_folds(out, args.folds)
    for i, done in capped.items():
        print(f"warning: fold {i} was stopped by --minutes {args.minutes:g} after {done} of "
              f"{args.steps} steps: it is not the recipe's fine-tune (a busy machine?)",
              file=sys.stderr, flush=True)

    def fold_score(i: int) -> dict[str, Any]:
        return _score_weights(out / f"fold-{i}" / WEIGHTS_FILE, clip, ref, [windows[i]],
                              args.second_scale)[0]

    with ThreadPoolExecutor(args.jobs) as pool:
        tuned = list(pool.map(fold_score, range(args.folds)))
    initial = _score_weights(init, clip, ref, windows, args.second_scale)
    in_window = [[k for k in (hand.frames if hand else {}) if a <= k <= b] for a, b in windows]
    hand_tuned = [hand_box_scores(out / f"fold-{i}" / WEIGHTS_FILE, frames, hand, ks,
                                  args.second_scale)
                  for i, ks in enumerate(in_window) if ks]
    hand_initial = [hand_box_scores(init, frames, hand, ks, args.second_scale)
                    for ks in in_window if ks]
    result = {
        "command": "rampguide eval site-folds " + " ".join(argv if argv is not None
                                                          else sys.argv[1:]),
        "clip": str(clip), "reference": ref.source, "windows": windows,
        "buffer_frames": args.buffer_frames, "init": str(init),
        "second_scale_min_height": args.second_scale,
        "folds": [{"window": list(w), "fine_tuned": s, "initial": s0}
                  for w, s, s0 in zip(windows, tuned, initial, strict=True)],
        "fine_tuned": add_scores(tuned), "initial": add_scores(initial),
        "seconds": round(time.perf_counter() - t0, 1),
        "folds_stopped_by_minutes": sorted(capped),
    }
    if hand_tuned:
        result["hand_boxes"] = {"file": hand.source, "fine_tuned": hand_box_totals(hand_tuned),
                                "initial": hand_box_totals(hand_initial)}
    (out / "folds.json").write_text(json.dumps(result, indent=1, default=str) + "\n")
    head = ("| weights | vehicles through both lines | one track | split | missed | "
            "line crossings found | doubled | false | tracks on two vehicles |\n"
            "|---|---|---|---|---|---|---|---|---|")
    rows = [_line(f"fold {i} {w[0]}-{w[1]}, fine-tuned without it", s)
            for i, (w, s) in enumerate(zip(windows, tuned, strict=True))]
    rows.append(_line("**all folds, fine-tuned (held out)**", result["fine_tuned"]))
    rows.append(_line(f"all folds, initial weights ({args.init.name})", result["initial"]))
    table = head + "\n" + "\n".join(rows) + "\n"
    if args.second_scale is not None:
        table = (f"Scored with the detector at two sizes (--second-scale "
                 f"{args.second_scale:g}: the frame also at half the width, its boxes at least "
                 f"{args.second_scale:g} of the frame's height tall taken in).\n\n" + table)
    if hand_tuned:
        tot = result["hand_boxes"]
        table += (f"\nThe detector (score {SCORE_THRESHOLD:g}) against the hand boxes of the "
                  f"frames each fold holds out ({_shown(hand.source)}; ground truth):\n\n"
                  "| weights | frames | boxes | precision / recall, IoU 0.5 | IoU 0.3 |\n"
                  "|---|---|---|---|---|\n"
                  + _hand_line("all folds, fine-tuned (held out)", tot["fine_tuned"]) + "\n"
                  + _hand_line(f"initial weights ({args.init.name})", tot["initial"]) + "\n")
    (out / "folds.md").write_text(table)
    print(table)
    print(f"wrote {out / 'folds.json'}, {out / 'folds.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
