"""Run a detector over frames at one resolution and score it with the devkit metrics."""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch
from tqdm import tqdm

from mural.eval.metrics import DetectionMetrics, evaluate
from mural.models.detector import Detector
from mural.models.multires import run_at
from mural.types import Detections, Frame


@dataclass
class EvalRun:
    pillar_size: float
    metrics: DetectionMetrics
    detections: list[Detections]
    seconds_per_frame: float


def detect_frames(
    model: Detector, frames: Iterable[Frame], progress: bool = False, desc: str = "detect"
) -> tuple[list[Frame], list[Detections], float]:
    """Detections for every frame (batch of one, eval mode), and the mean seconds per frame."""
    model.eval()
    kept: list[Frame] = []
    dets: list[Detections] = []
    elapsed = 0.0
    device = next(model.parameters()).device
    for frame in tqdm(frames, desc=desc, disable=not progress, unit="frame"):
        points = torch.from_numpy(frame.cloud.points).to(device)
        t0 = time.perf_counter()
        with torch.no_grad():
            det = model.predict([points])[0]
        elapsed += time.perf_counter() - t0
        kept.append(frame)
        dets.append(det)
    return kept, dets, elapsed / max(1, len(kept))


def evaluate_model(
    model: Detector,
    frames: Sequence[Frame],
    pillar_size: float,
    progress: bool = False,
) -> EvalRun:
    """mAP/NDS of ``model`` at ``pillar_size`` on ``frames`` (class ranges capped at the
    model's point range, so boxes the model cannot see are not counted against it)."""
    run_at(model, pillar_size)
    kept, dets, spf = detect_frames(model, frames, progress, desc=f"eval {pillar_size:.3f} m")
    r = model.config.point_range
    max_dist = min(abs(r[0]), abs(r[1]), r[3], r[4])
    metrics = evaluate(kept, dets, class_names=tuple(model.config.class_names), max_dist=max_dist)
    return EvalRun(pillar_size, metrics, dets, spf)
