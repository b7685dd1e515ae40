"""Can the detector see the hazard at all? Detection delay per resolution, latency set aside.

A closed-loop collision has two possible causes: the detector was too slow (latency, what
MURAL's scheduler addresses) or it did not detect the hazard in time at any speed (detection
quality). This script separates them. It drives each hazard scenario with a 50 ms oracle (so
the ego moves as a good detector would make it move) and also runs the checkpoint at each
trained resolution (``--sizes all``: the synthesized ones too), with no latency at all, on
every keyframe where the newest sweep hits the hazard and the hazard is ahead of the ego. Per such keyframe it records the points on the
hazard and, per resolution, the best detection within ``--radius`` m of the hazard's centre
(class, score, centre error).

Per scenario, seed and resolution the summary gives the time from the hazard's emergence
(the start of its last unbroken stretch of visibility, at least 5 points: the oracle's rule)
to its first detection (score at least the
closed loop's threshold, centre within 2 m): the reaction time the detector adds before any
latency. ``benchmarks/results/hazard_visibility.json``:

    .venv/bin/python benchmarks/hazard_visibility.py --checkpoint reference/mural_pp_synth.safetensors
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mural.anytime.timing import apply_resolution
from mural.atomic import atomic_write_json
from mural.closedloop.loop import ClosedLoop
from mural.closedloop.methods import DEFAULT_SCORE, DetectionJob, JobOutcome, Oracle
from mural.closedloop.scenarios import HAZARD_SCENARIOS, build_scenario
from mural.eval.deadline import machine_info
from mural.models.checkpoint import build_from_checkpoint, sha256_file

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
VISIBLE_POINTS = 5  # the oracle's min_points
MATCH_DIST = 2.0  # m: a detection this close to the hazard's centre counts as finding it


@dataclass
class Probe(Oracle):
    """A 50 ms oracle that drives the ego, and on the side runs the model on every job."""

    model: Any = None
    hazard_slot: int = 0  # the hazard's index among the loop's targets
    radius: float = 4.0
    synthesized: bool = False  # probe the synthesized resolutions too
    rows: list[dict[str, Any]] = field(default_factory=list)

    def run(self, job: DetectionJob) -> JobOutcome:
        g = job.gt_boxes[self.hazard_slot]
        points = int(job.gt_points[self.hazard_slot])
        # ahead of the ego, near its path and hit by the newest sweep: the frames that decide
        if points > 0 and -2.0 <= g[0] <= 40.0 and abs(g[1]) <= 20.0:
            self.rows.append({"t": round(job.time, 3), "x": round(float(g[0]), 2),
                              "y": round(float(g[1]), 2), "points": points,
                              "best": self._best(job, g)})
        return super().run(job)

    def _best(self, job: DetectionJob, g: np.ndarray) -> dict[str, Any]:
        sizes = [r for r in self.model.resolutions if self.synthesized or not r.synthesized]
        out: dict[str, Any] = {}
        for name, found in best_near(self.model, job, g, self.radius, sizes).items():
            if found is None:
                out[name] = None
                continue
            d, k = found
            dist = float(np.hypot(d.boxes[k, 0] - g[0], d.boxes[k, 1] - g[1]))
            out[name] = {"class": d.class_names[int(d.labels[k])],
                         "score": round(float(d.scores[k]), 3), "dist": round(dist, 2)}
        return out


def best_near(model: Any, job: DetectionJob, g: np.ndarray, radius: float,
              resolutions: list[Any], min_score: float = 0.0) -> dict[str, tuple[Any, int] | None]:
    """Per resolution: the model's detections on the job's keyframe (ego frame) and the index
    of the highest-scoring one at least ``min_score`` within ``radius`` m of the box ``g``
    (None: nothing there). Shared with ``cut_in.py``."""
    pts = torch.from_numpy(job.keyframe.cloud.points)
    out: dict[str, tuple[Any, int] | None] = {}
    for r in resolutions:
        apply_resolution(model, r)
        d = model.predict([pts])[0]
        near = np.flatnonzero((np.hypot(d.boxes[:, 0] - g[0], d.boxes[:, 1] - g[1]) <= radius)
                              & (d.scores >= min_score))
        out[r.name] = (d, int(near[np.argmax(d.scores[near])])) if len(near) else None
    return out


def probe_run(model: Any, scenario: str, seed: int, radius: float,
              synthesized: bool = False) -> list[dict[str, Any]]:
    sc = build_scenario(scenario, seed)
    probe = Probe(0.05, model=model, radius=radius, synthesized=synthesized)
    loop = ClosedLoop(sc, probe)
    probe.hazard_slot = int(np.flatnonzero(loop.targets == sc.hazards[0])[0])
    loop.run()
    return probe.rows


def emerged_at(rows: list[dict[str, Any]], gap: float = 0.3) -> float | None:
    """Start of the last unbroken stretch in which the hazard is visible: a glimpse far
    away (the truck through its alley) is not what the ego must react to."""
    start = last = None
    for r in rows:
        if r["points"] < VISIBLE_POINTS:
            continue
        if last is None or r["t"] - last > gap:
            start = r["t"]
        last = r["t"]
    return start


def reaction(rows: list[dict[str, Any]], res: str, threshold: float) -> dict[str, Any]:
    """Emergence (:func:`emerged_at`), first detection at ``res`` after it and the delay
    between them (seconds)."""
    seen = emerged_at(rows)
    found = next((r["t"] for r in rows if seen is not None and r["t"] >= seen
                  and (b := r["best"].get(res)) and b["score"] >= threshold
                  and b["dist"] <= MATCH_DIST), None)
    after = [b["score"] for r in rows if seen is not None and r["t"] >= seen
             and (b := r["best"].get(res))]
    return {"emerged_at": seen, "detected_at": found,
            "delay_s": None if seen is None or found is None else round(found - seen, 3),
            "median_score_while_visible": float(np.median(after)) if after else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="model .safetensors")
    ap.add_argument("--scenarios", default=",".join(HAZARD_SCENARIOS))
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--sizes", choices=("trained", "all"), default="trained",
                    help="the resolutions probed: trained only, or the synthesized ones too")
    ap.add_argument("--radius", type=float, default=4.0, help="m around the hazard searched")
    ap.add_argument("--score-threshold", type=float, default=DEFAULT_SCORE)
    ap.add_argument("--out", default=str(RESULTS / "hazard_visibility.json"))
    ap.add_argument("--resummarize", action="store_true",
                    help="recompute the summary from the frames already in --out (no runs)")
    args = ap.parse_args()
    if args.resummarize:
        runs = json.loads(Path(args.out).read_text())["runs"]
    else:
        torch.set_num_threads(1)
        model = build_from_checkpoint(args.checkpoint).eval()
        seeds = range(args.first_seed, args.first_seed + args.seeds)
        runs = [{"scenario": s, "seed": k,
                 "frames": probe_run(model, s, k, args.radius, args.sizes == "all")}
                for s, k in tqdm([(s, k) for s in args.scenarios.split(",") for k in seeds],
                                 desc="hazard runs")]
    sizes = sorted({res for run in runs for row in run["frames"] for res in row["best"]})
    for run in runs:
        run["reaction"] = {r: reaction(run["frames"], r, args.score_threshold) for r in sizes}
    for run in runs:
        cells = [f"{r} {x['delay_s'] if x['delay_s'] is not None else 'never'}"
                 for r, x in run["reaction"].items()]
        print(f"{run['scenario']} seed {run['seed']}: emerges at "
              f"{run['reaction'][sizes[0]]['emerged_at']} s; detection delay (s): "
              + ", ".join(cells))
    atomic_write_json(args.out, {"checkpoint": args.checkpoint,
                                 "checkpoint_sha256": sha256_file(Path(args.checkpoint)),
                                 "score_threshold": args.score_threshold, "sizes": args.sizes,
                                 "match_dist_m": MATCH_DIST, "visible_points": VISIBLE_POINTS,
                                 "machine": machine_info(), "runs": runs})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
