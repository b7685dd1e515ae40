"""Choosing the closed loop's detection score threshold on seeds it is not evaluated on.

Detections below the threshold never reach the tracker. A lower one sees a half-hidden
truck sooner (at 0.4 the drive model first detects it 0.5-1.2 s after it emerges from behind
the bus: benchmarks/hazard_visibility.py) but lets more false and misplaced boxes through,
which can stop the ego in dense urban for good. This script runs the closed loop (``mural.closedloop.runner.run_many``, emulated
timing, as ``benchmarks/closed_loop.py``) for one method at each of ``--thresholds`` on seeds
``--first-seed`` .. ``--first-seed + --seeds - 1``: by default 2000-2009, disjoint from the
evaluation's 0-9 and from the drive model's training drives (1000 on), so the choice is not
fitted to the table it is judged by.

A threshold may be per class (``0.3,car=0.4``: :class:`mural.closedloop.score.ScoreThreshold`):
the dense-urban stalls at 0.3 came from double-parked vans the detector calls "car", so a
class can keep the higher bar while the hazards' trucks and pedestrians get the lower one.

``--still-yaw narrowest`` runs the planner with ``still_narrowest_yaw`` (a still vehicle
sized by the least-reaching of its recent yaws), tried because the dense-urban stalls at low
thresholds were a double-parked van whose yaw flips and whose turned box held the ego
behind it. ``--stop-hold S`` runs it with ``stop_hold`` (a moving track that stopped the ego
stays a conflict for S seconds), for the cutting-in car whose box turns back along its lane
on alternate frames; ``--creep-speed V`` with ``creep_speed`` (the ego edges past a still
vehicle beside the corridor whose box reaches in, at V m/s, instead of stopping behind it).

``--compare FILE`` joins the rows of earlier outputs (same checkpoint, latency profile,
seeds, method and planner) to the choice, so a new candidate is judged against thresholds
whose runs are no longer on disk.

The rule: among thresholds whose dense-urban runs all reach the goal, the one with the fewest
hazard collisions; ties go to the higher threshold (fewer false positives). One JSON per run
under ``--work``/YAW_yaw[_holdS[ahead]][_creepV]/thr_T/runs (resumable); ``benchmarks/results/score_threshold.json`` holds
per threshold the dense-urban and hazard rows of ``mural.closedloop.report.summarize``, the
chosen threshold and the library default (``DEFAULT_SCORE``).

    .venv/bin/python benchmarks/score_threshold.py \\
        --checkpoint reference/mural_pp_drive.safetensors \\
        --latency benchmarks/results/closed_loop_latency_profile.json \\
        --vel-sigma 2.567545307631307 [--still-yaw narrowest \\
        --out benchmarks/results/score_threshold_narrowest.json]

Cost: about 25 minutes per threshold on a 2-core machine (40 runs; dense urban's are the
longest). To use both cores, run one ``--thresholds`` each in two processes with the same
``--work`` and their own ``--out``, then the full list once: it reads their runs back.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
from pathlib import Path
from typing import Any

from mural.atomic import atomic_write_json
from mural.closedloop.cli import parse_vel_sigma
from mural.closedloop.loop import DEFAULT_LOOP
from mural.closedloop.methods import DEFAULT_SCORE
from mural.closedloop.report import summarize
from mural.closedloop.runner import ADDED_LOOP_FIELDS, StaleRunError, load_sim_setup, run_many
from mural.closedloop.scenarios import SCENARIOS
from mural.closedloop.score import ScoreThreshold, ScoreThresholdError
from mural.eval.deadline import machine_info

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def choose(rows: dict[ScoreThreshold, dict[str, Any]]) -> ScoreThreshold | None:
    """The rule of the module doc; None when no threshold completes every dense run."""
    ok = [t for t, r in rows.items() if r["dense"].get("runs")
          and r["dense"]["completed"] == r["dense"]["runs"]]
    if not ok:
        return None
    return min(ok, key=lambda t: (rows[t]["hazard"].get("collisions", 0),
                                  *(-v for v in t.strictness())))


def parse_thresholds(specs: list[str]) -> list[ScoreThreshold]:
    """Each spec is one threshold (``0.4``, ``0.3,car=0.4``); a spec of numbers only
    (``0.3,0.4``) is several single thresholds, as this option read before per-class ones."""
    out: list[ScoreThreshold] = []
    for spec in specs:
        parts = [p for p in spec.split(",") if p.strip()]
        singles = all("=" not in p for p in parts)
        out += [ScoreThreshold.parse(p) for p in parts] if singles else [ScoreThreshold.parse(spec)]
    return sorted(set(out), key=lambda t: t.strictness())


def earlier_rows(path: Path, expect: dict[str, Any]) -> dict[ScoreThreshold, dict[str, Any]]:
    """The rows of an earlier output of this script, made with the same setup, method, seeds
    and planner (else ValueError naming the field): their runs need not exist any more."""
    d = json.loads(path.read_text())
    for key, want in expect.items():
        # a planner setting older files lack: they ran with the value that reproduces them
        have = d.get(key, ADDED_LOOP_FIELDS.get(("planner", key)))
        if have != want:
            raise ValueError(f"{path}: {key} {have!r}, not {want!r}; its rows answer another setup")
    return {ScoreThreshold.parse(t): row for t, row in d["thresholds"].items()}


def work_folder(threshold: ScoreThreshold) -> str:
    return "thr_" + re.sub(r"[^A-Za-z0-9.]+", "_", str(threshold).replace("=", ""))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="multi-resolution model .safetensors")
    ap.add_argument("--latency", required=True, help="its latency JSON (`mural calibrate`)")
    ap.add_argument("--force-latency", action="store_true",
                    help="accept a latency JSON measured on other weights of the same model "
                    "and grids (as closed_loop.py)")
    ap.add_argument("--vel-sigma", type=parse_vel_sigma, default="measured",
                    help="the detector's velocity noise for the tracker (as closed_loop.py)")
    ap.add_argument("--thresholds", nargs="+", default=["0.3,0.4"],
                    help="thresholds to try, space-separated: each one score (0.4) or a "
                    "default and per-class scores (0.3,car=0.4); 0.3,0.4 is two single ones")
    ap.add_argument("--method", default="mural", help="the method whose threshold is chosen")
    ap.add_argument("--first-seed", type=int, default=2000)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--still-yaw", choices=("latest", "narrowest"), default="latest",
                    help="how the planner lays out a still vehicle's box: by its latest yaw "
                    "(the default planner) or the least-reaching of its recent ones "
                    "(PlannerConfig.still_narrowest_yaw)")
    ap.add_argument("--stop-hold", type=float, default=DEFAULT_LOOP.planner.stop_hold,
                    help="seconds a moving track that stopped the ego stays a conflict "
                    "(PlannerConfig.stop_hold; 0: off; default "
                    f"{DEFAULT_LOOP.planner.stop_hold:g}, the default planner's)")
    ap.add_argument("--creep-speed", type=float, default=DEFAULT_LOOP.planner.creep_speed,
                    help="m/s the ego edges past a still vehicle beside the corridor whose box "
                    "reaches in (PlannerConfig.creep_speed; 0: it stops; default "
                    f"{DEFAULT_LOOP.planner.creep_speed:g}, the default planner's)")
    ap.add_argument("--hold-anywhere", action="store_true",
                    help="a held track is a conflict wherever it is predicted ahead of the "
                    "ego's centre, oncoming ones too (PlannerConfig.hold_ahead_only off, the "
                    "planner before 2026-12-20)")
    ap.add_argument("--compare", nargs="*", type=Path, default=[],
                    help="earlier outputs of this script (same checkpoint, latency, seeds, "
                    "method and planner): their rows join the choice without running again")
    ap.add_argument("--work", default=str(RESULTS / "score_threshold_runs"),
                    help="run JSONs, one folder per threshold (resumable)")
    ap.add_argument("--out", default=str(RESULTS / "score_threshold.json"))
    return ap


def main() -> int:
    ap = _parser()
    args = ap.parse_args()
    try:
        thresholds = parse_thresholds(args.thresholds)
    except ScoreThresholdError as err:
        ap.error(f"--thresholds: {err}")
    if not thresholds:
        ap.error("--thresholds: give at least one")

    t0 = time.perf_counter()
    base = load_sim_setup(args.checkpoint, args.latency, vel_sigma=args.vel_sigma,
                          force_latency=args.force_latency)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    loop = dataclasses.replace(DEFAULT_LOOP, planner=dataclasses.replace(
        DEFAULT_LOOP.planner, still_narrowest_yaw=args.still_yaw == "narrowest",
        stop_hold=args.stop_hold, creep_speed=args.creep_speed,
        hold_ahead_only=not args.hold_anywhere))
    hold = f"_hold{args.stop_hold:g}" + ("" if args.hold_anywhere else "ahead")
    planner = (f"{args.still_yaw}_yaw" + (hold if args.stop_hold else "")
               + (f"_creep{args.creep_speed:g}" if args.creep_speed else ""))
    rows: dict[ScoreThreshold, dict[str, Any]] = {}
    for thr in thresholds:
        setup = dataclasses.replace(base, score_threshold=thr)
        try:
            records = run_many(setup, list(SCENARIOS), [args.method], seeds,
                               Path(args.work) / planner / work_folder(thr),
                               loop)
        except StaleRunError as err:
            print(f"score_threshold: error: {err}", file=sys.stderr)
            return 2
        rows[thr] = summarize(records)["methods"][args.method]
    setup_info = {k: v for k, v in base.describe().items() if k != "score_threshold"}
    setup_info["latency_file"] = args.latency
    if args.force_latency:  # only then: older outputs, all unforced, lack the field
        setup_info["latency_forced"] = True
    expect = {"setup": setup_info, "method": args.method, "seeds": list(seeds),
              "still_yaw": args.still_yaw, "stop_hold": args.stop_hold,
              "creep_speed": args.creep_speed, "hold_ahead_only": not args.hold_anywhere}
    for path in args.compare:
        try:
            for thr, row in earlier_rows(path, expect).items():
                rows.setdefault(thr, row)
        except (OSError, ValueError, KeyError) as err:
            print(f"score_threshold: error: --compare {err}", file=sys.stderr)
            return 2
    rows = dict(sorted(rows.items(), key=lambda kv: kv[0].strictness()))
    chosen = choose(rows)
    atomic_write_json(Path(args.out), {
        "benchmark": "score_threshold", "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine_info(), "setup": setup_info,
        "method": args.method, "seeds": list(seeds), "still_yaw": args.still_yaw,
        "stop_hold": args.stop_hold, "creep_speed": args.creep_speed,
        "hold_ahead_only": not args.hold_anywhere, "compared_from": [str(p) for p in args.compare],
        "rule": "every dense-urban run completed; then fewest hazard collisions; ties: higher",
        "thresholds": {str(t): r for t, r in rows.items()},
        "chosen": None if chosen is None else str(chosen), "default_score": DEFAULT_SCORE,
        "wall_s": time.perf_counter() - t0})
    for t, r in rows.items():
        d, h = r["dense"], r["hazard"]
        print(f"threshold {t}: dense {d['completed']}/{d['runs']} completed, median "
              f"{d['median_time_s']:.2f} s; hazard collisions {h['collisions']}/{h['runs']}")
    print(f"chosen: {chosen} (DEFAULT_SCORE {DEFAULT_SCORE}); wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
