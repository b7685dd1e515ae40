"""Deadline-aware resolution scheduling: MURAL's Algorithm 1 and the static WCET baseline.

:class:`DynamicScheduler` (DS): resolutions finest first; for each, predict the frame's time
and re-read the clock; the first whose predicted total fits the time *remaining*
(``deadline - (now - frame_start)``, so the scheduler's own overhead counts against it) wins;
when none fits, the coarsest. ``margin`` (a fraction, default 0 as in the paper) asks the
stages predicted by per-frame fits (``pfe`` and ``sparse``) to fit with that much headroom:
the fits predict the typical time, so on a host with jitter some frames run over them, while
``dense`` and ``post`` are already predicted by their 99th percentiles. A predictor with
``lower_bounds(cloud, resolution)`` (ever tighter and costlier bounds of its prediction,
never more than it) lets a candidate that cannot fit be ruled out by the first bound that
shows it, before the costly part is computed: the decision is the same, and at tight
deadlines the scheduler no longer emulates the sparse CNN at every resolution before
falling back to the coarsest (always predicted in full). Its ``ceiling(cloud, resolution)``
(optional: the prediction for the heaviest frame it expects) spares the costlier bounds
where even that would fit, as at loose deadlines. An
:class:`OverrunTracker` (optional) raises that margin to the largest overrun of the last few
frames: a host that has turned slower than its calibration (another job, a warm chip, the
allocator in a worse state) shows it in every stage at once and for many frames, and one
slow frame is enough to see it. :class:`StaticScheduler` (SS): the finest resolution whose
WCET (end-to-end p99) fits the remaining time, or the coarsest.

Times in seconds. The clock is injectable (any callable returning seconds) for tests and
simulated time; the default is ``time.perf_counter``.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from mural.anytime.latency import LatencyModel
from mural.anytime.predictors import Predictor, StaticWCETPredictor
from mural.types import PointCloud, Resolution, StageTimes

Clock = Callable[[], float]


class DeadlineError(ValueError):
    """A deadline that is not a positive finite number of seconds."""


@dataclass(frozen=True)
class Candidate:
    """One resolution the scheduler tried."""

    resolution: Resolution
    predicted: StageTimes
    remaining: float  # seconds left when its prediction was compared
    fits: bool
    # ``predicted`` is only a lower bound (one of the predictor's ``lower_bounds``), which
    # already did not fit, so the full prediction was never made
    bound: bool = False


@dataclass(frozen=True)
class Decision:
    """The chosen resolution and why."""

    resolution: Resolution
    predicted: StageTimes
    remaining: float  # seconds left when it was chosen
    candidates: tuple[Candidate, ...]  # every resolution tried, finest first
    fallback: bool  # nothing fit: the coarsest was taken
    reason: str


def check_deadline(deadline: float) -> float:
    try:
        d = float(deadline)
    except (TypeError, ValueError):
        raise DeadlineError(f"deadline must be a number of seconds, got {deadline!r}") from None
    if not math.isfinite(d) or d <= 0:
        raise DeadlineError(f"deadline must be a positive finite number of seconds, got {d}")
    return d


def sort_finest_first(resolutions: Sequence[Resolution]) -> tuple[Resolution, ...]:
    if not resolutions:
        raise ValueError("a scheduler needs at least one resolution")
    return tuple(sorted(resolutions, key=lambda r: r.pillar_size))


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.1f} ms"


def _reason(chosen: Candidate, tried: Sequence[Candidate], fallback: bool,
            margin: str = "") -> str:
    misses = [f"{c.resolution.name} m {'at least' if c.bound else 'predicted'} "
              f"{_ms(c.predicted.total)} did not fit" for c in tried if not c.fits]
    r = chosen.resolution.name
    if fallback:
        head = (f"{r} m (coarsest, nothing fit): predicted {_ms(chosen.predicted.total)} > "
                f"{_ms(chosen.remaining)} left")
        misses = misses[:-1]  # the coarsest is the head
    else:
        head = f"{r} m: predicted {_ms(chosen.predicted.total)} <= {_ms(chosen.remaining)} left"
    if margin:
        head += f" ({margin})"
    return "; ".join([head, *misses])


class OverrunTracker:
    """How far the last ``window`` frames ran over their predictions, in units of the stages
    the margin applies to (pfe + sparse): the margin that would just have covered the worst.

    Kept by the runtime across scene changes (the host does not change with the scene) and
    cleared with a new run."""

    def __init__(self, window: int) -> None:
        if window < 1:
            raise ValueError(f"OverrunTracker window must be >= 1 frame, got {window}")
        self.recent: deque[float] = deque(maxlen=window)

    def record(self, predicted: StageTimes, actual: StageTimes) -> None:
        fitted = predicted.pfe + predicted.sparse
        if fitted > 0 and math.isfinite(actual.total):
            self.recent.append((actual.total - predicted.total) / fitted)

    def margin(self) -> float:
        """The worst recent overrun (0 with no history or none ran over)."""
        return max(0.0, *self.recent) if self.recent else 0.0

    def clear(self) -> None:
        self.recent.clear()


class DynamicScheduler:
    """Algorithm 1: the finest resolution whose predicted time fits the remaining time."""

    def __init__(
        self,
        resolutions: Sequence[Resolution],
        predictor: Predictor,
        clock: Clock = time.perf_counter,
        margin: float = 0.0,
        overrun: OverrunTracker | None = None,
    ) -> None:
        if not (math.isfinite(margin) and 0 <= margin < 1):
            raise ValueError(f"scheduler margin must be a fraction in [0, 1), got {margin}")
        self.resolutions = sort_finest_first(resolutions)
        self.predictor = predictor
        self.clock = clock
        self.base_margin = margin
        self.overrun = overrun

    @property
    def margin(self) -> float:
        """The margin on pfe + sparse now: the configured one, or the recent worst overrun
        where that is larger."""
        if self.overrun is None:
            return self.base_margin
        return max(self.base_margin, self.overrun.margin())

    def needed(self, predicted: StageTimes, margin: float | None = None) -> float:
        """Seconds a prediction needs left: its total plus the margin on the fitted stages."""
        m = self.margin if margin is None else margin
        return predicted.total + m * (predicted.pfe + predicted.sparse)

    def _margin_note(self, margin: float) -> str:
        if margin <= 0:
            return ""
        why = ", the worst overrun of recent frames" if margin > self.base_margin else ""
        return f"with a {100 * margin:.0f}% margin on pfe + sparse{why}"

    def choose(
        self, cloud: PointCloud, deadline: float, frame_start: float | None = None
    ) -> Decision:
        """Pick a resolution for ``cloud``, due ``deadline`` seconds after ``frame_start``
        (a reading of this scheduler's clock; default: now)."""
        d = check_deadline(deadline)
        start = self.clock() if frame_start is None else float(frame_start)
        margin = self.margin
        note = self._margin_note(margin)
        tried: list[Candidate] = []
        bounds = getattr(self.predictor, "lower_bounds", None)
        ceiling = getattr(self.predictor, "ceiling", None)
        for res in self.resolutions:
            if bounds is not None and res is not self.resolutions[-1]:
                top = (lambda r=res: ceiling(cloud, r)) if ceiling is not None else None
                out = self._ruled_out(bounds(cloud, res), top, res, d, start, margin)
                if out is not None:
                    tried.append(out)
                    continue
            predicted = self.predictor.predict(cloud, res)
            remaining = d - (self.clock() - start)
            c = Candidate(res, predicted, remaining, self.needed(predicted, margin) <= remaining)
            tried.append(c)
            if c.fits:
                return Decision(res, predicted, remaining, tuple(tried), False,
                                _reason(c, tried, False, note))
        last = tried[-1]
        return Decision(last.resolution, last.predicted, last.remaining, tuple(tried), True,
                        _reason(last, tried, True, note))


    def _ruled_out(self, bounds: Iterable[StageTimes], ceiling: Callable[[], StageTimes] | None,
                   res: Resolution, deadline: float, start: float,
                   margin: float) -> Candidate | None:
        """The first bound that does not fit the time left, as a candidate; None if all fit,
        or once one fits and so does ``ceiling()`` (asked for once, and only then): a tighter
        bound would then rule the candidate out only for a frame heavier than the predictor
        expects, so it is not worth its cost (the full prediction decides either way)."""
        top: StageTimes | None = None
        for low in bounds:
            remaining = deadline - (self.clock() - start)
            if self.needed(low, margin) > remaining:
                return Candidate(res, low, remaining, False, bound=True)
            if ceiling is not None:
                top = ceiling() if top is None else top
                if self.needed(top, margin) <= remaining:
                    return None
        return None


class StaticScheduler:
    """SS: the finest resolution whose WCET (end-to-end p99) fits; WCETs read once."""

    def __init__(self, latency: LatencyModel, clock: Clock = time.perf_counter) -> None:
        self.resolutions = sort_finest_first(latency.resolutions)
        self.predictor = StaticWCETPredictor(latency)
        self.clock = clock

    def choose(
        self, cloud: PointCloud, deadline: float, frame_start: float | None = None
    ) -> Decision:
        d = check_deadline(deadline)
        start = self.clock() if frame_start is None else float(frame_start)
        remaining = d - (self.clock() - start)
        tried: list[Candidate] = []
        for res in self.resolutions:
            predicted = self.predictor.predict(cloud, res)
            c = Candidate(res, predicted, remaining, predicted.total <= remaining)
            tried.append(c)
            if c.fits:
                return Decision(res, predicted, remaining, tuple(tried), False,
                                _reason(c, tried, False))
        last = tried[-1]
        return Decision(last.resolution, last.predicted, remaining, tuple(tried), True,
                        _reason(last, tried, True))
