"""Time the dense-CNN optimisations (empty-border crop, attribute convs at peaks only) against
the plain dense + post stages, side by side, and check that detections do not change.

Frames: simulated val scenes (2 seeds x 5 keyframes), PointPillars synth config at 0.25 m
(256 x 256 BEV). Two inputs per frame: the whole cloud, and the cloud cut to x in [-10, 40] m
(a front-facing sensor), where the crop has empty columns to remove. Each variant runs once
per round, interleaved (base, crop, patches, both, ...), and we report per-round ratios'
medians. Weights: random, and the trained run runs/pp_0.250 (final weights, else its latest
intermediate checkpoint, labelled so) for timings with realistic heatmaps and for mAP with and
without the optimisations (devkit mAP at max_dist 32 m; on the front cut the ground truth
behind the cut counts as missed, alike for both).

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/dense_opt.py
writes benchmarks/results/dense_opt.json.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

from mural.anytime.dense_opt import run_dense_optimised
from mural.anytime.timing import apply_resolution
from mural.atomic import atomic_write_json
from mural.data.sim import recipe_frames
from mural.eval.metrics import evaluate
from mural.models.checkpoint import build_from_checkpoint
from mural.models.detector import Detector
from mural.train.config import load_run_config
from mural.types import Detections, Frame

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import git_commit  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "pointpillars_synth.yaml"
RUN = ROOT / "runs" / "pp_0.250"
SHIPPED = ROOT / "reference" / "mural_pp_synth.safetensors"
OUT = ROOT / "benchmarks" / "results" / "dense_opt.json"
FRONT = (-10.0, 40.0)  # x range of the front-facing cut
#: name -> (crop, sparse_attributes); None is the plain run_dense + run_post.
VARIANTS: dict[str, tuple[bool, bool] | None] = {
    "base": None,
    "crop": (True, False),
    "patches": (False, True),
    "crop+patches": (True, True),
}


def find_checkpoint() -> tuple[Path | None, str]:
    """runs/pp_0.250's final weights, else its latest intermediate checkpoint, else the shipped
    MURAL PointPillars reference (run at its 0.25 m slot: the same network and BEV size)."""
    final = RUN / "model.safetensors"
    if final.exists():
        return final, "final"
    steps = sorted((RUN / "checkpoints").glob("step_*/model.safetensors"))
    if steps:
        return steps[-1], f"intermediate {steps[-1].parent.name}"
    return (SHIPPED, "shipped MURAL reference at 0.25 m") if SHIPPED.exists() else (None, "none")


def at_quarter_metre(model: Detector) -> Detector:
    """``model`` at its 0.25 m slot (a multi-resolution checkpoint may load at another)."""
    (res,) = [r for r in model.resolutions if abs(r.pillar_size - 0.25) < 1e-9]
    apply_resolution(model, res)
    return model


def front_cut(frame: Frame) -> torch.Tensor:
    pts = frame.cloud.points
    keep = (pts[:, 0] >= FRONT[0]) & (pts[:, 0] <= FRONT[1])
    return torch.from_numpy(np.ascontiguousarray(pts[keep]))


@torch.no_grad()
def bev_of(model: Detector, points: torch.Tensor) -> torch.Tensor:
    return model.run_sparse(model.run_pfe([points]))


def variant_fn(model: Detector, bev: torch.Tensor, v: tuple[bool, bool] | None) -> Callable[[], list[Detections]]:
    if v is None:
        return lambda: model.run_post(model.run_dense(bev))
    return lambda: run_dense_optimised(model, bev, crop=v[0], sparse_attributes=v[1])[0]


@torch.no_grad()
def time_frame(model: Detector, bev: torch.Tensor, repeats: int) -> dict[str, list[float]]:
    fns = {k: variant_fn(model, bev, v) for k, v in VARIANTS.items()}
    for fn in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return times


def summarise(per_frame: list[dict[str, list[float]]]) -> dict[str, object]:
    """Median seconds per variant and the median over rounds of variant / base."""
    out: dict[str, object] = {}
    for k in VARIANTS:
        out[f"{k}_median_ms"] = 1e3 * statistics.median(t for f in per_frame for t in f[k])
        if k != "base":
            ratios = [a / b for f in per_frame for a, b in zip(f[k], f["base"], strict=True)]
            out[f"ratio_{k}_over_base"] = statistics.median(ratios)
    return out


def bench_input(model: Detector, bevs: list[torch.Tensor], repeats: int) -> dict[str, object]:
    per_frame, widths = [], []
    for bev in bevs:
        _, info = run_dense_optimised(model, bev)
        widths.append(info.crop_width / info.full_width)
        per_frame.append(time_frame(model, bev, repeats))
    res = summarise(per_frame)
    res["crop_width_fraction"] = widths
    res["frames_fully_occupied"] = sum(w == 1.0 for w in widths)
    return res


@torch.no_grad()
def accuracy(model: Detector, frames: list[Frame], bevs: list[torch.Tensor]) -> dict[str, object]:
    """mAP and detection changes with and without the optimisations."""
    base = [model.run_post(model.run_dense(b))[0] for b in bevs]
    opt = [run_dense_optimised(model, b)[0][0] for b in bevs]
    names = model.head.class_names
    m_base = evaluate(frames, base, class_names=names, max_dist=32.0).mean_ap
    m_opt = evaluate(frames, opt, class_names=names, max_dist=32.0).mean_ap
    same = [
        len(a) == len(b) and np.allclose(np.sort(a.scores), np.sort(b.scores), atol=1e-4)
        for a, b in zip(base, opt, strict=True)
    ]
    return {
        "map_base": m_base,
        "map_optimised": m_opt,
        "map_difference": m_opt - m_base,
        "frames_with_identical_detections": int(sum(same)),
        "num_detections_base": int(sum(len(d) for d in base)),
        "num_detections_optimised": int(sum(len(d) for d in opt)),
    }


def machine() -> dict[str, object]:
    commit = git_commit() or "unknown"
    return {"platform": platform.platform(), "processor": platform.processor(),
            "python": sys.version.split()[0], "torch": torch.__version__,
            "threads": torch.get_num_threads(), "device": "cpu", "commit": commit}


def run_model(model: Detector, frames: list[Frame], repeats: int, with_map: bool) -> dict[str, object]:
    inputs = {
        "full_cloud": [bev_of(model, torch.from_numpy(f.cloud.points)) for f in frames],
        "front_x_-10_40": [bev_of(model, front_cut(f)) for f in frames],
    }
    out: dict[str, object] = {k: bench_input(model, b, repeats) for k, b in inputs.items()}
    if with_map:
        for k, bevs in inputs.items():
            out[f"accuracy_{k}"] = accuracy(model, frames, bevs)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--keyframes", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    frames = recipe_frames("val", args.scenes, args.keyframes)
    torch.manual_seed(0)
    random_model = Detector(load_run_config(CONFIG).model).eval()
    results: dict[str, object] = {
        "frames": len(frames),
        "repeats_per_frame": args.repeats,
        "bev_shape": list(bev_of(random_model, torch.from_numpy(frames[0].cloud.points)).shape),
        "random_weights": run_model(random_model, frames, args.repeats, with_map=False),
    }
    ckpt, kind = find_checkpoint()
    results["checkpoint"] = {"path": str(ckpt) if ckpt else None, "kind": kind}
    if ckpt is not None:
        trained = at_quarter_metre(build_from_checkpoint(ckpt).eval())
        results["trained_weights"] = run_model(trained, frames, args.repeats, with_map=True)
    results["machine"] = machine()
    results["timestamp"] = datetime.now(UTC).isoformat()
    atomic_write_json(args.out, results)
    print_summary(results)
    print(f"wrote {args.out}")
    return 0


def print_summary(results: dict[str, object]) -> None:
    for weights in ("random_weights", "trained_weights"):
        block = results.get(weights)
        if not isinstance(block, dict):
            continue
        for name, res in block.items():
            if name.startswith("accuracy"):
                print(f"{weights:16s} {name}: {res}")
                continue
            ratios = {k: round(v, 3) for k, v in res.items() if k.startswith("ratio")}
            print(f"{weights:16s} {name:16s} fully occupied {res['frames_fully_occupied']}/"
                  f"{len(res['crop_width_fraction'])} {ratios}")


if __name__ == "__main__":
    raise SystemExit(main())
