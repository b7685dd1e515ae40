"""The shipped reference models (benchmarks/ship_models.py) and the demo (``mural demo``):
synthesized slots, manifest, README and size check on a fake runs folder; the quick demo end
to end on a tiny shipped model, its caches, and the error for a missing model."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch
from _benchmarks import load_benchmark
from _shared import TINY_MODEL, one_thread  # noqa: F401

from mural.demo import DRIVE_KEY, DemoError, DemoOptions, auto_deadlines, resolve_model, run_demo
from mural.eval.trace import REQUIRED_FIELDS, read_trace
from mural.models.checkpoint import build_from_checkpoint, load_meta, save_checkpoint, sha256_file
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.models.multires import make_multires
from mural.models.norm import resolution_norms
from mural.train.config import load_run_config

REPO = Path(__file__).resolve().parents[1]
THREE = TINY_MODEL | {"pillar_sizes": [0.2, 0.25, 0.5]}  # grids 80, 64, 32; stride 8
SYNTH_GRIDS = [72, 48, 24]  # geometric means 0.224, 0.354 -> 72, 48; 0.5 x 1.28 -> 24


def _load_ship_models():
    return load_benchmark("ship_models")


ship_models = _load_ship_models()


def _fake_run(folder: Path, raw: dict, steps: int = 5) -> None:
    """A finished run: weights with distinct BN slots, run_config.json, log.jsonl in which
    the steps after step 2 were logged twice (a resumed run)."""
    torch.manual_seed(0)
    model = make_multires(Detector(ModelConfig.model_validate(raw)))
    with torch.no_grad():
        for _, norm in resolution_norms(model):
            for i, slot in enumerate(norm.slots):
                slot.running_var.fill_(1.0 + 0.1 * i)
                slot.weight.normal_()
    save_checkpoint(folder / "model", model, step=steps)
    (folder / "run_config.json").write_text(json.dumps({
        "model": raw, "train": {"epochs": 1, "batch_size": 2},
        "data": {"recipe": "train", "seeds": [0, 2], "keyframes_per_scene": 3, "sweeps": 10},
    }))
    lines = [{"step": s, "seconds": 1.0, "time": 1000.0 + s} for s in range(1, steps + 1)]
    lines += [{"step": s, "seconds": 2.0, "time": 2000.0 + s} for s in range(3, steps + 1)]
    (folder / "log.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines) + '{"st')


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("ship")
    _fake_run(root / "runs" / "mural_pp", THREE)
    _fake_run(root / "runs" / "pn_0.250", TINY_MODEL | {"pillar_sizes": [0.25]})
    man = ship_models.ship(root / "runs", root / "reference")
    return root / "reference", man


# ----------------------------------------------------------------------------- ship_models


def test_the_mural_model_gets_three_synthesized_slots(shipped: tuple[Path, dict]) -> None:
    ref, man = shipped
    meta = load_meta(ref / "mural_pp_synth.json")
    assert [(r.grid[0], r.synthesized) for r in meta.resolutions] == [
        (80, False), (64, False), (32, False), *[(g, True) for g in SYNTH_GRIDS]]
    model = build_from_checkpoint(ref / "mural_pp_synth.safetensors")
    assert sum(r.synthesized for r in model.resolutions) == 3
    entry = next(m for m in man["models"] if m["name"] == "mural_pp_synth")
    assert [r["kind"] for r in entry["resolutions"]].count("synthesized") == 3
    assert [r["grid"][0] for r in entry["resolutions"]] == [80, 64, 32, *SYNTH_GRIDS]


def test_manifest_records_files_hashes_and_recipe(shipped: tuple[Path, dict]) -> None:
    ref, man = shipped
    assert json.loads((ref / "MANIFEST.json").read_text()) == man
    by_name = {m["name"]: m for m in man["models"]}
    assert set(by_name) == {"mural_pp_synth", "pillarnet_synth"}
    for m in by_name.values():
        weights = ref / m["file"]
        assert m["sha256"] == sha256_file(weights)
        assert m["size_bytes"] == weights.stat().st_size
        assert (ref / m["meta_file"]).is_file() and m["created"]
    recipe = by_name["mural_pp_synth"]["recipe"]
    assert recipe["config"] == "configs/pointpillars_synth.yaml"  # from train_baselines.RUNS
    assert recipe["resolutions"] == [0.25, 0.32, 0.5] and recipe["shared_bn"] is False
    assert recipe["steps"] == 5
    # steps 1-2 once (1 s each), 3-5 re-logged after a resume (their last record, 2 s each)
    assert recipe["train_seconds"] == pytest.approx(2 * 1.0 + 3 * 2.0)
    assert recipe["elapsed_seconds"] == pytest.approx(2005.0 - 1001.0)
    # the single-resolution fallback run is shipped as it is, and says why
    pn = by_name["pillarnet_synth"]
    assert pn["recipe"]["run"] == "pn_0.250" and pn["synthesis"].startswith("none: 1 trained")
    assert [r["kind"] for r in pn["resolutions"]] == ["trained"]
    # CenterPoint had no run: skipped, with the reason in the manifest and README
    skipped = {m.split(":")[0]: m for m in man["skipped"]}
    assert set(skipped) == {"mural_pp_drive", "centerpoint_synth"} and "cp_0.250" in skipped["centerpoint_synth"]
    text = (ref / "README.md").read_text()
    assert "## mural_pp_synth" in text and "## pillarnet_synth" in text
    assert "python benchmarks/ship_models.py" in text
    assert "| 0.333 | 48 x 48 | synthesized |" in text
    assert not list(ref.glob(".staging-*"))


def test_only_rebuilds_the_named_models_and_keeps_the_others(shipped: tuple[Path, dict],
                                                             tmp_path: Path) -> None:  # fmt: skip
    ref, man = shipped
    out = tmp_path / "ref"
    shutil.copytree(ref, out)
    runs = ref.parent / "runs"
    _fake_run(runs / "mural_pp_drive5hl", THREE)
    try:
        again = ship_models.ship(runs, out, only={"mural_pp_drive"})
    finally:
        shutil.rmtree(runs / "mural_pp_drive5hl")
    by_name = {m["name"]: m for m in again["models"]}
    assert list(by_name) == ["mural_pp_synth", "mural_pp_drive", "pillarnet_synth"]
    old = {m["name"]: m for m in man["models"]}
    assert by_name["mural_pp_synth"] == old["mural_pp_synth"]  # kept, not rebuilt
    assert by_name["mural_pp_drive"]["sha256"] == sha256_file(out / "mural_pp_drive.safetensors")
    # the closed-loop model's extra sizes (0.333, 0.348 m) snap to this range's free grids
    drive_grids = [r["grid"][0] for r in by_name["mural_pp_drive"]["resolutions"]]
    assert drive_grids == [80, 64, 32, *SYNTH_GRIDS, 56, 40]
    with pytest.raises(ship_models.ShipError, match="unknown model"):
        ship_models.ship(runs, out, only={"nope"})


def test_a_model_over_the_size_limit_is_refused(shipped: tuple[Path, dict],
                                                tmp_path: Path) -> None:  # fmt: skip
    ref, _ = shipped
    runs = ref.parent / "runs"
    too_big = r"mural_pp_synth \(from .*mural_pp/model.safetensors\): weights of 0\.\d+ MB, over"
    with pytest.raises(ship_models.ShipError, match=too_big + " the 0.001 MB limit"):
        ship_models.ship(runs, tmp_path / "ref", limit=1000)
    assert not (tmp_path / "ref" / "mural_pp_synth.safetensors").exists()


def test_retrain_command_records_the_chains_caches_before_training() -> None:
    runs = {"base": ship_models.Run("c.yaml", [0.25]),
            "drive": ship_models.Run("c.yaml", [0.25], init_from="base", extra_caches=("cache/a",),
                                     record=("--out cache/a",)),
            "more": ship_models.Run("c.yaml", [0.25], init_from="drive", extra_caches=("cache/b",),
                                    record=("--out cache/b --seeds 3",))}
    assert ship_models.retrain_command("more", runs) == (
        "python benchmarks/drive_frames.py --out cache/a && "
        "python benchmarks/drive_frames.py --out cache/b --seeds 3 && "
        "python benchmarks/train_baselines.py --runs base drive more")
    assert ship_models.retrain_command("base", runs) == "python benchmarks/train_baselines.py --runs base"
    runs["again"] = ship_models.Run("c.yaml", [0.25], init_from="more", extra_caches=("cache/b",),
                                    record=("--out cache/b --seeds 3",))
    assert ship_models.retrain_command("again", runs).count("--out cache/b") == 1  # made once


def test_a_run_started_from_a_shipped_model_is_its_own_chain(tmp_path: Path) -> None:
    """A shipped model holds synthesized slots a run can train; it is in the repository, so
    the retrain line starts at the run, and the weights come from the file, not runs/."""
    runs = {"drive": ship_models.Run("c.yaml", [0.25]),
            "promote": ship_models.Run("c.yaml", [0.25, 0.4],
                                       init_from="reference/mural_pp_drive.safetensors")}
    assert ship_models.retrain_command("promote", runs) == (
        "python benchmarks/train_baselines.py --runs promote")
    start = runs["promote"].train_overrides(tmp_path)["init_from"]
    assert Path(start) == ship_models.REPO / "reference" / "mural_pp_drive.safetensors"


def test_a_run_started_from_a_committed_file_takes_it_out_of_git(tmp_path: Path) -> None:
    """PATH@REV: the file as committed at REV (a shipped model the run has since replaced),
    with its JSON, so the retrain line reproduces the run; a revision git lacks is named."""
    run = ship_models.Run("c.yaml", [0.25], init_from="reference/mural_pp_synth.safetensors@HEAD")
    assert run.starts_from_file
    start = Path(run.train_overrides(tmp_path)["init_from"])
    assert start.parent == tmp_path / ".init"
    assert sha256_file(start) == sha256_file(REPO / "reference" / "mural_pp_synth.safetensors")
    assert load_meta(start).arch == "pointpillars"
    bad = ship_models.Run("c.yaml", [0.25], init_from="reference/mural_pp_synth.safetensors@nosuchrev")
    init_error = sys.modules[ship_models.Run.__module__].InitError  # train_baselines
    with pytest.raises(init_error, match="git cannot show nosuchrev:reference/mural_pp_synth"):
        bad.train_overrides(tmp_path)


def test_a_run_setting_the_rotation_keeps_the_configs_other_augmentations(tmp_path: Path) -> None:
    """An override replaces the whole augment section, so the run carries the file's flips,
    scaling and translation over and changes the rotation alone."""
    config = "configs/pointpillars_synth.yaml"
    run = ship_models.Run(config, [0.25], rotation=3.0)
    augment = run.train_overrides(tmp_path)["augment"]
    expected = load_run_config(REPO / config).train.augment.model_dump(mode="json")
    assert expected["rotation"] != 3.0
    assert augment == {**expected, "rotation": 3.0}
    assert "augment" not in ship_models.Run(config, [0.25]).train_overrides(tmp_path)


def test_a_run_setting_the_leak_overrides_the_head_beside_its_code_weights() -> None:
    run = ship_models.Run("c.yaml", [0.25], code_weights=(1.0,) * 10, attribute_leak=0.1)
    assert run.head_overrides() == {"code_weights": [1.0] * 10, "attribute_leak": 0.1}
    assert ship_models.Run("c.yaml", [0.25]).head_overrides() == {}


def test_a_run_training_one_part_passes_it_to_the_trainer(tmp_path: Path) -> None:
    run = ship_models.Run("c.yaml", [0.25], train_only=("head",))
    assert run.train_overrides(tmp_path) == {"train_only": ["head"]}
    assert "train_only" not in ship_models.Run("c.yaml", [0.25]).train_overrides(tmp_path)


def test_refresh_commands_rewrites_only_the_retrain_lines(shipped: tuple[Path, dict],
                                                          tmp_path: Path) -> None:
    ref, _ = shipped
    ref = Path(shutil.copytree(ref, tmp_path / "ref"))
    man = json.loads((ref / "MANIFEST.json").read_text())
    man["models"][0]["recipe"]["command"] = "python benchmarks/stale.py"
    (ref / "MANIFEST.json").write_text(json.dumps(man))
    run = man["models"][0]["recipe"]["run"]
    runs = {run: ship_models.Run("c.yaml", [0.25], record=("--out cache/x",))}
    fresh = ship_models.refresh_commands(ref, runs)
    want = "python benchmarks/drive_frames.py --out cache/x && python benchmarks/train_baselines.py --runs " + run
    assert fresh["models"][0]["recipe"]["command"] == want
    assert json.loads((ref / "MANIFEST.json").read_text()) == fresh
    assert fresh["models"][0]["sha256"] == man["models"][0]["sha256"]
    readme = (ref / "README.md").read_text()
    assert f"- retrain: `{want}`" in readme and "stale.py" not in readme
    with pytest.raises(ship_models.ShipError, match="no manifest"):
        ship_models.refresh_commands(tmp_path / "nothing")


def test_missing_required_run_says_how_to_train_it(tmp_path: Path, capsys) -> None:
    (tmp_path / "runs").mkdir()
    with pytest.raises(ship_models.ShipError, match="train_baselines.py --runs mural_pp"):
        ship_models.ship(tmp_path / "runs", tmp_path / "ref")
    assert ship_models.main(["--runs", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 2
    assert "no runs folder" in capsys.readouterr().err


def test_synthesis_grids_for_the_reference_config() -> None:
    """The PointPillars synth config (0.25 / 0.32 / 0.5 m, +-32 m, stride 8)."""
    from mural.models.checkpoint import default_resolutions
    from mural.train.config import load_run_config

    cfg = load_run_config(REPO / "configs" / "pointpillars_synth.yaml").model
    trained = default_resolutions(cfg)
    grids = ship_models.synthesis_grids(cfg, trained, trained)
    assert grids == [224, 160, 104]
    assert all(g % cfg.total_stride == 0 for g in grids)


# ----------------------------------------------------------------------------- the demo


def test_quick_demo_runs_end_to_end_and_caches(shipped: tuple[Path, dict], tmp_path: Path,
                                               capsys) -> None:  # fmt: skip
    from mural.cli import main

    ref, _ = shipped
    model = ref / "mural_pp_synth.safetensors"
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--model", str(model), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    names = [m["method"] for m in results["methods"]]
    assert names == ["mural", "fixed-0.200", "fixed-0.250", "fixed-0.500", "valo"]
    assert all(len(m["points"]) == 2 for m in results["methods"])
    assert results["num_frames"] == 3 and results["timing"] == "measured"
    # the drive went through the nuScenes layout and back through the devkit
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-synth", dataroot=str(out / "nuscenes"), verbose=False)
    assert len(nusc.sample) == 3 and "annotated frames" in printed
    table = (out / "table.txt").read_text()
    assert all(n in table and n in printed for n in names)
    for png in ("accuracy_vs_deadline.png", "selection_rates.png", "bev_detections.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    trace_ms = results["demo"]["trace_deadline_ms"]
    trace = read_trace(out / f"trace_mural_{trace_ms:.0f}ms.jsonl")
    assert len(trace) == 3 and all(set(REQUIRED_FIELDS) <= set(t) for t in trace)
    assert {t["method"] for t in trace} == {"mural"}
    assert all(t["deadline_ms"] == pytest.approx(trace_ms) for t in trace)
    assert results["demo"]["latency_cached"] is False and "demo done in" in printed
    # a second run reads the drive and the latency profile back
    drive_key = out / "nuscenes" / DRIVE_KEY
    stamp = drive_key.stat().st_mtime_ns
    again = run_demo(DemoOptions.quick(model, out))
    assert again.results["demo"]["latency_cached"] is True
    assert drive_key.stat().st_mtime_ns == stamp
    assert [m["method"] for m in again.results["methods"]] == names


def test_auto_deadlines_make_the_finest_trained_model_miss_the_tightest(
        shipped: tuple[Path, dict], tmp_path: Path) -> None:  # fmt: skip
    from mural.anytime.calibrate import calibrate
    from mural.data.dataset import random_frames

    ref, _ = shipped
    model = build_from_checkpoint(ref / "mural_pp_synth.safetensors")
    lat = calibrate(model, None, random_frames(2), 3, tmp_path / "l.json", progress=False,
                    plots=False)
    ds = auto_deadlines(lat, 4)
    finest = next(e for e in lat.entries if e.resolution.name == "0.200")
    assert len(ds) == 4 and ds == sorted(ds) and ds[-1] <= 0.25
    assert ds[0] < finest.e2e_min and ds[-1] >= min(0.25, finest.e2e_p99)


def test_missing_model_gives_a_clear_error(tmp_path: Path, capsys) -> None:
    from mural.cli import main

    with pytest.raises(DemoError, match="ship_models.py.*--model"):
        resolve_model(tmp_path / "nope.safetensors")
    assert main(["demo", "--model", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not found" in err and "benchmarks/ship_models.py" in err
    assert not (tmp_path / "o").exists()
