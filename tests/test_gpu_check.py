"""benchmarks/gpu_check.py (the prepared device run) and benchmarks/stage_mix.py."""

from __future__ import annotations

import json
import sys
import tarfile
from pathlib import Path

import pytest

from mural.anytime.runtime import AnytimeDetector, RuntimeOptions
from tests._benchmarks import load_benchmark
from tests._tiny_runtime import build_tiny, random_cloud

gpu_check = load_benchmark("gpu_check")
stage_mix = load_benchmark("stage_mix")


def test_the_check_runs_each_step_in_its_limit_skips_what_does_not_fit_and_packs_the_rest(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    py = sys.executable

    def fake_steps(work: Path, device: str, sizes: object) -> list:
        return [
            ("ok", [py, "-c", f"open({str(work / 'result.json')!r}, 'w').write('{{}}')"], 20),
            ("fails", [py, "-c", "import sys; print('bad input'); sys.exit(2)"], 20),
            ("hangs", [py, "-c", "import time; time.sleep(30)"], 1),
            ("late", [py, "-c", "print('never')"], 25),
        ]

    monkeypatch.setattr(gpu_check, "steps", fake_steps)
    work, out = tmp_path / "work", tmp_path / "out"
    rc = gpu_check.main(["--out", str(out), "--work", str(work), "--device", "cpu",
                         "--budget-s", "22"])
    assert rc == 1  # not every step passed
    summary = json.loads((out / "gpu_check.json").read_text())
    steps = {s["name"]: s for s in summary["steps"]}
    assert steps["ok"]["returncode"] == 0
    assert steps["fails"]["returncode"] == 2 and "bad input" in steps["fails"]["log_tail"]
    assert steps["hangs"]["returncode"] is None and "limit" in steps["hangs"]["note"]
    # about 20 s were left for a step allowed 25: skipped, not started and cut off
    assert steps["late"]["note"].startswith("skipped")
    with tarfile.open(out / "gpu_check.tar.gz") as tar:
        names = set(tar.getnames())
    assert {"result.json", "gpu_check.json", "logs/ok.log", "logs/fails.log"} <= names


def test_the_check_needs_an_out_folder_unless_it_only_fetches(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as err:
        gpu_check.main(["--device", "cpu"])
    assert err.value.code == 2 and "--out" in capsys.readouterr().err


def test_the_device_steps_cover_the_three_issues_measurements() -> None:
    names = [name for name, _, _ in gpu_check.steps(Path("/tmp/w"), "cuda")]
    assert names[:3] == ["env", "frames", "calibrate"]
    assert {"stage_mix", "latency", "deadlines", "latency_cpu"} <= set(names)
    argv = {name: cmd for name, cmd, _ in gpu_check.steps(Path("/tmp/w"), "cuda")}
    assert argv["calibrate"][argv["calibrate"].index("--device") + 1] == "cuda"
    assert argv["latency_cpu"][argv["latency_cpu"].index("--device") + 1] == "cpu"


def test_the_stage_mix_is_the_schedulers_prediction_per_stage(tmp_path: Path) -> None:
    model, latency = build_tiny(tmp_path)
    det = AnytimeDetector(model, latency, RuntimeOptions(timing="emulated", forecasting=False))
    rows = stage_mix.stage_rows(det, "random", random_cloud(3000))
    assert [r.resolution for r in rows] == [r.name for r in det.resolutions]
    assert rows[0].over_finest == pytest.approx(1.0)
    for r in rows:
        assert r.total_ms == pytest.approx(r.pfe_ms + r.sparse_ms + r.dense_ms + r.post_ms)
        assert r.pfe_post_share == pytest.approx((r.pfe_ms + r.post_ms) / r.total_ms)
        assert r.points == 3000
    assert rows[-1].total_ms < rows[0].total_ms  # the tiny model's costs grow with the grid
    assert "| random |" in stage_mix.table(rows)


def test_a_what_if_device_is_written_down_with_its_stage_factors(tmp_path: Path) -> None:
    import argparse

    from mural.anytime.latency import load_latency, save_latency

    _, latency = build_tiny(tmp_path)
    factors = stage_mix.parse_stage_factors("pfe=0.25,post=0.5")
    assert (factors.pfe, factors.sparse, factors.dense, factors.post) == (0.25, 1.0, 1.0, 0.5)
    for bad, why in (("gpu=2", "unknown stage 'gpu'"), ("pfe=x", "expected STAGE=RATIO"),
                     ("post=0", "must be positive")):
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            stage_mix.parse_stage_factors(bad)
    source = save_latency(tmp_path / "in.json", latency)
    out = stage_mix.write_what_if(source, factors, tmp_path / "what_if.json")
    what_if = load_latency(out)
    assert what_if.device.endswith("what-if: pfe x0.25, post x0.5")
    e, w = latency.entries[0], what_if.entries[0]
    assert w.stage_p99.pfe == pytest.approx(0.25 * e.stage_p99.pfe)
    assert w.stage_p99.dense == pytest.approx(e.stage_p99.dense)
    assert w.pfe.coeffs == pytest.approx([0.25 * c for c in e.pfe.coeffs])


def test_the_wheels_to_fetch_follow_pyprojects_pins() -> None:
    import tomllib

    deps = tomllib.loads((gpu_check.ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    wanted = gpu_check.device_wheels()
    assert [w for w in wanted if w.split("==")[0] in gpu_check.DEVICE_LACKS] == [
        d for name in gpu_check.DEVICE_LACKS for d in deps if d.startswith(name + "==")]
    assert not any(w.startswith(("spconv", "cumm", "torch", "numpy")) for w in wanted)
