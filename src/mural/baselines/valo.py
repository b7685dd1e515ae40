"""VALO-style input slicing (Soyyigit et al., 2024), the anytime baseline MURAL compares with.

The BEV range is split into ``num_tiles`` (16) equal tiles along x. Each frame processes the
largest prefix of non-empty tiles, starting after the last tile processed and wrapping
around, whose predicted time fits the deadline; forecasts of earlier detections fill the
skipped tiles. Slicing is done on the input: the point cloud is cropped to the chosen tiles'
x range(s) before the model runs. VALO runs one resolution, the finest trained one.

Prediction (VALO's history-based one, with input slicing): each sparse layer's input count is
the count the last frame produced, scaled by the ratio of the points in the candidate tiles to
the points that frame ran on (active sites grow with the points that fill the grid); before
any history, each layer's largest calibration count scaled by the candidate's share of this
cloud's points. PFE from its quadratic in the points, dense at the candidate's BEV crop width
(dense-CNN crop on), post at its p99. The counts learnt after a frame are the max-pool
emulator's for the cloud that ran, which equal the sparse CNN's exactly.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from torch import nn

from mural.anytime.dense_opt import DEFAULT_MARGIN_CELLS
from mural.anytime.emulate import LayerCounts
from mural.anytime.forecast import Forecaster
from mural.anytime.latency import LatencyModel
from mural.anytime.runtime import (
    AnytimeDetector,
    Clock,
    Result,
    RuntimeOptions,
    bev_width,
    crop_for_extent,
    prepare_cloud,
)
from mural.anytime.scheduler import Candidate, Decision, check_deadline
from mural.types import Detections, PointCloud, Resolution, StageTimes

DEFAULT_TILES = 16


@dataclass(frozen=True)
class TilePlan:
    """The tiles one frame processes, in processing order, and the cloud cropped to them."""

    tiles: tuple[int, ...]
    cloud: PointCloud
    predicted: StageTimes
    fits: bool


def tile_index(x: np.ndarray, xmin: float, xmax: float, num_tiles: int) -> np.ndarray:
    """Tile of each x (metres); values at the range's edges go to the end tiles."""
    width = (xmax - xmin) / num_tiles
    return np.clip(np.floor((np.asarray(x, np.float64) - xmin) / width), 0, num_tiles - 1
                   ).astype(np.int64)


def tile_prefixes(occupied: np.ndarray, last: int) -> list[tuple[int, ...]]:
    """Candidate tile sets, largest first: for k non-empty tiles after ``last`` (wrapping),
    every tile from ``last + 1`` up to the k-th non-empty one."""
    n = len(occupied)
    order = [(last + 1 + i) % n for i in range(n)]
    ends = [i for i, t in enumerate(order) if occupied[t]]
    return [tuple(order[: e + 1]) for e in reversed(ends)]


class TileHistoryPredictor:
    """VALO's history-based prediction for a tile subset (see the module doc)."""

    def __init__(self, latency: LatencyModel, model: nn.Module, resolution: Resolution,
                 dense_opt: bool, margin_cells: int) -> None:
        self.entry = latency.entry(resolution)
        self.model, self.resolution = model, resolution
        self.dense_opt, self.margin = dense_opt, margin_cells
        self._inputs: list[float] | None = None
        self._points = 0

    def reset(self) -> None:
        self._inputs, self._points = None, 0

    def predict(self, cloud: PointCloud, full_points: int) -> StageTimes:
        return self.predict_for(cloud.num_points, cloud.x_extent, full_points)

    def predict_for(self, n: int, x_extent: tuple[float, float] | None,
                    full_points: int) -> StageTimes:
        """The prediction for ``n`` points with x in ``x_extent``, out of ``full_points``."""
        e = self.entry
        if self._inputs is not None and self._points > 0:
            inputs = [x * n / self._points for x in self._inputs]
        else:
            share = n / max(1, full_points)
            inputs = [lf.fit.x_max * share for lf in e.layers]
        full = bev_width(self.model, self.resolution)
        width = crop_for_extent(self.model, x_extent, self.resolution, self.margin).width \
            if self.dense_opt else full
        dense, post = e.planned_back_time(width, full, self.dense_opt)
        return StageTimes(e.pfe(n), e.sparse_time_from_inputs(inputs), dense, post)

    def observe(self, counts: Sequence[LayerCounts], num_points: int) -> None:
        if not counts:
            return
        by_name = {c.name: c.num_in for c in counts}
        self._inputs = [float(by_name.get(lf.name, lf.fit.x_max)) for lf in self.entry.layers]
        self._points = num_points


class Valo:
    """VALO on one resolution of ``model`` (default: its finest trained slot)."""

    def __init__(
        self,
        model: nn.Module,
        latency: LatencyModel,
        resolution: Resolution | None = None,
        *,
        num_tiles: int = DEFAULT_TILES,
        timing: str = "measured",
        seed: int = 0,
        noise_sigma: float = 0.05,
        emulate_device_factor: float = 1.0,
        dense_opt: bool = True,
        margin_cells: int = DEFAULT_MARGIN_CELLS,
        clock: Clock = time.perf_counter,
        forecaster: Forecaster | None = None,
        name: str = "valo",
    ) -> None:
        if num_tiles < 1:
            raise ValueError(f"Valo: num_tiles must be >= 1, got {num_tiles}")
        if resolution is None:
            trained = [r for r in model.resolutions if not r.synthesized]  # type: ignore[attr-defined]
            resolution = min(trained or model.resolutions, key=lambda r: r.pillar_size)  # type: ignore[attr-defined]
        opts = RuntimeOptions(scheduler="dynamic", use_synthesized=True, dense_opt=dense_opt,
                              forecasting=False, predictor="wcet", timing=timing,
                              noise_sigma=noise_sigma, emulate_device_factor=emulate_device_factor,
                              seed=seed, margin_cells=margin_cells)
        # The inner runtime runs the stages (and owns timing); VALO does its own scheduling.
        self.inner = AnytimeDetector(model, latency, opts, resolutions=[resolution], clock=clock)
        self.resolution = resolution
        self.model, self.name, self.num_tiles = model, name, num_tiles
        self.clock = self.inner.clock
        assert self.inner.latency is not None
        self.predictor = TileHistoryPredictor(self.inner.latency, model, resolution, dense_opt,
                                              margin_cells)
        self.forecaster = forecaster or Forecaster()
        self.last_tile = num_tiles - 1  # the first frame starts at tile 0
        self._virtual_now = 0.0

    forecasting = True

    def reset(self, seed: int | None = None) -> None:
        self.forecaster.reset()
        self.predictor.reset()
        self.last_tile = self.num_tiles - 1
        self.inner.reset(seed)
        if seed is not None:
            self._virtual_now = 0.0

    # ----- one frame ---------------------------------------------------------------------

    def plan(self, cloud: PointCloud, remaining: float) -> TilePlan:
        """The largest prefix of non-empty tiles predicted to fit ``remaining`` seconds (one
        tile when none does)."""
        r = self.model.config.point_range  # type: ignore[attr-defined]
        x = cloud.points[:, 0]
        tiles = tile_index(x, r[0], r[3], self.num_tiles)
        # each candidate's point count and x extent from per-tile sums, so that a candidate
        # costs microseconds; cropping the cloud for each took 3-5 ms (60 ms a frame here).
        # lo and hi take x's dtype: ufunc.at with a cast is 20x slower (numpy 1.26)
        count = np.bincount(tiles, minlength=self.num_tiles)
        lo = np.full(self.num_tiles, np.inf, dtype=x.dtype)
        hi = np.full(self.num_tiles, -np.inf, dtype=x.dtype)
        np.minimum.at(lo, tiles, x)
        np.maximum.at(hi, tiles, x)
        chosen, p = (), StageTimes()
        for chosen in tile_prefixes(count > 0, self.last_tile):
            sel = list(chosen)
            p = self.predictor.predict_for(int(count[sel].sum()),
                                           (float(lo[sel].min()), float(hi[sel].max())),
                                           cloud.num_points)
            if p.total <= remaining:
                break
        # the last candidate is the smallest, one tile: taken when none fits
        assert chosen  # the cloud is non-empty, so one tile is occupied
        sub = PointCloud(np.ascontiguousarray(cloud.points[np.isin(tiles, chosen)]))
        return TilePlan(chosen, sub, p, p.total <= remaining)

    def detect(self, cloud: PointCloud | np.ndarray, deadline: float, now: float | None = None,
               ego_pose: np.ndarray | None = None) -> Result:
        d = check_deadline(deadline)
        start = self.clock()
        now = float(now) if now is not None else (
            self._virtual_now if self.inner.emulation is not None else float(self.clock()))
        pose = np.eye(4) if ego_pose is None else ego_pose
        try:
            forecast: Detections | None = self.forecaster.forecast(now, pose)
        except Exception:  # noqa: BLE001 - a bad pose: no forecast this frame
            forecast = None
        prep = prepare_cloud(cloud, self.model.config.point_range)  # type: ignore[attr-defined]
        empty = Detections.empty(tuple(self.model.head.class_names))  # type: ignore[union-attr]
        if prep.cloud is None:
            dets = forecast if forecast is not None else empty
            return Result(dets, None, StageTimes(), d, True, prep.reason, 0.0, ran=False,
                          forecasts_used=len(dets) if forecast is not None else 0,
                          standin=forecast)
        try:
            plan = self.plan(prep.cloud, d - (self.clock() - start))
            overhead = self.clock() - start
            run = self.inner.run_stages(plan.cloud, self.resolution, d - overhead)
            counts = self.inner.counter.counts(plan.cloud, self.resolution) \
                if self.inner.counter is not None and self.inner.counter.emulator else []
        except Exception as err:  # noqa: BLE001 - a frame never raises
            dets = forecast if forecast is not None else empty
            return Result(dets, None, StageTimes(), d, False,
                          f"error: {type(err).__name__}: {err}", 0.0, ran=False,
                          forecasts_used=len(dets) if forecast is not None else 0,
                          standin=forecast)
        self.last_tile = plan.tiles[-1]
        self.predictor.observe(counts, plan.cloud.num_points)
        dets, used = run.detections, 0
        merge_start = self.clock()
        if forecast is not None:
            fill = self._in_skipped(forecast, plan.tiles)
            dets = self.forecaster.merge(run.detections, fill)
            used = len(dets) - len(run.detections)
        # ready once merged, as in the MURAL runtime: the merge counts against the deadline
        latency = overhead + run.times.total + (self.clock() - merge_start)
        met = latency <= d
        if forecast is not None and met:  # a late job is aborted: never in the history
            self.forecaster.update(run.detections, now, pose)
        if self.inner.emulation is not None:
            self._virtual_now = now + latency
        cand = Candidate(self.resolution, plan.predicted, d - overhead, plan.fits)
        why = (f"{len(plan.tiles)}/{self.num_tiles} tiles from {plan.tiles[0]} "
               f"({plan.cloud.num_points} points): predicted {1e3 * plan.predicted.total:.1f} ms"
               f"{'' if plan.fits else ' (nothing fit: one tile)'}")
        decision = Decision(self.resolution, plan.predicted, d - overhead, (cand,),
                            not plan.fits, why)
        verdict = "met" if met else f"late: {1e3 * latency:.1f} ms > {1e3 * d:.1f} ms"
        return Result(dets, decision, run.times, d, met, f"{why}; {verdict}", latency, overhead,
                      self.resolution, True, run.crop_width, run.full_width, 0, used, forecast,
                      plan.tiles)

    def _in_skipped(self, forecast: Detections, processed: Sequence[int]) -> Detections:
        """The forecasts whose centres lie in range, in tiles this frame skipped."""
        r = self.model.config.point_range  # type: ignore[attr-defined]
        x = forecast.boxes[:, 0]
        inside = (x >= r[0]) & (x < r[3]) & (forecast.boxes[:, 1] >= r[1]) & \
            (forecast.boxes[:, 1] < r[4])
        keep = inside & ~np.isin(tile_index(x, r[0], r[3], self.num_tiles), list(processed))
        return Detections(forecast.boxes[keep], forecast.scores[keep], forecast.labels[keep],
                          forecast.class_names)
