"""Latency model: fits, the JSON file and its refusals, and calibration end to end."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from mural.anytime import calibrate as calib
from mural.anytime.calibrate import CalibrationError, calibrate, merge_passes, sample_cloud
from mural.anytime.latency import (
    SCHEMA_VERSION,
    FitError,
    LatencyFileError,
    Quadratic,
    StaleLatencyError,
    fit_quadratic,
    load_latency,
    model_hash,
    model_resolutions,
    save_latency,
)
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.ops.sparse import sparse_convs
from mural.types import PointCloud, Resolution, StageTimes

SIZES = [0.25, 0.4, 0.5]


def tiny_config(arch: str = "pillarnet", name: str | None = None) -> ModelConfig:
    extra = {"voxel_height": 0.2} if arch == "centerpoint" else {}
    return ModelConfig(
        name=name or f"tiny_{arch}",
        arch=arch,
        point_range=(-16.0, -16.0, -3.0, 16.0, 16.0, 3.0),
        pillar_sizes=SIZES,
        pfe={"channels": [8]},
        sparse={"channels": [8, 16, 16, 16]},
        bev={"layer_nums": [1], "layer_strides": [1], "num_filters": [16],
             "upsample_factors": [2.0], "num_upsample_filters": [16]},
        head={"shared_channels": 8, "head_channels": 8},
        **extra,
    )


def frames(n: int = 3) -> list[PointCloud]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        pts = rng.uniform([-16, -16, -2, 0, 0], [16, 16, 2, 255, 0], (1500 + 1500 * i, 5))
        out.append(PointCloud.from_array(pts.astype(np.float32)))
    return out


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Detector, Path]:
    torch.manual_seed(0)
    model = Detector(tiny_config()).eval()
    out = tmp_path_factory.mktemp("cal") / "lat.json"
    calibrate(model, None, frames(), num_samples=8, out_path=out, progress=False, warmup=1,
              dense_width_samples=2)
    return model, out


# ----------------------------------------------------------------------------- fits


def test_quadratic_fit_recovers_coefficients_and_residuals() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(1000, 20000, 50)
    noise = rng.normal(0, 1e-5, 50)
    y = 2e-11 * x**2 + 3e-7 * x + 1e-3 + noise
    fit = fit_quadratic(x, y, "test")
    np.testing.assert_allclose(fit.coeffs, (2e-11, 3e-7, 1e-3), rtol=0.15)
    assert 0.5e-5 < fit.residual_rms < 2e-5
    assert fit.residual_max >= fit.residual_rms
    assert fit(10000) == pytest.approx(2e-11 * 1e8 + 3e-3 + 1e-3, rel=0.02)
    assert (fit.x_min, fit.x_max) == (x.min(), x.max())


def test_quadratic_fit_is_not_pulled_up_by_a_few_interrupted_samples() -> None:
    """10% of the samples 20 ms slow (another program took the core): the Huber fit stays
    on the typical time, where least squares stands above it everywhere."""
    rng = np.random.default_rng(1)
    x = rng.uniform(1000, 20000, 200)
    truth = 2e-11 * x**2 + 3e-7 * x + 1e-3
    y = truth + rng.normal(0, 2e-4, 200) + np.where(rng.random(200) < 0.1, 0.02, 0.0)
    robust, ls = fit_quadratic(x, y, "t"), fit_quadratic(x, y, "t", robust=False)
    grid = np.linspace(2000, 19000, 50)
    want = 2e-11 * grid**2 + 3e-7 * grid + 1e-3
    assert np.abs([robust(v) for v in grid] - want).max() < 5e-4
    assert (np.array([ls(v) for v in grid]) - want).min() > 1e-3  # ~2 ms too high throughout
    assert (robust.loss, ls.loss) == ("huber", "linear")
    # the file keeps milliseconds: the round trip may move a value by an ulp, no more
    back = Quadratic.from_json(robust.to_json())
    assert (back.num_samples, back.loss) == (robust.num_samples, robust.loss)
    fields = ("residual_rms", "residual_max", "x_min", "x_max")
    np.testing.assert_allclose([*back.coeffs, *(getattr(back, f) for f in fields)],
                               [*robust.coeffs, *(getattr(robust, f) for f in fields)],
                               rtol=1e-15, atol=0)


def test_a_latency_fit_written_before_the_robust_fit_reads_as_least_squares() -> None:
    d = fit_quadratic([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.5], "t").to_json()
    del d["loss"]
    assert Quadratic.from_json(d).loss == "linear"


@pytest.mark.parametrize("coeffs", [(2e-9, -4e-5, 0.3), (-1e-9, 3e-5, 0.01), (0.0, 1e-6, 0.0),
                                    (1e-9, 1e-5, -0.2)])
def test_quadratic_minimum_over_a_range_is_the_smallest_value_there(
        coeffs: tuple[float, float, float]) -> None:
    """Convex with its vertex inside, concave, linear, and one clamped at zero."""
    fit = Quadratic(coeffs, 0.0, 0.0, 3, 0.0, 1.0)
    for lo, hi in [(0, 30000), (5000, 12000), (15000, 15000), (100, 40000)]:
        grid = min(fit(x) for x in np.linspace(lo, hi, 4001))
        assert fit.min_over(lo, hi) == pytest.approx(grid, rel=1e-4, abs=1e-12)
        assert fit.min_over(lo, hi) <= grid + 1e-15


def test_too_few_samples_is_a_clear_error() -> None:
    with pytest.raises(FitError, match="at least 3 samples, got 2"):
        fit_quadratic([1, 2], [0.1, 0.2], "layer x")


def test_constant_x_fits_a_constant() -> None:
    fit = fit_quadratic([5, 5, 5, 5], [1.0, 2.0, 3.0, 2.0], "c")
    assert fit.coeffs[:2] == (0.0, 0.0) and fit(123) == pytest.approx(2.0)


# ----------------------------------------------------------------------------- calibrate


def test_calibration_writes_json_fits_and_samples_only_in_its_folder(
    calibrated: tuple[Detector, Path],
) -> None:
    model, out = calibrated
    assert sorted(p.name for p in out.parent.iterdir()) == sorted(
        [out.name, "lat.samples.jsonl", "lat_fits"]
    )
    lines = (out.parent / "lat.samples.jsonl").read_text().splitlines()
    assert len(lines) == 1 + 8 * len(SIZES)
    pngs = {p.name for p in (out.parent / "lat_fits").iterdir()}
    layers = [n for n, _ in sparse_convs(model.sparse_backbone)]
    for r in ("0.250", "0.400", "0.500"):
        assert {f"{r}_pfe.png", f"{r}_e2e_hist.png"} <= pngs
        assert {f"{r}_sparse_{n}.png" for n in layers} <= pngs
    data = json.loads(out.read_text())
    assert data["schema_version"] == SCHEMA_VERSION
    entry = data["resolutions"][0]
    assert entry["resolution"]["grid"]["shape"] == [128, 128, 1]
    assert [layer["name"] for layer in entry["sparse_layers"]] == layers
    assert entry["e2e_min_ms"] <= entry["e2e_p99_ms"]
    assert entry["dense_p99_by_width_ms"] and all(k.isdigit() for k in entry["dense_p99_by_width_ms"])
    assert all(k.endswith("_ms") for k in entry if ("p99" in k or "min" in k) and "ratio" not in k)
    assert data["lookup_table"] is None  # pillar model
    # the dense-CNN optimisation's path is timed on every sample and fitted
    assert entry["dco_dense_p99_ms"] > 0 and entry["dco_post_p99_ms"] > 0
    # how far the samples ran over MURAL's own prediction (the scheduler margin's evidence)
    assert 0.2 < entry["e2e_overrun_ratio_p99"] < 20


def test_round_trip_predicts_the_same(calibrated: tuple[Detector, Path], tmp_path: Path) -> None:
    model, out = calibrated
    lat = load_latency(out, model)
    copy = tmp_path / "copy.json"
    save_latency(copy, lat)
    again = load_latency(copy, model)
    for a, b in zip(lat.entries, again.entries, strict=True):
        assert a.resolution == b.resolution
        assert a.pfe(40000) == pytest.approx(b.pfe(40000))
        assert a.e2e_p99 == pytest.approx(b.e2e_p99)
        xs = [1000.0] * len(a.layers)
        assert a.sparse_time_from_inputs(xs) == pytest.approx(b.sparse_time_from_inputs(xs))


def test_the_samples_fit_again_by_least_squares(calibrated: tuple[Detector, Path]) -> None:
    """What benchmarks/latency.py compares: the same samples, the other loss."""
    model, out = calibrated
    lat = load_latency(out, model)
    samples = calib.read_samples(out)
    assert len(samples) == 8 * len(lat.entries)
    again = calib.fit_latency(model, lat.resolutions, samples)
    ls = calib.fit_latency(model, lat.resolutions, samples, robust=False)
    for a, b, c in zip(lat.entries, again.entries, ls.entries, strict=True):
        assert a.pfe.coeffs == pytest.approx(b.pfe.coeffs)  # refitting is deterministic
        assert (a.pfe.loss, c.pfe.loss) == ("huber", "linear")
        assert all(lf.fit.loss == "linear" for lf in c.layers)


def test_read_samples_without_a_calibration_says_so(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no calibration samples"):
        calib.read_samples(tmp_path / "lat.json")


def test_resume_measures_only_what_is_missing(
    calibrated: tuple[Detector, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model, out = calibrated
    jsonl = tmp_path / "lat.samples.jsonl"
    lines = (out.parent / "lat.samples.jsonl").read_text().splitlines()
    # Two whole runs lost and a torn line, as a crash mid-write leaves them.
    jsonl.write_text("\n".join(lines[:-2]) + "\n" + lines[-2][:20])
    measured: list[tuple[int, str]] = []
    real = calib._measure

    def counting(model, cloud, res, index, widths, dco):  # type: ignore[no-untyped-def]
        measured.append((index, res.name))
        return real(model, cloud, res, index, widths, dco)

    monkeypatch.setattr(calib, "_measure", counting)
    lat = calibrate(model, None, frames(), num_samples=8, out_path=tmp_path / "lat.json",
                    progress=False, plots=False, dense_width_samples=2)
    assert measured == [(7, "0.400"), (7, "0.500")]
    assert all(e.num_samples == 8 for e in lat.entries)
    assert len(jsonl.read_text().splitlines()) == 1 + 8 * len(SIZES)


def test_resuming_a_finished_calibration_leaves_its_file_alone(
    calibrated: tuple[Detector, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model, out = calibrated
    for name in ("lat.json", "lat.samples.jsonl"):
        (tmp_path / name).write_bytes((out.parent / name).read_bytes())
    before = (tmp_path / "lat.json").read_bytes()
    monkeypatch.setattr(calib, "_measure", lambda *a: pytest.fail("nothing is missing"))
    lat = calibrate(model, None, frames(), num_samples=8, out_path=tmp_path / "lat.json",
                    progress=False, plots=False, dense_width_samples=2)
    assert (tmp_path / "lat.json").read_bytes() == before  # not rewritten with a new "created"
    assert all(e.num_samples == 8 for e in lat.entries)


def test_a_finished_file_without_its_samples_stands_for_as_many_samples(
    calibrated: tuple[Detector, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model, out = calibrated
    (tmp_path / "lat.json").write_bytes(out.read_bytes())  # the samples file is not copied
    before = (tmp_path / "lat.json").read_bytes()
    real = calib._measure
    monkeypatch.setattr(calib, "_measure", lambda *a: pytest.fail("the fits stand"))
    calibrate(model, None, frames(), num_samples=8, out_path=tmp_path / "lat.json",
              progress=False, plots=False, dense_width_samples=2)
    assert (tmp_path / "lat.json").read_bytes() == before
    # asked for another number of samples, it measures afresh
    measured: list[int] = []
    monkeypatch.setattr(calib, "_measure", lambda *a: measured.append(a[3]) or real(*a))
    lat = calibrate(model, None, frames(), num_samples=4, out_path=tmp_path / "lat.json",
                    progress=False, plots=False, dense_width_samples=2)
    assert sorted(set(measured)) == [0, 1, 2, 3]
    assert all(e.num_samples == 4 for e in lat.entries)


def test_resume_from_another_model_is_refused(
    calibrated: tuple[Detector, Path], tmp_path: Path
) -> None:
    _, out = calibrated
    (tmp_path / "lat.samples.jsonl").write_text((out.parent / "lat.samples.jsonl").read_text())
    other = Detector(tiny_config()).eval()  # other random weights
    with pytest.raises(CalibrationError, match="model_hash"):
        calibrate(other, None, frames(), 8, tmp_path / "lat.json", progress=False)


def test_too_few_samples_and_no_frames_are_refused(tmp_path: Path) -> None:
    model = Detector(tiny_config()).eval()
    with pytest.raises(CalibrationError, match="at least 3"):
        calibrate(model, None, frames(), 2, tmp_path / "l.json", progress=False)
    with pytest.raises(CalibrationError, match="no frames"):
        calibrate(model, None, [], 8, tmp_path / "l.json", progress=False)


def test_voxel_model_gets_a_lookup_table_of_the_same_samples(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = Detector(tiny_config("centerpoint")).eval()
    res = model_resolutions(model)[1:]
    lat = calibrate(model, res, frames(), 4, tmp_path / "v.json", progress=False, warmup=0,
                    dense_widths=0, plots=False)
    assert lat.lookup is not None
    assert lat.lookup.columns == ("0.400", "0.500")
    assert len(lat.lookup.rows) == 4
    raw = [json.loads(x) for x in (tmp_path / "v.samples.jsonl").read_text().splitlines()[1:]]
    for r in raw:
        t = lat.lookup.rows[r["sample"]][lat.lookup.column(r["resolution"])]
        assert 1e3 * t.total == pytest.approx(r["total_ms"])


def test_load_variation_is_deterministic_and_varies() -> None:
    fr = frames()
    r = tiny_config().point_range
    a = [sample_cloud(fr, i, 12, r, seed=1).num_points for i in range(12)]
    b = [sample_cloud(fr, i, 12, r, seed=1).num_points for i in range(12)]
    assert a == b and len(set(a)) > 6
    assert max(a) > max(f.num_points for f in fr)  # copies add load


# ----------------------------------------------------------------------------- refusals


def _rewrite(src: Path, dst: Path, edit) -> Path:  # type: ignore[no-untyped-def]
    data = json.loads(src.read_text())
    edit(data)
    dst.write_text(json.dumps(data))
    return dst


def test_file_for_another_model_is_refused(calibrated: tuple[Detector, Path]) -> None:
    model, out = calibrated
    other = Detector(tiny_config(name="another")).eval()
    with pytest.raises(LatencyFileError, match="'tiny_pillarnet'.*not for 'another'"):
        load_latency(out, other)


def test_file_for_another_arch_is_refused(calibrated: tuple[Detector, Path], tmp_path: Path) -> None:
    model, out = calibrated
    path = _rewrite(out, tmp_path / "a.json", lambda d: d["model"].update(arch="centerpoint"))
    with pytest.raises(LatencyFileError, match=r"\(centerpoint\), not for 'tiny_pillarnet' \(pillarnet\)"):
        load_latency(path, model)


def test_file_for_other_resolutions_is_refused(calibrated: tuple[Detector, Path]) -> None:
    model, out = calibrated
    fewer = model_resolutions(model)[:2]
    with pytest.raises(LatencyFileError, match="0.500 m.*the model runs"):
        load_latency(out, model, fewer)


def test_a_slot_of_another_kind_is_stale_unless_forced(calibrated: tuple[Detector, Path]) -> None:
    """Trained where the file has it synthesized (or the other way round): other weights at the
    same grid, so refused as stale, accepted when forced, and looked up by its grid."""
    model, out = calibrated
    trained = model_resolutions(model)
    synth = [*trained[:2], Resolution(trained[2].grid, synthesized=True)]
    with pytest.raises(StaleLatencyError, match="0.500 m trained in the file, synthesized in the model"):
        load_latency(out, model, synth)
    latency = load_latency(out, model, synth, force=True)
    assert latency.entry(synth[2]) is latency.entry(trained[2])


def test_stale_file_is_refused_unless_forced(calibrated: tuple[Detector, Path]) -> None:
    model, out = calibrated
    changed = Detector(tiny_config()).eval()
    changed.load_state_dict(model.state_dict())
    assert model_hash(changed) == model_hash(model)
    with torch.no_grad():
        next(changed.parameters())[0] += 1.0
    assert model_hash(changed) != model_hash(model)
    with pytest.raises(StaleLatencyError, match="stale.*force=True"):
        load_latency(out, changed)
    assert load_latency(out, changed, force=True).model_name == "tiny_pillarnet"


def test_wrong_schema_version_and_garbage_are_refused(
    calibrated: tuple[Detector, Path], tmp_path: Path
) -> None:
    model, out = calibrated
    path = _rewrite(out, tmp_path / "s.json", lambda d: d.update(schema_version=99))
    with pytest.raises(LatencyFileError, match="schema_version 99"):
        load_latency(path, model)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(LatencyFileError, match="not a readable JSON"):
        load_latency(bad)
    with pytest.raises(LatencyFileError, match="no such latency file"):
        load_latency(tmp_path / "missing.json")
    broken = _rewrite(out, tmp_path / "b.json", lambda d: d["resolutions"][0].pop("pfe"))
    with pytest.raises(LatencyFileError, match="malformed.*pfe"):
        load_latency(broken)


def test_calibration_records_the_mural_version(calibrated: tuple[Detector, Path]) -> None:
    import mural

    _, out = calibrated
    assert json.loads(out.read_text())["mural_version"] == mural.__version__


def test_demo_cache_remeasures_a_profile_from_another_version(
    calibrated: tuple[Detector, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mural import demo

    model, out = calibrated
    folder = tmp_path / "latency"
    folder.mkdir()
    cached = folder / f"latency_{model_hash(model)[:16]}_8.json"
    for name in ("lat.json", "lat.samples.jsonl"):  # a finished calibration, samples and all
        (folder / name.replace("lat", cached.stem)).write_text((out.parent / name).read_text())
    measured: list[int] = []
    real = calib._measure

    def counting(model, cloud, res, index, widths, dco):  # type: ignore[no-untyped-def]
        measured.append(index)
        return real(model, cloud, res, index, widths, dco)

    monkeypatch.setattr(calib, "_measure", counting)
    _, _, hit = demo.calibrated_latency(model, frames(), 8, folder, progress=False)
    assert hit and not measured  # same version, device and threads: the cache stands
    _rewrite(cached, cached, lambda d: d.update(mural_version="0.0.1"))
    lat, _, hit = demo.calibrated_latency(model, frames(), 8, folder, progress=False)
    assert not hit and len(measured) == 8 * len(SIZES)  # all measured again, none resumed
    assert lat.mural_version != "0.0.1"


def test_after_cloud_runs_once_per_cloud_after_all_its_resolutions(
    calibrated: tuple[Detector, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model, _ = calibrated
    events: list[object] = []
    real = calib._measure

    def logging(model, cloud, res, index, widths, dco):  # type: ignore[no-untyped-def]
        events.append((index, res.name))
        return real(model, cloud, res, index, widths, dco)

    monkeypatch.setattr(calib, "_measure", logging)
    calibrate(model, None, frames(), num_samples=4, out_path=tmp_path / "lat.json",
              progress=False, plots=False, warmup=0, dense_width_samples=0, passes=2,
              after_cloud=lambda: events.append("after"))
    one_pass = [e for i in range(4) for e in [*((i, f"{s:.3f}") for s in SIZES), "after"]]
    assert events == one_pass * 2


def test_passes_take_each_samples_fastest_dense_and_post(
    calibrated: tuple[Detector, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model, _ = calibrated
    real = calib._measure
    slow = {(3, "0.400")}  # one sample hit by another program's load in the first pass

    def measure(model, cloud, res, index, widths, dco):  # type: ignore[no-untyped-def]
        s = real(model, cloud, res, index, widths, dco)
        if (index, res.name) in slow:
            slow.discard((index, res.name))
            s = replace(s, times=replace(s.times, dense=10.0, post=10.0))
        return s

    monkeypatch.setattr(calib, "_measure", measure)
    out = tmp_path / "lat.json"
    lat = calibrate(model, None, frames(), num_samples=8, out_path=out, progress=False,
                    plots=False, dense_width_samples=2, passes=2)
    assert lat.passes == 2 and load_latency(out, model).passes == 2
    entry = next(e for e in lat.entries if e.resolution.name == "0.400")
    assert entry.stage_p99.dense < 1.0 and entry.stage_p99.post < 1.0  # the 10 s run is gone
    lines = (tmp_path / "lat.samples.jsonl").read_text().splitlines()
    assert len(lines) == 1 + 2 * 8 * len(SIZES)
    # one pass asked of the same file: the first pass's samples alone, the slow one included
    one = calibrate(model, None, frames(), num_samples=8, out_path=out, progress=False,
                    plots=False, dense_width_samples=2, passes=1)
    assert one.passes == 1
    assert next(e for e in one.entries if e.resolution.name == "0.400").stage_p99.dense > 1.0


def test_a_file_merged_by_an_older_rule_is_refitted_or_measured_again(
    calibrated: tuple[Detector, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Multi-pass files from before the pass merge was recorded took PFE and sparse from the
    first pass: reusing one as finished would mix the old rule into a run of this code."""
    model, _ = calibrated
    out = tmp_path / "lat.json"
    real = calib._measure
    measured: list[int] = []
    monkeypatch.setattr(calib, "_measure", lambda *a: measured.append(a[3]) or real(*a))
    lat = calibrate(model, None, frames(), num_samples=8, out_path=out, progress=False,
                    plots=False, dense_width_samples=2, passes=2)
    assert lat.pass_merge == calib.PASS_MERGE and load_latency(out, model).pass_merge == lat.pass_merge
    one = tmp_path / "one.json"
    assert calibrate(model, None, frames(), 8, one, progress=False, plots=False,
                     dense_width_samples=2).pass_merge == ""  # one pass: nothing was merged
    measured.clear()
    old = lambda d: d.pop("pass_merge")  # noqa: E731
    _rewrite(out, out, old)
    refit = calibrate(model, None, frames(), num_samples=8, out_path=out, progress=False,
                      plots=False, dense_width_samples=2, passes=2)
    assert not measured and refit.pass_merge == calib.PASS_MERGE  # samples there: refitted
    _rewrite(out, out, old)
    calib.samples_path(out).unlink()
    again = calibrate(model, None, frames(), num_samples=8, out_path=out, progress=False,
                      plots=False, dense_width_samples=2, passes=2)
    assert len(measured) == 2 * 8 * len(SIZES) and again.pass_merge == calib.PASS_MERGE


def test_passes_take_each_samples_median_pfe_and_sparse_layers() -> None:
    """One slow pass (a host phase, a process warming up) is outvoted by two others."""
    from mural.anytime.timing import LayerTiming

    def sample(repeat: int, pfe: float, layer: float) -> calib.Sample:
        return calib.Sample(0, "0.250", 100, StageTimes(pfe, 2 * layer, 0.05 + repeat, 0.01),
                            (LayerTiming("a", 10, 10, layer), LayerTiming("b", 10, 5, layer)),
                            repeat=repeat)

    (merged,) = merge_passes([sample(0, 0.030, 0.014), sample(1, 0.020, 0.010),
                              sample(2, 0.021, 0.011)])
    assert merged.times.pfe == 0.021 and merged.times.sparse == 0.022
    assert [t.seconds for t in merged.layers] == [0.011, 0.011]
    assert [t.num_out for t in merged.layers] == [10, 5]
    assert merged.times.dense == 0.05  # dense and post: still the fastest pass
    two = merge_passes([sample(0, 0.030, 0.014), sample(1, 0.020, 0.010)])[0]
    assert two.times.pfe == pytest.approx(0.025)


def test_zero_passes_is_refused(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="pass"):
        calibrate(Detector(tiny_config()).eval(), None, frames(), 8, tmp_path / "l.json",
                  progress=False, passes=0)
