"""benchmarks/latency.py --interleave: val frames spread over the calibration, in drive order."""

from __future__ import annotations

from types import SimpleNamespace

from tests._benchmarks import load_benchmark

latency = load_benchmark("latency")


def test_interleaved_measures_one_frame_every_few_clouds_in_order(monkeypatch) -> None:
    measured: list[int] = []

    def fake_measure(model, index, cloud):
        measured.append(index)
        return [latency.ValRun(index, None, None, [], 0.0)]

    monkeypatch.setattr(latency, "measure_frame", fake_measure)
    val = latency.ValDrive(None, [SimpleNamespace(cloud=None)] * 3, clouds=10)  # every 3rd cloud
    for _ in range(10):
        val()
    assert measured == [0, 1, 2]  # after clouds 3, 6 and 9, in drive order
    assert not val.next_frame()  # the drive is done; nothing is measured twice
    short = latency.ValDrive(None, [SimpleNamespace(cloud=None)] * 4, clouds=2)  # more frames than clouds
    short(), short()
    assert [r.frame for r in short.runs] == [0, 1]
    while short.next_frame():  # the rest after the calibration
        pass
    assert [r.frame for r in short.runs] == [0, 1, 2, 3]


def test_rescore_predicts_the_measured_drive_again_under_the_fits_of_this_code(tmp_path) -> None:
    """A run's val drive is kept; --rescore refits its own samples and replays it. With the
    code unchanged, the rescored errors are the measured run's; a run without a kept drive
    is named, not a traceback."""
    import json

    import torch
    from _tiny_runtime import build_tiny

    from mural.models.checkpoint import save_checkpoint

    torch.set_num_threads(1)
    model, _ = build_tiny(tmp_path / "tiny")
    save_checkpoint(tmp_path / "tiny" / "model", model)
    ckpt = tmp_path / "tiny" / "model.safetensors"
    out = tmp_path / "run"
    common = ["--checkpoint", str(ckpt), "--out", str(out), "--threads", "1"]
    rc = latency.main([*common, "--calib-samples", "4", "--calib-passes", "2", "--calib-scenes",
                       "1", "--val-scenes", "1", "--frames", "1", "--max-drift", "100"])
    assert rc == 0 and (out / "latency_model" / "val_runs.jsonl").is_file()
    assert latency.main([*common, "--rescore"]) == 0
    measured = json.loads((out / "latency.json").read_text())
    again = json.loads((out / "latency_rescored.json").read_text())
    assert again["rescored"]["from"].endswith("latency.json")
    assert again["host_drift"] == measured["host_drift"]
    for name, r in measured["resolutions"].items():
        for key in ("e2e_mural", "sparse_mural", "e2e_history"):
            assert again["resolutions"][name]["errors_ms"][key] == r["errors_ms"][key]
    (out / "latency_model" / "val_runs.jsonl").unlink()
    assert latency.main([*common, "--rescore"]) == 2
