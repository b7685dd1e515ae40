"""How soon does each resolution read the merge car's cut-in? Latency set aside.

The closed loop's last MURAL collision (merge seed 5, 2026-12-19) came from the detections,
not from their latency: at 8 m/s MURAL's budget (150 ms) admits 0.4 m at most, and there the
car already 0.8 m out of its lane was still boxed in it, its heading turned back by 180
degrees and its velocity pointing backwards, while 0.25 and 0.32 m read the turn from the
same keyframe. This script measures that for every resolution of the checkpoint (trained and
synthesized) over several seeds. It drives ``merge`` with a 50 ms oracle (the ego moves as a
good detector would make it move) and, on each keyframe of the cut (the car moving towards
the ego's lane and not yet in it), runs the model at every resolution with no latency and
takes the highest-scoring detection at least ``--score-threshold`` within ``--radius`` m of
the car.

Per resolution the summary gives, over the seeds:

- ``read_delay_s``: from the cut's start to the first keyframe whose detection stands at
  least ``READ_SHIFT`` m out of the car's lane towards the ego's (the truth needs about 0.2 s
  for that much); a seed whose cut is never read counts as the cut's whole length;
- ``lag_m``: the median of (true - detected) lateral offset towards the ego's lane;
- ``flipped``: the share of detections whose heading is more than 90 degrees off the truth's
  (what turns the car's box back along its lane and its velocity backwards);
- ``missed``: the share of cut keyframes with no detection at all.

``benchmarks/results/cut_in.json``:

    .venv/bin/python benchmarks/cut_in.py --checkpoint reference/mural_pp_drive.safetensors
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from mural.atomic import atomic_write_json
from mural.closedloop.loop import ClosedLoop
from mural.closedloop.methods import DEFAULT_SCORE, DetectionJob, JobOutcome, Oracle
from mural.closedloop.scenarios import EGO_Y, LANE1_Y, build_scenario
from mural.closedloop.sensing import boxes_to_world
from mural.eval.deadline import machine_info
from mural.models.checkpoint import build_from_checkpoint, sha256_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hazard_visibility import best_near  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
READ_SHIFT = 0.5  # m out of its lane towards the ego's: the cut-in is read
CUT_SPEED = 0.5  # m/s of true lateral speed towards the ego's lane: the car is cutting in


@dataclass
class CutProbe(Oracle):
    """A 50 ms oracle that drives the ego and, on the side, runs the model on every keyframe
    of the cut at every resolution."""

    model: Any = None
    slot: int = 0  # the car's index among the loop's targets
    radius: float = 3.0
    score_threshold: float = DEFAULT_SCORE
    rows: list[dict[str, Any]] = field(default_factory=list)

    def run(self, job: DetectionJob) -> JobOutcome:
        g = job.gt_boxes[self.slot]
        truth = boxes_to_world(g, job.pose)[0]
        if truth[8] >= CUT_SPEED and truth[1] < EGO_Y:
            self.rows.append({"t": round(job.time, 3), "y": round(float(truth[1]), 3),
                              "yaw": round(float(truth[6]), 3), "det": self._detections(job, g)})
        return super().run(job)

    def _detections(self, job: DetectionJob, g: np.ndarray) -> dict[str, Any]:
        out: dict[str, Any] = {}
        found = best_near(self.model, job, g, self.radius, list(self.model.resolutions),
                          self.score_threshold)
        for name, hit in found.items():
            if hit is None:
                out[name] = None
                continue
            d, k = hit
            w = boxes_to_world(d.boxes[k], job.pose)[0]
            out[name] = {"y": round(float(w[1]), 3), "yaw": round(float(w[6]), 3),
                         "vy": round(float(w[8]), 2), "score": round(float(d.scores[k]), 3)}
        return out


def probe_run(model: Any, seed: int, radius: float, threshold: float) -> list[dict[str, Any]]:
    sc = build_scenario("merge", seed)
    probe = CutProbe(0.05, model=model, radius=radius, score_threshold=threshold)
    loop = ClosedLoop(sc, probe)
    probe.slot = int(np.flatnonzero(loop.targets == sc.hazards[0])[0])
    loop.run()
    return probe.rows


def summarize(runs: list[dict[str, Any]], res: str) -> dict[str, Any]:
    """The module doc's four numbers for one resolution over the runs."""
    delays, lags, flips, dets, frames = [], [], 0, 0, 0
    for run in runs:
        rows = run["frames"]
        if not rows:
            continue
        start = rows[0]["t"]
        read = next((r["t"] for r in rows if (d := r["det"].get(res)) is not None
                     and d["y"] - LANE1_Y >= READ_SHIFT), None)
        delays.append((read if read is not None else rows[-1]["t"]) - start)
        for r in rows:
            frames += 1
            d = r["det"].get(res)
            if d is None:
                continue
            dets += 1
            lags.append(r["y"] - d["y"])
            flips += math.cos(d["yaw"] - r["yaw"]) < 0
    return {"read_delay_s": [round(x, 3) for x in delays],
            "median_read_delay_s": float(np.median(delays)) if delays else None,
            "lag_m": float(np.median(lags)) if lags else None,
            "flipped": flips / dets if dets else None,
            "missed": 1 - dets / frames if frames else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="multi-resolution model .safetensors")
    ap.add_argument("--seeds", type=int, default=10, help="merge seeds 0 .. N-1")
    ap.add_argument("--radius", type=float, default=3.0, help="m around the car searched")
    ap.add_argument("--score-threshold", type=float, default=DEFAULT_SCORE)
    ap.add_argument("--out", default=str(RESULTS / "cut_in.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = build_from_checkpoint(args.checkpoint).eval()
    runs = [{"seed": k, "frames": probe_run(model, k, args.radius, args.score_threshold)}
            for k in tqdm(range(args.seeds), desc="merge drives")]
    sizes = [r.name for r in model.resolutions]
    synthesized = [r.name for r in model.resolutions if r.synthesized]
    summary = {s: summarize(runs, s) for s in sizes}
    for s, x in summary.items():
        print(f"{s} m{' (synthesized)' if s in synthesized else ''}: median read delay "
              f"{x['median_read_delay_s']:.2f} s, lag {x['lag_m']:.2f} m, flipped "
              f"{100 * x['flipped']:.0f}%, missed {100 * x['missed']:.0f}%")
    atomic_write_json(args.out, {"checkpoint": args.checkpoint,
                                 "checkpoint_sha256": sha256_file(Path(args.checkpoint)),
                                 "score_threshold": args.score_threshold, "radius_m": args.radius,
                                 "read_shift_m": READ_SHIFT, "synthesized": synthesized,
                                 "machine": machine_info(), "summary": summary, "runs": runs})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
