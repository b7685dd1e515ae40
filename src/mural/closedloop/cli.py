"""``mural sim``: closed-loop driving runs and their report (:func:`add_sim_parser` is
``mural.cli.build_parser``'s hook for it)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mural.closedloop.methods import DEFAULT_ASSOCIATION_SCORE, DEFAULT_SCORE
from mural.closedloop.scenarios import HAZARD_SCENARIOS, SCENARIOS
from mural.closedloop.score import ScoreThreshold, ScoreThresholdError, parse_score

DESCRIPTION = """\
Closed-loop driving in the built-in simulator (MURAL, "Closed-loop evaluation"). The ego
(kinematic bicycle) follows the scenario's route; the LiDAR sweeps (20 Hz) come from the world
as it is at each instant and are merged into 10-sweep keyframes as in training; a detection
job runs on the newest keyframe whenever the detector is idle, with the deadline
d = BASE - SLOPE * v ms (v in m/s; the paper's 250 - 12.5 v), and its result reaches the
tracker (constant-velocity Kalman filter; Hungarian association in ByteTrack's two stages:
confident boxes first, then weaker ones down to --association-score for the tracks left) only
after its latency; the planner stops for predicted conflicts in the ego corridor (it creeps
past a still vehicle beside the lane whose box reaches in), slows near pedestrians at its edge
and accelerates otherwise. Collisions come from the true geometry.

Timing: emulated (default; deterministic per seed) takes each job's latency from the latency
profile (`mural calibrate`) scaled to a slower device, by --device-factor or so that the finest
resolution's p99 takes --finest-latency-ms (as the paper emulated an Orin); measured uses this
machine's clock.

Scenarios: dense_urban (completion time, false-positive rate), truck, merge, jaywalker
(hazards at about 8 m/s: collisions). Methods: mural, fixed:SIZE (e.g. fixed:0.25, the
checkpoint at one pillar size), oracle or oracle:MS (true boxes of what the sweep saw, after
MS milliseconds). One JSON per run under OUT/runs, with its per-frame trace (deadline,
resolution and why the scheduler chose it, latency, boxes) and the planner's command at each
step; finished runs are skipped, so a killed command resumes. Then OUT/closed_loop.json,
closed_loop.md (tables) and closed_loop_strip.png. Both list each hazard collision link by
link (closed_loop_collisions.png draws them): when the hazard started, when a detection first
lay on it and reached the tracker, when the tracker could confirm it, when the planner first
stopped, and the first of these links from which a full brake could no longer have stopped
short: detected too late, confirmed too late, or tracked in time but stopped late.
"""


def _methods(text: str) -> list[str]:
    out = [m.strip() for m in text.split(",") if m.strip()]
    if not out:
        raise argparse.ArgumentTypeError("expected comma-separated methods, e.g. mural,fixed:0.25")
    return out


def _scenarios(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    expanded: list[str] = []
    for n in names:
        expanded += list(HAZARD_SCENARIOS) if n == "hazards" else [n]
    bad = [n for n in expanded if n not in SCENARIOS]
    if bad or not expanded:
        raise argparse.ArgumentTypeError(
            f"unknown scenario(s) {bad or text!r}; choose from {', '.join(SCENARIOS)} or hazards")
    return expanded


def add_sim_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``sim`` to a ``mural`` subparsers object; returns the new parser."""
    p = subparsers.add_parser(
        "sim", help="closed-loop driving: MURAL vs fixed resolutions in the simulator",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", type=_scenarios, required=True,
                   help=f"comma-separated: {', '.join(SCENARIOS)}, or hazards (all three)")
    p.add_argument("--method", type=_methods, default=["mural"],
                   help="comma-separated: mural, mural:trained (no synthesized sizes), fixed:SIZE, "
                   "oracle[:MS] (default mural)")
    p.add_argument("--runs", type=int, default=10, help="seeds per scenario (default 10)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--checkpoint", default=None, help="model .safetensors (not for oracle)")
    p.add_argument("--latency", default=None, help="latency JSON from `mural calibrate`")
    p.add_argument("--timing", choices=("emulated", "measured"), default="emulated",
                   help="latency from the profile (deterministic) or this machine's clock")
    p.add_argument("--device-factor", type=float, default=None,
                   help="emulated: scale every latency by this (overrides --finest-latency-ms)")
    p.add_argument("--finest-latency-ms", type=float, default=250.0,
                   help="emulated: scale so the finest resolution's p99 takes this (default 250)")
    p.add_argument("--deadline", default="250,12.5",
                   help="BASE,SLOPE of d = BASE - SLOPE * v in ms (default 250,12.5)")
    p.add_argument("--score-threshold", type=parse_score_threshold, default=DEFAULT_SCORE,
                   help="detections below this score are dropped: one score, or a default "
                   f"and per-class scores, e.g. 0.3,car=0.4 (default {DEFAULT_SCORE})")
    p.add_argument("--association-score", type=parse_association_score,
                   default=DEFAULT_ASSOCIATION_SCORE,
                   help="boxes under --score-threshold but at least this may keep a track "
                   "alive (never start one), as in ByteTrack; 'none' drops them (default "
                   f"{DEFAULT_ASSOCIATION_SCORE if DEFAULT_ASSOCIATION_SCORE is not None else 'none'})")
    p.add_argument("--force-latency", action="store_true",
                   help="use a latency file measured on other weights of the same model")
    p.add_argument("--vel-sigma", type=parse_vel_sigma, default="measured",
                   help="the detector's velocity noise for the tracker, m/s; 'measured' "
                   "(default: the model's mAVE on 40 simulated val keyframes, under a "
                   "minute), 'measured-per-class' (each class's AVE there, the mean for "
                   "classes without one) or 'tracker' (the tracker config's 1 m/s)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sim)
    return p


def parse_association_score(text: str) -> float | None:
    """``--association-score``: a score in [0, 1], or ``none``."""
    if text.strip().lower() == "none":
        return None
    try:
        return parse_score(text, "association score (or none)")
    except ScoreThresholdError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def parse_score_threshold(text: str) -> ScoreThreshold:
    """``--score-threshold``: ``0.4`` or ``0.3,car=0.4``."""
    try:
        return ScoreThreshold.parse(text)
    except ScoreThresholdError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def parse_vel_sigma(text: str) -> float | str | None:
    """``--vel-sigma``: m/s, ``measured``, ``measured-per-class`` or ``tracker`` (None: the
    tracker config's)."""
    if text in ("measured", "measured-per-class", "tracker"):
        return None if text == "tracker" else text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected m/s, 'measured', 'measured-per-class' or 'tracker', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"velocity noise must be positive m/s, got {text}")
    return value


def _deadline(text: str):  # noqa: ANN202 - DeadlineMap, imported lazily
    from mural.closedloop.loop import DeadlineMap

    try:
        base, slope = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--deadline {text!r}: expected BASE,SLOPE in ms, e.g. 250,12.5") from None
    return DeadlineMap(base, slope)


def cmd_sim(args: argparse.Namespace) -> None:
    from dataclasses import replace

    from mural.closedloop.loop import DEFAULT_LOOP
    from mural.closedloop.report import write_report
    from mural.closedloop.runner import load_sim_setup, run_many

    if args.runs < 1:
        raise ValueError(f"--runs must be at least 1, got {args.runs}")
    uses_model = any(not m.startswith("oracle") for m in args.method)
    if args.checkpoint is None and uses_model:
        raise ValueError("--checkpoint is needed for methods other than oracle (the shipped "
                         "closed-loop model: --checkpoint reference/mural_pp_drive.safetensors "
                         "--latency benchmarks/results/stage_mix_recal/"
                         "profile_b_eight_slots.json --force-latency)")
    setup = load_sim_setup(args.checkpoint, args.latency, args.timing, args.device_factor,
                           args.finest_latency_ms, args.score_threshold, args.force_latency,
                           args.vel_sigma if uses_model else None, args.association_score)
    config = replace(DEFAULT_LOOP, deadline=_deadline(args.deadline))
    seeds = list(range(args.seed, args.seed + args.runs))
    records = run_many(setup, args.scenario, args.method, seeds, args.out, config,
                       progress=not args.no_progress)
    strip = next((r for r in records if r["trace"]["snapshots"]), None)
    paths = write_report(records, Path(args.out), {"setup": setup.describe()}, strip)
    print(Path(paths["markdown"]).read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
