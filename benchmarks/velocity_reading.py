"""How well do detectors read motion along the sensor's heading, and across it?

The closed loop's hazard evidence (``hazard_evidence.py``) found the boxes on a pedestrian
stepping out or a truck pulling out moving towards the ego's path at a fraction of the truth.
This measures the same thing without a drive, in a few minutes per model: on the keyframes
of a frame cache (default ``cache/drive_hazards7``, hazard drives at seeds 1024-1047, which
only ``mural_pp_drive7`` trained on), for every moving object with enough points, the velocity
of the detection on it, split by whether the object moves mostly along the sensor's x or
across it (``mural.eval.velocity``). ``read share``: the detector's velocity along the true
one over the true speed (1: read right; 0: read as still), median per class and direction;
``silent``: found objects whose velocity is the bias of their task's velocity branch alone
(every hidden unit off around the peak), which send the branch no gradient to learn from.

    .venv/bin/python benchmarks/velocity_reading.py reference/mural_pp_drive.safetensors \\
        drive5v=runs/mural_pp_drive5v/synth8.safetensors

Writes ``benchmarks/results/velocity_reading.json`` and a bar chart beside it (``.png``).
A missing cache is made by the command the error names (about 6 minutes here).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from train_baselines import DRIVE7_CACHES, DRIVE7_RECORD

from mural.atomic import atomic_write_json
from mural.data.dataset import DatasetError, cache_key, load_cached
from mural.eval.deadline import machine_info
from mural.eval.evaluate import detect_frames
from mural.eval.velocity import (
    DIRECTIONS,
    MatchRule,
    VelocityReading,
    moving_objects,
    summarize_velocity,
)
from mural.models.checkpoint import CheckpointError, build_from_checkpoint
from mural.models.multires import ResolutionError, resolutions_of, slot_named
from mural.types import Frame

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DEFAULT_CACHE = DRIVE7_CACHES[0]  # drive7's hazard drives, which no other drive model trained on
MAKE_DEFAULT_CACHE = f"python benchmarks/drive_frames.py {DRIVE7_RECORD[0]}"


def parse_model(spec: str) -> tuple[str, str]:
    """``LABEL=PATH`` or ``PATH`` (labelled by its file name's stem and folder)."""
    label, sep, path = spec.partition("=")
    if sep:
        return label, path
    p = Path(spec)
    return (p.parent.name if p.stem in ("model", "synth8") else p.stem), spec


def spread(frames: Sequence[Frame], count: int) -> list[Frame]:
    """``count`` of ``frames`` (all if fewer), evenly spread."""
    picks = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).astype(int))
    return [frames[int(i)] for i in picks]


def silent_velocities(model: torch.nn.Module) -> dict[str, tuple[float, float]]:
    """Per class, what its task's velocity branch gives with every hidden unit off: the bias
    of the branch's last conv (``mural.models.heads.CenterHead``)."""
    head = model.head
    out = {}
    for task, branches in zip(head.config.tasks, head.attribute_heads, strict=True):
        if "vel" in branches:
            bias = tuple(float(b) for b in branches["vel"][-1].bias.detach().float().cpu().numpy())
            out.update(dict.fromkeys(task, bias))
    return out


def slot_size(model: torch.nn.Module, pillar_size: float) -> float:
    """The exact pillar size of the model's slot named like ``pillar_size`` (0.333 is the
    0.3333 m slot); ResolutionError naming the slots if none."""
    slot = slot_named(model, pillar_size)
    if slot is None:
        raise ResolutionError(f"no slot of {pillar_size:.3f} m; the model holds "
                              f"{', '.join(r.name for r in resolutions_of(model))}")
    return slot.pillar_size


def read_model(path: str, pillar_size: float, frames: list, rule: MatchRule,
               progress: bool = True) -> list[VelocityReading]:
    model = build_from_checkpoint(path)
    detections, _ = detect_frames(model, frames, slot_size(model, pillar_size), progress)
    silent = silent_velocities(model)
    objects = [o for frame, dets in zip(frames, detections, strict=True)
               for o in moving_objects(frame, dets, rule, silent)]
    return summarize_velocity(objects)


def plot(models: list[dict], path: Path) -> Path:
    """Read share per class and direction (groups), one bar per model."""
    from matplotlib.figure import Figure

    groups = sorted({(r["name"], r["direction"]) for m in models for r in m["readings"]},
                    key=lambda g: (g[0], DIRECTIONS.index(g[1])))
    fig = Figure(figsize=(max(6.0, 1.1 * len(groups)), 3.6))
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(models))
    for i, m in enumerate(models):
        share = {(r["name"], r["direction"]): r["read_share"] for r in m["readings"]}
        ys = [share.get(g) for g in groups]
        xs = [j + (i - (len(models) - 1) / 2) * width for j in range(len(groups))]
        ax.bar(xs, [np.nan if y is None else y for y in ys], width, label=m["label"])
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xticks(range(len(groups)), [f"{n}\n{d}" for n, d in groups], fontsize=8)
    ax.set_ylabel("velocity read / true (median)")
    ax.set_title("Moving objects' velocity as read, by direction of motion", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", metavar="[LABEL=]CHECKPOINT",
                    help="the detectors to read, side by side")
    ap.add_argument("--cache", default=DEFAULT_CACHE, help=f"a frame cache (default {DEFAULT_CACHE})")
    ap.add_argument("--frames", type=int, default=400, help="keyframes, evenly spread (default 400)")
    ap.add_argument("--pillar-size", type=float, default=0.25,
                    help="the model's slot to run, to the mm (default 0.25)")
    ap.add_argument("--min-score", type=float, default=MatchRule.min_score,
                    help=f"detections counted (default {MatchRule.min_score})")
    ap.add_argument("--out", default=str(RESULTS / "velocity_reading.json"))
    return ap


def main() -> None:
    ap = _parser()
    args = ap.parse_args()
    if args.frames < 1:
        ap.error(f"--frames must be at least 1, got {args.frames}")
    try:
        cache = load_cached(args.cache)
    except (OSError, DatasetError) as err:
        hint = f"; make it with: {MAKE_DEFAULT_CACHE}" if args.cache == DEFAULT_CACHE else ""
        sys.exit(f"velocity_reading: error: cannot read the frame cache {args.cache}: {err}{hint}")
    frames = spread(cache, args.frames)
    torch.set_num_threads(1)  # the same reading on any count; this leaves a core to others
    rule = MatchRule(min_score=args.min_score)
    models = []
    for label, path in map(parse_model, args.models):
        try:
            readings = read_model(path, args.pillar_size, frames, rule)
        except (OSError, CheckpointError, ResolutionError) as err:
            sys.exit(f"velocity_reading: error: {label}: {err}")
        models.append({"label": label, "checkpoint": path, "readings": [asdict(r) for r in readings]})
        for r in readings:
            print(label, r)
    out = Path(args.out)
    atomic_write_json(out, {"benchmark": "velocity_reading", "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                            "cache": args.cache, "cache_key": cache_key(args.cache),
                            "frames": len(frames), "pillar_size": args.pillar_size,
                            "rule": asdict(rule), "machine": machine_info(), "models": models})
    plot(models, out.with_suffix(".png"))
    print(f"wrote {out} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
