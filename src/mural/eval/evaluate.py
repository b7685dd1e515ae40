"""Run a detector over frames at one resolution and score it with the devkit metrics."""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tqdm import tqdm

from mural.anytime.timing import time_stages
from mural.eval.metrics import DetectionMetrics, evaluate
from mural.models.detector import Detector
from mural.models.multires import run_at
from mural.types import STAGES, Detections, Frame, StageTimes


@dataclass
class EvalRun:
    pillar_size: float
    metrics: DetectionMetrics
    detections: list[Detections]
    times: list[StageTimes]  # per frame, batch of one

    @property
    def seconds_per_frame(self) -> float:
        return statistics.fmean(t.total for t in self.times) if self.times else 0.0

    def median_stage_ms(self) -> dict[str, float]:
        return {s: 1e3 * statistics.median(getattr(t, s) for t in self.times) for s in STAGES}


def evaluate_model(
    model: Detector,
    frames: Sequence[Frame],
    pillar_size: float,
    progress: bool = False,
) -> EvalRun:
    """mAP/NDS and stage times of ``model`` at ``pillar_size`` on ``frames`` (class ranges
    capped at the model's point range, so boxes it cannot see are not counted against it)."""
    dets, times = detect_frames(model, frames, pillar_size, progress)
    r = model.config.point_range
    max_dist = min(abs(r[0]), abs(r[1]), r[3], r[4])
    metrics = evaluate(frames, dets, class_names=tuple(model.config.class_names), max_dist=max_dist)
    return EvalRun(pillar_size, metrics, dets, times)


def detect_frames(model: Detector, frames: Sequence[Frame], pillar_size: float,
                  progress: bool = False) -> tuple[list[Detections], list[StageTimes]]:
    """Detections and stage times of ``model`` in eval mode at ``pillar_size``, frame by frame."""
    run_at(model, pillar_size)
    model.eval()
    dets, times = [], []
    with torch.no_grad():
        for frame in tqdm(frames, desc=f"eval {pillar_size:.3f} m", disable=not progress,
                          unit="frame"):
            d, t = time_stages(model, frame.cloud)
            dets.append(d)
            times.append(t)
    return dets, times
