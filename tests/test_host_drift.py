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


def _stat_file(tmp_path, steal: int, total_rest: int):  # noqa: ANN001, ANN202
    """A /proc/stat whose first line has ``steal`` and, in user time, ``total_rest``."""
    path = tmp_path / "stat"
    path.write_text(f"cpu  {total_rest} 0 0 0 0 0 0 {steal} 50 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    return path


def test_the_steal_share_is_the_hypervisors_part_of_the_cpu_time_between_reads(tmp_path) -> None:  # noqa: ANN001
    stat = _stat_file(tmp_path, steal=100, total_rest=900)
    assert hd.cpu_jiffies(stat) == (100, 1000)  # guest time (50) is already in user: not added
    meter = hd.StealMeter(stat)
    assert meter.share() is None  # no CPU time has passed: no share, not a division by zero
    _stat_file(tmp_path, steal=130, total_rest=1170)  # 300 jiffies more, 30 of them stolen
    assert abs(meter.share() - 0.1) < 1e-12
    # a kernel without the file or with another layout: unknown, never a crash
    assert hd.cpu_jiffies(tmp_path / "missing") is None
    (tmp_path / "odd").write_text("intr 1 2 3\n")
    assert hd.cpu_jiffies(tmp_path / "odd") is None and hd.StealMeter(tmp_path / "odd").share() is None


def test_the_verdict_and_json_carry_the_steal_of_blocks_and_phases() -> None:
    drift = _with([200.0, 300.0])
    drift.blocks[0].steal_share = 0.012
    drift.phase_steal = {"calibration": 0.25, "the val drive": None}
    v = drift.verdict()
    assert "b0 200.0 ms (steal 1.2%)" in v and "b1 300.0 ms (steal n/a)" in v
    assert "steal 25.0% over calibration" in v and "steal n/a over the val drive" in v
    back = json.loads(json.dumps(drift.to_json()))
    assert back["phase_steal"] == {"calibration": 0.25, "the val drive": None}
    assert back["blocks"][0]["steal_share"] == 0.012
    # a probe file written before the field existed still loads
    old = {k: v for k, v in back["blocks"][1].items() if k != "steal_share"}
    assert hd.ProbeBlock(**old).steal_share is None


def test_host_watch_summary_ranks_block_medians_against_steal() -> None:
    watch = load_benchmark("host_watch")
    s = watch.summary([100.0, 130.0, 110.0, 150.0], [0.01, 0.05, 0.02, 0.08])
    assert s["spearman_median_vs_steal"] == 1.0  # slower block, more steal, every time
    assert s["slowest_over_fastest"] == 1.5 and abs(s["mean_steal_share"] - 0.04) < 1e-12
    flat = watch.summary([100.0, 130.0, 110.0], [0.02, 0.02, 0.02])
    assert flat["spearman_median_vs_steal"] is None  # no steal change: nothing to rank
    assert watch.summary([100.0, 120.0], [])["mean_steal_share"] is None  # kernel without it
