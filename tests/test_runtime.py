"""The anytime runtime: a Result on every frame, scheduling under deadlines, emulated timing."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from _shared import REAL_SCAN
from _tiny_runtime import build_tiny, random_cloud

from mural.anytime.latency import LatencyModel
from mural.anytime.runtime import (
    ABLATION,
    AnytimeDetector,
    RuntimeOptions,
    RuntimeOptionsError,
    scale_latency,
    scale_stages,
)
from mural.anytime.scheduler import DeadlineError
from mural.baselines.fixed import fixed_detector
from mural.models.detector import Detector
from mural.types import PointCloud, PointCloudError, StageTimes


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Detector, LatencyModel]:
    return build_tiny(tmp_path_factory.mktemp("lat"))


def emulated(**kw: object) -> RuntimeOptions:
    return RuntimeOptions(timing="emulated", **kw)  # type: ignore[arg-type]


def test_empty_cloud_returns_a_result(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    det = AnytimeDetector(model, lat, emulated())
    r = det.detect(PointCloud(np.zeros((0, 5), np.float32)), 0.1, now=0.0)
    assert r.reason.startswith("empty cloud")
    assert not r.ran and len(r.detections) == 0 and r.times.total == 0


def test_nan_points_are_dropped_not_raised(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    det = AnytimeDetector(model, lat, emulated())
    pts = random_cloud(2000).points.copy()
    pts[::7, 1] = np.nan
    with pytest.warns(UserWarning, match="NaN"):
        r = det.detect(pts, 0.1, now=0.0)  # a raw array: validated by PointCloud.from_array
    assert r.ran and r.resolution is not None
    with pytest.warns(UserWarning, match="NaN"):
        r2 = det.detect(PointCloud(pts), 0.1, now=0.25)  # the trusting constructor
    assert r2.ran
    r3 = det.detect(np.zeros((5, 3), np.float32), 0.1, now=0.5)  # wrong shape
    assert not r3.ran and "bad cloud" in r3.reason


def test_points_all_out_of_range(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    det = AnytimeDetector(model, lat, emulated())
    pts = random_cloud(500).points.copy()
    pts[:, 0] += 100.0
    r = det.detect(PointCloud(pts), 0.1, now=0.0)
    assert "no points in range" in r.reason and not r.ran


def test_real_scan(tiny: tuple[Detector, LatencyModel]) -> None:
    if not REAL_SCAN.exists():
        pytest.skip(f"real scan not found at {REAL_SCAN} (/work/shared absent)")
    from mural.data.kitti import load_pcd_bin

    model, lat = tiny
    frame = load_pcd_bin(REAL_SCAN)
    r = AnytimeDetector(model, lat, emulated()).detect(frame.cloud, 0.2, now=0.0,
                                                       ego_pose=frame.ego_pose)
    assert r.ran and r.resolution is not None and r.reason
    assert r.latency == pytest.approx(r.times.total)


def test_backend_error_returns_the_forecast(tiny: tuple[Detector, LatencyModel],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    model, lat = tiny
    det = AnytimeDetector(model, lat, emulated(forecasting=True))
    cloud = random_cloud(3000)
    # Emulated times come from a calibration measured on this (shared, noisy) machine: a
    # deadline far above any of them keeps the test about the error path, not the load.
    first = det.detect(cloud, 100.0, now=0.0)
    assert first.ran and first.deadline_met

    def boom(pfe: object) -> None:
        raise RuntimeError("sparse backend exploded")

    monkeypatch.setattr(model, "run_sparse", boom)
    r = det.detect(cloud, 100.0, now=0.25)
    assert not r.ran and not r.deadline_met
    assert "RuntimeError" in r.reason and "exploded" in r.reason
    assert len(r.detections) == len(first.detections)  # forecast of the earlier frame


@pytest.mark.parametrize("deadline", [0.0, -0.01, math.nan, math.inf])
def test_bad_deadline_is_an_error(tiny: tuple[Detector, LatencyModel], deadline: float) -> None:
    model, lat = tiny
    with pytest.raises(DeadlineError):
        AnytimeDetector(model, lat, emulated()).detect(random_cloud(100), deadline)


def test_bad_options_are_errors() -> None:
    with pytest.raises(RuntimeOptionsError, match="scheduler"):
        RuntimeOptions(scheduler="fast")
    with pytest.raises(RuntimeOptionsError, match="device_factor"):
        RuntimeOptions(emulate_device_factor=0)
    with pytest.raises(RuntimeOptionsError, match="overrun_window"):
        RuntimeOptions(overrun_window=-1)


def test_tighter_deadlines_pick_coarser_resolutions(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    det = AnytimeDetector(model, lat, emulated(forecasting=False, dense_opt=False))
    cloud = random_cloud(3000, 5)
    predicted = {c.resolution.name: c.predicted.total
                 for c in det.detect(cloud, 1e-4, now=0.0).decision.candidates}
    # Deadlines just above each resolution's prediction, plus one below all and one above all.
    deadlines = sorted([1e-4, 10.0] + [t * 1.001 for t in predicted.values()])
    sizes = [det.detect(cloud, d, now=0.0).resolution.pillar_size for d in deadlines]
    assert all(a >= b for a, b in zip(sizes, sizes[1:], strict=False))  # looser: finer
    assert sizes[0] == max(r.pillar_size for r in det.resolutions)
    assert sizes[-1] == min(r.pillar_size for r in det.resolutions)
    assert len(set(sizes)) >= 2


class Tick:
    """A clock whose every reading advances ``step`` seconds."""

    def __init__(self, step: float = 1e-3) -> None:
        self.t, self.step = 0.0, step

    def __call__(self) -> float:
        self.t += self.step
        return self.t


def test_overruns_of_recent_frames_widen_the_margin_across_scenes_not_runs(
        tiny: tuple[Detector, LatencyModel]) -> None:
    """Measured timing on a clock far slower than the calibration: every frame runs over
    its prediction, and the margin becomes the worst of the window."""
    model, lat = tiny
    options = RuntimeOptions(overrun_window=3, forecasting=False, drift_alpha=0.0)
    det = AnytimeDetector(model, lat, options, clock=Tick(0.02))
    cloud = random_cloud(2500, 7)
    results = [det.detect(cloud, 5.0, now=0.25 * i) for i in range(5)]
    over = [(r.times.total - r.predicted.total) / (r.predicted.pfe + r.predicted.sparse)
            for r in results]
    assert min(over) > 0.1
    assert det.scheduler.margin == pytest.approx(max(over[-3:]))
    assert "the worst overrun of recent frames" in det.detect(cloud, 5.0, now=2.0).reason
    det.reset()  # a new scene: the host is the same
    assert det.scheduler.margin > 0.1
    det.reset(seed=4)  # a new run
    assert det.scheduler.margin == pytest.approx(0.1)
    for off in (dataclasses.replace(options, overrun_window=0),
                dataclasses.replace(options, timing="emulated")):
        d = AnytimeDetector(model, lat, off, clock=Tick(0.02))
        for i in range(3):
            d.detect(cloud, 5.0, now=0.25 * i)
        assert d.overrun is None and d.scheduler.margin == pytest.approx(0.1)


def test_a_host_slower_than_its_calibration_scales_the_fitted_predictions_up(
        tiny: tuple[Detector, LatencyModel]) -> None:
    """Measured timing on a clock far slower than the calibration: the drift factor rises,
    and with it each frame's pfe + sparse prediction, closer to what the frames take; a new
    scene keeps it, a new run forgets it; emulated timing or alpha 0 have none."""
    model, lat = tiny
    options = RuntimeOptions(overrun_window=0, forecasting=False, drift_alpha=0.5)
    det = AnytimeDetector(model, lat, options, clock=Tick(0.02))
    cloud = random_cloud(2500, 7)
    results = [det.detect(cloud, 5.0, now=0.25 * i) for i in range(6)]

    def fitted(t: StageTimes) -> float:
        return t.pfe + t.sparse

    gaps = [fitted(r.times) / fitted(r.predicted) for r in results]
    assert gaps[0] > 1.3  # uncorrected, the first frame ran 30% over its fits
    assert gaps[-1] == pytest.approx(1.0, abs=0.03)
    assert det.drift is not None and det.drift.factor == pytest.approx(gaps[0], rel=0.03)
    det.reset()
    assert det.drift.factor > 1.3
    det.reset(seed=1)
    assert det.drift.factor == 1.0
    for off in (dataclasses.replace(options, drift_alpha=0.0),
                dataclasses.replace(options, timing="emulated")):
        assert AnytimeDetector(model, lat, off, clock=Tick(0.02)).drift is None
    with pytest.raises(RuntimeOptionsError, match="drift_alpha"):
        RuntimeOptions(drift_alpha=1.5)


def test_the_lower_bound_never_exceeds_the_prediction_nor_changes_a_decision(
        tiny: tuple[Detector, LatencyModel], monkeypatch: pytest.MonkeyPatch) -> None:
    from mural.anytime.runtime import CropAwarePredictor

    model, lat = tiny
    cloud = random_cloud(3000, 8)
    det = AnytimeDetector(model, lat, emulated(forecasting=False))
    predictor = det.scheduler.predictor
    for res in det.resolutions:
        cheap, low = predictor.lower_bounds(cloud, res)
        full = predictor.predict(cloud, res)
        assert cheap.sparse == 0 < low.sparse <= full.sparse
        assert cheap.total <= low.total <= full.total
    totals = [predictor.predict(cloud, r).total for r in det.resolutions]
    deadlines = [1e-4, *(t * f for t in totals for f in (0.99, 1.2, 1.5))]
    with_bound = [det.detect(cloud, d, now=0.0).resolution.name for d in deadlines]
    monkeypatch.setattr(CropAwarePredictor, "lower_bounds", None)
    plain = AnytimeDetector(model, lat, emulated(forecasting=False))
    assert [plain.detect(cloud, d, now=0.0).resolution.name for d in deadlines] == with_bound
    assert len(set(with_bound)) >= 2


def test_synthesized_resolutions_only_when_on(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    off = AnytimeDetector(model, lat, emulated(use_synthesized=False))
    on = AnytimeDetector(model, lat, emulated(use_synthesized=True))
    assert not any(r.synthesized for r in off.resolutions)
    assert any(r.synthesized for r in on.resolutions)
    r = off.detect(random_cloud(2000), 1e-4, now=0.0)
    assert not any(c.resolution.synthesized for c in r.decision.candidates)


def test_emulated_timing_is_deterministic_for_a_seed(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    cloud = random_cloud(2500, 3)

    def times(seed: int) -> list[float]:
        det = AnytimeDetector(model, lat, emulated(seed=seed, noise_sigma=0.2))
        return [det.detect(cloud, 0.05, now=0.25 * i).latency for i in range(4)]

    assert times(1) == times(1)
    assert times(1) != times(2)


def test_device_factor_scales_emulated_times(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    cloud = random_cloud(2500, 4)
    base = fixed_detector(model, 0.4, lat, timing="emulated", seed=3).detect(cloud, 1.0, now=0)
    slow = fixed_detector(model, 0.4, lat, timing="emulated", seed=3,
                          emulate_device_factor=2.5).detect(cloud, 1.0, now=0)
    assert slow.times.total == pytest.approx(2.5 * base.times.total, rel=1e-6)
    scaled = scale_latency(lat, 2.0)
    assert scaled.entries[0].e2e_p99 == pytest.approx(2.0 * lat.entries[0].e2e_p99)


def test_stage_factors_scale_their_stages_alone(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    cloud = random_cloud(2500, 4)
    halved = scale_stages(lat, StageTimes(pfe=0.5, sparse=1.0, dense=1.0, post=0.25), "what-if")
    base = fixed_detector(model, 0.4, lat, timing="emulated", seed=3).detect(cloud, 1.0, now=0)
    what_if = fixed_detector(model, 0.4, halved, timing="emulated", seed=3).detect(
        cloud, 1.0, now=0)
    assert what_if.times.pfe == pytest.approx(0.5 * base.times.pfe, rel=1e-6)
    assert what_if.times.post == pytest.approx(0.25 * base.times.post, rel=1e-6)
    assert what_if.times.dense == pytest.approx(base.times.dense, rel=1e-6)
    assert what_if.times.sparse == pytest.approx(base.times.sparse, rel=1e-6)
    e, w = lat.entries[0], halved.entries[0]
    share = w.stage_p99.total / e.stage_p99.total
    assert share < 1 and w.e2e_p99 == pytest.approx(share * e.e2e_p99)
    assert halved.device == "what-if"
    with pytest.raises(ValueError, match="stage factor dense must be positive"):
        scale_stages(lat, StageTimes(1.0, 1.0, 0.0, 1.0), "bad")


def test_dense_opt_crops_and_region_drop_drops(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    pts = random_cloud(3000, 6).points.copy()
    pts[:, 0] = np.abs(pts[:, 0]) * 0.25  # only 0..4 m ahead: a narrow occupied extent
    cloud = PointCloud(pts)
    full = AnytimeDetector(model, lat, emulated(dense_opt=False)).detect(cloud, 1.0, now=0)
    crop = AnytimeDetector(model, lat, emulated(dense_opt=True, margin_cells=0)).detect(
        cloud, 1.0, now=0)  # the default margin (32 cells) is wider than this tiny map
    assert crop.crop_width < crop.full_width == full.crop_width
    tight = AnytimeDetector(model, lat, emulated(dense_opt=False, region_drop=True))
    r = tight.detect(cloud, 1e-4, now=0)
    assert r.region_drop > 0 and r.crop_width == r.full_width - 2 * r.region_drop


def test_measured_mode_uses_the_injected_clock(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny

    det = AnytimeDetector(model, lat, RuntimeOptions(predictor="wcet", forecasting=False),
                          clock=Tick())
    r = det.detect(random_cloud(1000), 0.5, now=0.0)
    # Each stage spans whole clock ticks, so every measured time is a multiple of 1 ms.
    for t in (r.times.pfe, r.times.sparse, r.times.dense, r.times.post):
        assert t == pytest.approx(round(t / 1e-3) * 1e-3) and t > 0


def test_merging_forecasts_counts_in_the_measured_latency(tiny: tuple[Detector, LatencyModel]) -> None:
    """The result is ready only once merged with the forecasts: a merge that takes 10 ms of
    the clock makes the latency 10 ms longer than scheduling + stages."""
    from mural.anytime.forecast import Forecaster

    model, lat = tiny
    clock = Tick()

    class SlowMerge(Forecaster):
        def merge(self, current, forecast):  # type: ignore[no-untyped-def]
            clock.t += 0.010
            return super().merge(current, forecast)

    det = AnytimeDetector(model, lat, RuntimeOptions(predictor="wcet"), clock=clock,
                          forecaster=SlowMerge())
    r = det.detect(random_cloud(1000), 5.0, now=0.0)
    assert r.standin is not None  # an (empty) forecast is merged on every frame
    assert r.latency == pytest.approx(r.overhead + r.times.total + 0.010 + 1e-3)


def test_ablation_is_five_options() -> None:
    assert list(ABLATION) == ["SS", "DS", "DS-APS", "DS-APS-DCO", "DS-APS-DCO-FRC"]
    assert ABLATION["SS"].scheduler == "static"
    assert ABLATION["DS-APS-DCO-FRC"].forecasting and not ABLATION["DS-APS-DCO"].forecasting


def test_dense_time_interpolates(tiny: tuple[Detector, LatencyModel]) -> None:
    _, lat = tiny
    e = lat.entries[0]
    full = e.resolution.grid.shape[0] // 8
    assert e.dense_time(full, full) == pytest.approx(e.dense_p99)
    w = min(e.dense_p99_by_width)
    assert e.dense_time(w, full) == pytest.approx(e.dense_p99_by_width[w])


def test_dco_times_replace_plain_ones_only_when_calibrated(tiny: tuple[Detector, LatencyModel]) -> None:
    """The DCO path moves the attribute convs from dense into post: with its calibration
    the dense prediction shrinks by its share and post is its own p99; without, both stay."""
    _, lat = tiny
    e = lat.entries[0]
    full = e.resolution.grid.shape[0] // 8
    plain = dataclasses.replace(e, dco_dense_p99=None, dco_post_p99=None)
    assert plain.dense_time(full, full, dco=True) == pytest.approx(plain.dense_p99)
    assert plain.post_time(dco=True) == pytest.approx(plain.post_p99)
    dco = dataclasses.replace(e, dco_dense_p99=0.5 * e.dense_p99, dco_post_p99=3 * e.post_p99)
    w = min(e.dense_p99_by_width)
    assert dco.dense_time(w, full, dco=True) == pytest.approx(0.5 * e.dense_p99_by_width[w])
    assert dco.post_time(dco=True) == pytest.approx(3 * e.post_p99)
    assert dco.post_time() == pytest.approx(e.post_p99)
    back = type(e).from_json(dco.to_json())
    assert back.dco_dense_p99 == pytest.approx(dco.dco_dense_p99)
    assert back.dco_post_p99 == pytest.approx(dco.dco_post_p99)


def test_patch_path_only_where_its_calibration_says_it_pays(tiny: tuple[Detector, LatencyModel]) -> None:
    """DCO's attribute convs at peaks cost a fixed gather in post; where the calibration says
    that costs more than the convs it saves, the runtime predicts and runs the plain path."""
    model, lat = tiny
    res = [r for r in model.resolutions if r.name == "0.400"]

    def run(dco_post_factor: float) -> tuple[float, float, float]:
        entries = [dataclasses.replace(e, dco_dense_p99=0.8 * e.dense_p99,
                                       dco_post_p99=dco_post_factor * e.post_p99)
                   for e in lat.entries]
        det = AnytimeDetector(model, dataclasses.replace(lat, entries=entries),
                              emulated(noise_sigma=0.0, margin_cells=0, forecasting=False),
                              resolutions=res)
        r = det.detect(random_cloud(2500, 9), 1.0, now=0)
        assert r.predicted is not None
        return r.predicted.post, r.times.post, det.latency.entry(res[0]).post_p99

    predicted, ran, plain = run(1000.0)
    assert predicted == pytest.approx(plain) and ran == pytest.approx(plain)
    predicted, _, plain = run(1.5)
    assert predicted == pytest.approx(1.5 * plain)


def test_warm_up_runs_every_resolution_and_records_nothing(
        tiny: tuple[Detector, LatencyModel], monkeypatch: pytest.MonkeyPatch) -> None:
    model, lat = tiny
    det = AnytimeDetector(model, lat, RuntimeOptions(overrun_window=3), clock=Tick(0.02))
    ran: list[str] = []
    inner = det.run_stages
    monkeypatch.setattr(det, "run_stages", lambda c, res, left: ran.append(res.name) or inner(c, res, left))
    assert det.warm_up(random_cloud(2000, 3), repeats=2) == 2 * len(det.resolutions)
    assert ran == [r.name for r in det.resolutions for _ in range(2)]
    # the clock ran 50x slow, yet no overrun was recorded and nothing is forecast
    assert det.scheduler.margin == pytest.approx(det.options.time_margin)
    assert det.forecaster is not None and not det.forecaster._history
    with pytest.raises(PointCloudError, match="warm_up needs a cloud"):
        det.warm_up(np.zeros((0, 5), np.float32))
    assert AnytimeDetector(model, lat, emulated()).warm_up(random_cloud(2000, 3)) == 0
