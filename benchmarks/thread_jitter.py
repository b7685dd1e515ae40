"""Frame-time spread on one and on two torch threads, side by side.

The same val frames run end to end (``run_timed``) at one resolution, in short blocks that
alternate between the thread counts (1, 2, 1, 2, ...), so that a change of machine load lands
on both. Per thread count it reports the median, p5 and p95 end-to-end ms and p95 / median,
the spread that a latency prediction and a deadline margin must absorb. On a shared 2-core
machine which count is steadier changes with the host's load, so the result is only good
for the time it was measured at.

    .venv/bin/python benchmarks/thread_jitter.py
writes benchmarks/results/thread_jitter.json.
"""

from __future__ import annotations

import argparse
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch
from provenance import git_commit
from tqdm import tqdm

from mural.anytime.latency import model_resolutions
from mural.anytime.timing import apply_resolution, run_timed
from mural.atomic import atomic_write_json
from mural.data.sim import iter_frames, load_recipe, recipe_seeds
from mural.eval.deadline import machine_info
from mural.models.checkpoint import build_from_checkpoint

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"


def stats(ms: list[float]) -> dict[str, float]:
    v = np.asarray(ms, dtype=np.float64)
    p5, med, p95 = np.percentile(v, [5, 50, 95])
    return {"runs": len(v), "median_ms": float(med), "p5_ms": float(p5), "p95_ms": float(p95),
            "max_ms": float(v.max()), "p95_over_median": float(p95 / med)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path,
                   default=REPO / "reference" / "pillarnet_synth.safetensors")
    p.add_argument("--resolution", default=None, help="pillar size name (default: the finest)")
    p.add_argument("--frames", type=int, default=5, help="val keyframes, cycled")
    p.add_argument("--block", type=int, default=5, help="runs per block of one thread count")
    p.add_argument("--rounds", type=int, default=8, help="blocks per thread count")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--out", type=Path, default=RESULTS / "thread_jitter.json")
    args = p.parse_args(argv)
    model = build_from_checkpoint(args.checkpoint)
    resolutions = {r.name: r for r in model_resolutions(model)}
    name = args.resolution or min(resolutions, key=float)
    if name not in resolutions:
        p.error(f"--resolution {name}: the checkpoint holds {', '.join(resolutions)}")
    apply_resolution(model, resolutions[name])
    recipe = load_recipe("val")
    clouds = [f.cloud for f in iter_frames(recipe, recipe_seeds(recipe, 1), args.frames)]
    times: dict[int, list[float]] = {n: [] for n in args.threads}
    k = 0
    with tqdm(total=args.rounds * len(args.threads) * args.block, unit="run") as bar:
        for _ in range(args.rounds):
            for n in args.threads:
                torch.set_num_threads(n)
                run_timed(model, clouds[k % len(clouds)])  # the first run after a switch is slow
                for _ in range(args.block):
                    times[n].append(1e3 * run_timed(model, clouds[k % len(clouds)]).times.total)
                    k += 1
                    bar.update(1)
    result = {
        "benchmark": "thread_jitter", "checkpoint": str(args.checkpoint), "resolution": name,
        "commit": git_commit(), "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_info(), "block": args.block, "rounds": args.rounds,
        "threads": {str(n): stats(v) for n, v in times.items()},
    }
    atomic_write_json(args.out, result)
    for n, s in result["threads"].items():
        print(f"{n} thread(s): median {s['median_ms']:.1f} ms, p5 {s['p5_ms']:.1f}, "
              f"p95 {s['p95_ms']:.1f}, p95/median {s['p95_over_median']:.2f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
