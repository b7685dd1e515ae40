"""What the loop runs as its detector: the MURAL runtime, a fixed resolution, or an oracle.

One call is one detection job on one keyframe; the job's latency (emulated from the latency
profile, or measured) is how long the loop waits before the result reaches the tracker.
Method names: ``mural`` (dynamic scheduler over every resolution of the checkpoint, trained
and synthesized, with the dense-CNN crop; its forecaster is off because the tracker predicts),
``mural:trained`` (the same over the trained resolutions only: the synthesized ones left out,
the closed loop's APS ablation), ``fixed:SIZE`` (the checkpoint at one pillar size), ``oracle``
or ``oracle:MS`` (true boxes of
the objects the newest sweep hit with at least ``min_points`` returns, after ``MS``
milliseconds, default 50).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mural.closedloop.score import ScoreThreshold
from mural.closedloop.sensing import Keyframe
from mural.closedloop.tracker import ClassNoise, VelocityNoise
from mural.types import PointCloudError

DEFAULT_ORACLE_MS = 50.0
# the synth PointPillars at 0.25 m: 40 % of its detections at 0.3 in dense_urban are false,
# 13 % at 0.4 (the paper's finest model: 13.6 %); benchmarks/score_threshold.py chose 0.3 for
# mural_pp_drive on seeds 2000-2009 with the planner's creep past still vehicles beside the
# lane (0.4 collided in 8 of 30 hazards there, 0.3 in 2; without the creep 0.3 stranded the
# ego in 4 of 10 dense-urban runs and 0.4 was kept); with the planner's stop hold as it is
# now (ahead of the bumper, not oncoming) 0.3 collided in 0 of 30 and 0.4 in 7
# (score_threshold_hold_ahead.json)
DEFAULT_SCORE = 0.3
# RuntimeMethod.association_score unless told (None: no tentative boxes)
DEFAULT_ASSOCIATION_SCORE: float | None = None
# the oracle's velocities are the true ones; a small noise keeps the filter well conditioned
ORACLE_VEL_SIGMA = 0.1


class MethodError(ValueError):
    """A method name or its inputs that cannot be used."""


@dataclass
class DetectionJob:
    keyframe: Keyframe  # .cloud: the merged sweeps in the ego frame (merged on first use)
    deadline: float  # seconds
    gt_boxes: np.ndarray  # (M, 9) ego frame, every target in range (for the oracle)
    gt_names: list[str]
    gt_points: np.ndarray  # (M,) returns of the newest sweep on each

    @property
    def time(self) -> float:
        return self.keyframe.time

    @property
    def pose(self) -> np.ndarray:
        return self.keyframe.pose


@dataclass
class JobOutcome:
    boxes: np.ndarray  # (K, 9) ego frame at the job's time
    names: list[str]
    scores: np.ndarray  # (K,)
    latency: float  # seconds from the job's start to its result
    resolution: str  # pillar size name, or the method's label
    deadline_met: bool
    reason: str = ""
    vel_sigma: VelocityNoise | None = None  # m/s: of the boxes' velocities (None: the tracker's)
    # boxes (J, 9) under the score threshold but at least the method's association score: they
    # may keep a track alive but never start one (see RuntimeMethod.association_score)
    tentative: np.ndarray = field(default_factory=lambda: np.zeros((0, 9)))


class ClosedLoopMethod(Protocol):
    name: str

    def reset(self, seed: int) -> None: ...

    def run(self, job: DetectionJob) -> JobOutcome: ...


@dataclass
class RuntimeMethod:
    """An :class:`~mural.anytime.runtime.AnytimeDetector` (MURAL or a fixed resolution)."""

    detector: Any
    name: str
    score_threshold: ScoreThreshold = ScoreThreshold(DEFAULT_SCORE)
    vel_sigma: VelocityNoise | None = None  # m/s: the model's measured velocity error (velocity_sigma)
    # ByteTrack's second association: a box scoring at least this but under the threshold goes
    # to the tracker as tentative (None: dropped, as before 2026-12-22). At 0.4 m the drive
    # model reads a pedestrian stepping out or a truck pulling out from behind cover at 0.1-0.3
    # on most frames, and the track its one confident box started died unconfirmed.
    association_score: float | None = None
    warmed: bool = False  # the detector has run each of its resolutions once (measured timing)

    def reset(self, seed: int) -> None:
        self.detector.reset(seed=seed)

    def run(self, job: DetectionJob) -> JobOutcome:
        if not self.warmed:
            # before the first timed job, off the sim clock: a cold resolution runs slower
            # (AnytimeDetector.warm_up; a no-op in emulated timing)
            try:
                self.detector.warm_up(job.keyframe.cloud)
                self.warmed = True
            except PointCloudError:
                pass  # nothing in range to warm up on: the next job tries again
        r = self.detector.detect(job.keyframe.cloud, job.deadline, now=job.time, ego_pose=job.pose)
        d = r.detections
        all_names = [d.class_names[int(i)] for i in d.labels]
        keep = self.score_threshold.keep(all_names, d.scores)
        names = [n for n, k in zip(all_names, keep, strict=True) if k]
        res = r.resolution.name if r.resolution is not None else "none"
        tentative = np.zeros(len(keep), dtype=bool)
        if self.association_score is not None:
            tentative = ~keep & (np.asarray(d.scores) >= self.association_score)
        # a frame the model did not run on (empty cloud) still costs no time: result at once
        return JobOutcome(d.boxes[keep].astype(np.float64), names, d.scores[keep], float(r.latency),
                          res, bool(r.deadline_met), r.reason, self.vel_sigma,
                          d.boxes[tentative].astype(np.float64).reshape(-1, 9))


@dataclass
class Oracle:
    """True boxes of what the newest sweep saw, after a fixed latency (see the module doc)."""

    latency: float = DEFAULT_ORACLE_MS / 1e3
    min_points: int = 5
    position_sigma: float = 0.0  # m of gaussian noise on the centres
    name: str = "oracle"
    seed: int = 0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def __post_init__(self) -> None:
        if not (self.latency >= 0 and math.isfinite(self.latency)):
            raise MethodError(f"oracle latency must be >= 0 seconds, got {self.latency}")

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 99])

    def run(self, job: DetectionJob) -> JobOutcome:
        seen = np.asarray(job.gt_points) >= self.min_points
        boxes = np.asarray(job.gt_boxes, np.float64)[seen].copy()
        if self.position_sigma > 0 and len(boxes):
            boxes[:, :2] += self.rng.normal(0.0, self.position_sigma, (len(boxes), 2))
        names = [n for n, s in zip(job.gt_names, seen, strict=True) if s]
        return JobOutcome(boxes, names, np.ones(len(boxes)), self.latency, self.name,
                          self.latency <= job.deadline, vel_sigma=ORACLE_VEL_SIGMA)


def check_association_score(score: float | None) -> None:
    if score is not None and not 0.0 <= score <= 1.0:
        raise MethodError(f"association score must be in [0, 1] (or none), got {score}")


def parse_oracle(spec: str) -> Oracle:
    """``oracle`` or ``oracle:MS``."""
    _, _, ms = spec.partition(":")
    try:
        latency = float(ms) / 1e3 if ms else DEFAULT_ORACLE_MS / 1e3
    except ValueError:
        raise MethodError(f"method {spec!r}: expected oracle or oracle:MS (milliseconds)") from None
    return Oracle(latency, name=spec if ms else "oracle")


def device_factor_for(latency: Any, finest_ms: float, model: Any = None,
                      cloud: Any = None) -> float:
    """The emulate_device_factor that makes the finest resolution take ``finest_ms`` (the
    paper's emulated Orin: about 250 ms at the finest size): its predicted time on ``cloud``
    (a typical keyframe) with ``model``, or else its calibrated end-to-end p99 (which the
    calibration's heaviest, repeated clouds set, so typical frames come out faster)."""
    if not finest_ms > 0:
        raise MethodError(f"finest latency must be positive ms, got {finest_ms}")
    finest = min(latency.entries, key=lambda e: e.resolution.pillar_size)
    seconds = finest.e2e_p99
    if model is not None and cloud is not None:
        from mural.anytime.predictors import MuralPredictor
        from mural.anytime.runtime import make_emulator, prepare_cloud

        prep = prepare_cloud(cloud, model.config.point_range)
        if prep.cloud is not None:
            seconds = MuralPredictor(latency, make_emulator(model)).predict(
                prep.cloud, finest.resolution).total
    return finest_ms / 1e3 / seconds


def velocity_sigma(model: Any, scenes: int = 4, frames: int = 10,
                   per_class: bool = False) -> VelocityNoise:
    """The model's velocity error (m/s): the devkit's mAVE at its finest trained resolution on
    simulated val keyframes. The tracker weighs the detector's velocities by it: the small
    reference models learn velocity poorly (mAVE of several m/s), and trusting their
    near-zero velocity for a crossing truck hides its approach until it is in the lane.
    1 m/s (the tracker's default) when the keyframes give no estimate (no true positives).
    ``per_class``: each class's AVE (:class:`ClassNoise`), the mean for classes without one."""
    from mural.data.sim import recipe_frames
    from mural.eval.evaluate import evaluate_model

    val = recipe_frames("val", scenes, frames)
    finest = min((r for r in model.resolutions if not r.synthesized), key=lambda r: r.pillar_size)
    metrics = evaluate_model(model, val, finest.pillar_size).metrics
    mean = float(metrics.tp.vel)
    mean = mean if math.isfinite(mean) and mean > 0 else 1.0
    if not per_class:
        return mean
    return ClassNoise(mean, tuple((c.name, float(c.tp.vel)) for c in metrics.classes
                                  if math.isfinite(c.tp.vel) and c.tp.vel > 0))


#: MURAL's method names: whether its scheduler's candidates include synthesized resolutions.
MURAL_METHODS = {"mural": True, "mural:trained": False}


def build_method(spec: str, model: Any = None, latency: Any = None, *, timing: str = "emulated",
                 device_factor: float = 1.0, seed: int = 0,
                 score_threshold: float | str | ScoreThreshold = DEFAULT_SCORE,
                 vel_sigma: VelocityNoise | None = None,
                 association_score: float | None = None) -> ClosedLoopMethod:
    """A method by name (see the module doc); detectors need ``model`` and ``latency``;
    ``score_threshold`` is one score or per class (:class:`ScoreThreshold`);
    ``association_score``: see :attr:`RuntimeMethod.association_score`."""
    if spec == "oracle" or spec.startswith("oracle:"):
        return parse_oracle(spec)
    if model is None:
        raise MethodError(f"method {spec!r} needs a checkpoint (--checkpoint)")
    check_association_score(association_score)
    score_threshold = ScoreThreshold.parse(score_threshold)
    score_threshold.check_classes(model.config.class_names)
    if latency is None and (timing == "emulated" or spec in MURAL_METHODS):
        raise MethodError(f"method {spec!r} with {timing} timing needs a latency file "
                          "(--latency: from `mural calibrate` of this checkpoint, or one of "
                          "the same architecture and sizes with --force-latency)")
    from mural.anytime.runtime import AnytimeDetector, RuntimeOptions

    if spec in MURAL_METHODS:
        opts = RuntimeOptions(forecasting=False, timing=timing, seed=seed,
                              emulate_device_factor=device_factor,
                              use_synthesized=MURAL_METHODS[spec])
        return RuntimeMethod(AnytimeDetector(model, latency, opts, name=spec), spec,
                             score_threshold, vel_sigma, association_score)
    if spec.startswith("fixed:"):
        from mural.baselines.fixed import fixed_detector
        from mural.models.multires import ResolutionError

        names = ", ".join(r.name for r in model.resolutions)
        try:
            size = float(spec.partition(":")[2])
        except ValueError:
            raise MethodError(f"method {spec!r}: SIZE is a pillar size in metres; the checkpoint "
                              f"runs {names}") from None
        try:
            det = fixed_detector(model, size, latency, timing=timing, seed=seed,
                                 emulate_device_factor=device_factor, name=spec)
        except ResolutionError as err:  # it names the sizes the model holds
            raise MethodError(f"method {spec!r}: {err}") from None
        return RuntimeMethod(det, spec, score_threshold, vel_sigma, association_score)
    raise MethodError(f"unknown method {spec!r}; use mural, mural:trained, fixed:SIZE (e.g. "
                      "fixed:0.25), oracle or oracle:MS")
