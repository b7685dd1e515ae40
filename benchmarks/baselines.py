"""Reference baselines on the simulated benchmark: mAP/NDS, stage times, training time.

For every finished run of ``benchmarks/train_baselines.py`` (``runs/NAME/model.safetensors``):
the devkit mAP/NDS on the simulated val split at the run's own pillar size, median stage
times per resolution, and the training time from its ``log.jsonl``. The finest PointPillars
model is also evaluated at the other pillar sizes (the paper's "pillar size mismatch" table).
Writes ``benchmarks/results/baselines.json``; ``benchmarks/report.py`` renders it.

    python benchmarks/baselines.py [--scenes 10 --frames 10]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from mural.atomic import atomic_write_json
from mural.data.sim import recipe_frames
from mural.eval.evaluate import evaluate_model
from mural.models.checkpoint import build_from_checkpoint
from mural.train.log import read_training_log
from mural.types import Frame

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import git_commit  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "benchmarks" / "results" / "baselines.json"
MISMATCH_RUN = "pp_0.250"
MISMATCH_SIZES = (0.25, 0.32, 0.5)


def machine() -> dict[str, object]:
    commit = git_commit() or "unknown"
    return {"platform": platform.platform(), "processor": platform.processor(),
            "torch": torch.__version__, "threads": torch.get_num_threads(), "commit": commit,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S")}


def training_record(run_dir: Path) -> dict[str, float]:
    """Steps and minutes from the run's log (:class:`mural.train.log.TrainingLog`)."""
    log = read_training_log(run_dir / "log.jsonl")
    return {"steps": log.steps, "minutes": log.train_seconds / 60.0,
            "median_step_s": log.median_step_seconds,
            "minutes_at_median_step": log.seconds_at_median_step / 60.0}


def evaluate_at(model, frames: list[Frame], size: float) -> dict[str, object]:
    """Metrics and median stage times at ``size``: one of the model's resolutions (grid and
    BN slot), or any other valid pillar size on the grid alone (the mismatch table)."""
    run = evaluate_model(model, frames, size)
    return {
        "mAP": run.metrics.mean_ap,
        "NDS": run.metrics.nd_score,
        "AP": {c.name: c.ap for c in run.metrics.classes},
        "median_stage_ms": run.median_stage_ms(),
        "median_total_ms": 1e3 * statistics.median(t.total for t in run.times),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs-dir", default=str(REPO / "runs"))
    p.add_argument("--scenes", type=int, default=10, help="val scenes (default 10)")
    p.add_argument("--frames", type=int, default=10, help="keyframes per val scene (default 10)")
    args = p.parse_args(argv)
    frames = recipe_frames("val", args.scenes, args.frames)
    results: dict[str, object] = {}
    for run_dir in sorted(Path(args.runs_dir).iterdir()):
        ckpt = run_dir / "model.safetensors"
        if not ckpt.exists():
            continue
        model = build_from_checkpoint(ckpt)
        own = list(model.config.pillar_sizes)
        sizes = list(MISMATCH_SIZES) if run_dir.name == MISMATCH_RUN else own
        results[run_dir.name] = {
            "arch": model.config.arch,
            "trained_pillar_sizes": own,
            "training": training_record(run_dir),
            "eval": {f"{s:.3f}": evaluate_at(model, frames, s) for s in sizes},
        }
        print(run_dir.name, {k: round(v["mAP"], 4) for k, v in results[run_dir.name]["eval"].items()})
    atomic_write_json(OUT, {"machine": machine(), "val": {"recipe": "val", "scenes": args.scenes,
                            "frames_per_scene": args.frames, "frames": len(frames)},
                            "runs": results})
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
