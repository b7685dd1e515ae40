"""Frame-time jitter from the C allocator: stage times and page faults per frame with glibc's
default malloc policy and with :func:`mural.anytime.heap.keep_freed_memory`, side by side.

Each policy runs in its own fresh process (the policy is process-wide and cannot be undone),
one after the other, twice each in alternation (off, on, off, on) so that a change of machine
load does not land on one policy only. A process runs the runtime over a simulated val drive,
cycling through every resolution as the scheduler switches them, and records each frame's
pfe and end-to-end times and minor page faults (``getrusage``), reported per resolution.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/malloc_policy.py
writes benchmarks/results/malloc_policy.json. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
DEADLINES_MS = (90.0, 110.0, 130.0)


def child(checkpoint: Path, latency: Path, scenes: int, frames: int, policy: bool) -> dict:
    """One process's frames (called in the child): per-frame ms and faults.

    Frames run through the full MURAL runtime (dynamic scheduler, forecasting), under
    deadlines that take turns (:data:`DEADLINES_MS`) so that it switches resolutions. The
    runtime sets the policy itself in measured timing, so the "off" process replaces that
    call with a no-op to show what the policy prevents."""
    import mural.anytime.runtime as runtime_module
    from mural.anytime.heap import keep_freed_memory
    from mural.anytime.latency import load_latency
    from mural.data.sim import recipe_frames
    from mural.models.checkpoint import build_from_checkpoint

    torch.set_num_threads(1)
    applied = keep_freed_memory() if policy else False
    if not policy:
        runtime_module.keep_freed_memory = lambda: False
    model = build_from_checkpoint(checkpoint)
    runtime = runtime_module.AnytimeDetector(model, load_latency(latency, model))
    drive = recipe_frames("val", scenes, frames)
    rows = []
    for i, frame in enumerate(drive * 2):  # the first pass warms up; the second counts
        deadline = DEADLINES_MS[i % len(DEADLINES_MS)] / 1e3
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        r = runtime.detect(frame.cloud, deadline, now=frame.timestamp, ego_pose=frame.ego_pose)
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
        if i >= len(drive) and r.predicted is not None:
            rows.append({"resolution": r.resolution.name, "pfe_ms": 1e3 * r.times.pfe,
                         "pfe_error_ms": 1e3 * (r.times.pfe - r.predicted.pfe),
                         "e2e_ms": 1e3 * r.latency, "faults": faults, "met": r.deadline_met})
    return {"policy": policy, "applied": applied, "frames": rows}


def _stats(values: list[float]) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(v.max())}


def summary(frames: list[dict]) -> dict:
    """Per resolution: pfe and end-to-end ms, and faults per frame."""
    out = {}
    for res in sorted({f["resolution"] for f in frames}, key=float):
        mine = [f for f in frames if f["resolution"] == res]
        out[res] = {k: _stats([f[k] for f in mine])
                    for k in ("pfe_ms", "pfe_error_ms", "e2e_ms", "faults")}
        out[res]["frames"] = len(mine)
        out[res]["missed"] = sum(not f["met"] for f in mine)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path,
                   default=REPO / "reference" / "mural_pp_synth.safetensors")
    p.add_argument("--latency", type=Path, default=None,
                   help="its latency file (default: the one benchmarks/deadlines.py calibrated "
                   "for these weights in benchmarks/results/deadlines_pp/latency/)")
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--frames", type=int, default=10, help="keyframes per val scene")
    p.add_argument("--rounds", type=int, default=2, help="processes per policy, alternating")
    p.add_argument("--out", type=Path, default=RESULTS / "malloc_policy.json")
    p.add_argument("--child", choices=("off", "on"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.latency is None:
        from mural.models.checkpoint import sha256_file

        sha = sha256_file(args.checkpoint)[:12]
        args.latency = RESULTS / "deadlines_pp" / "latency" / f"{sha}.json"
    if args.child:
        print(json.dumps(child(args.checkpoint, args.latency, args.scenes, args.frames,
                               args.child == "on")))
        return 0
    runs: dict[str, list[dict]] = {"off": [], "on": []}
    for r in range(args.rounds):
        for policy in ("off", "on"):
            print(f"round {r + 1}/{args.rounds}: policy {policy}", flush=True)
            out = subprocess.run(
                [sys.executable, __file__, "--child", policy, "--checkpoint", str(args.checkpoint),
                 "--latency", str(args.latency), "--scenes", str(args.scenes),
                 "--frames", str(args.frames)],
                check=True, capture_output=True, text=True).stdout
            runs[policy].append(json.loads(out.strip().splitlines()[-1]))
    from provenance import git_commit

    from mural.atomic import atomic_write_json
    from mural.eval.deadline import machine_info

    result = {
        "benchmark": "malloc_policy", "checkpoint": str(args.checkpoint),
        "commit": git_commit(), "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "latency": str(args.latency), "deadlines_ms": list(DEADLINES_MS),
        "machine": machine_info(), "torch_threads": 1,
        "applied": all(run["applied"] for run in runs["on"]),
        "policies": {k: summary([f for run in v for f in run["frames"]]) for k, v in runs.items()},
    }
    off, on = result["policies"]["off"], result["policies"]["on"]
    both = [r for r in on if r in off]
    result["pfe_p95_ratio_on_over_off"] = {
        r: on[r]["pfe_ms"]["p95"] / off[r]["pfe_ms"]["p95"] for r in both}
    atomic_write_json(args.out, result)
    for k in ("off", "on"):
        for r, s in result["policies"][k].items():
            print(f"{k} {r}: {s['frames']} frames, pfe median {s['pfe_ms']['median']:.1f} ms "
                  f"p95 {s['pfe_ms']['p95']:.1f}, pfe error p95 {s['pfe_error_ms']['p95']:.1f}, "
                  f"faults median {s['faults']['median']:.0f}, missed {s['missed']}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
