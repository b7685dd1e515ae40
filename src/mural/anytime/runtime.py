"""The anytime detector: schedule a resolution for the frame in hand, run it, time it, merge
forecasts, and always hand back a :class:`Result`.

One call of :meth:`AnytimeDetector.detect` is one frame (MURAL, sections 4.4-4.7)::

    validate + range-crop the cloud  -> "empty cloud" / "no points in range": no model run
    Scheduler.choose(cloud, deadline) -> Decision (dynamic: Algorithm 1; static: WCET)
    pfe -> sparse -> [region drop] -> dense (crop + sparse attributes) -> post
    Forecaster: forecast earlier on-time detections to now, merge (current ones win)

Whatever happens to the frame's data (NaN points, an empty cloud, points all out of range, a
sparse-backend error) the result is a :class:`Result` with a reason; only a bad *deadline*
(<= 0, NaN: a programming error at the call site) raises :class:`DeadlineError`.

Timing modes: ``measured`` reads the (injectable) clock around each stage, synchronising the
device first; ``emulated`` lets a latency profile stand in for the clock: each stage takes the
MURAL prediction for the resolution and crop actually run, times a seeded lognormal noise,
times ``emulate_device_factor`` (a slower device, as the paper emulated for its closed loop;
the scheduler's latency model is scaled by the same factor, as a calibration on that device
would be). Emulated runs are deterministic for a seed.

Late results: a late job counts as aborted (the paper's open-loop protocol), so its detections
never enter the forecaster's history; :attr:`Result.standin` is what stands in for it.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from mural.anytime.dense_opt import (
    DEFAULT_MARGIN_CELLS,
    CropPlan,
    crop_alignment,
    dense_stage,
    plan_crop,
    post_stage,
)
from mural.anytime.emulate import EmulatorError, MaxPoolEmulator
from mural.anytime.forecast import Forecaster
from mural.anytime.heap import keep_freed_memory
from mural.anytime.latency import LatencyModel, Quadratic, ResolutionLatency
from mural.anytime.predictors import (
    AdjustedPredictor,
    DriftCorrected,
    DriftTracker,
    MuralPredictor,
    Predictor,
    build_predictor,
)
from mural.anytime.region_drop import plan_region_drop
from mural.anytime.scheduler import (
    Decision,
    DynamicScheduler,
    OverrunTracker,
    StaticScheduler,
    check_deadline,
    sort_finest_first,
)
from mural.anytime.timing import apply_resolution, cloud_tensor, model_device, synchronizer
from mural.types import STAGES, Detections, PointCloud, PointCloudError, Resolution, StageTimes

Clock = Callable[[], float]

SCHEDULERS = ("dynamic", "static")
TIMINGS = ("measured", "emulated")


class RuntimeOptionsError(ValueError):
    """Options or inputs the runtime cannot be built from (never raised per frame)."""


@dataclass(frozen=True)
class RuntimeOptions:
    """What the anytime runtime does; the paper's ablation is five of these (:data:`ABLATION`)."""

    scheduler: str = "dynamic"  # "dynamic" (Algorithm 1) or "static" (WCET)
    use_synthesized: bool = True  # APS: candidates include synthesized resolutions
    dense_opt: bool = True  # DCO: BEV crop + attribute convs at heatmap peaks
    forecasting: bool = True  # FRC
    region_drop: bool = False  # voxel models: drop BEV columns when time runs short
    predictor: str = "mural"  # "mural" | "history" | "lookup" | "wcet" (dynamic scheduler)
    timing: str = "measured"  # "measured" | "emulated"
    noise_sigma: float = 0.05  # emulated: sigma of the per-stage lognormal factor
    emulate_device_factor: float = 1.0  # emulated: every time scaled by this
    seed: int = 0
    margin_cells: int = DEFAULT_MARGIN_CELLS
    # Dynamic scheduler: a resolution fits when its predicted total plus time_margin x its
    # fitted stages (pfe + sparse) <= time left. 0 is the paper's Algorithm 1. The per-frame
    # fits predict the typical time (dense and post are p99s already);
    # a latency file's ``e2e_overrun_ratio_p99`` says how far its calibration samples ran
    # over them, and a loaded host or the emulation's noise push some frames further.
    time_margin: float = 0.1
    # Dynamic scheduler, measured timing: the margin rises to the worst overrun of this many
    # recent frames (:class:`OverrunTracker`); 0 turns the feedback off (the paper has none).
    # Emulated timing draws its noise independently per frame: nothing to track there.
    overrun_window: int = 10
    # Dynamic scheduler, measured timing: pfe and sparse predictions are scaled by how much
    # slower or faster than calibration recent frames ran (:class:`DriftTracker`, this weight
    # per frame; 0.2 tracks within a few frames); 0 turns it off (the paper has none). In
    # the open-loop sweeps it let MURAL run finer where the host had turned faster than its
    # calibration, without more misses; as a predictor of single frames
    # (``benchmarks/latency.py``) it was better at some resolutions and worse at others, the
    # frame-to-frame jitter of this 2-core host being as large as the drift.
    # Emulated timing: never (nothing drifts).
    drift_alpha: float = 0.2

    def __post_init__(self) -> None:
        if self.scheduler not in SCHEDULERS:
            raise RuntimeOptionsError(f"RuntimeOptions.scheduler: {self.scheduler!r}; use {SCHEDULERS}")
        if self.timing not in TIMINGS:
            raise RuntimeOptionsError(f"RuntimeOptions.timing: {self.timing!r}; use {TIMINGS}")
        if self.predictor not in ("mural", "history", "lookup", "wcet"):
            raise RuntimeOptionsError(f"RuntimeOptions.predictor: unknown {self.predictor!r}")
        if not (self.noise_sigma >= 0 and math.isfinite(self.noise_sigma)):
            raise RuntimeOptionsError(f"RuntimeOptions.noise_sigma must be >= 0, got {self.noise_sigma}")
        if not (math.isfinite(self.time_margin) and 0 <= self.time_margin < 1):
            raise RuntimeOptionsError(
                f"RuntimeOptions.time_margin must be a fraction in [0, 1), got {self.time_margin}")
        if not (isinstance(self.overrun_window, int) and self.overrun_window >= 0):
            raise RuntimeOptionsError(
                f"RuntimeOptions.overrun_window must be a whole number of frames >= 0, "
                f"got {self.overrun_window!r}")
        if not (math.isfinite(self.drift_alpha) and 0 <= self.drift_alpha <= 1):
            raise RuntimeOptionsError(
                f"RuntimeOptions.drift_alpha must be a weight in [0, 1], got {self.drift_alpha}")
        f = self.emulate_device_factor
        if not (f > 0 and math.isfinite(f)):
            raise RuntimeOptionsError(f"RuntimeOptions.emulate_device_factor must be > 0, got {f}")

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


#: The paper's ablation (Table "Normalized accuracy of MURAL variants").
ABLATION: dict[str, RuntimeOptions] = {
    "SS": RuntimeOptions("static", False, False, False, predictor="wcet"),
    "DS": RuntimeOptions("dynamic", False, False, False),
    "DS-APS": RuntimeOptions("dynamic", True, False, False),
    "DS-APS-DCO": RuntimeOptions("dynamic", True, True, False),
    "DS-APS-DCO-FRC": RuntimeOptions("dynamic", True, True, True),
}


@dataclass
class Result:
    """One frame's outcome."""

    detections: Detections  # what the run produced (merged with forecasts when on)
    decision: Decision | None  # None when nothing was scheduled (no run, or one fixed resolution)
    times: StageTimes  # measured (or emulated) stage seconds; zeros when the model did not run
    deadline: float
    deadline_met: bool
    reason: str
    latency: float  # end to end: scheduling + stages + merging forecasts, seconds
    overhead: float = 0.0  # scheduling seconds
    resolution: Resolution | None = None
    ran: bool = True  # the model ran to the end
    crop_width: int | None = None  # BEV columns the dense stage ran on
    full_width: int | None = None
    region_drop: int = 0  # BEV columns dropped per side
    forecasts_used: int = 0  # forecast boxes in ``detections``
    standin: Detections | None = None  # forecast of earlier on-time results, to stand in if late
    tiles: tuple[int, ...] = ()  # VALO: tiles processed

    @property
    def predicted(self) -> StageTimes | None:
        return self.decision.predicted if self.decision is not None else None


# --------------------------------------------------------------------------- latency helpers


def bev_width(model: nn.Module, resolution: Resolution) -> int:
    return resolution.grid.shape[0] // int(model.sparse_stride)  # type: ignore[attr-defined]


def predicted_crop(model: nn.Module, cloud: PointCloud, resolution: Resolution,
                   margin_cells: int) -> CropPlan:
    """The dense crop the points' x extent will give (a superset of the BEV's occupied
    columns, plus the margin), before anything runs."""
    return crop_for_extent(model, cloud.x_extent, resolution, margin_cells)


def crop_for_extent(model: nn.Module, extent: tuple[float, float] | None,
                    resolution: Resolution, margin_cells: int) -> CropPlan:
    """:func:`predicted_crop` of points whose x lies in ``extent`` (None: no points)."""
    width = bev_width(model, resolution)
    if extent is None:
        return plan_crop(width, None, crop_alignment(model), margin_cells)  # type: ignore[arg-type]
    g = resolution.grid
    col = g.cell_size[0] * int(model.sparse_stride)  # type: ignore[attr-defined]
    lo = int(np.clip((extent[0] - g.point_range[0]) // col, 0, width - 1))
    hi = int(np.clip((extent[1] - g.point_range[0]) // col, 0, width - 1))
    return plan_crop(width, (lo, hi), crop_alignment(model), margin_cells)  # type: ignore[arg-type]


class CropAwarePredictor(AdjustedPredictor):
    """A predictor whose dense time is that of the crop the cloud's extent gives (DCO on)."""

    def __init__(self, base: Predictor, latency: LatencyModel, model: nn.Module,
                 margin_cells: int) -> None:
        super().__init__(base)
        self.latency, self.model, self.margin = latency, model, margin_cells
        # this cloud's (dense, post) per resolution: the bounds and the prediction of one
        # candidate share them, and the crop and the path choice cost ~0.1 ms each time
        self._cloud: PointCloud | None = None
        self._back: dict[str, tuple[float, float]] = {}

    def adjust(self, p: StageTimes, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        if cloud is not self._cloud:
            self._cloud, self._back = cloud, {}
        back = self._back.get(resolution.name)
        if back is None:
            entry = self.latency.entry(resolution)
            full = bev_width(self.model, resolution)
            width = predicted_crop(self.model, cloud, resolution, self.margin).width
            back = self._back[resolution.name] = entry.planned_back_time(width, full, True)
        return dataclasses.replace(p, dense=min(p.dense, back[0]), post=back[1])


def scale_latency(latency: LatencyModel, factor: float) -> LatencyModel:
    """The latency model of a device ``factor`` times slower (every time scaled)."""
    if factor == 1.0:
        return latency
    return scale_stages(latency, StageTimes(factor, factor, factor, factor),
                        f"{latency.device} x{factor:g} (emulated)")


def scale_stages(latency: LatencyModel, factors: StageTimes, device: str) -> LatencyModel:
    """The latency model of a device on which each stage takes ``factors`` (a StageTimes of
    ratios, not seconds) times as long as on the calibrating one, named ``device``. A device
    with another stage mix than the calibrating one (a GPU's voxelization and NMS are a far
    smaller share than a CPU's) is not one factor away: this is how a what-if device is
    written down until a calibration on it exists. End-to-end times scale by the stage p99s'
    total, the only split of them there is."""
    for name in STAGES:
        if not getattr(factors, name) > 0:
            raise ValueError(f"stage factor {name} must be positive, got {getattr(factors, name)}")
    ratios = {getattr(factors, name) for name in STAGES}
    # one factor for every stage scales end-to-end times by exactly that factor
    uniform = ratios.pop() if len(ratios) == 1 else None

    def q(fit: Quadratic | None, f: float) -> Quadratic | None:
        if fit is None:
            return None
        return dataclasses.replace(fit, coeffs=tuple(f * v for v in fit.coeffs),
                                   residual_rms=f * fit.residual_rms,
                                   residual_max=f * fit.residual_max)

    def st(t: StageTimes) -> StageTimes:
        return StageTimes(factors.pfe * t.pfe, factors.sparse * t.sparse,
                          factors.dense * t.dense, factors.post * t.post)

    def entry(e: ResolutionLatency) -> ResolutionLatency:
        p99 = st(e.stage_p99)
        if uniform is None and not e.stage_p99.total > 0:
            raise ValueError(f"{e.resolution.name}: no stage times to split its end-to-end "
                             "time by; scale every stage alike")
        e2e = uniform if uniform is not None else p99.total / e.stage_p99.total
        fs, fd, fp = factors.sparse, factors.dense, factors.post
        return dataclasses.replace(
            e, pfe=q(e.pfe, factors.pfe), stage_p99=p99,
            layers=tuple(dataclasses.replace(lf, fit=q(lf.fit, fs)) for lf in e.layers),
            sparse_other=q(e.sparse_other, fs), e2e_p99=e2e * e.e2e_p99, e2e_min=e2e * e.e2e_min,
            dense_p99_by_width={w: fd * t for w, t in e.dense_p99_by_width.items()},
            dco_dense_p99=None if e.dco_dense_p99 is None else fd * e.dco_dense_p99,
            dco_post_p99=None if e.dco_post_p99 is None else fp * e.dco_post_p99)

    lookup = latency.lookup
    if lookup is not None:
        lookup = dataclasses.replace(lookup, rows=[[st(t) for t in row] for row in lookup.rows])
    return dataclasses.replace(latency, entries=[entry(e) for e in latency.entries],
                               lookup=lookup, device=device)


def restrict_latency(latency: LatencyModel, resolutions: Sequence[Resolution]) -> LatencyModel:
    """``latency`` with only the entries of ``resolutions`` (e.g. the trained ones)."""
    keep = [latency.entry(r) for r in resolutions]
    return dataclasses.replace(latency, entries=keep)


def make_emulator(model: nn.Module) -> MaxPoolEmulator | None:
    try:
        return MaxPoolEmulator.from_detector(model)
    except EmulatorError:
        return None  # PointPillars: no sparse CNN, its sparse time is the p99


class EmulatedTiming:
    """Stage times from the latency profile: MURAL's prediction for the cloud, resolution and
    crop that ran, times a seeded lognormal factor per stage."""

    def __init__(self, latency: LatencyModel, model: nn.Module, sigma: float, seed: int) -> None:
        self.latency = latency
        self.model = model
        self.truth = MuralPredictor(latency, make_emulator(model))
        self.sigma = sigma
        self.rng = np.random.default_rng(seed)

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def draw(self) -> np.ndarray:
        """Four noise factors (pfe, sparse, dense, post), drawn together for determinism."""
        if self.sigma == 0:
            return np.ones(4)
        return self.rng.lognormal(0.0, self.sigma, 4)

    def front(self, cloud: PointCloud, res: Resolution, noise: np.ndarray) -> tuple[float, float]:
        p = self.truth.predict(cloud, res)
        return float(p.pfe * noise[0]), float(p.sparse * noise[1])

    def back(self, res: Resolution, width: int, full: int, patches: bool,
             noise: np.ndarray) -> tuple[float, float]:
        """Dense and post on ``width`` columns, on the attribute path that ran."""
        dense, post = self.latency.entry(res).back_time(width, full, patches)
        return float(dense * noise[2]), float(post * noise[3])


# --------------------------------------------------------------------------- input checks


@dataclass(frozen=True)
class Prepared:
    cloud: PointCloud | None  # None: nothing to run on
    reason: str


def prepare_cloud(cloud: object, point_range: Sequence[float]) -> Prepared:
    """A finite, in-range PointCloud, or None and why; never raises."""
    if isinstance(cloud, np.ndarray):
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                cloud = PointCloud.from_array(cloud, source="detect(cloud)")
            for w in caught:
                warnings.warn(str(w.message), stacklevel=3)
        except PointCloudError as err:
            return Prepared(None, f"bad cloud: {err}")
    if not isinstance(cloud, PointCloud):
        return Prepared(None, f"bad cloud: expected a PointCloud, got {type(cloud).__name__}")
    pts = cloud.points
    if pts.ndim != 2 or pts.shape[1] != 5 or pts.dtype != np.float32:
        return Prepared(None, f"bad cloud: expected (N, 5) float32, got {pts.shape} {pts.dtype}")
    # The whole-array check is ~10x cheaper than the per-row mask (0.3 against 3.6 ms on 290k
    # points here), and nearly every cloud passes it.
    if not np.isfinite(pts).all():
        finite = np.isfinite(pts).all(axis=1)
        warnings.warn(f"detect: dropped {int((~finite).sum())} of {len(pts)} points with NaN "
                      "or inf values", stacklevel=3)
        pts = pts[finite]
    if len(pts) == 0:
        return Prepared(None, "empty cloud")
    r = point_range
    inside = np.ones(len(pts), dtype=bool)
    for a in range(3):
        inside &= (pts[:, a] >= r[a]) & (pts[:, a] < r[a + 3])
    if not inside.any():
        return Prepared(None, f"no points in range ({len(pts)} points all outside {tuple(r)})")
    if not inside.all():
        pts = np.compress(inside, pts, axis=0)  # 3x faster than pts[inside] on (N, 5) rows
    return Prepared(PointCloud(np.ascontiguousarray(pts)), "")


# --------------------------------------------------------------------------- the runtime


@dataclass
class StageRun:
    """What :meth:`AnytimeDetector.run_stages` ran and produced."""

    cloud: PointCloud
    detections: Detections
    times: StageTimes
    crop_width: int
    full_width: int
    region_drop: int


class _FrozenClock:
    """Emulated mode: scheduling costs no time."""

    def __call__(self) -> float:
        return 0.0


class AnytimeDetector:
    """A multi-resolution detector behind a deadline-aware scheduler (see the module doc).

    ``resolutions`` default to the model's slot table (minus synthesized slots when
    ``use_synthesized`` is off); ``latency`` may be None only for a single resolution in
    measured mode (nothing to schedule: the fixed baseline).
    """

    def __init__(
        self,
        model: nn.Module,
        latency: LatencyModel | None,
        options: RuntimeOptions = RuntimeOptions(),
        resolutions: Sequence[Resolution] | None = None,
        clock: Clock = time.perf_counter,
        forecaster: Forecaster | None = None,
        name: str = "mural",
    ) -> None:
        self.model = model.eval()
        self.options = options
        self.name = name
        table = list(resolutions) if resolutions is not None else list(model.resolutions)  # type: ignore[attr-defined]
        if not options.use_synthesized:
            table = [r for r in table if not r.synthesized]
        if not table:
            raise RuntimeOptionsError("AnytimeDetector: no candidate resolutions (all synthesized?)")
        self.resolutions = sort_finest_first(table)
        emulated = options.timing == "emulated"
        if latency is None and (emulated or len(self.resolutions) > 1):
            raise RuntimeOptionsError(
                "AnytimeDetector: a latency model is needed to schedule several resolutions or "
                "to emulate timing; run `mural calibrate`"
            )
        self.latency = None
        if latency is not None:
            self.latency = restrict_latency(scale_latency(latency, options.emulate_device_factor),
                                            self.resolutions)
        self.clock: Clock = _FrozenClock() if emulated else clock
        if not emulated:
            keep_freed_memory()  # steady frame times; changes malloc for the process
        self.emulation = (EmulatedTiming(self.latency, model, options.noise_sigma, options.seed)
                          if emulated and self.latency is not None else None)
        dynamic = options.scheduler == "dynamic"
        self.overrun = (OverrunTracker(options.overrun_window)
                        if options.overrun_window and dynamic and not emulated else None)
        self.drift = (DriftTracker(options.drift_alpha)
                      if options.drift_alpha and dynamic and not emulated else None)
        self.scheduler = self._build_scheduler()
        self.forecaster = (forecaster or Forecaster()) if options.forecasting else None
        self._device = model_device(model)
        self._sync = synchronizer(self._device)
        self._virtual_now = 0.0
        self.counter = MuralPredictor(self.latency, make_emulator(model)) \
            if self.latency is not None else None

    def _build_scheduler(self) -> DynamicScheduler | StaticScheduler | None:
        if self.latency is None:
            return None
        o = self.options
        if o.scheduler == "static":
            return StaticScheduler(self.latency, clock=self.clock)
        predictor = build_predictor(o.predictor, self.latency, make_emulator(self.model))
        if self.drift is not None:
            predictor = DriftCorrected(predictor, self.drift)
        if o.dense_opt:
            predictor = CropAwarePredictor(predictor, self.latency, self.model, o.margin_cells)
        return DynamicScheduler(self.resolutions, predictor, clock=self.clock,
                                margin=o.time_margin, overrun=self.overrun)

    # ----- state -------------------------------------------------------------------------

    @property
    def forecasting(self) -> bool:
        return self.forecaster is not None

    def reset(self, seed: int | None = None) -> None:
        """Forget the forecaster's and predictors' history (a new scene); ``seed`` also
        restarts the emulated noise and forgets the recent overruns and drift (a new run)."""
        if self.forecaster is not None:
            self.forecaster.reset()
        self.scheduler = self._build_scheduler()
        if seed is not None and self.emulation is not None:
            self.emulation.reseed(seed)
        if seed is not None:
            self._virtual_now = 0.0
            if self.overrun is not None:
                self.overrun.clear()
            if self.drift is not None:
                self.drift.clear()

    def warm_up(self, cloud: PointCloud | np.ndarray, repeats: int = 1) -> int:
        """Run ``cloud`` through every candidate resolution ``repeats`` times, untimed and
        unrecorded (no scheduler, forecaster or overrun history changes); the number of runs
        made. Call it once before the first timed frame: in measured timing a process's first
        run at a resolution is slower than the next ones, as the convolution backend builds
        kernels for that resolution's map sizes and the heap grows, and a deadline scheduler
        would count that as a miss. Emulated timing measures nothing: no runs."""
        if self.emulation is not None:
            return 0
        prep = prepare_cloud(cloud, self.model.config.point_range)  # type: ignore[attr-defined]
        if prep.cloud is None:
            raise PointCloudError(f"warm_up needs a cloud with points in range: {prep.reason}")
        for res in self.resolutions:
            for _ in range(repeats):
                self.run_stages(prep.cloud, res, math.inf)
        return len(self.resolutions) * repeats

    # ----- one frame ---------------------------------------------------------------------

    def detect(
        self,
        cloud: PointCloud | np.ndarray,
        deadline: float,
        now: float | None = None,
        ego_pose: np.ndarray | None = None,
    ) -> Result:
        """Detect in ``cloud`` within ``deadline`` seconds; ``now`` is scene time (seconds) and
        ``ego_pose`` the 4x4 world-from-ego pose, both for forecasting."""
        d = check_deadline(deadline)  # a programming error: raises DeadlineError
        start = self.clock()
        now = self._now(now)
        pose = np.eye(4) if ego_pose is None else ego_pose
        standin, why = self._forecast(now, pose)
        prep = prepare_cloud(cloud, self.model.config.point_range)  # type: ignore[attr-defined]
        if prep.cloud is None:
            return self._no_run(standin, d, prep.reason, ran=False, met=True, why=why)
        try:
            decision = self._choose(prep.cloud, d, start)
            overhead = self.clock() - start
            run = self.run_stages(prep.cloud, decision.resolution if decision else self.resolutions[0],
                                d - overhead)
        except Exception as err:  # noqa: BLE001 - a frame never raises; the reason says why
            return self._no_run(standin, d, f"error: {type(err).__name__}: {err}",
                                ran=False, met=False, why=why)
        return self._finish(run, decision, overhead, d, now, pose, standin, why)

    def _now(self, now: float | None) -> float:
        if now is not None:
            return float(now)
        if self.emulation is not None:
            return self._virtual_now
        return float(self.clock())

    def _choose(self, cloud: PointCloud, deadline: float, start: float) -> Decision | None:
        if self.scheduler is None:
            return None
        return self.scheduler.choose(cloud, deadline, frame_start=start)

    def _forecast(self, now: float, pose: np.ndarray) -> tuple[Detections | None, str]:
        if self.forecaster is None:
            return None, ""
        try:
            return self.forecaster.forecast(now, pose), ""
        except Exception as err:  # noqa: BLE001 - bad pose/time: no forecast this frame
            return None, f"forecast skipped: {err}"

    def _no_run(self, standin: Detections | None, deadline: float, reason: str, *, ran: bool,
                met: bool, why: str) -> Result:
        dets = standin if standin is not None else Detections.empty(self._class_names())
        reason = "; ".join(x for x in (reason, why) if x)
        return Result(dets, None, StageTimes(), deadline, met, reason, 0.0, ran=ran,
                      forecasts_used=len(dets) if standin is not None else 0, standin=standin)

    def _class_names(self) -> tuple[str, ...]:
        return tuple(self.model.head.class_names)  # type: ignore[union-attr]

    def _finish(self, run: StageRun, decision: Decision | None, overhead: float, deadline: float,
                now: float, pose: np.ndarray, standin: Detections | None, why: str) -> Result:
        dets, used = run.detections, 0
        merge_start = self.clock()
        if self.forecaster is not None and standin is not None:
            try:
                dets = self.forecaster.merge(run.detections, standin)
                used = len(dets) - len(run.detections)
            except Exception as err:  # noqa: BLE001
                why = "; ".join(x for x in (why, f"forecast skipped: {err}") if x)
        # the result is ready once merged, so the merge counts against the deadline
        latency = overhead + run.times.total + (self.clock() - merge_start)
        met = latency <= deadline
        if self.forecaster is not None and met:  # a late job is aborted: never in the history
            try:
                self.forecaster.update(run.detections, now, pose)
            except Exception as err:  # noqa: BLE001
                why = "; ".join(x for x in (why, f"forecast skipped: {err}") if x)
        if self.emulation is not None:
            self._virtual_now = now + latency
        self._observe(run, decision)
        res = decision.resolution if decision is not None else self.resolutions[0]
        head = decision.reason if decision is not None else f"{res.name} m (fixed)"
        verdict = "met" if met else f"late: {1e3 * latency:.1f} ms > {1e3 * deadline:.1f} ms"
        reason = "; ".join(x for x in (head, verdict, why) if x)
        return Result(dets, decision, run.times, deadline, met, reason, latency, overhead, res,
                      True, run.crop_width, run.full_width, run.region_drop, used, standin)

    def _observe(self, run: StageRun, decision: Decision | None) -> None:
        """Feed history-based predictors what this frame ran (counts: the emulator's, which
        are exact)."""
        if self.scheduler is None or decision is None:
            return
        if self.overrun is not None:
            self.overrun.record(decision.predicted, run.times)
        if self.drift is not None:
            self.drift.record(decision.predicted, run.times)
        res = decision.resolution
        counts = None
        if self.options.predictor == "history" and self.counter is not None \
                and self.counter.emulator is not None:
            counts = self.counter.counts(run.cloud, res)
        self.scheduler.predictor.observe(run.times, counts, res, run.cloud)

    @torch.no_grad()
    def run_stages(self, cloud: PointCloud, res: Resolution, remaining: float) -> StageRun:
        """Run the four stages at ``res``; ``remaining``: seconds left after scheduling."""
        model, sync, clock = self.model, self._sync, self.clock
        noise = self.emulation.draw() if self.emulation is not None else None
        sync()
        t0 = clock()
        apply_resolution(model, res)  # timed: a deployed detector switches too (0.4 ms here)
        pfe = model.run_pfe([cloud_tensor(cloud, self._device)])
        sync()
        t1 = clock()
        bev = model.run_sparse(pfe)
        sync()
        t2 = clock()
        pfe_t, sparse_t = t1 - t0, t2 - t1
        if self.emulation is not None:
            pfe_t, sparse_t = self.emulation.front(cloud, res, noise)
        full = int(bev.shape[-1])
        window = self._region_window(bev, res, cloud, remaining - pfe_t - sparse_t)
        o = self.options
        patches = self._use_patches(res, cloud, full, window)
        t2 = clock()
        out = dense_stage(model, bev, crop=o.dense_opt, sparse_attributes=patches,
                          margin_cells=o.margin_cells, window=window)
        sync()
        t3 = clock()
        dets = post_stage(model, out)[0]
        sync()
        t4 = clock()
        dense_t, post_t = t3 - t2, t4 - t3
        if self.emulation is not None:
            dense_t, post_t = self.emulation.back(res, out.info.crop_width, full,
                                                  out.info.sparse_attributes, noise)
        drop = window.x0 if window is not None else 0
        return StageRun(cloud, dets, StageTimes(pfe_t, sparse_t, dense_t, post_t), out.info.crop_width,
                    full, drop)

    def _use_patches(self, res: Resolution, cloud: PointCloud, full: int,
                     window: CropPlan | None) -> bool:
        """DCO's attribute convs at peaks, where the calibration says they pay on the
        columns this frame keeps (the same width the crop-aware predictor priced)."""
        if not self.options.dense_opt:
            return False
        if self.latency is None:
            return True
        width = window.width if window is not None else \
            predicted_crop(self.model, cloud, res, self.options.margin_cells).width
        return self.latency.entry(res).patches_pay(width, full)

    def _region_window(self, bev: torch.Tensor, res: Resolution, cloud: PointCloud,
                       left: float) -> CropPlan | None:
        if not self.options.region_drop or self.latency is None:
            return None
        entry, dco = self.latency.entry(res), self.options.dense_opt
        full = int(bev.shape[-1])
        occupied = predicted_crop(self.model, cloud, res, self.options.margin_cells) if dco else None
        plan = plan_region_drop(
            full, max(0.0, left),
            lambda w: sum(entry.planned_back_time(w, full, dco)),
            crop_alignment(self.model), occupied=occupied,  # type: ignore[arg-type]
        )
        return plan.window(full) if plan.drop_per_side > 0 else None
