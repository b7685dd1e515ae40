"""The ``mural`` command: help texts, data synth -> devkit, data info, viz, and clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mural.cli import build_parser, main

COMMANDS = [
    [],
    ["data"],
    ["data", "synth"],
    ["data", "info"],
    ["viz"],
    ["viz", "frame"],
    ["train"],
    ["eval"],
    ["synthesize"],
    ["calibrate"],
    ["run"],
    ["bench"],
    ["bench", "deadlines"],
    ["demo"],
]


@pytest.mark.parametrize("words", COMMANDS, ids=lambda w: " ".join(w) or "mural")
def test_every_command_has_help(words: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([*words, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: mural" in out and len(out.splitlines()) > 3


def test_synth_nuscenes_loads_in_the_devkit_and_summarises(tmp_path, capsys) -> None:
    from nuscenes.nuscenes import NuScenes

    out = tmp_path / "D"
    argv = ["data", "synth", "--recipe", "demo", "--scenes", "1", "--frames", "2"]
    assert main([*argv, "--format", "nuscenes", "--out", str(out), "--quiet"]) == 0
    nusc = NuScenes(version="v1.0-synth", dataroot=str(out), verbose=False)
    assert len(nusc.sample) == 2
    for sample in nusc.sample:
        path = nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"])
        assert path.endswith(".pcd.bin")
    from mural.data.nuscenes import NuScenesSource
    from mural.data.sim.geometry import points_in_boxes

    for frame in NuScenesSource(out, sweeps=5):  # the demo recipe merges 5 sweeps
        recount = points_in_boxes(frame.cloud.points[:, :3], frame.boxes.data)
        assert (recount == frame.num_lidar_pts).all()
    capsys.readouterr()
    assert main(["data", "info", str(out), "--sweeps", "5"]) == 0
    table = capsys.readouterr().out
    assert "frames" in table and "2" in table.split("frames")[1].splitlines()[0]


def test_viz_frame_writes_png(tmp_path) -> None:
    png = tmp_path / "bev.png"
    assert main(["viz", "frame", "--recipe", "demo", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_path_is_a_clear_error_not_a_traceback(tmp_path, capsys) -> None:
    assert main(["data", "info", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert "mural: error:" in err and "nowhere" in err and "Traceback" not in err


def test_columns_option_reads_an_ambiguous_bin_and_the_default_warns(tmp_path, capsys) -> None:
    from mural.data.kitti import write_bin

    scan = write_bin(tmp_path / "scan.bin", np.ones((8, 5), np.float32))  # 160 bytes: 4 or 5
    assert main(["data", "info", str(scan)]) == 0
    captured = capsys.readouterr()
    assert "points per frame (mean)        10.0" in captured.out  # read as 10 rows of 4
    assert captured.err.startswith("mural: warning: ") and "--columns 5" in captured.err
    assert main(["data", "info", str(scan), "--columns", "5"]) == 0
    captured = capsys.readouterr()
    assert "points per frame (mean)         8.0" in captured.out and captured.err == ""


def test_run_refuses_a_bad_deadline_in_ms_before_loading_anything(tmp_path, capsys) -> None:
    argv = ["run", str(tmp_path / "none.safetensors"), "--data", str(tmp_path), "--latency",
            str(tmp_path / "none.json"), "--trace", str(tmp_path / "t.jsonl")]
    assert main([*argv, "--deadline-ms", "-5"]) == 2
    err = capsys.readouterr().err
    assert "deadline_ms=-5: a deadline must be a positive number of ms" in err


def test_ctrl_c_is_one_line_and_exit_130(monkeypatch, capsys) -> None:
    import mural.cli

    def interrupted(args) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(mural.cli, "cmd_data_info", interrupted)
    assert main(["data", "info", "anything"]) == 130
    err = capsys.readouterr().err
    assert err.startswith("mural: interrupted") and "--resume" in err and "Traceback" not in err


def test_bad_pillar_size_names_the_problem(capsys) -> None:
    assert main(["viz", "frame", "--pillar-sizes", "0.3", "--recipe", "demo"]) == 2
    err = capsys.readouterr().err
    assert "0.3" in err and "whole cells" in err


def test_eval_without_ground_truth_says_so_instead_of_scoring_zero(tmp_path, capsys) -> None:
    points = np.random.default_rng(0).uniform(-20, 20, (500, 4)).astype(np.float32)
    points.tofile(tmp_path / "scan.bin")
    checkpoint = Path(__file__).resolve().parents[1] / "reference" / "mural_pp_synth.safetensors"
    assert main(["eval", str(checkpoint), "--data", str(tmp_path / "scan.bin")]) == 2
    err = capsys.readouterr().err
    assert "no frame has ground-truth boxes" in err and "mural run" in err


def test_demo_refuses_a_thread_count_below_one(capsys) -> None:
    import torch

    before = torch.get_num_threads()
    assert main(["demo", "--threads", "0"]) == 2
    assert "--threads" in capsys.readouterr().err and torch.get_num_threads() == before


def test_calibrate_run_and_bench_deadlines_end_to_end(tmp_path, capsys) -> None:
    """A tiny two-resolution checkpoint through `mural eval`, `mural calibrate`, `mural run`
    (trace) and `mural bench deadlines` (emulated timing) on a simulated drive."""
    import json

    import torch
    from _shared import TINY_MODEL

    from mural.models.checkpoint import save_checkpoint
    from mural.models.config import ModelConfig
    from mural.models.detector import Detector
    from mural.models.multires import make_multires

    torch.manual_seed(0)
    model = make_multires(Detector(ModelConfig.model_validate(TINY_MODEL))).eval()
    ckpt = tmp_path / "tiny.safetensors"
    save_checkpoint(ckpt, model)
    data = tmp_path / "D"
    assert main(["data", "synth", "--recipe", "demo", "--scenes", "1", "--frames", "3",
                 "--out", str(data), "--quiet"]) == 0
    metrics = tmp_path / "eval.json"
    assert main(["eval", str(ckpt), "--data", str(data), "--sweeps", "5", "--out", str(metrics),
                 "--no-progress"]) == 0
    by_size = json.loads(metrics.read_text())["resolutions"]
    assert set(by_size) == {"0.250", "0.500"} and all("ms_per_frame" in v for v in by_size.values())
    lat = tmp_path / "lat" / "latency.json"
    assert main(["calibrate", str(ckpt), "--data", str(data), "--out", str(lat),
                 "--samples", "4", "--no-progress"]) == 0
    assert json.loads(lat.read_text())["schema_version"] >= 1
    trace = tmp_path / "trace.jsonl"
    assert main(["run", str(ckpt), "--data", str(data), "--latency", str(lat),
                 "--deadline-ms", "200", "--trace", str(trace)]) == 0
    lines = [json.loads(x) for x in trace.read_text().splitlines()]
    assert len(lines) == 3 and all("reason" in x for x in lines)
    assert main(["run", str(ckpt), "--data", str(data), "--latency", str(lat),
                 "--deadline-ms", "200", "--trace", str(trace), "--drift-alpha", "0.2"]) == 0
    assert main(["run", str(ckpt), "--data", str(data), "--latency", str(lat),
                 "--deadline-ms", "200", "--trace", str(trace), "--drift-alpha", "2"]) == 2
    assert "drift_alpha must be a weight in [0, 1], got 2.0" in capsys.readouterr().err
    out = tmp_path / "bench"
    assert main(["bench", "deadlines", str(ckpt), "--data", str(data), "--latency", str(lat),
                 "--deadlines", "100:200:100", "--timing", "emulated", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results and (out / "accuracy_vs_deadline.png").exists()
    capsys.readouterr()
