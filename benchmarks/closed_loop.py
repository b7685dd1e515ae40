"""Closed-loop driving: every scenario x method x seed (MURAL, "Closed-loop evaluation").

Runs dense_urban, truck, merge and jaywalker, each over ``--seeds`` seeds, for MURAL, three
fixed resolutions of the same checkpoint and two oracles (true boxes after 50 ms and 400 ms:
the scenarios' sanity rows; the slow oracle shows the hazards punish latency), with emulated
timing (deterministic per seed; the latency profile scaled so that the finest resolution's p99
takes ``--finest-latency-ms``, as the paper emulated an Orin). One JSON per run under
``--work``/runs (finished runs are skipped: a killed benchmark resumes where it stopped), a
tqdm bar over runs; then:

- benchmarks/results/closed_loop.json: the two tables' numbers per method, the checks against
  the targets, the setup and machine, a timestamp;
- benchmarks/results/closed_loop.md: the tables (dense urban and hazards side by side);
- benchmarks/results/closed_loop_strip.png: one MURAL hazard run (BEV, detections, the chosen
  resolution and deadline per frame); closed_loop_latency.png: latency per method.

    .venv/bin/python benchmarks/closed_loop.py --checkpoint runs/mural_pp/model.safetensors \\
        --latency runs/mural_pp/latency.json [--seeds 10] [--methods mural,fixed:0.25,...]

Cost: every run casts 20 sweeps per simulated second and calls the detector every job
(emulated latency costs no sim time but the forward pass costs wall time); the per-run wall
time is in each run's JSON (``metrics.wall_s``, ``metrics.detector_wall_s``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from mural.anytime.latency import LatencyFileError
from mural.atomic import atomic_write
from mural.closedloop.cli import (  # noqa: E402
    parse_association_score,
    parse_score_threshold,
    parse_vel_sigma,
)
from mural.closedloop.loop import DEFAULT_LOOP, LoopConfig  # noqa: E402
from mural.closedloop.methods import DEFAULT_ASSOCIATION_SCORE, DEFAULT_SCORE  # noqa: E402
from mural.closedloop.report import method_order, write_report  # noqa: E402
from mural.closedloop.runner import (  # noqa: E402
    RECORD_VERSION,
    StaleRunError,
    load_sim_setup,
    loop_dict,
    run_many,
)
from mural.closedloop.scenarios import SCENARIOS  # noqa: E402
from mural.eval.deadline import machine_info  # noqa: E402
from mural.models.checkpoint import CheckpointError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def default_methods(model: Any) -> list[str]:
    """MURAL, the checkpoint's trained resolutions as fixed baselines, two oracles."""
    sizes = sorted(r.pillar_size for r in model.resolutions if not r.synthesized)
    return ["mural", *[f"fixed:{s:g}" for s in sizes], "oracle:50", "oracle:400"]


def plot_latency(records: list[dict[str, Any]], path: Path) -> Path:
    """Mean latency per method and scenario kind, with the deadline at 8 m/s marked."""
    from matplotlib.figure import Figure

    methods = method_order([r["metrics"]["method"] for r in records])
    fig = Figure(figsize=(7, 3.5))
    ax = fig.add_subplot()
    width = 0.38
    for j, kind in enumerate(("dense", "hazard")):
        vals = []
        for m in methods:
            lat = [f["latency_ms"] for r in records if r["metrics"]["method"] == m
                   and r["metrics"]["kind"] == kind for f in r["trace"]["frames"]]
            vals.append(float(np.mean(lat)) if lat else 0.0)
        ax.bar(np.arange(len(methods)) + (j - 0.5) * width, vals, width, label=kind)
    ax.axhline(150.0, color="k", linestyle="--", linewidth=0.8, label="deadline at 8 m/s")
    ax.set_xticks(np.arange(len(methods)), methods, fontsize=8)
    ax.set(ylabel="mean latency (ms)", title="Closed loop: detection latency per method")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=100))


def _loop_config(args: argparse.Namespace) -> LoopConfig:
    """The loop the flags ask for (the library's defaults otherwise)."""
    return dataclasses.replace(
        DEFAULT_LOOP, sweeps=args.sweeps,
        tracker=dataclasses.replace(DEFAULT_LOOP.tracker,
                                    tentative_confirms_only=args.tentative_confirms_only,
                                    use_velocity=not args.no_detector_velocity,
                                    velocity_along_only=args.velocity_along_only,
                                    score_noise=args.score_noise,
                                    score_noise_ref=args.score_noise_ref,
                                    score_noise_velocity=not args.score_noise_positions_only,
                                    accel_sigma=args.accel_sigma),
        planner=dataclasses.replace(DEFAULT_LOOP.planner, young_hits=args.young_hits))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="multi-resolution model .safetensors")
    ap.add_argument("--latency", required=True, help="its latency JSON (`mural calibrate`)")
    ap.add_argument("--force-latency", action="store_true",
                    help="accept a latency JSON measured on other weights of the same model "
                    "and resolutions (emulated stage times depend on the architecture and the "
                    "active cells, not on the weights' values)")
    ap.add_argument("--vel-sigma", type=parse_vel_sigma, default="measured",
                    help="the detector's velocity noise for the tracker: m/s, 'measured' "
                    "(default: the model's mAVE on simulated val keyframes), "
                    "'measured-per-class' (each class's AVE there) or 'tracker'")
    ap.add_argument("--score-threshold", type=parse_score_threshold, default=DEFAULT_SCORE,
                    help="detections below it never reach the tracker: one score or per "
                    f"class, e.g. 0.3,car=0.4 (default {DEFAULT_SCORE})")
    ap.add_argument("--association-score", type=parse_association_score,
                    default=DEFAULT_ASSOCIATION_SCORE,
                    help="boxes under the threshold but at least this may keep a track alive, "
                    "never start one (RuntimeMethod.association_score); 'none': dropped")
    ap.add_argument("--tentative-confirms-only", action="store_true",
                    help="the weak boxes update only tracks not yet confirmed "
                    "(TrackerConfig.tentative_confirms_only)")
    ap.add_argument("--no-detector-velocity", action="store_true",
                    help="the tracker's filter measures positions only, not the detector's "
                    "velocities (TrackerConfig.use_velocity off)")
    ap.add_argument("--velocity-along-only", action="store_true",
                    help="the filter measures only the detector velocity's component along the "
                    "ego's heading; motion across it comes from the positions "
                    "(TrackerConfig.velocity_along_only)")
    ap.add_argument("--score-noise", action=argparse.BooleanOptionalAction,
                    default=DEFAULT_LOOP.tracker.score_noise,
                    help="a detection's position and velocity noise in the tracker's filter "
                    "scales with 1 - its score, as StrongSORT's NSA Kalman filter does "
                    f"(TrackerConfig.score_noise; default {DEFAULT_LOOP.tracker.score_noise})")
    ap.add_argument("--score-noise-ref", type=float, default=DEFAULT_LOOP.tracker.score_noise_ref,
                    help="with --score-noise, the score whose box gets the filter's noise as "
                    "it is (TrackerConfig.score_noise_ref; default "
                    f"{DEFAULT_LOOP.tracker.score_noise_ref}: StrongSORT's 1 - score)")
    ap.add_argument("--score-noise-positions-only", action="store_true",
                    help="with --score-noise, scale the position noise only: the velocity "
                    "noise stays --vel-sigma (TrackerConfig.score_noise_velocity off)")
    ap.add_argument("--accel-sigma", type=float, default=DEFAULT_LOOP.tracker.accel_sigma,
                    help="the tracker's process noise, m/s^2 of white acceleration: how fast "
                    "a track's velocity may follow a manoeuvre (TrackerConfig.accel_sigma; "
                    f"default {DEFAULT_LOOP.tracker.accel_sigma})")
    ap.add_argument("--young-hits", type=int, default=DEFAULT_LOOP.planner.young_hits,
                    help="vehicle tracks with fewer updates are not held still by their speed "
                    f"noise (PlannerConfig.young_hits; default {DEFAULT_LOOP.planner.young_hits}"
                    ", 0: off)")
    ap.add_argument("--sweeps", type=int, default=DEFAULT_LOOP.sweeps,
                    help=f"sweeps merged per keyframe (default {DEFAULT_LOOP.sweeps}, as the "
                    "models are trained; fewer smear a moving object less but carry fewer "
                    "points, and a model trained on 10 reads its velocity from their spread)")
    ap.add_argument("--methods", default=None, help="comma-separated (default: mural, each "
                    "trained resolution as fixed:SIZE, oracle:50, oracle:400)")
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0,
                    help="seeds run from here (default 0, the evaluation's; the drive model's "
                    "training drives are 1000 on, so choose settings on others, e.g. 2000)")
    ap.add_argument("--dense-seeds", type=int, default=None,
                    help="seeds of dense_urban, whose runs are the longest (default --seeds)")
    ap.add_argument("--finest-latency-ms", type=float, default=250.0)
    ap.add_argument("--work", default=str(RESULTS / "closed_loop_runs"),
                    help="folder of per-run JSONs (resumable)")
    ap.add_argument("--out", default=str(RESULTS))
    return ap


def main() -> None:
    args = _parser().parse_args()

    try:
        loop = _loop_config(args)
    except ValueError as err:
        sys.exit(f"closed_loop: error: {err}")

    import torch

    torch.set_num_threads(1)
    try:
        setup = load_sim_setup(args.checkpoint, args.latency, "emulated", None,
                               args.finest_latency_ms, args.score_threshold, args.force_latency,
                               args.vel_sigma, args.association_score)
    except (OSError, CheckpointError, LatencyFileError) as err:
        sys.exit(f"closed_loop: error: {err}")
    methods = args.methods.split(",") if args.methods else default_methods(setup.model)
    scenarios = [s for s in args.scenarios.split(",") if s]
    t0 = time.perf_counter()
    dense_seeds = args.seeds if args.dense_seeds is None else args.dense_seeds
    try:
        records = [r for name in scenarios for r in run_many(
            setup, [name], methods,
            range(args.first_seed,
                  args.first_seed + (dense_seeds if name == "dense_urban" else args.seeds)),
            args.work, loop)]
    except StaleRunError as err:
        sys.exit(f"closed_loop: error: {err}")
    pictured = [r for r in records if r["trace"]["snapshots"]]
    strip = next((r for r in pictured if r["metrics"]["method"] == "mural"
                  and r["metrics"]["kind"] == "hazard"), pictured[0] if pictured else None)
    extra = {"benchmark": "closed_loop", "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
             "loop": loop_dict(loop),  # the tracker and planner settings the runs used
             "record_version": RECORD_VERSION,  # the loop's version the runs were made with
             "machine": machine_info(),
             "setup": setup.describe() | {"latency_file": args.latency,
                                          "latency_forced": args.force_latency},
             "methods_run": methods,
             "scenarios": scenarios, "seeds": args.seeds, "first_seed": args.first_seed,
             "dense_seeds": dense_seeds,
             "wall_s_this_invocation": time.perf_counter() - t0,
             "wall_s_per_run": {m: float(np.mean([r["metrics"]["wall_s"] for r in records
                                                  if r["metrics"]["method"] == m]))
                                for m in methods}}
    out = Path(args.out)
    paths = write_report(records, out, extra, strip)
    paths["latency"] = plot_latency(records, out / "closed_loop_latency.png")
    print(paths["markdown"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))


if __name__ == "__main__":
    main()
