"""The open-loop deadline protocol (MURAL, "Open-loop Evaluation").

Frames run in drive order, one every ``period`` seconds of scene time (0.25 s), each with the
same deadline. A result within its deadline goes into a buffer and is the frame's output; a
late one is discarded (the job counts as aborted) and the buffered last on-time result stands
in, forecast to the frame's time where the method forecasts. A scene change (``Frame.scene``
differs from the previous frame's) resets the method's forecast and history and empties the
buffer. Per deadline: mAP and NDS (devkit, on every frame with its output or stand-in), miss
rate, resolution selection rates and end-to-end times.

A deadline longer than the period is refused: the next frame would arrive while this one is
still allowed to run, which this sequential protocol does not model.
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from mural.anytime.runtime import ABLATION, AnytimeDetector, Result, RuntimeOptions
from mural.atomic import atomic_write_json
from mural.eval.metrics import evaluate
from mural.eval.trace import TraceWriter, trace_record
from mural.types import Detections, Frame, PointCloudError

DEFAULT_PERIOD = 0.25


class Method(Protocol):
    name: str

    @property
    def forecasting(self) -> bool: ...

    def reset(self, seed: int | None = None) -> None: ...

    def detect(self, cloud: Any, deadline: float, now: float | None = None,
               ego_pose: np.ndarray | None = None) -> Result: ...


@dataclass
class DeadlinePoint:
    """One method at one deadline."""

    deadline_s: float
    mean_ap: float
    nds: float
    miss_rate: float  # late (or failed) frames / frames
    num_frames: int
    num_missed: int
    selection: dict[str, float]  # resolution name -> share of frames that ran it
    mean_latency_s: float  # end to end, frames that ran
    p99_latency_s: float
    mean_forecasts: float  # forecast boxes per frame in the outputs used

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in d.items()}


@dataclass
class DeadlineResult:
    """One method across deadlines."""

    method: str
    timing: str
    period: float
    points: list[DeadlinePoint] = field(default_factory=list)
    options: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "timing": self.timing, "period": self.period,
                "options": self.options, "points": [p.to_dict() for p in self.points]}


def check_deadlines(deadlines: Sequence[float], period: float) -> list[float]:
    from mural.anytime.scheduler import check_deadline

    out = [check_deadline(d) for d in deadlines]
    if not out:
        raise ValueError("no deadlines given")
    late = [d for d in out if d > period + 1e-12]
    if late:
        raise ValueError(
            f"deadlines {[round(1e3 * d, 3) for d in late]} ms exceed the period "
            f"{1e3 * period:g} ms; the open-loop protocol needs deadline <= period"
        )
    return out


def spread_ms(lo: float, hi: float, count: int) -> list[float]:
    """``count`` deadlines (ms) evenly from ``lo`` to ``hi`` seconds, rounded to 10 ms, or to
    5 ms where 10 would repeat one (a narrow range: PointPillars' pillar encoder, the same
    at every resolution, brought its coarsest and finest within 30 ms here); a range too
    narrow even for 5 gives fewer deadlines, never the same one twice."""
    raw = [1e3 * (lo + (hi - lo) * i / max(1, count - 1)) for i in range(count)]
    for step in (10.0, 5.0):
        out = sorted({round(v / step) * step for v in raw})
        if len(out) == count:
            return out
    return out


def parse_deadlines_ms(spec: str | Sequence[float]) -> list[float]:
    """``"60:240:30"`` (start:stop:step, stop inclusive), ``"80,100,150"`` or a list, in ms;
    returns seconds."""
    return [ms * 1e-3 for ms in _checked_ms(f"deadlines {spec!r}", _deadlines_ms(spec))]


def _deadlines_ms(spec: str | Sequence[float]) -> list[float]:
    if not isinstance(spec, str):
        return [float(v) for v in spec]
    usage = "expected start:stop:step or a comma-separated list in ms, e.g. 60:240:30 or 80,100,150"
    try:
        if "," in spec:
            return [float(v) for v in spec.split(",")]
        nums = [float(p) for p in spec.split(":")]
    except ValueError:
        raise ValueError(f"deadlines {spec!r}: {usage}") from None
    if len(nums) == 1:
        return nums
    if len(nums) != 3 or nums[2] <= 0 or nums[1] < nums[0]:
        raise ValueError(f"deadlines {spec!r}: expected start:stop:step with step > 0 and "
                         "stop >= start")
    start, stop, step = nums
    count = int(math.floor((stop - start) / step + 1e-9)) + 1
    return [start + i * step for i in range(count)]


def _checked_ms(label: str, values: list[float]) -> list[float]:
    """``values``, refused in the user's unit (ms) unless each is a positive finite number
    (the scheduler would refuse them too, but in seconds and after the data is loaded)."""
    bad = [v for v in values if not (math.isfinite(v) and v > 0)]
    if bad or not values:
        got = ", ".join(f"{v:g}" for v in bad) if bad else "none"
        raise ValueError(f"{label}: a deadline must be a positive number of ms, got {got}")
    return values


def _class_names(method: Method) -> tuple[str, ...]:
    model = getattr(method, "model", None)
    return tuple(model.head.class_names) if model is not None else Detections.empty().class_names


@dataclass
class ProtocolRun:
    """Every frame's result and the output that counts for it."""

    results: list[Result]
    outputs: list[Detections]
    used: list[str]  # "own" or "standin"


class _Protocol:
    """One method's pass over the frames under one deadline, a frame at a time."""

    def __init__(self, method: Method, deadline: float, seed: int,
                 trace: TraceWriter | None) -> None:  # fmt: skip
        method.reset(seed=seed)
        self.method, self.deadline, self.trace = method, deadline, trace
        self.names = _class_names(method)
        self.run = ProtocolRun([], [], [])
        self.buffer: Detections | None = None
        self.scene: str | None = None

    def step(self, frame: Frame) -> None:
        method = self.method
        if frame.scene != self.scene:
            method.reset()
            self.buffer, self.scene = None, frame.scene
        result = method.detect(frame.cloud, self.deadline, now=frame.timestamp,
                               ego_pose=frame.ego_pose)
        if result.deadline_met:
            out, used = result.detections, "own"
            self.buffer = out
        elif method.forecasting and result.standin is not None:
            out, used = result.standin, "standin"
        else:
            out = self.buffer if self.buffer is not None else Detections.empty(self.names)
            used = "standin"
        self.run.results.append(result)
        self.run.outputs.append(out)
        self.run.used.append(used)
        if self.trace is not None:
            self.trace.write(trace_record(frame.token, frame.scene, frame.timestamp, method.name,
                                          result, used, len(out)))


def run_protocol(
    method: Method,
    frames: Sequence[Frame],
    deadline: float,
    *,
    seed: int = 0,
    trace: TraceWriter | None = None,
) -> ProtocolRun:
    """The frames under one deadline, late results replaced; see the module doc."""
    return run_protocols([method], frames, deadline, seed=seed, trace=trace)[0]


def run_protocols(
    methods: Sequence[Method],
    frames: Sequence[Frame],
    deadline: float,
    *,
    seed: int = 0,
    trace: TraceWriter | None = None,
) -> list[ProtocolRun]:
    """Several methods interleaved frame by frame (the order rotating from frame to frame),
    so that in measured timing they all see the same machine load; each keeps its own state,
    so the result per method is what :func:`run_protocol` alone would give it."""
    runs = [_Protocol(m, deadline, seed, trace) for m in methods]
    for i, frame in enumerate(frames):
        for k in range(len(runs)):
            runs[(i + k) % len(runs)].step(frame)
    return [r.run for r in runs]


def warm_up(methods: Sequence[Method], frames: Sequence[Frame], deadline: float) -> None:
    """Run every method on ``frames`` once, untimed, before anything is measured (each
    protocol resets its method's state before it starts); a method with a ``warm_up``
    (:meth:`~mural.anytime.runtime.AnytimeDetector.warm_up`) first runs every resolution it
    may choose, which ``deadline`` alone would not reach. In measured timing a process's
    first frames run slower than the rest, until its heap holds the blocks a frame needs (see
    :mod:`mural.anytime.heap`): the first PointPillars frames here took 45-70 ms in the pillar
    encoder where later ones took 31-37 (2026-12-15), which a deadline sweep would count as
    misses of the scheduler."""
    for m in methods:
        if hasattr(m, "warm_up"):
            _warm_up_resolutions(m, frames)
    for frame in frames:
        for m in methods:
            m.detect(frame.cloud, deadline, now=frame.timestamp, ego_pose=frame.ego_pose)


def _warm_up_resolutions(method: AnytimeDetector, frames: Sequence[Frame]) -> None:
    """On the first of ``frames`` with points in range (none: no warm-up beyond the frames)."""
    for frame in frames:
        try:
            method.warm_up(frame.cloud)
            return
        except PointCloudError:
            continue


def point_of(method: Method, frames: Sequence[Frame], deadline: float, run: ProtocolRun,
             max_dist: float | None) -> DeadlinePoint:  # fmt: skip
    """The metrics of one method's :class:`ProtocolRun` at one deadline."""
    mean_ap, nds = _accuracy(frames, run.outputs, _class_names(method), max_dist)
    n = len(frames)
    ran = [r for r in run.results if r.ran]
    lat = np.asarray([r.latency for r in ran], dtype=np.float64)
    chosen = [r.resolution.name for r in ran if r.resolution is not None]
    forecasts = sum(r.forecasts_used if u == "own" else len(o)
                    for r, u, o in zip(run.results, run.used, run.outputs, strict=True)
                    if u == "own" or method.forecasting)
    missed = sum(not r.deadline_met for r in run.results)
    return DeadlinePoint(
        deadline_s=deadline, mean_ap=mean_ap, nds=nds,
        miss_rate=missed / n, num_frames=n, num_missed=missed,
        selection={r: chosen.count(r) / n for r in sorted(set(chosen))},
        mean_latency_s=float(lat.mean()) if len(lat) else math.nan,
        p99_latency_s=float(np.percentile(lat, 99)) if len(lat) else math.nan,
        mean_forecasts=forecasts / n,
    )


def empty_result(method: Method, period: float) -> DeadlineResult:
    """A result for ``method`` with no points yet: its name, timing and options."""
    opts = getattr(method, "options", None)
    inner = getattr(method, "inner", None)
    timing = (opts or getattr(inner, "options", RuntimeOptions())).timing
    return DeadlineResult(method.name, timing, period,
                          options=opts.to_dict() if isinstance(opts, RuntimeOptions) else {})


def run_deadline_benchmark(
    method: Method,
    frames: Sequence[Frame],
    deadlines: Sequence[float],
    period: float = DEFAULT_PERIOD,
    *,
    seed: int = 0,
    max_dist: float | None = None,
    trace: TraceWriter | None = None,
) -> DeadlineResult:
    """``method`` (its timing, measured or emulated, and latency model are set where it is
    built) on ``frames`` under each deadline (seconds)."""
    return run_deadline_benchmarks([method], frames, deadlines, period, seed=seed,
                                   max_dist=max_dist, trace=trace)[0]


def run_deadline_benchmarks(
    methods: Sequence[Method],
    frames: Sequence[Frame],
    deadlines: Sequence[float],
    period: float = DEFAULT_PERIOD,
    *,
    seed: int = 0,
    max_dist: float | None = None,
    trace: TraceWriter | None = None,
    on_deadline: Callable[[float, list[DeadlinePoint]], None] | None = None,
    warmup_frames: int = 3,
) -> list[DeadlineResult]:
    """Every method under each deadline, interleaved frame by frame (:func:`run_protocols`),
    each deadline after :func:`warm_up` on the first ``warmup_frames`` frames (again before
    every deadline, for a few seconds: the evaluation between two deadlines works through
    other memory; the first frame after it was late at two of five deadlines on 2026-12-17,
    though in a slow phase of the host, so the cause is not settled); ``on_deadline(deadline,
    points)`` is called as each deadline finishes (to checkpoint)."""
    if not frames:
        raise ValueError("run_deadline_benchmarks: no frames")
    ds = check_deadlines(deadlines, period)
    results = [empty_result(m, period) for m in methods]
    for d in ds:
        warm_up(methods, frames[:warmup_frames], period)
        runs = run_protocols(methods, frames, d, seed=seed, trace=trace)
        points = [point_of(m, frames, d, r, max_dist) for m, r in zip(methods, runs, strict=True)]
        for res, point in zip(results, points, strict=True):
            res.points.append(point)
        if on_deadline is not None:
            on_deadline(d, points)
    return results


# --------------------------------------------------------------------------- the CLI's calls


@dataclass
class BenchSetup:
    model: torch.nn.Module
    latency: Any
    frames: list[Frame]
    max_dist: float


def machine_info() -> dict[str, Any]:
    return {"platform": platform.platform(), "processor": platform.processor(),
            "cpu_count": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def model_max_dist(model: torch.nn.Module) -> float:
    r = model.config.point_range  # type: ignore[attr-defined]
    return float(min(abs(r[0]), abs(r[1]), r[3], r[4]))


def load_setup(checkpoint: str | Path, data: str | Path, latency_path: str | Path | None,
               max_frames: int | None = None, force_latency: bool = False,
               columns: int | None = None) -> BenchSetup:
    from mural.anytime.latency import load_latency
    from mural.data.sources import open_source
    from mural.models.checkpoint import build_from_checkpoint

    model = build_from_checkpoint(checkpoint)
    latency = load_latency(latency_path, model, force=force_latency) if latency_path else None
    frames = []
    for f in open_source(data, columns=columns):
        frames.append(f)
        if max_frames is not None and len(frames) >= max_frames:
            break
    return BenchSetup(model, latency, frames, model_max_dist(model))


MethodFactory = Callable[[], Method]


def build_methods(
    model: torch.nn.Module,
    latency: Any,
    methods: Sequence[str],
    timing: str,
    options: RuntimeOptions | None = None,
    fixed_models: Sequence[tuple[str, torch.nn.Module, Any]] = (),
    emulate_device_factor: float = 1.0,
    seed: int = 0,
    time_margin: float | None = None,
) -> list[Method]:
    """Method objects by name: "mural" (``options``), an ablation name (:data:`ABLATION`),
    "fixed" (every trained resolution of ``model``, or each of ``fixed_models``), "valo".
    ``time_margin``, when given, is the dynamic scheduler's margin for "mural" and every
    ablation variant alike."""
    from mural.baselines.fixed import fixed_detector
    from mural.baselines.valo import Valo

    def opts(base: RuntimeOptions) -> RuntimeOptions:
        margin = base.time_margin if time_margin is None else time_margin
        return RuntimeOptions(**{**base.to_dict(), "timing": timing, "seed": seed,
                                 "emulate_device_factor": emulate_device_factor,
                                 "time_margin": margin})

    out: list[Method] = []
    for name in methods:
        if name == "mural":
            out.append(AnytimeDetector(model, latency, opts(options or RuntimeOptions()),
                                       name="mural"))
        elif name in ABLATION:
            out.append(AnytimeDetector(model, latency, opts(ABLATION[name]), name=name))
        elif name == "fixed":
            kw = {"timing": timing, "seed": seed, "emulate_device_factor": emulate_device_factor}
            if fixed_models:
                for label, m, lat in fixed_models:
                    out.append(fixed_detector(m, None, lat, name=label, **kw))
            else:
                for r in model.resolutions:  # type: ignore[attr-defined]
                    if not r.synthesized:
                        out.append(fixed_detector(model, r, latency, **kw))
        elif name == "valo":
            out.append(Valo(model, latency, timing=timing, seed=seed,
                            emulate_device_factor=emulate_device_factor))
        else:
            raise ValueError(f"unknown method {name!r}; use mural, fixed, valo or one of "
                             f"{list(ABLATION)}")
    return out


def reference_map(model: torch.nn.Module, frames: Sequence[Frame], max_dist: float,
                  latency: Any = None) -> dict[str, Any]:
    """mAP/NDS of the finest trained resolution with no deadline (the normalisation of the
    accuracy-vs-deadline figure)."""
    from mural.baselines.fixed import fixed_detector

    det = fixed_detector(model, None, None)
    outs = [det.detect(f.cloud, 1e9, now=f.timestamp, ego_pose=f.ego_pose).detections
            for f in frames]
    mean_ap, nds = _accuracy(frames, outs, tuple(model.head.class_names),  # type: ignore[union-attr]
                             max_dist)
    return {"method": det.name, "mean_ap": _none_if_nan(mean_ap), "nds": _none_if_nan(nds)}


def _accuracy(frames: Sequence[Frame], outputs: Sequence[Any], class_names: Sequence[str],
              max_dist: float | None) -> tuple[float, float]:
    """mAP and NDS of ``outputs``; NaN for both (None in the JSON, n/a in tables) when no
    frame is annotated, as with plain .bin files: the devkit would score every method 0."""
    if not any(f.has_annotations for f in frames):
        return math.nan, math.nan
    m = evaluate(list(frames), outputs, class_names=tuple(class_names), max_dist=max_dist)
    return float(m.mean_ap), float(m.nd_score)


def _none_if_nan(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def bench_results(
    setup: BenchSetup,
    deadlines: Sequence[float],
    methods: Sequence[str],
    timing: str,
    *,
    period: float = DEFAULT_PERIOD,
    options: RuntimeOptions | None = None,
    fixed_models: Sequence[tuple[str, torch.nn.Module, Any]] = (),
    emulate_device_factor: float = 1.0,
    seed: int = 0,
    time_margin: float | None = None,
) -> dict[str, Any]:
    """Every method at every deadline, as the JSON results.json holds."""
    ds = check_deadlines(deadlines, period)
    objs = build_methods(setup.model, setup.latency, methods, timing, options, fixed_models,
                         emulate_device_factor, seed, time_margin)
    runs = run_deadline_benchmarks(objs, setup.frames, ds, period, seed=seed,
                                   max_dist=setup.max_dist)
    return results_document([r.to_dict() for r in runs], ds, setup.frames, timing, period,
                            reference_map(setup.model, setup.frames, setup.max_dist),
                            emulate_device_factor)


def results_document(methods: list[dict[str, Any]], deadlines: Sequence[float],
                     frames: Sequence[Frame], timing: str, period: float,
                     reference: dict[str, Any], emulate_device_factor: float = 1.0,
                     **extra: Any) -> dict[str, Any]:  # fmt: skip
    """The results JSON that the plots and tables read (``methods``: DeadlineResult dicts)."""
    return {
        "benchmark": "deadlines",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine_info(),
        "timing": timing,
        "period_s": period,
        "emulate_device_factor": emulate_device_factor,
        "deadlines_ms": [1e3 * d for d in deadlines],
        "num_frames": len(frames),
        **extra,
        "reference": reference,
        "methods": methods,
    }


def bench_deadlines(
    checkpoint: str | Path,
    data: str | Path,
    deadlines_ms: str | Sequence[float] = "60:240:30",
    methods: Sequence[str] = ("mural", "fixed", "valo"),
    out_dir: str | Path = "bench_deadlines",
    timing: str = "measured",
    latency_path: str | Path | None = None,
    *,
    fixed: Sequence[str | Path] = (),
    fixed_latency: Sequence[str | Path | None] = (),
    period: float = DEFAULT_PERIOD,
    max_frames: int | None = None,
    emulate_device_factor: float = 1.0,
    seed: int = 0,
    plots: bool = True,
    time_margin: float | None = None,
    columns: int | None = None,
) -> Path:
    """Run the benchmark and write ``out_dir/results.json`` (+ figures and tables unless
    ``plots`` is off); returns the JSON's path."""
    from mural.anytime.latency import load_latency
    from mural.models.checkpoint import build_from_checkpoint

    if latency_path is None:
        raise ValueError("bench_deadlines: a latency file is needed (run `mural calibrate`)")
    deadlines = parse_deadlines_ms(deadlines_ms)  # before loading: a typo fails at once
    setup = load_setup(checkpoint, data, latency_path, max_frames, columns=columns)
    fixed_models = []
    for i, ck in enumerate(fixed):
        m = build_from_checkpoint(ck)
        lp = fixed_latency[i] if i < len(fixed_latency) else None
        fixed_models.append((f"fixed-{Path(ck).stem}", m, load_latency(lp, m) if lp else None))
    results = bench_results(setup, deadlines, methods, timing,
                            period=period, fixed_models=fixed_models,
                            emulate_device_factor=emulate_device_factor, seed=seed,
                            time_margin=time_margin)
    out = Path(out_dir)
    path = atomic_write_json(out / "results.json", results)
    if plots:
        from mural.eval.plots import write_outputs

        write_outputs(results, out)
    return path


def run_trace(
    checkpoint: str | Path,
    data: str | Path,
    deadline_ms: float,
    trace_path: str | Path,
    latency_path: str | Path,
    options: RuntimeOptions | None = None,
    *,
    period: float = DEFAULT_PERIOD,
    max_frames: int | None = None,
    columns: int | None = None,
) -> DeadlineResult:
    """``mural run CKPT --data D --deadline-ms 120 --trace T.jsonl``: the anytime runtime on
    every frame under one deadline, one trace line per frame; returns the metrics."""
    _checked_ms(f"deadline_ms={deadline_ms:g}", [float(deadline_ms)])
    options = options or RuntimeOptions()
    setup = load_setup(checkpoint, data, latency_path, max_frames, columns=columns)
    method = AnytimeDetector(setup.model, setup.latency, options, name="mural")
    with TraceWriter(trace_path) as trace:
        return run_deadline_benchmark(method, setup.frames, [deadline_ms * 1e-3], period,
                                      seed=options.seed, max_dist=setup.max_dist, trace=trace)
