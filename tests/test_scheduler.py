"""Algorithm 1, the static WCET scheduler, and the four predictors."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import pytest
import torch

from mural.anytime.emulate import LayerCounts, MaxPoolEmulator
from mural.anytime.latency import (
    LatencyModel,
    LayerFit,
    LookupTable,
    Quadratic,
    ResolutionLatency,
)
from mural.anytime.predictors import (
    DriftCorrected,
    DriftTracker,
    HistoryPredictor,
    LookupTablePredictor,
    MuralPredictor,
    StaticWCETPredictor,
    build_predictor,
)
from mural.anytime.scheduler import (
    DeadlineError,
    DynamicScheduler,
    OverrunTracker,
    StaticScheduler,
)
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.ops.sparse import recording
from mural.types import GridSpec, PointCloud, Resolution, StageTimes

RANGE = (-16.0, -16.0, -3.0, 16.0, 16.0, 3.0)
SIZES = (0.25, 0.4, 0.5)


def res(size: float) -> Resolution:
    return Resolution(GridSpec.pillars(RANGE, size))


CLOUD = PointCloud.from_array(
    np.random.default_rng(0).uniform([-16, -16, -2, 0, 0], [16, 16, 2, 1, 0], (4000, 5)).astype(
        np.float32
    )
)


class FakeClock:
    """Advances only when told (or by ``tick`` per reading)."""

    def __init__(self, start: float = 100.0, tick: float = 0.0) -> None:
        self.now = start
        self.tick = tick

    def __call__(self) -> float:
        t = self.now
        self.now += self.tick
        return t


class FixedPredictor:
    """Predicts fixed totals; may advance a clock while predicting (scheduling overhead)."""

    def __init__(self, totals: dict[str, float], clock: FakeClock | None = None,
                 cost: float = 0.0) -> None:
        self.totals = totals
        self.clock = clock
        self.cost = cost
        self.asked: list[str] = []

    def predict(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        self.asked.append(resolution.name)
        if self.clock is not None:
            self.clock.now += self.cost
        return StageTimes(sparse=self.totals[resolution.name])

    def observe(self, measured, counts, resolution, cloud=None) -> None:  # type: ignore[no-untyped-def]
        pass


RESOLUTIONS = [res(0.5), res(0.25), res(0.4)]  # deliberately unsorted
TOTALS = {"0.250": 0.090, "0.400": 0.060, "0.500": 0.040}


# ----------------------------------------------------------------------------- Algorithm 1


def test_picks_the_finest_that_fits() -> None:
    p = FixedPredictor(TOTALS)
    s = DynamicScheduler(RESOLUTIONS, p, FakeClock())
    d = s.choose(CLOUD, 0.070)
    assert d.resolution.name == "0.400" and not d.fallback
    assert p.asked == ["0.250", "0.400"]  # finest first, stops at the first fit
    assert [c.fits for c in d.candidates] == [False, True]
    assert d.predicted.total == pytest.approx(0.060)
    assert d.remaining == pytest.approx(0.070)
    assert d.reason == (
        "0.400 m: predicted 60.0 ms <= 70.0 ms left; 0.250 m predicted 90.0 ms did not fit"
    )
    assert s.choose(CLOUD, 0.090).resolution.name == "0.250"  # <= fits exactly


def test_a_margin_asks_for_headroom() -> None:
    """With a 20% margin on the fitted stages (this predictor puts everything in sparse),
    60 ms predicted needs 72 ms left: 70 ms now takes the next one."""
    s = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS), FakeClock(), margin=0.2)
    d = s.choose(CLOUD, 0.070)
    assert d.resolution.name == "0.500" and not d.fallback
    assert "20% margin" in d.reason
    assert s.choose(CLOUD, 0.072).resolution.name == "0.400"
    # dense and post are p99s already: no margin on them
    assert s.needed(StageTimes(pfe=0.01, sparse=0.01, dense=0.05, post=0.01)) == pytest.approx(0.084)


class BoundedPredictor(FixedPredictor):
    """Half of each total in pfe, half in sparse; the lower bounds are a quarter of the
    total, then the pfe half."""

    def __init__(self, totals: dict[str, float]) -> None:
        super().__init__(totals)
        self.bounded: list[str] = []

    def predict(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        self.asked.append(resolution.name)
        t = self.totals[resolution.name]
        return StageTimes(pfe=t / 2, sparse=t / 2)

    def lower_bounds(self, cloud: PointCloud, resolution: Resolution) -> Iterator[StageTimes]:
        self.bounded.append(resolution.name)
        yield StageTimes(pfe=self.totals[resolution.name] / 4)
        self.bounded.append(resolution.name + " tighter")
        yield StageTimes(pfe=self.totals[resolution.name] / 2)


def test_a_lower_bound_rules_out_candidates_without_their_full_prediction() -> None:
    """40 ms left: 0.25 m (at least 45 ms) is ruled out by its bound alone; 0.4 m's bound
    (30 ms) fits, so it is predicted in full (60 ms: no); the coarsest is always predicted
    in full. The decision is the one without bounds."""
    p = BoundedPredictor(TOTALS)
    d = DynamicScheduler(RESOLUTIONS, p, FakeClock()).choose(CLOUD, 0.040)
    plain = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS), FakeClock()).choose(CLOUD, 0.040)
    assert d.resolution.name == plain.resolution.name == "0.500"
    assert p.bounded == ["0.250", "0.250 tighter", "0.400", "0.400 tighter"]
    assert p.asked == ["0.400", "0.500"]
    assert [c.bound for c in d.candidates] == [True, False, False]
    assert "0.250 m at least 45.0 ms did not fit; 0.400 m predicted 60.0 ms did not fit" in d.reason
    # nothing fits: the fallback still carries the coarsest's full prediction
    p = BoundedPredictor(TOTALS)
    f = DynamicScheduler(RESOLUTIONS, p, FakeClock()).choose(CLOUD, 0.001)
    assert f.fallback and not f.candidates[-1].bound and f.predicted.sparse > 0
    assert p.bounded == ["0.250", "0.400"]  # the cheapest bound was enough: no tighter one


class CeilingPredictor(BoundedPredictor):
    """BoundedPredictor expecting no frame heavier than 1.2x its totals."""

    def ceiling(self, cloud: PointCloud, resolution: Resolution) -> StageTimes:
        return StageTimes(pfe=1.2 * self.totals[resolution.name])


def test_a_fitting_ceiling_spares_the_tighter_bounds_and_changes_no_decision() -> None:
    """200 ms left: even 0.25 m's ceiling (108 ms) fits, so no tighter bound is computed;
    at 100 ms it does not, so the tighter bound is; either way the decision is the one
    without bounds."""
    for deadline, bounded in ((0.200, ["0.250"]), (0.100, ["0.250", "0.250 tighter"])):
        p = CeilingPredictor(TOTALS)
        d = DynamicScheduler(RESOLUTIONS, p, FakeClock()).choose(CLOUD, deadline)
        plain = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS), FakeClock())
        assert d.resolution.name == plain.choose(CLOUD, deadline).resolution.name == "0.250"
        assert p.bounded == bounded and p.asked == ["0.250"]


def test_a_recent_overrun_raises_the_margin_for_the_window_then_lets_go() -> None:
    """A frame predicted at 60 ms (all in sparse) that took 75 ms ran 25% over: for the next
    two frames 60 ms needs 75 ms left, so 72 ms left takes the next resolution down."""
    overrun = OverrunTracker(window=2)
    s = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS), FakeClock(), margin=0.1,
                         overrun=overrun)
    assert s.choose(CLOUD, 0.072).resolution.name == "0.400"  # 66 ms needed: fits
    overrun.record(StageTimes(sparse=0.060), StageTimes(sparse=0.070, post=0.005))
    assert s.margin == pytest.approx(0.25)
    d = s.choose(CLOUD, 0.072)
    assert d.resolution.name == "0.500"
    assert "25% margin on pfe + sparse, the worst overrun of recent frames" in d.reason
    # frames that ran under their predictions push the overrun out of the window
    for _ in range(2):
        overrun.record(StageTimes(sparse=0.060), StageTimes(sparse=0.050))
    assert s.margin == pytest.approx(0.1)
    assert s.choose(CLOUD, 0.072).resolution.name == "0.400"
    overrun.record(StageTimes(sparse=0.060), StageTimes(sparse=0.090))
    overrun.clear()
    assert s.margin == pytest.approx(0.1)


def test_drift_learns_how_much_slower_the_host_runs_and_undoes_its_own_scaling() -> None:
    """Frames that take 1.5x the fits: the corrected predictions converge to 1.5x (the
    tracker divides its own factor out of each prediction before learning), dense and post
    untouched; bounds and ceiling scale alike; a new run forgets it."""
    drift = DriftTracker(alpha=0.5)
    p = DriftCorrected(CeilingPredictor(TOTALS), drift)
    r = RESOLUTIONS[1]
    for _ in range(30):
        predicted = p.predict(CLOUD, r)
        truth = StageTimes(pfe=1.5 * TOTALS["0.250"] / 2, sparse=1.5 * TOTALS["0.250"] / 2,
                           post=0.003)
        drift.record(predicted, truth)
    assert drift.factor == pytest.approx(1.5, rel=1e-6)
    assert p.predict(CLOUD, r).total == pytest.approx(1.5 * TOTALS["0.250"], rel=1e-6)
    assert [b.total for b in p.lower_bounds(CLOUD, r)] == pytest.approx(
        [1.5 * TOTALS["0.250"] / 4, 1.5 * TOTALS["0.250"] / 2])
    assert p.ceiling(CLOUD, r).pfe == pytest.approx(1.5 * 1.2 * TOTALS["0.250"])
    kept = StageTimes(pfe=0.01, sparse=0.01, dense=0.02, post=0.005)
    scaled = DriftCorrected(FixedPredictor(TOTALS), drift).adjust(kept, CLOUD, r)
    assert (scaled.dense, scaled.post) == (0.02, 0.005)
    assert DriftCorrected(FixedPredictor(TOTALS), drift).lower_bounds is None
    drift.clear()
    assert drift.factor == 1.0


def test_drift_ignores_frames_with_nothing_to_learn_and_stays_within_its_limit() -> None:
    with pytest.raises(ValueError, match="alpha"):
        DriftTracker(alpha=0.0)
    drift = DriftTracker(alpha=1.0)
    drift.record(StageTimes(dense=0.02), StageTimes(dense=0.05))  # nothing fitted
    drift.record(StageTimes(pfe=0.01), StageTimes(pfe=math.inf))  # a broken measurement
    assert drift.factor == 1.0
    drift.record(StageTimes(pfe=0.01), StageTimes(pfe=1.0))  # one absurd frame: 100x
    assert drift.factor == pytest.approx(DriftTracker.LIMIT)
    drift.record(StageTimes(pfe=0.01), StageTimes(pfe=1e-6))
    assert drift.factor == pytest.approx(1 / DriftTracker.LIMIT)


def test_an_overrun_tracker_needs_a_window_and_skips_frames_with_nothing_fitted() -> None:
    with pytest.raises(ValueError, match="window must be >= 1"):
        OverrunTracker(window=0)
    t = OverrunTracker(window=3)
    t.record(StageTimes(dense=0.02), StageTimes(dense=0.05))  # no pfe/sparse: no unit
    t.record(StageTimes(pfe=0.01), StageTimes(pfe=math.inf))
    assert t.margin() == 0.0
    with pytest.raises(ValueError, match="margin"):
        DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS), FakeClock(), margin=-0.1)


def test_remaining_time_is_reread_after_each_prediction() -> None:
    # 0.400 would fit a 70 ms deadline, but each prediction costs 6 ms of the budget: after
    # two predictions 58 ms remain, so 0.400 (60 ms) no longer fits and 0.500 is chosen.
    clock = FakeClock()
    s = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS, clock, cost=0.006), clock)
    d = s.choose(CLOUD, 0.070)
    assert d.resolution.name == "0.500"
    assert [round(c.remaining, 6) for c in d.candidates] == [0.064, 0.058, 0.052]
    # Time spent before scheduling (frame_start earlier) counts too.
    clock2 = FakeClock(start=10.0)
    s2 = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS), clock2)
    assert s2.choose(CLOUD, 0.070, frame_start=10.0).resolution.name == "0.400"
    assert s2.choose(CLOUD, 0.070, frame_start=9.985).resolution.name == "0.500"


def test_a_later_candidate_fits_only_while_time_is_left() -> None:
    # 9.9 ms per prediction: 40.3 ms remain for 0.500 (40 ms): it fits.
    clock = FakeClock()
    s = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS, clock, cost=0.0099), clock)
    d = s.choose(CLOUD, 0.070)
    assert d.resolution.name == "0.500" and not d.fallback
    assert d.remaining == pytest.approx(0.0403)
    # 11 ms per prediction: 37 ms remain, nothing fits, the coarsest is the fallback.
    clock = FakeClock()
    s = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS, clock, cost=0.011), clock)
    d = s.choose(CLOUD, 0.070)
    assert d.resolution.name == "0.500" and d.fallback
    assert d.remaining == pytest.approx(0.037)


def test_nothing_fits_falls_back_to_the_coarsest() -> None:
    s = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS), FakeClock())
    d = s.choose(CLOUD, 0.010)
    assert d.fallback and d.resolution.name == "0.500"
    assert len(d.candidates) == 3 and not any(c.fits for c in d.candidates)
    assert d.reason.startswith("0.500 m (coarsest, nothing fit): predicted 40.0 ms > 10.0 ms")
    assert "0.250 m predicted 90.0 ms did not fit" in d.reason


@pytest.mark.parametrize("deadline", [0.0, -0.05, math.nan, math.inf, -math.inf, "soon"])
def test_bad_deadlines_are_refused(deadline: object) -> None:
    s = DynamicScheduler(RESOLUTIONS, FixedPredictor(TOTALS), FakeClock())
    with pytest.raises(DeadlineError, match="deadline must be"):
        s.choose(CLOUD, deadline)  # type: ignore[arg-type]
    assert issubclass(DeadlineError, ValueError)


def test_no_resolutions_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one resolution"):
        DynamicScheduler([], FixedPredictor(TOTALS))


# ----------------------------------------------------------------------------- hand-made model


def _fit(c2: float, c1: float, c0: float, x_max: float = 5000.0) -> Quadratic:
    return Quadratic((c2, c1, c0), 0.0, 0.0, 10, 0.0, x_max)


def latency_model(layer_names: Sequence[str] = ("a", "b")) -> LatencyModel:
    entries = []
    for k, size in enumerate(SIZES):
        scale = 1.0 / (k + 1)  # coarser is faster
        entries.append(
            ResolutionLatency(
                resolution=res(size),
                pfe=_fit(0.0, 1e-7, 0.001),
                layers=tuple(LayerFit(n, _fit(0.0, 2e-6 * scale, 0.0)) for n in layer_names),
                stage_p99=StageTimes(0.004, 0.02 * scale, 0.01 * scale, 0.002),
                e2e_p99=0.05 * scale,
                e2e_min=0.02 * scale,
                num_samples=10,
            )
        )
    rows = [[StageTimes(sparse=t * s) for s in (1.0, 0.5, 1 / 3)] for t in (0.03, 0.06, 0.09)]
    lut = LookupTable(("0.250", "0.400", "0.500"), rows)
    return LatencyModel("m", "pillarnet", "h", "cpu", 1, entries, lut)


def test_static_scheduler_uses_the_wcet() -> None:
    lat = latency_model()
    s = StaticScheduler(lat, FakeClock())
    assert s.choose(CLOUD, 0.05).resolution.name == "0.250"  # WCET 50 ms fits exactly
    assert s.choose(CLOUD, 0.03).resolution.name == "0.400"  # 25 ms
    d = s.choose(CLOUD, 0.01)
    assert d.fallback and d.resolution.name == "0.500"
    p = StaticWCETPredictor(lat).predict(CLOUD, res(0.4))
    assert p.total == pytest.approx(0.025)


# ----------------------------------------------------------------------------- predictors


def test_history_predictor_uses_last_counts_then_scales_then_falls_back() -> None:
    lat = latency_model()
    h = HistoryPredictor(lat)
    r25, r40 = res(0.25), res(0.4)
    # Never seen: each layer's calibration maximum (5000).
    assert h.layer_inputs(CLOUD, r25) == [5000.0, 5000.0]
    h.observe(StageTimes(), [LayerCounts("a", 1000, 900), LayerCounts("b", 900, 900)], r25,
              CLOUD)
    assert h.layer_inputs(CLOUD, r25) == [1000.0, 900.0]  # last frame ran r25: as they are
    expect = 1e-7 * 4000 + 0.001 + 2e-6 * 1900 + 0.01 + 0.002
    assert h.predict(CLOUD, r25).total == pytest.approx(expect)
    # The next frame ran r40; r25's counts are older now: scaled by points (2000 / 4000).
    half = PointCloud(CLOUD.points[:2000])
    h.observe(StageTimes(), [LayerCounts("a", 10, 10), LayerCounts("b", 10, 10)], r40, CLOUD)
    assert h.layer_inputs(half, r25) == [500.0, 450.0]
    assert h.layer_inputs(half, r40) == [10.0, 10.0]


def test_lookup_predictor_takes_the_nearest_row() -> None:
    lat = latency_model()
    p = LookupTablePredictor(lat)
    assert p.predict(CLOUD, res(0.25)).total == pytest.approx(0.09)  # no history: slowest
    p.observe(StageTimes(sparse=0.032), None, res(0.4))  # row 1 at 0.400 is 30 ms
    assert p.row() == 1
    assert p.predict(CLOUD, res(0.25)).total == pytest.approx(0.06)
    assert p.predict(CLOUD, res(0.5)).total == pytest.approx(0.02)
    with pytest.raises(KeyError, match="no resolution 0.320"):
        p.observe(StageTimes(), None, Resolution(GridSpec.from_grid(RANGE, 100)))
    no_table = latency_model()
    no_table.lookup = None
    with pytest.raises(ValueError, match="no lookup table"):
        build_predictor("lookup", no_table)


def test_mural_predictor_sums_layer_fits_at_the_real_counts() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(
        name="tiny", arch="pillarnet", point_range=RANGE, pillar_sizes=list(SIZES),
        pfe={"channels": [8]}, sparse={"channels": [8, 16, 16, 16]},
        bev={"layer_nums": [1], "layer_strides": [1], "num_filters": [16],
             "upsample_factors": [2.0], "num_upsample_filters": [16]},
        head={"shared_channels": 8, "head_channels": 8},
    )
    model = Detector(cfg).eval()
    emulator = MaxPoolEmulator.from_detector(model)
    lat = latency_model(emulator.layer_names)
    p = MuralPredictor(lat, emulator)
    for k, size in enumerate(SIZES):
        model.set_grid(cfg.grid_for(size))
        with torch.no_grad(), recording(model.sparse_backbone) as rec:
            model.run_sparse(model.run_pfe([torch.from_numpy(CLOUD.points)]))
        real_inputs = sum(v[-1][0] for v in rec.values())
        want = 2e-6 / (k + 1) * real_inputs
        got = p.predict(CLOUD, res(size))
        assert got.sparse == pytest.approx(want)
        assert got.pfe == pytest.approx(1e-7 * CLOUD.num_points + 0.001)
        assert got.dense == pytest.approx(0.01 / (k + 1))
    # Predictions differ with the cloud: fewer points, fewer active sites, less time.
    sparse_cloud = PointCloud(CLOUD.points[:500])
    assert p.predict(sparse_cloud, res(0.25)).sparse < p.predict(CLOUD, res(0.25)).sparse


def test_dynamic_scheduler_on_the_real_clock() -> None:
    lat = latency_model()
    s = DynamicScheduler(lat.resolutions, StaticWCETPredictor(lat))
    # 45 ms: the 50 ms WCET never fits, the 25 ms one does unless the (shared, loaded)
    # machine stalls 20 ms between clock reads.
    d = s.choose(CLOUD, 0.045)
    assert d.resolution.name == "0.400" and 0 < d.remaining <= 0.045
    with pytest.raises(ValueError, match="unknown predictor"):
        build_predictor("oracle", lat)
