"""The host check of the measured benchmarks (benchmarks/host_drift.py)."""

from __future__ import annotations

import json

import torch
from _benchmarks import load_benchmark

hd = load_benchmark("host_drift")


def _with(medians: list[float], tolerance: float = 0.05):
    drift = hd.HostDrift("0.250", tolerance)
    drift.blocks = [hd.ProbeBlock(f"b{i}", "t", m, [m]) for i, m in enumerate(medians)]
    return drift


def test_a_steady_host_passes_and_a_drifting_one_is_named() -> None:
    steady = _with([200.0, 204.0, 198.0])
    assert steady.ok and abs(steady.drift - 204 / 198 + 1) < 1e-12
    assert steady.verdict().startswith("host steady")
    # the second try of 2026-12-19: calibration fast, the val drive on a slower host
    slowed = _with([214.0, 218.0, 321.0])
    assert not slowed.ok and "drifted 50.0%" in slowed.verdict() and "Rerun" in slowed.verdict()
    assert _with([100.0]).drift == 0.0 and _with([100.0]).ok
    assert json.loads(json.dumps(slowed.to_json()))["ok"] is False


def test_probe_times_one_frame_in_a_block_and_leaves_the_resolution_set(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    """Under calibration's malloc policy, set before the first timed run: a block before
    calibration must time the same process as the blocks after it."""
    from _tiny_runtime import build_tiny, random_cloud

    from mural.anytime.latency import model_resolutions

    torch.set_num_threads(1)
    model, _ = build_tiny(tmp_path)
    coarsest = max(model_resolutions(model), key=lambda r: r.pillar_size)
    events: list[str] = []
    monkeypatch.setattr(hd, "keep_freed_memory", lambda: events.append("policy") or True)
    timed = hd.run_timed
    monkeypatch.setattr(hd, "run_timed", lambda m, c: events.append("run") or timed(m, c))
    block = hd.probe(model, random_cloud(2000, 1), coarsest, "before", runs=4)
    assert block.label == "before" and len(block.runs_ms) == 4 and block.median_ms > 0
    assert model.grid == coarsest.grid
    assert events == ["policy"] + ["run"] * 5  # one untimed run, then the block


def test_the_calibration_probe_is_kept_beside_the_latency_file(tmp_path) -> None:  # noqa: ANN001
    deadlines = load_benchmark("deadlines")
    taken: list[str] = []

    def block(label: str):
        taken.append(label)
        return hd.ProbeBlock(label, "t", 200.0, [200.0])

    path = tmp_path / "abc.host_probe.json"
    # a latency file from before the probe existed: nothing to compare against, nothing taken
    assert deadlines._calibration_probe(block, path, calibrated_now=False) is None
    assert taken == [] and not path.exists()
    fresh = deadlines._calibration_probe(block, path, calibrated_now=True)
    assert taken == ["after calibration"] and path.exists()
    # a later invocation reuses the calibration, so it reads the probe of its time back
    assert deadlines._calibration_probe(block, path, calibrated_now=False) == fresh
    assert taken == ["after calibration"]
