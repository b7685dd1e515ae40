"""Time mural.ops.voxelize (dynamic and capped) against spconv's PointToVoxel, side by side.

Input: the real nuScenes scan tiled with 5 cm jitter to ``--points`` points (about ten merged
sweeps), or seeded uniform points if the scan is absent. Grids on a +-51.2 m x/y range with
z in [-5, 3): pillars of 0.1 m and 0.2 m, voxels of 0.1 x 0.1 x 0.2 m. Caps follow
CenterPoint's nuScenes test settings (pillars: 20 points, 60000 cells; voxels: 10, 120000).
Each configuration reports the median of ``--repeats`` runs, at torch threads 2 and 1
(spconv's CPU PointToVoxel is single-threaded either way), and the ratio ours / spconv.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/voxelize.py
writes benchmarks/results/voxelize.json.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

from mural.atomic import atomic_write_json
from mural.ops.voxelize import voxelize
from mural.types import GridSpec

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import git_commit  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCAN = ROOT.parent / "shared" / "data" / "real" / "nuscenes_n015_LIDAR_TOP_1532402927647951.pcd.bin"
RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


@dataclass(frozen=True)
class Case:
    name: str
    cell_size: tuple[float, float, float]
    max_points: int
    max_cells: int


CASES = (
    Case("pillar_0.1", (0.1, 0.1, 8.0), 20, 60000),
    Case("pillar_0.2", (0.2, 0.2, 8.0), 20, 60000),
    Case("voxel_0.1x0.1x0.2", (0.1, 0.1, 0.2), 10, 120000),
)


def make_points(n: int, seed: int = 0) -> tuple[torch.Tensor, str]:
    gen = torch.Generator().manual_seed(seed)
    if SCAN.exists():
        scan = torch.from_numpy(np.fromfile(SCAN, dtype=np.float32).reshape(-1, 5))
        reps = -(-n // scan.shape[0])
        pts = scan.repeat(reps, 1)[:n].clone()
        pts[:, :3] += 0.05 * torch.randn(n, 3, generator=gen)
        return pts, f"real scan {SCAN.name} tiled x{reps} with 5 cm jitter"
    pts = torch.rand(n, 5, generator=gen)
    pts[:, :3] = pts[:, :3] * torch.tensor([120.0, 120.0, 10.0]) - torch.tensor([60.0, 60.0, 6.0])
    return pts, "uniform random points (real scan absent)"


def time_interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Seconds per call of every candidate, one call each per round (ABC ABC ...), so load
    from other processes on a shared machine hits all candidates alike."""
    for fn in fns.values():
        fn()  # warm-up: allocator, lazy init
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return times


def run_case(case: Case, pts: torch.Tensor, repeats: int) -> dict[str, object]:
    from spconv.pytorch.utils import PointToVoxel

    grid = GridSpec(RANGE, case.cell_size)
    ptv = PointToVoxel(
        vsize_xyz=list(case.cell_size),
        coors_range_xyz=list(RANGE),
        num_point_features=pts.shape[1],
        max_num_voxels=case.max_cells,
        max_num_points_per_voxel=case.max_points,
    )
    caps = {"max_points": case.max_points, "max_cells": case.max_cells}
    fns: dict[str, Callable[[], object]] = {
        "spconv": lambda: ptv(pts),
        "ours_dynamic": lambda: voxelize(pts, grid),
        "ours_dynamic_sort": lambda: voxelize(pts, grid, method="sort"),
        "ours_capped": lambda: voxelize(pts, grid, **caps),
    }
    out: dict[str, object] = {
        "case": asdict(case),
        "grid_shape_xyz": list(grid.shape),
        "cells": voxelize(pts, grid).num_cells,
        # Sanity: same cells kept under the same caps.
        "cells_capped_ours": voxelize(pts, grid, **caps).num_cells,
        "cells_capped_spconv": int(ptv(pts)[0].shape[0]),
    }
    for threads in (2, 1):
        torch.set_num_threads(threads)
        times = time_interleaved(fns, repeats)
        res: dict[str, object] = {
            "median_ms": {k: 1e3 * statistics.median(v) for k, v in times.items()},
        }
        # Median of per-round ratios: robust to drift in machine load between rounds.
        for k in ("ours_dynamic", "ours_dynamic_sort", "ours_capped"):
            ratios = [o / r for o, r in zip(times[k], times["spconv"], strict=True)]
            res[f"ratio_{k}_over_spconv"] = statistics.median(ratios)
        out[f"threads_{threads}"] = res
    return out


def machine_info() -> dict[str, object]:
    import spconv

    return {
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "spconv": getattr(spconv, "__version__", "unknown"),
        "device": "cpu",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "voxelize.json")
    args = ap.parse_args(argv)
    pts, source = make_points(args.points)
    results = []
    for case in CASES:
        res = run_case(case, pts, args.repeats)
        results.append(res)
        for t in (2, 1):
            r = res[f"threads_{t}"]
            assert isinstance(r, dict)
            print(
                f"{case.name:20s} threads={t} "
                + " ".join(f"{k}={v:.2f}ms" for k, v in r["median_ms"].items())
                + f" dyn/spconv={r['ratio_ours_dynamic_over_spconv']:.2f}"
                + f" capped/spconv={r['ratio_ours_capped_over_spconv']:.2f}"
            )
    atomic_write_json(
        args.out,
        {
            "benchmark": "voxelize",
            "timestamp": datetime.now(UTC).isoformat(),
            "git_head": git_commit(),
            "machine": machine_info(),
            "points": args.points,
            "point_source": source,
            "point_range": list(RANGE),
            "repeats": args.repeats,
            "statistic": "median ms over interleaved rounds; ratios: median of per-round ratios",
            "results": results,
        },
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
