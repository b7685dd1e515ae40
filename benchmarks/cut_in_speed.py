"""How fast is the ego going when the merge car starts to cut in, per method?

``merge``'s car cuts in once the ego is a set gap behind it, so the ego's speed at that moment
decides how much room there is to react. A method that has already slowed for something else
(a false positive, a parked car read as moving) meets the cut-in slower and has more time,
whatever its reading of the cut itself. This runs the closed loop as ``closed_loop.py`` does
(emulated latency, the committed profile) and records, per method and seed, the ego's speed
at the cut's start and whether the run collided.

``benchmarks/results/cut_in_speed.json``:

    .venv/bin/python benchmarks/cut_in_speed.py --checkpoint reference/mural_pp_drive.safetensors

(the committed JSON: the model shipped before drive5hl, on ``closed_loop_latency_profile.json``).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mural.atomic import atomic_write_json
from mural.closedloop.loop import DEFAULT_LOOP, RunTrace, run_closed_loop
from mural.closedloop.runner import load_sim_setup
from mural.closedloop.scenarios import build_scenario
from mural.eval.deadline import machine_info

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import git_commit, repo_path  # noqa: E402
from shipped_setup import PROFILE, VEL_SIGMA  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def speed_at(trace: RunTrace, t: float) -> float | None:
    """The ego's speed (m/s) at time ``t`` of a run, None when ``t`` is not a time (the cut
    never started: the run ended first)."""
    if not math.isfinite(t):
        return None
    ego = np.asarray(trace.ego)
    return float(np.interp(t, ego[:, 0], ego[:, 4]))


def summarize(runs: list[dict[str, Any]], methods: list[str]) -> dict[str, dict[str, Any]]:
    """Per method: runs, hazard collisions, the median speed at the cut (over the runs whose
    cut started) and how many met it at full speed."""
    summary = {}
    for m in methods:
        mine = [r for r in runs if r["method"] == m]
        speeds = [r["speed_at_cut_mps"] for r in mine if r["speed_at_cut_mps"] is not None]
        summary[m] = {"runs": len(mine), "collisions": sum(r["collided"] for r in mine),
                      "median_speed_at_cut_mps": statistics.median(speeds) if speeds else None,
                      "at_full_speed": sum(r["at_full_speed"] for r in mine)}
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default="reference/mural_pp_drive.safetensors")
    p.add_argument("--methods", default="mural,fixed:0.25,fixed:0.32,fixed:0.5",
                   help="comma-separated closed-loop methods (default: MURAL and three fixed sizes)")
    p.add_argument("--seeds", type=int, default=10, help="merge seeds from 0 (default 10)")
    p.add_argument("--latency", default=str(PROFILE),
                   help="latency profile of the checkpoint's sizes (default: the closed loop's; "
                   "used whatever weights it was measured on)")
    p.add_argument("--out", default=str(RESULTS / "cut_in_speed.json"))
    args = p.parse_args(argv)
    setup = load_sim_setup(args.checkpoint, args.latency, force_latency=True,
                           vel_sigma=VEL_SIGMA)
    methods = [m for m in args.methods.split(",") if m]
    built = {m: setup.method(m) for m in methods}  # one per method, as closed_loop.py builds
    runs = []
    jobs = [(m, seed) for m in methods for seed in range(args.seeds)]
    for m, seed in tqdm(jobs, desc="merge runs", unit="run"):
        scenario = build_scenario("merge", seed)
        metrics, trace = run_closed_loop(scenario, built[m], DEFAULT_LOOP)
        speed = speed_at(trace, scenario.scripted[0].t_trigger)
        runs.append({"method": m, "seed": seed, "speed_at_cut_mps": speed,
                     # within 0.1 m/s of the scenario's cruise speed: it had not slowed
                     "at_full_speed": speed is not None and speed >= scenario.target_speed - 0.1,
                     "collided": metrics.hazard_collision})
    summary = summarize(runs, methods)
    atomic_write_json(Path(args.out), {
        "benchmark": "cut_in_speed", "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "commit": git_commit(), "checkpoint": repo_path(Path(args.checkpoint)),
        "setup": setup.describe(), "machine": machine_info(), "summary": summary, "runs": runs})
    for m, s in summary.items():
        print(f"{m}: {s['collisions']}/{s['runs']} collisions, median speed at the cut "
              f"{s['median_speed_at_cut_mps']} m/s, {s['at_full_speed']} at full speed")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
