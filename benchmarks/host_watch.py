"""Does the host's CPU steal explain its changes of speed? One frame timed in blocks for minutes.

The measured benchmarks here read this shared host slowing down and speeding up by a third
within a run (``host_drift.py``). A guest can see one cause directly: CPU steal, the time the
hypervisor ran other guests on its vCPUs (``host_drift.StealMeter``). This script times one
val frame end to end at one resolution in back-to-back blocks for ``--minutes`` and records
each block's median and steal share, then the rank correlation between the two. Steal as
large as the slowdown (a block 30% slower with about a third of its core stolen) says the
slow phases are other guests taking our CPU, which dedicated vCPUs would cure. Steal that
rises with the slow phases but stays far below them says other guests' load reaches us
through what a guest cannot see (the shared caches and memory bus, the host's clock), which
only a machine of its own cures.

    .venv/bin/python benchmarks/host_watch.py --minutes 10 --out DIR

writes DIR/host_watch.json and DIR/host_watch.png (block median and steal over time).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch
from host_drift import DEFAULT_RUNS, StealMeter, probe
from provenance import git_commit
from scipy.stats import spearmanr
from tqdm import tqdm

from mural.anytime.latency import model_resolutions
from mural.atomic import atomic_write, atomic_write_json
from mural.data.sim import recipe_frames
from mural.eval.deadline import machine_info
from mural.models.checkpoint import build_from_checkpoint

REPO = Path(__file__).resolve().parents[1]


def _shown(path: Path) -> str:
    """A path inside the repository relative to it (results are read on other machines)."""
    full = path.resolve()
    return str(full.relative_to(REPO)) if full.is_relative_to(REPO) else str(path)


def summary(medians: list[float], steal: list[float]) -> dict[str, float | None]:
    """Spread of the block medians, mean steal and their rank correlation (None if undefined)."""
    fast, slow = min(medians), max(medians)
    rho = None
    if len(medians) > 2 and len(set(steal)) > 1 and len(set(medians)) > 1:
        rho = float(spearmanr(medians, steal).statistic)
    return {"blocks": len(medians), "fastest_ms": fast, "slowest_ms": slow,
            "slowest_over_fastest": slow / fast, "median_ms": statistics.median(medians),
            "mean_steal_share": float(np.mean(steal)) if steal else None,
            "max_steal_share": max(steal) if steal else None, "spearman_median_vs_steal": rho}


def plot(minutes: list[float], medians: list[float], steal: list[float], path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 3.5))
    ax = fig.add_subplot()
    ax.plot(minutes, medians, "o-", ms=3, color="tab:blue")
    ax.set_xlabel("minutes since start")
    ax.set_ylabel("end-to-end ms (block median)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(minutes, [100 * s for s in steal], "s-", ms=3, color="tab:red")
    ax2.set_ylabel("CPU steal, % of the VM's CPU time", color="tab:red")
    ax.set_title("One frame timed in blocks: the host's speed and its CPU steal")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path,
                   default=REPO / "reference" / "pillarnet_synth.safetensors")
    p.add_argument("--minutes", type=float, default=10.0, help="how long to watch (default 10)")
    p.add_argument("--runs", type=int, default=DEFAULT_RUNS, help="timed runs per block")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", type=Path, required=True, help="folder for the JSON and PNG")
    args = p.parse_args(argv)
    if not args.minutes > 0 or args.runs < 1:
        p.error("--minutes must be positive and --runs at least 1")
    torch.set_num_threads(args.threads)
    model = build_from_checkpoint(args.checkpoint)
    res = min(model_resolutions(model), key=lambda r: r.pillar_size)
    cloud = recipe_frames("val", 1, 1)[0].cloud
    t0, end = time.monotonic(), time.monotonic() + 60 * args.minutes
    blocks, at = [], []
    whole = StealMeter()
    with tqdm(total=round(60 * args.minutes), unit="s", desc="watching") as bar:
        while (now := time.monotonic()) < end:
            blocks.append(probe(model, cloud, res, f"block {len(blocks)}", runs=args.runs))
            at.append((now - t0) / 60)
            bar.update(min(bar.total, round(time.monotonic() - t0)) - bar.n)
    medians = [b.median_ms for b in blocks]
    steal = [b.steal_share for b in blocks]
    if any(s is None for s in steal):
        print("host_watch: this kernel gives no CPU steal (/proc/stat); speeds only",
              file=sys.stderr)
        steal = []
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "host_watch", "checkpoint": _shown(args.checkpoint), "resolution": res.name,
        "commit": git_commit(), "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_info(), "threads": args.threads, "runs_per_block": args.runs,
        "whole_steal_share": whole.share(), "summary": summary(medians, steal),
        "blocks": [{"minute": m, "median_ms": b.median_ms, "steal_share": b.steal_share}
                   for m, b in zip(at, blocks, strict=True)],
    }
    atomic_write_json(args.out / "host_watch.json", result)
    if steal:
        plot(at, medians, steal, args.out / "host_watch.png")
    s = result["summary"]
    rho = s["spearman_median_vs_steal"]
    print(f"{s['blocks']} blocks: {s['fastest_ms']:.1f} to {s['slowest_ms']:.1f} ms "
          f"({100 * (s['slowest_over_fastest'] - 1):.0f}% apart); mean steal "
          f"{100 * (s['mean_steal_share'] or 0):.1f}%; rank correlation of block median and "
          f"steal {'n/a' if rho is None else f'{rho:.2f}'}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
