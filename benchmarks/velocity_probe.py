"""Is the head or the features the limit on reading pedestrians' motion?

``velocity_reading.py`` found the drive models reading a moving pedestrian's velocity at a few
percent of the truth. This samples each model's maps at the centre cells of the annotated
objects of one frame cache (``--fit-cache``, default ``cache/drive_hazards5``, hazard drives the
drive models trained on), fits a linear (ridge) probe per layer from the features to the true
velocity, and reads it on another cache's objects (``--test-cache``, default
``cache/drive_hazards7``, which only ``mural_pp_drive7`` trained on), beside the head's own
velocity at the same cells (``mural.eval.feature_probe``). Where a probe on the head's input
reads far more of the motion than the head does, the features hold it and the head does not
read it. Cars are the control: the head reads them well.

    .venv/bin/python benchmarks/velocity_probe.py drive6=runs/mural_pp_drive6/synth8.safetensors

Writes ``benchmarks/results/velocity_probe.json`` and a chart beside it (``.png``). About
3 minutes per model here at the defaults.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm
from train_baselines import DRIVE5_CACHES, DRIVE7_CACHES
from velocity_reading import parse_model, slot_size, spread

from mural.atomic import atomic_write_json
from mural.data.dataset import DatasetError, cache_key, load_cached
from mural.eval.deadline import machine_info
from mural.eval.feature_probe import (
    LAYERS,
    CentreSamples,
    centre_samples,
    probe_layer,
    read_shares,
    velocity_task,
)
from mural.models.checkpoint import CheckpointError, build_from_checkpoint
from mural.models.multires import ResolutionError, run_at
from mural.types import Frame

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def samples(model: torch.nn.Module, frames: list[Frame], classes: list[str],
            what: str) -> dict[str, CentreSamples]:
    parts: dict[str, list[CentreSamples]] = {c: [] for c in classes}
    for frame in tqdm(frames, desc=what, unit="frame"):
        for c, part in centre_samples(model, frame, classes).items():
            parts[c].append(part)
    return {c: CentreSamples.join(p) for c, p in parts.items()}


def probe_model(path: str, pillar_size: float, fit_frames: list[Frame], test_frames: list[Frame],
                classes: list[str]) -> list[dict]:
    model = build_from_checkpoint(path)
    for c in classes:
        velocity_task(model, c)  # refuse a class the model lacks before the slow part
    run_at(model, slot_size(model, pillar_size))
    model.eval()
    fit = samples(model, fit_frames, classes, "fit frames")
    test = samples(model, test_frames, classes, "test frames")
    out = []
    for c in classes:
        out.append({"class": c, "fit_samples": len(fit[c]), "test_samples": len(test[c]),
                    "head": {"fitted": [asdict(r) for r in read_shares(fit[c].head, fit[c].truth)],
                             "held_out": [asdict(r) for r in read_shares(test[c].head, test[c].truth)]},
                    "probes": [asdict(probe_layer(fit[c], test[c], layer)) for layer in LAYERS]})
    return out


def _held_out_share(reading: dict, direction: str) -> float:
    share = next(r for r in reading["held_out"] if r["direction"] == direction)["read_share"]
    return np.nan if share is None else share


def plot(models: list[dict], path: Path) -> Path:
    """Held-out read share per direction: the head's own, then each layer's probe; a row of
    panels per model, a column per class, the moving objects' count under each direction."""
    from matplotlib.figure import Figure

    classes = list(dict.fromkeys(c["class"] for m in models for c in m["classes"]))
    fig = Figure(figsize=(4.4 * len(classes), 2.6 * len(models) + 0.4))
    axes = fig.subplots(len(models), len(classes), squeeze=False, sharey=True)
    directions = ("all", "along", "across")
    for row, m in enumerate(models):
        for col, name in enumerate(classes):
            ax = axes[row][col]
            c = next((c for c in m["classes"] if c["class"] == name), None)
            if c is None:
                ax.set_axis_off()
                continue
            bars = [("head", c["head"])] + [(f"probe: {p['layer']}", p) for p in c["probes"]]
            width = 0.8 / len(bars)
            for i, (label, reading) in enumerate(bars):
                xs = [j + (i - (len(bars) - 1) / 2) * width for j in range(len(directions))]
                ax.bar(xs, [_held_out_share(reading, d) for d in directions], width, label=label)
            moving = {r["direction"]: r["moving"] for r in c["head"]["held_out"]}
            ax.axhline(1.0, color="k", lw=0.8, ls="--")
            ax.set_xticks(range(len(directions)),
                          [f"{d}\n({moving.get(d, 0)})" for d in directions], fontsize=8)
            ax.set_title(f"{m['label']}: {name}", fontsize=9)
            if col == 0:
                ax.set_ylabel("held-out read / true", fontsize=8)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", metavar="[LABEL=]CHECKPOINT", help="the detectors to probe")
    ap.add_argument("--fit-cache", default=DRIVE5_CACHES[0],
                    help=f"frames the probes are fitted on (default {DRIVE5_CACHES[0]})")
    ap.add_argument("--test-cache", default=DRIVE7_CACHES[0],
                    help=f"frames they are read on (default {DRIVE7_CACHES[0]})")
    ap.add_argument("--frames", type=int, default=150,
                    help="keyframes of each cache, evenly spread (default 150)")
    ap.add_argument("--classes", default="pedestrian,car",
                    help="comma-separated classes (default pedestrian,car; car is the control)")
    ap.add_argument("--pillar-size", type=float, default=0.25,
                    help="the model's slot to run, to the mm (default 0.25)")
    ap.add_argument("--out", default=str(RESULTS / "velocity_probe.json"))
    return ap


def main() -> None:
    ap = _parser()
    args = ap.parse_args()
    if args.frames < 1:
        ap.error(f"--frames must be at least 1, got {args.frames}")
    classes = [c for c in args.classes.split(",") if c]
    if not classes:
        ap.error("--classes names no class")
    try:
        fit_frames = spread(load_cached(args.fit_cache), args.frames)
        test_frames = spread(load_cached(args.test_cache), args.frames)
    except (OSError, DatasetError) as err:
        sys.exit(f"velocity_probe: error: cannot read a frame cache: {err}; "
                 "benchmarks/drive_frames.py makes them (see train_baselines.py's records)")
    torch.set_num_threads(1)  # the same reading on any count; this leaves a core to others
    models = []
    for label, path in map(parse_model, args.models):
        try:
            per_class = probe_model(path, args.pillar_size, fit_frames, test_frames, classes)
        except (OSError, CheckpointError, ResolutionError, ValueError) as err:
            sys.exit(f"velocity_probe: error: {label}: {err}")
        models.append({"label": label, "checkpoint": path, "classes": per_class})
        for c in per_class:
            print(label, c["class"], f"head {_held_out_share(c['head'], 'all'):.2f}",
                  *(f"{p['layer']} {_held_out_share(p, 'all'):.2f}" for p in c["probes"]))
    out = Path(args.out)
    atomic_write_json(out, {
        "benchmark": "velocity_probe", "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "fit_cache": args.fit_cache, "fit_cache_key": cache_key(args.fit_cache),
        "test_cache": args.test_cache, "test_cache_key": cache_key(args.test_cache),
        "frames": args.frames, "pillar_size": args.pillar_size, "layers": list(LAYERS),
        "machine": machine_info(), "models": models})
    plot(models, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
