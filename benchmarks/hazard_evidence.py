"""What did the detector and the tracker say of the hazard before each collision?

The collision anatomy (``collisions`` in a closed_loop.py output) says at which link each
hazard collision lost its time; "tracked in time, stopped late" leaves open whether the
planner misread good evidence or the evidence was poor, as a record keeps neither the
detector's velocities nor the tracks' states. This script runs each hazard collision of one
method again (emulated timing is deterministic: it checks that the run collides at the same
instant as its results say) with :class:`mural.closedloop.evidence.EvidenceLog` watching, and
writes per collision, from the hazard's start to the planner's first stop (or the hit):

- ``lag_m``: how much farther from the ego's path the box on the hazard stood than the truth
  at its keyframe (median; the merged 10 sweeps smear a moving object back along its way);
- ``flipped``: boxes turned round (heading more than 90 degrees off: a velocity backwards);
- ``true_toward`` / ``box_toward`` / ``track_toward``: the speed towards the ego's path of the
  truth, of the detector's velocity and of the confirmed track the planner read (medians);
- ``held_still``: results after which the planner held that track still.

Outputs ``benchmarks/results/hazard_evidence.json`` and ``hazard_evidence.png`` (per
collision: the hazard's lateral offset from the path and its speed towards it, truth, boxes
and track, with the stop and the hit marked):

    .venv/bin/python benchmarks/hazard_evidence.py --checkpoint reference/mural_pp_drive.safetensors \\
        --latency benchmarks/results/closed_loop_latency_profile.json --vel-sigma 2.567545307631307 \\
        --method mural
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from tqdm import tqdm

from mural.anytime.latency import LatencyFileError
from mural.atomic import atomic_write, atomic_write_json
from mural.closedloop.cli import parse_association_score, parse_score_threshold, parse_vel_sigma
from mural.closedloop.evidence import EvidenceLog, median_or_none, summarize
from mural.closedloop.loop import DEFAULT_LOOP, HazardTrack, RunTrace, run_closed_loop
from mural.closedloop.methods import DEFAULT_ASSOCIATION_SCORE, DEFAULT_SCORE
from mural.closedloop.runner import DETECTOR_SETUP, SimSetup, load_sim_setup, same_loop
from mural.closedloop.scenarios import HAZARD_SCENARIOS, build_scenario
from mural.eval.deadline import machine_info
from mural.models.checkpoint import CheckpointError

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


CONTEXT_S = 0.5  # s of evidence kept before the hazard's start


class NotReproduced(RuntimeError):
    """A run did not end as its results said: another code version or setup."""


def reacted_at(trace: RunTrace, hazard: int, since: float) -> float | None:
    """The first plan step from ``since`` on at which the planner stopped for the hazard's
    track (None: never)."""
    return next((e[0] for e, read in zip(trace.ego, trace.hazard_tracks, strict=True)
                 if e[0] >= since - 1e-9 and read[hazard] == HazardTrack.CONFLICT), None)


def replay(setup: SimSetup, scenario: str, method: str, seed: int,
           hit_at: float | None) -> dict[str, Any]:
    """One hazard run again with the evidence log; it must hit at ``hit_at`` (None: not hit)
    as the results say. The summary's window runs from the hazard's start to the planner's
    first stop for it (or the hit, or the run's end)."""
    log = EvidenceLog()
    metrics, trace = run_closed_loop(build_scenario(scenario, seed),
                                     setup.method(method, seed), DEFAULT_LOOP, log)
    hit = metrics.collision_time if metrics.hazard_collision else None
    if (hit is None) != (hit_at is None) or (hit is not None and abs(hit - hit_at) > 1e-6):
        raise NotReproduced(f"{scenario} seed {seed}: the results hit the hazard at {hit_at}, "
                            f"the run again at {hit}")
    hazard = metrics.collision_hazard if metrics.collision_hazard is not None else 0
    start = metrics.hazard_starts[hazard] or 0.0
    reacted = reacted_at(trace, hazard, start)
    until = reacted if reacted is not None else (hit if hit is not None else metrics.sim_time)
    return {"scenario": scenario, "seed": seed, "collision_at": hit, "started_at": start,
            "reacted_at": reacted,
            "summary": summarize(log.rows, hazard, start, until).to_dict(),
            "rows": [_rounded(asdict(r)) for r in log.rows
                     if r.hazard == hazard and r.keyframe_time >= start - CONTEXT_S]}


def aggregate(runs: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per scenario and outcome (hit / not hit): runs, and medians over them of the reaction
    time from the start and of each summary speed."""
    out: dict[str, dict[str, Any]] = {}
    for r in runs:
        key = f"{r['scenario']} {'hit' if r['collision_at'] is not None else 'not hit'}"
        out.setdefault(key, {"runs": []})["runs"].append(r)
    for group in out.values():
        rs = group.pop("runs")
        group.update(runs=len(rs),
                     reaction_s=median_or_none([r["reacted_at"] - r["started_at"]
                                                for r in rs if r["reacted_at"] is not None]),
                     never_reacted=sum(r["reacted_at"] is None for r in rs),
                     **{k: median_or_none([r["summary"][k] for r in rs
                                           if r["summary"][k] is not None])
                        for k in ("lag_m", "true_toward", "box_toward", "track_toward")})
    return dict(sorted(out.items()))


def check_setup(results: dict[str, Any], setup: SimSetup) -> str | None:
    """Why ``results`` were not made with ``setup`` and the default loop (None: they were)."""
    have, want = results.get("setup", {}), setup.describe()
    for key in DETECTOR_SETUP:
        if have.get(key) != want.get(key):
            return f"{key} {have.get(key)!r}, not {want.get(key)!r}"
    if same_loop(results.get("loop", {}), DEFAULT_LOOP):
        return None
    return "other loop settings than the defaults"


#: collisions drawn at most (the first, by scenario and seed): a fixed size's 55 would make a
#: picture 12,000 pixels tall
MAX_PICTURED = 8


def plot(cases: list[dict[str, Any]], path: Path) -> Path:
    """Per collision (the first :data:`MAX_PICTURED`): offset from the path and speed towards
    it, truth, boxes and track."""
    from matplotlib.figure import Figure

    shown, cases = len(cases), cases[:MAX_PICTURED]
    fig = Figure(figsize=(10, 2.4 * len(cases)))
    axes = fig.subplots(len(cases), 2, squeeze=False)
    for (a_off, a_vel), case in zip(axes, cases, strict=True):
        rows = case["rows"]
        times = [r["keyframe_time"] for r in rows] + [r["time"] for r in rows]
        for ax, key, unit in ((a_off, "offset", "offset from path (m)"),
                              (a_vel, "toward", "towards path (m/s)")):
            # the offset's side does not matter here, its distance from the path does
            def value(reading: dict[str, Any], key: str = key) -> float:
                return abs(reading[key]) if key == "offset" else reading[key]

            for source, when, fmt, style, label in (
                    ("truth", "keyframe_time", "k-", {}, "truth (keyframe)"),
                    ("box", "keyframe_time", "o", {"color": "tab:orange"}, "box (its keyframe)"),
                    ("track", "time", "s-", {"color": "tab:blue", "ms": 3}, "track (delivery)")):
                seen = [r for r in rows if r[source]]
                ax.plot([r[when] for r in seen], [value(r[source]) for r in seen], fmt,
                        label=label, **style)
            for x, color in ((case["reacted_at"], "g"), (case["collision_at"], "r")):
                if x is not None:
                    ax.axvline(x, color=color, linestyle="--", linewidth=0.8)
            ax.set_ylabel(unit, fontsize=8)
            ax.set_xlim(min(times) - 0.05, case["collision_at"] + 0.05)
        read = f", read as {case['read_as']}" if case.get("read_as") else ""
        a_off.set_title(f"{case['scenario']} seed {case['seed']}: {case['verdict']}{read}",
                        fontsize=9, loc="left")
    axes[0][0].legend(fontsize=7)
    more = f"; the first {len(cases)} of {shown} collisions" if shown > len(cases) else ""
    fig.suptitle("Dashed: the planner's first stop for the hazard (green) and the hit (red)"
                 + more, fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("sim time (s)", fontsize=8)
    fig.tight_layout()
    return atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=90))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="the checkpoint the runs were made with (required "
                    "unless --plot-only)")
    ap.add_argument("--latency", help="their latency JSON (required unless --plot-only)")
    ap.add_argument("--force-latency", action="store_true",
                    help="as closed_loop.py's (a latency JSON of other weights)")
    ap.add_argument("--vel-sigma", type=parse_vel_sigma, default="measured",
                    help="as closed_loop.py's; it must match the runs' setup")
    ap.add_argument("--score-threshold", type=parse_score_threshold, default=DEFAULT_SCORE)
    ap.add_argument("--association-score", type=parse_association_score,
                    default=DEFAULT_ASSOCIATION_SCORE)
    ap.add_argument("--results", default=str(RESULTS / "collision_anatomy" / "closed_loop.json"),
                    help="a closed_loop.py closed_loop.json with its collisions, made with the "
                    "default loop settings")
    ap.add_argument("--method", default="mural", help="whose collisions (default mural)")
    ap.add_argument("--out", default=str(RESULTS / "hazard_evidence.json"))
    ap.add_argument("--plot-only", action="store_true",
                    help="draw --out's picture again from its JSON, running nothing")
    return ap


def main() -> None:
    ap = _parser()
    args = ap.parse_args()
    if not args.plot_only and not (args.checkpoint and args.latency):
        ap.error("--checkpoint and --latency are required (unless --plot-only)")
    if args.plot_only:
        out = Path(args.out)
        try:
            runs = json.loads(out.read_text())["runs"]
        except (OSError, json.JSONDecodeError, KeyError) as err:
            sys.exit(f"hazard_evidence: error: cannot read the runs of {out}: {err}")
        print(f"wrote {plot([r for r in runs if r['collision_at'] is not None], out.with_suffix('.png'))}")
        return
    try:
        setup = load_sim_setup(args.checkpoint, args.latency, "emulated", None, 250.0,
                               args.score_threshold, args.force_latency, args.vel_sigma,
                               args.association_score)
    except (OSError, CheckpointError, LatencyFileError) as err:
        sys.exit(f"hazard_evidence: error: {err}")
    try:
        results = json.loads(Path(args.results).read_text())
    except (OSError, json.JSONDecodeError) as err:
        sys.exit(f"hazard_evidence: error: cannot read {args.results}: {err}")
    if why := check_setup(results, setup):
        sys.exit(f"hazard_evidence: error: {args.results} was made with {why}; give the "
                 "flags its setup had")
    hits = {(c["scenario"], c["seed"]): c for c in results.get("collisions", [])
            if c["method"] == args.method}
    seeds = range(results["first_seed"], results["first_seed"] + results["seeds"])
    jobs = [(sc, seed) for sc in results["scenarios"] if sc in HAZARD_SCENARIOS for seed in seeds]
    runs = []
    for sc, seed in tqdm(jobs, desc=f"replaying {args.method}", unit="run"):
        try:
            hit = hits.get((sc, seed))
            run = replay(setup, sc, args.method, seed, hit and hit["collision_at"])
        except NotReproduced as err:
            sys.exit(f"hazard_evidence: error: {err}")
        if hit:
            run.update(verdict=hit["verdict"], read_as=hit.get("read_as"))
        runs.append(run)
    cases = [r for r in runs if r["collision_at"] is not None]
    for r in runs:
        if r["collision_at"] is None:
            del r["rows"]  # the picture shows the collisions only
    out = Path(args.out)
    atomic_write_json(out, {"benchmark": "hazard_evidence",
                            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                            "results": _shown(Path(args.results)), "method": args.method,
                            "setup": setup.describe(), "machine": machine_info(),
                            "by_outcome": aggregate(runs), "runs": runs})
    plot(cases, out.with_suffix(".png"))
    for key, group in aggregate(runs).items():
        print(key, group)
    print(f"wrote {out} and {out.with_suffix('.png')}")


def _shown(path: Path) -> str:
    """``path`` relative to the repository where it lies inside it."""
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def _rounded(obj: Any) -> Any:
    """``obj`` with its floats to 3 decimals (nested dicts too)."""
    if isinstance(obj, float):
        return round(obj, 3)
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    return obj


if __name__ == "__main__":
    main()
