"""The open-loop deadline protocol, the benchmark's outputs and the per-frame trace."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from _tiny_runtime import build_tiny

from mural.anytime.latency import LatencyModel
from mural.anytime.runtime import AnytimeDetector, Result, RuntimeOptions
from mural.eval.deadline import (
    BenchSetup,
    bench_results,
    build_methods,
    check_deadlines,
    parse_deadlines_ms,
    run_deadline_benchmark,
    run_deadline_benchmarks,
    run_protocol,
)
from mural.eval.plots import ablation_table, miss_rate_table, write_outputs
from mural.eval.trace import REQUIRED_FIELDS, TraceWriter, read_trace
from mural.models.detector import Detector
from mural.types import Boxes, Detections, Frame, PointCloud, PointCloudError, StageTimes


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Detector, LatencyModel]:
    return build_tiny(tmp_path_factory.mktemp("deadline"))


def make_frames(scenes: int = 2, per_scene: int = 3) -> list[Frame]:
    """A car ahead in every frame, ground points around; 0.25 s apart, ego driving on x."""
    rng = np.random.default_rng(0)
    frames = []
    for s in range(scenes):
        for i in range(per_scene):
            ground = rng.uniform([-16, -16, -1.8, 0, 0], [16, 16, -1.6, 1, 0], (1500, 5))
            car = rng.uniform([7, -1, -1.5, 0, 0], [11, 1, 0, 1, 0], (300, 5))
            pose = np.eye(4)
            pose[0, 3] = 2.0 * i
            frames.append(Frame(
                token=f"s{s}f{i}", scene=f"scene-{s}", timestamp=100.0 * s + 0.25 * i,
                cloud=PointCloud.from_array(np.concatenate([ground, car]).astype(np.float32)),
                ego_pose=pose,
                boxes=Boxes(np.array([[9, 0, -0.75, 4, 2, 1.5, 0, 0, 0]], np.float32), ["car"]),
                num_lidar_pts=np.array([300]),
            ))
    return frames


class Scripted:
    """A method whose results are scripted per call: (met, label of its detections)."""

    name = "scripted"

    def __init__(self, script: list[tuple[bool, int]], forecasting: bool = False) -> None:
        self.script = list(script)
        self.forecasting = forecasting
        self.resets = 0

    def reset(self, seed: int | None = None) -> None:
        self.resets += 1

    def detect(self, cloud, deadline, now=None, ego_pose=None) -> Result:  # type: ignore[no-untyped-def]
        met, label = self.script.pop(0)
        det = Detections(np.zeros((1, 9), np.float32), np.ones(1, np.float32),
                         np.array([label]))
        standin = Detections(np.zeros((1, 9), np.float32), np.full(1, 0.5, np.float32),
                             np.array([9]))
        return Result(det, None, StageTimes(pfe=0.01), deadline, met, "scripted", 0.01,
                      standin=standin)


def test_parse_deadlines() -> None:
    got = parse_deadlines_ms("60:240:30")
    assert got == pytest.approx([x * 1e-3 for x in range(60, 241, 30)])
    assert parse_deadlines_ms([100, 150]) == pytest.approx([0.1, 0.15])
    assert parse_deadlines_ms("120") == pytest.approx([0.12])
    assert parse_deadlines_ms("80,100,150") == pytest.approx([0.08, 0.1, 0.15])
    with pytest.raises(ValueError, match="start:stop:step"):
        parse_deadlines_ms("60:abc")
    with pytest.raises(ValueError, match="comma-separated"):
        parse_deadlines_ms("80,x")
    with pytest.raises(ValueError, match=r"'0,-3,100'.*positive number of ms, got 0, -3"):
        parse_deadlines_ms("0,-3,100")
    with pytest.raises(ValueError, match="positive number of ms, got nan"):
        parse_deadlines_ms([float("nan")])
    with pytest.raises(ValueError, match="exceed the period"):
        check_deadlines([0.1, 0.3], period=0.25)


def test_late_result_is_discarded_and_the_previous_stands_in() -> None:
    frames = make_frames(scenes=2, per_scene=3)
    # scene 0: on time (label 1), late (2), late (3); scene 1: late (4), on time (5), late (6)
    script = [(True, 1), (False, 2), (False, 3), (False, 4), (True, 5), (False, 6)]
    run = run_protocol(Scripted(script), frames, 0.1)
    labels = [int(o.labels[0]) if len(o) else None for o in run.outputs]
    assert labels == [1, 1, 1, None, 5, 5]  # the scene change emptied the buffer
    assert run.used == ["own", "standin", "standin", "standin", "own", "standin"]


def test_methods_warm_up_on_the_first_frames_before_anything_counts() -> None:
    frames = make_frames(scenes=1, per_scene=4)
    # two warm-up calls (late, label 7: never an output), then the measured pass
    method = Scripted([(False, 7), (False, 7)] + [(True, k) for k in range(4)])
    (result,) = run_deadline_benchmarks([method], frames, [0.1], 0.25, warmup_frames=2)
    assert method.script == []  # 2 + 4 calls: nothing more, nothing less
    assert method.resets >= 1  # the protocol starts from a clean state after the warm-up
    assert result.points[0].num_missed == 0  # the warm-up's late frames are not counted
    # again before every deadline
    method = Scripted(([(False, 7)] * 2 + [(True, k) for k in range(4)]) * 2)
    result, = run_deadline_benchmarks([method], frames, [0.1, 0.2], 0.25, warmup_frames=2)
    assert method.script == [] and [p.num_missed for p in result.points] == [0, 0]


def test_resolution_warm_up_skips_frames_with_nothing_in_range() -> None:
    frames = make_frames(scenes=1, per_scene=2)
    empty = dataclasses.replace(frames[0], cloud=PointCloud(np.zeros((0, 5), np.float32)))

    class Warmable(Scripted):
        warmed: list[int]

        def warm_up(self, cloud):  # type: ignore[no-untyped-def]
            if cloud.num_points == 0:
                raise PointCloudError("warm_up needs a cloud with points in range: empty")
            self.warmed.append(cloud.num_points)

    method = Warmable([(True, 1)] * 4)
    method.warmed = []
    run_deadline_benchmarks([method], [empty, frames[1]], [0.1], 0.25, warmup_frames=2)
    assert method.warmed == [frames[1].cloud.num_points]  # the empty frame was passed over


def test_forecasting_methods_stand_in_with_their_forecast() -> None:
    frames = make_frames(scenes=1, per_scene=2)
    run = run_protocol(Scripted([(True, 1), (False, 2)], forecasting=True), frames, 0.1)
    assert int(run.outputs[1].labels[0]) == 9  # the forecast, not the late output


def test_a_late_job_does_not_feed_the_forecaster(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    frames = make_frames(scenes=1, per_scene=2)
    det = AnytimeDetector(model, lat, RuntimeOptions(timing="emulated"))
    det.detect(frames[0].cloud, 1e-4, now=0.0, ego_pose=frames[0].ego_pose)  # late
    assert det.forecaster.num_kept == 0
    # Emulated times come from a calibration measured on this shared machine; a deadline far
    # above them is on time whatever the load was.
    det.detect(frames[1].cloud, 100.0, now=0.25, ego_pose=frames[1].ego_pose)  # on time
    assert det.forecaster.num_kept == 1


def test_benchmark_metrics_and_outputs(tiny: tuple[Detector, LatencyModel],
                                       tmp_path: Path) -> None:
    model, lat = tiny
    frames = make_frames()
    setup = BenchSetup(model, lat, frames, max_dist=16.0)
    predicted = [e.e2e_p99 for e in lat.entries]
    # The loose deadline is relative to the latency model; the period is stretched to admit
    # it, since the protocol refuses deadlines past the period.
    deadlines = [1e-4, max(predicted) * 2]  # nothing fits 0.1 ms; everything fits the other
    methods = ["mural", "fixed", "valo", "SS", "DS-APS-DCO-FRC"]
    results = bench_results(setup, deadlines, methods, "emulated", seed=1,
                            period=max(0.25, deadlines[1]))
    text = json.dumps(results, allow_nan=False)  # strict JSON
    names = [m["method"] for m in json.loads(text)["methods"]]
    assert names[0] == "mural" and "valo" in names and "SS" in names
    assert sum(n.startswith("fixed-") for n in names) == 3  # one per trained pillar size
    for m in results["methods"]:
        assert [p["deadline_s"] for p in m["points"]] == pytest.approx(deadlines)
        for p in m["points"]:
            assert p["num_frames"] == len(frames) and 0 <= p["miss_rate"] <= 1
            assert p["mean_ap"] is not None and p["nds"] is not None
    mural = results["methods"][0]["points"]
    assert mural[0]["miss_rate"] > mural[1]["miss_rate"]
    fine = min(mural[1]["selection"], key=float)
    coarse = max(mural[0]["selection"], key=float)
    assert float(fine) <= float(coarse)
    paths = write_outputs(results, tmp_path)
    for p in paths:
        assert p.exists() and p.stat().st_size > 0
    assert paths[0].read_bytes()[:4] == b"\x89PNG"
    assert "| SS |" in ablation_table(results) and "| valo |" in miss_rate_table(results)


def test_frames_without_annotations_give_no_accuracy_not_zero(
        tiny: tuple[Detector, LatencyModel], tmp_path: Path) -> None:
    model, lat = tiny
    frames = [dataclasses.replace(f, boxes=Boxes(np.zeros((0, 9), np.float32), []),
                                  num_lidar_pts=np.zeros(0, np.int64))
              for f in make_frames(scenes=1)]
    results = bench_results(BenchSetup(model, lat, frames, max_dist=16.0), [0.25], ["mural"],
                            "emulated", seed=1)
    (point,) = results["methods"][0]["points"]
    assert point["mean_ap"] is None and point["nds"] is None  # .bin files: nothing to score
    assert point["num_frames"] == len(frames) and point["mean_latency_s"] > 0
    assert results["reference"]["mean_ap"] is None
    assert write_outputs(results, tmp_path)  # the tables and figures still come


def test_interleaved_methods_get_what_each_would_alone(tiny: tuple[Detector, LatencyModel]) -> None:
    """Interleaving frame by frame (one load for all, in measured timing) changes nothing
    else: in emulated timing each method's points equal its run on its own, though all of
    them share one model whose resolution they switch."""
    model, lat = tiny
    frames = make_frames()
    deadlines = [max(e.e2e_p99 for e in lat.entries) * f for f in (0.4, 2.0)]
    period = max(0.25, deadlines[1])

    def methods() -> list:
        return build_methods(model, lat, ["mural", "fixed", "valo"], "emulated", seed=3)

    together = run_deadline_benchmarks(methods(), frames, deadlines, period, seed=3,
                                       max_dist=16.0)
    alone = [run_deadline_benchmark(m, frames, deadlines, period, seed=3, max_dist=16.0)
             for m in methods()]
    assert len(together) == 5  # mural, three fixed, valo
    for a, b in zip(together, alone, strict=True):
        assert a.to_dict() == b.to_dict()
    # the tight deadline makes MURAL choose differently from the loose one (not a no-op test)
    assert together[0].points[0].selection != together[0].points[1].selection


def test_trace_has_one_line_per_frame(tiny: tuple[Detector, LatencyModel],
                                      tmp_path: Path) -> None:
    model, lat = tiny
    frames = make_frames(scenes=1, per_scene=3)
    det = AnytimeDetector(model, lat, RuntimeOptions(timing="emulated"))
    path = tmp_path / "t.jsonl"
    with TraceWriter(path) as trace:
        out = run_deadline_benchmark(det, frames, [0.1], seed=0, max_dist=16.0, trace=trace)
        assert len(read_trace(path)) == len(frames)  # flushed as it goes
    lines = read_trace(path)
    assert [ln["token"] for ln in lines] == [f.token for f in frames]
    for ln in lines:
        assert set(REQUIRED_FIELDS) <= set(ln)
        assert ln["deadline_ms"] == pytest.approx(100.0)
        assert set(ln["measured"]) == {"pfe_ms", "sparse_ms", "dense_ms", "post_ms", "total_ms"}
    assert sum(not ln["met"] for ln in lines) == out.points[0].num_missed


def test_ablation_table_finds_the_full_runtime_by_its_options() -> None:
    from mural.anytime.runtime import ABLATION

    point = {"deadline_s": 0.1, "mean_ap": 0.2}
    results = {"deadlines_ms": [100.0], "reference": {"mean_ap": 0.4}, "methods": [
        {"method": "mural", "options": ABLATION["DS-APS-DCO-FRC"].to_dict(), "points": [point]},
        {"method": "fixed-0.250", "options": {**ABLATION["SS"].to_dict(), "scheduler": "dynamic"},
         "points": [point]},
    ]}
    table = ablation_table(results)
    assert "| DS-APS-DCO-FRC | 50.0 |" in table
    assert "| SS |" not in table  # a fixed model is not the static-scheduler variant


def test_spread_deadlines_never_repeat_one() -> None:
    from mural.eval.deadline import spread_ms

    assert spread_ms(0.100, 0.220, 5) == [100.0, 130.0, 160.0, 190.0, 220.0]
    # 10 ms steps would give 130 twice (the PointPillars sweep of 2026-12-17): 5 ms instead
    assert spread_ms(0.110, 0.140, 5) == [110.0, 120.0, 125.0, 130.0, 140.0]
    narrow = spread_ms(0.100, 0.104, 5)
    assert len(set(narrow)) == len(narrow) < 5


def test_the_sweep_refuses_bad_deadlines_before_it_calibrates(capsys, monkeypatch) -> None:  # noqa: ANN001
    """A typo in --deadlines is a usage error at once, not a traceback after minutes of
    calibration (2026-12-20: `--deadlines 80,100,...` failed so, after calibrating)."""
    from _benchmarks import load_benchmark

    sweep = load_benchmark("deadlines")
    monkeypatch.setattr(sweep, "build_from_checkpoint",
                        lambda *a: pytest.fail("the model must not be loaded first"))
    for bad, why in (("80,x", "comma-separated"), ("80,-5", "positive"),
                     ("60:abc", "start:stop:step")):
        with pytest.raises(SystemExit) as stop:
            sweep.main(["--deadlines", bad])
        assert stop.value.code == 2 and why in capsys.readouterr().err
    assert sweep._checked_deadlines("80,100,150") == (pytest.approx([0.08, 0.1, 0.15]), 0.25)
