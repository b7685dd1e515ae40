"""Latency predictors: ``predict(cloud, resolution) -> StageTimes`` before a frame runs, and
``observe(measured, counts, resolution)`` after it (history-based predictors learn from it).

- :class:`MuralPredictor` (MURAL's, pillar models): each sparse layer's input count from the
  max-pool emulator on this very cloud, mapped through the per-layer quadratics; PFE from its
  quadratic in the number of points; dense and post from their p99s.
- :class:`HistoryPredictor` (VALO's): the same quadratics, fed with the counts the previous
  frame produced at that resolution.
- :class:`LookupTablePredictor` (MURAL's, voxel models): the calibration sample whose time at
  the last-used resolution is nearest the last measured time stands in for this frame.
- :class:`StaticWCETPredictor` (the SS baseline): the end-to-end p99 of each resolution.
- :class:`DriftCorrected` wraps any of them: the fitted stages scaled by how much slower or
  faster than its calibration the host has run lately (:class:`DriftTracker`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from mural.anytime.emulate import LayerCounts, MaxPoolEmulator, Occupancy
from mural.anytime.latency import LatencyModel, ResolutionLatency
from mural.types import PointCloud, Resolution, StageTimes


class Predictor(Protocol):
    def predict(self, cloud: PointCloud, resolution: Resolution) -> StageTimes: ...

    def observe(
        self,
        measured: StageTimes,
        counts: Sequence[LayerCounts] | None,
        resolution: Resolution,
        cloud: PointCloud | None = None,
    ) -> None: ...


def _stages(entry: ResolutionLatency, cloud: PointCloud, sparse: float) -> StageTimes:
    return StageTimes(
        pfe=entry.pfe(cloud.num_points), sparse=sparse, dense=entry.dense_p99, post=entry.post_p99
    )


class MuralPredictor:
    """Max-pool emulated counts + per-layer quadratics (+ PFE quadratic, dense/post p99).

    Occupancy is binned, and the max-pools run, only for the resolutions actually asked about
    (:class:`~mural.anytime.emulate.Occupancy` caches the per-cloud work), so Algorithm 1
    stopping at the first fit pays for the candidates it tried and no more.
    Without an emulator (PointPillars: no sparse CNN) the sparse stage is its p99.

    :meth:`lower_bounds` ends with the emulation of every ``bound_step``-th point only: the
    sites a subset of the points makes active are a subset of the sites, layer by layer (a
    submanifold conv keeps its input sites and a max-pool is monotone in its input), so each
    layer's count is at least the subset's and at most its grid's cells, and each layer's fit
    at its minimum between the two never exceeds the prediction. Binning an eighth of the
    points costs about a quarter of binning them all here, and the bound comes to 0.7-0.9 of
    the predicted sparse time on simulated frames (10 sweeps pile many points in each
    pillar): enough to rule out the fine resolutions at tight deadlines without emulating
    them in full. :meth:`ceiling` lets the scheduler skip that bound at loose deadlines.
    """

    def __init__(
        self,
        latency: LatencyModel,
        emulator: MaxPoolEmulator | None,
        device: torch.device | str = "cpu",
        bound_step: int = 8,
    ) -> None:
        if bound_step < 1:
            raise ValueError(f"MuralPredictor: bound_step must be >= 1, got {bound_step}")
        self.latency = latency
        self.emulator = emulator
        self.device = torch.device(device)
        self.bound_step = bound_step
        self._cloud: PointCloud | None = None
        self._occupancy: dict[int, Occupancy] = {}  # this cloud's, by point step (1: all)
        self.last_counts: dict[str, list[LayerCounts]] = {}  # by resolution name, this cloud

    def _occupancy_of(self, cloud: PointCloud, step: int = 1) -> Occupancy:
        assert self.emulator is not None
        if cloud is not self._cloud:
            self._cloud, self._occupancy, self.last_counts = cloud, {}, {}
        occ = self._occupancy.get(step)
        if occ is None:
            pts = torch.from_numpy(cloud.points[::step]).to(self.device)
            occ = self._occupancy[step] = Occupancy(pts, self.emulator.ndim)
        return occ

    def counts(self, cloud: PointCloud, resolution: Resolution) -> list[LayerCounts]:
        """Emulated per-layer counts of ``cloud`` at ``resolution``."""
        if self.emulator is None:
            return []
        self.latency.entry(resolution)  # KeyError naming it if it is not in the latency model
        counts = self.emulator.counts(self._occupancy_of(cloud).grid(resolution.grid))
        self.last_counts[resolution.name] = counts
        return counts

    def predict(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        entry = self.latency.entry(resolution)
        if self.emulator is None:
            return _stages(entry, cloud, entry.stage_p99.sparse)
        return _stages(entry, cloud, entry.sparse_time(self.counts(cloud, resolution)))

    def lower_bounds(self, cloud: PointCloud, resolution: Resolution) -> Iterator[StageTimes]:
        """Lower bounds of :meth:`predict`, cheapest and loosest first, for the scheduler to
        rule out what cannot fit before paying for the next: the prediction without the
        sparse stage (nothing to compute), then with the sparse stage bounded from every
        ``bound_step``-th point."""
        entry = self.latency.entry(resolution)
        if self.emulator is None:
            yield _stages(entry, cloud, entry.stage_p99.sparse)
            return
        yield _stages(entry, cloud, 0.0)
        grid = self._occupancy_of(cloud, self.bound_step).grid(resolution.grid)
        low = self.emulator.counts(grid)
        cells = self.emulator.input_cells(tuple(grid.shape))
        yield _stages(entry, cloud, entry.sparse_time_at_least(low, cells))

    def ceiling(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        """The prediction with every sparse layer at the largest input count of its
        calibration: where that fits, the scheduler skips :meth:`lower_bounds`' costly
        bound, which would rule out only a frame heavier than any calibration sample. Not
        a bound on anything: the full prediction still decides."""
        entry = self.latency.entry(resolution)
        if self.emulator is None:
            return _stages(entry, cloud, entry.stage_p99.sparse)
        return _stages(entry, cloud, entry.sparse_time_from_inputs(entry.largest_inputs()))

    def observe(
        self,
        measured: StageTimes,
        counts: Sequence[LayerCounts] | None,
        resolution: Resolution,
        cloud: PointCloud | None = None,
    ) -> None:
        """Nothing to learn: every prediction comes from the frame in hand."""


@dataclass
class _Seen:
    counts: list[LayerCounts]
    num_points: int
    frame: int


class HistoryPredictor:
    """VALO's history-based prediction: per-layer counts from the last frame at that resolution.

    When the previous frame ran this resolution its counts are used as they are (VALO). When it
    ran another one, the last counts seen at this resolution are scaled by the ratio of the
    current cloud's points to that frame's points (where both are known), since active counts
    grow with the points that fill the grid; a resolution never seen yet uses each layer's
    largest calibration count, a conservative stand-in until it has history.
    """

    def __init__(self, latency: LatencyModel) -> None:
        self.latency = latency
        self._seen: dict[str, _Seen] = {}
        self._frame = 0

    def layer_inputs(self, cloud: PointCloud, resolution: Resolution) -> list[float]:
        entry = self.latency.entry(resolution)
        seen = self._seen.get(resolution.name)
        if seen is None:
            return entry.largest_inputs()
        by_name = {c.name: c.num_in for c in seen.counts}
        scale = 1.0
        if seen.frame != self._frame and seen.num_points > 0 and cloud.num_points > 0:
            scale = cloud.num_points / seen.num_points
        return [scale * by_name.get(lf.name, lf.fit.x_max) for lf in entry.layers]

    def predict(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        entry = self.latency.entry(resolution)
        sparse = entry.sparse_time_from_inputs(self.layer_inputs(cloud, resolution))
        return _stages(entry, cloud, sparse)

    def observe(
        self,
        measured: StageTimes,
        counts: Sequence[LayerCounts] | None,
        resolution: Resolution,
        cloud: PointCloud | None = None,
    ) -> None:
        self._frame += 1
        if counts:
            n = cloud.num_points if cloud is not None else 0
            self._seen[resolution.name] = _Seen(list(counts), n, self._frame)


class LookupTablePredictor:
    """MURAL's voxel-model predictor: the nearest calibration sample at the last resolution.

    Finds the row whose total time in the column of the last-used resolution is nearest the
    last measured total, and predicts that row's stage times at every resolution. Before any
    observation it predicts each column's slowest sample (a conservative start).
    """

    def __init__(self, latency: LatencyModel) -> None:
        if latency.lookup is None or not latency.lookup.rows:
            raise ValueError(
                f"latency model of {latency.model_name!r} has no lookup table; calibrate "
                "a voxel model to get one"
            )
        self.table = latency.lookup
        self._last: tuple[str, float] | None = None

    def row(self) -> int | None:
        """The row standing in for the next frame (None before any observation)."""
        if self._last is None:
            return None
        name, total = self._last
        totals = self.table.totals(self.table.column(name))
        return int(np.argmin(np.abs(totals - total)))

    def predict(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        col = self.table.column(resolution.name)
        row = self.row()
        if row is None:
            row = int(np.argmax(self.table.totals(col)))
        return self.table.rows[row][col]

    def observe(
        self,
        measured: StageTimes,
        counts: Sequence[LayerCounts] | None,
        resolution: Resolution,
        cloud: PointCloud | None = None,
    ) -> None:
        self.table.column(resolution.name)  # refuse a resolution the table lacks, now
        self._last = (resolution.name, measured.total)


class StaticWCETPredictor:
    """The end-to-end p99 of each resolution, whatever the cloud.

    Split across the stages in proportion to the per-stage p99s so ``total`` is the WCET.
    """

    def __init__(self, latency: LatencyModel) -> None:
        self.latency = latency

    def predict(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        entry = self.latency.entry(resolution)
        p = entry.stage_p99
        if p.total <= 0:
            return StageTimes(pfe=entry.e2e_p99)
        k = entry.e2e_p99 / p.total
        return StageTimes(p.pfe * k, p.sparse * k, p.dense * k, p.post * k)

    def observe(
        self,
        measured: StageTimes,
        counts: Sequence[LayerCounts] | None,
        resolution: Resolution,
        cloud: PointCloud | None = None,
    ) -> None:
        """Static: nothing to learn."""


class DriftTracker:
    """How much slower (> 1) or faster (< 1) than its calibration the host runs now: an
    exponential average, weight ``alpha`` per frame, of measured / predicted over the stages
    the per-frame fits predict (pfe + sparse).

    Why: the fits are calibrated minutes before a drive, and on a shared CPU the frames then
    run faster or slower than the fits say, often the same way for many frames at a time
    (``benchmarks/latency.py`` reports the median signed error per stage; in the deadline
    sweeps the frames ran over). ``predicted`` is what was predicted with the factor then in
    force, so that it is undone before the update. Kept by the runtime across scenes (the
    host does not change with the scene)."""

    #: the factor stays within [1 / LIMIT, LIMIT]: one absurd frame must not wreck the next
    LIMIT = 2.0

    def __init__(self, alpha: float) -> None:
        if not (0 < alpha <= 1):
            raise ValueError(f"DriftTracker alpha must be in (0, 1], got {alpha}")
        self.alpha = alpha
        self._log = 0.0

    @property
    def factor(self) -> float:
        return math.exp(self._log)

    def record(self, predicted: StageTimes, actual: StageTimes) -> None:
        fitted, ran = predicted.pfe + predicted.sparse, actual.pfe + actual.sparse
        if not (fitted > 0 and ran > 0 and math.isfinite(ran)):
            return
        ratio = ran / (fitted / self.factor)
        self._log += self.alpha * (math.log(ratio) - self._log)
        self._log = min(max(self._log, -math.log(self.LIMIT)), math.log(self.LIMIT))

    def clear(self) -> None:
        self._log = 0.0


class AdjustedPredictor:
    """``base``'s predictions, lower bounds and ceiling, each passed through :meth:`adjust`
    (the wrappers' one job); what it learns from, it passes on to ``base``."""

    def __init__(self, base: Predictor) -> None:
        self.base = base

    def adjust(self, p: StageTimes, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        raise NotImplementedError

    def predict(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        return self.adjust(self.base.predict(cloud, resolution), cloud, resolution)

    @property
    def lower_bounds(self) -> Callable[[PointCloud, Resolution], Iterator[StageTimes]] | None:
        base = getattr(self.base, "lower_bounds", None)
        if base is None:
            return None
        return lambda cloud, res: (self.adjust(b, cloud, res) for b in base(cloud, res))

    @property
    def ceiling(self) -> Callable[[PointCloud, Resolution], StageTimes] | None:
        base = getattr(self.base, "ceiling", None)
        if base is None:
            return None
        return lambda cloud, res: self.adjust(base(cloud, res), cloud, res)

    def observe(
        self,
        measured: StageTimes,
        counts: Sequence[LayerCounts] | None,
        resolution: Resolution,
        cloud: PointCloud | None = None,
    ) -> None:
        self.base.observe(measured, counts, resolution, cloud)


class DriftCorrected(AdjustedPredictor):
    """``base`` with pfe and sparse scaled by the drift tracker's factor (dense and post are
    p99s: left as they are)."""

    def __init__(self, base: Predictor, drift: DriftTracker) -> None:
        super().__init__(base)
        self.drift = drift

    def adjust(self, p: StageTimes, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        f = self.drift.factor
        return dataclasses.replace(p, pfe=f * p.pfe, sparse=f * p.sparse)


PREDICTORS = ("mural", "history", "lookup", "wcet")


def build_predictor(
    kind: str, latency: LatencyModel, emulator: MaxPoolEmulator | None = None
) -> Predictor:
    """One of :data:`PREDICTORS` by name."""
    if kind == "mural":
        return MuralPredictor(latency, emulator)
    if kind == "history":
        return HistoryPredictor(latency)
    if kind == "lookup":
        return LookupTablePredictor(latency)
    if kind == "wcet":
        return StaticWCETPredictor(latency)
    raise ValueError(f"unknown predictor {kind!r}; choose one of {PREDICTORS}")
