"""benchmarks/closed_loop_candidate.py: the protocol's bars, seed splits and stage order."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import pytest
from _benchmarks import load_benchmark

cand = load_benchmark("closed_loop_candidate")


def _hazard_run(collisions: int, runs: int) -> dict:
    return {"methods": {"mural": {"hazard": {"runs": runs, "collisions": collisions}}},
            "checks": {}}


def _dense_run(completed: int, median: float, ratio: float | None = None) -> dict:
    checks = {} if ratio is None else {"mural_over_finest_median_time": ratio}
    return {"methods": {"mural": {"dense": {"runs": 10, "completed": completed,
                                            "median_time_s": median}}}, "checks": checks}


def test_seed_chunks_cover_the_stage_once() -> None:
    stage = cand.Stage("haz", "mural", cand.HAZARDS, 2010, 20)
    assert stage.chunks(2) == [(2010, 10), (2020, 10)]
    assert stage.chunks(3) == [(2010, 7), (2017, 7), (2024, 6)]
    assert cand.Stage("x", "mural", "merge", 0, 1).chunks(4) == [(0, 1)]


def _stale_bars(folder: Path) -> Path:
    """Copies of the shipped setup's selection runs stamped with an older loop's version."""
    for name in cand.SHIPPED_ON_SELECTION:
        run = json.loads((cand.RESULTS / f"{name}.json").read_text())
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / f"{name}.json").write_text(json.dumps(run | {"record_version": 5}))
    return folder


def test_the_bars_come_from_the_shipped_setups_runs_on_this_loop(tmp_path) -> None:
    haz, dense = (json.loads((cand.RESULTS / f"{name}.json").read_text())["methods"]["mural"]
                  for name in cand.SHIPPED_ON_SELECTION)
    rule = cand.shipped_rule()
    assert rule.dense_median_s == pytest.approx(1.1 * dense["dense"]["median_time_s"])
    assert rule.hazard_collisions == haz["hazard"]["collisions"] and rule.ship_ratio == 1.15
    with pytest.raises(cand.StaleBarsError, match="older closed loop .* run them again"):
        cand.shipped_rule(_stale_bars(tmp_path))  # runs of an older loop set no bar


def test_selection_and_ship_rules() -> None:
    rule = cand.Rule(42.0, 6)
    assert cand.selection_passes(rule, _hazard_run(5, 60), _dense_run(10, 41.9))
    assert not cand.selection_passes(rule, _hazard_run(6, 60), _dense_run(10, 41.9))
    assert not cand.selection_passes(rule, _hazard_run(0, 60), _dense_run(9, 30.0))
    assert not cand.selection_passes(rule, _hazard_run(0, 60), _dense_run(10, 42.1))
    assert cand.ships(rule, _hazard_run(0, 30), _dense_run(10, 40.0, 1.15))
    assert not cand.ships(rule, _hazard_run(1, 30), _dense_run(10, 40.0, 1.0))
    assert not cand.ships(rule, _hazard_run(0, 30), _dense_run(10, 40.0, 1.16))
    assert not cand.ships(rule, _hazard_run(0, 30), _dense_run(10, 40.0))  # no finest row


@pytest.mark.parametrize("selection_collisions", [2, 7])
def test_evaluation_runs_only_after_the_selection_passes(tmp_path: Path, monkeypatch,
                                                         selection_collisions: int) -> None:
    fake = {"haz": _hazard_run(selection_collisions, 60), "dense": _dense_run(10, 35.0),
            "eval_haz": _hazard_run(1, 30), "eval_dense": _dense_run(10, 37.0, 1.1),
            "more_haz": _hazard_run(2, 60)}
    called = []

    def fake_call(stage, first, seeds, work, common, report) -> None:  # noqa: ANN001
        called.append((stage.name, first, seeds, report))
        assert common[-1] == "--score-noise" and "--vel-sigma" in common
        folder = work / "reports" / (stage.name if report else f".{stage.name}_{first}")
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "closed_loop.json").write_text(json.dumps(fake[stage.name]))

    monkeypatch.setattr(cand, "_call", fake_call)
    monkeypatch.setattr(cand, "shipped_rule", lambda: cand.Rule(1.1 * 32.85, 4))
    out, work = tmp_path / "cand", tmp_path / "elsewhere"  # the work need not lie in OUT
    assert cand.main(["--checkpoint", "c.safetensors", "--latency", "l.json", "--out", str(out),
                      "--work", str(work), "--", "--score-noise"]) == 0
    verdict = json.loads((out / "verdict.json").read_text())
    names = {name for name, *_ in called}
    assert ("haz", 2010, 10, False) in called and ("haz", 2010, 20, True) in called
    assert not list((work / "reports").glob(".*"))  # the chunks' own reports are gone
    if selection_collisions < 6:
        assert verdict["selection"]["passed"] and names == set(fake)
        assert verdict["evaluation"] == {"hazards": "1/30", "dense_ratio": 1.1, "ships": False}
        assert verdict["total"] == f"{selection_collisions + 3}/150"
        assert all((out / f"{n}.json").exists() for n in fake)
    else:
        assert not verdict["selection"]["passed"] and names == {"haz", "dense"}
        assert "evaluation" not in verdict and "total" not in verdict


def test_a_failed_stage_is_one_line_naming_its_log_and_no_verdict(tmp_path: Path, monkeypatch,
                                                                  capsys) -> None:
    def failing_call(stage, first, seeds, work, common, report) -> None:  # noqa: ANN001
        raise cand.StageError(f"closed_loop.py for {stage.name} exited with status 1; its log: L")

    monkeypatch.setattr(cand, "_call", failing_call)
    monkeypatch.setattr(cand, "shipped_rule", lambda: cand.Rule(1.1 * 32.85, 4))
    out = tmp_path / "cand"
    assert cand.main(["--checkpoint", "c", "--latency", "l", "--out", str(out)]) == 2
    assert "closed_loop_candidate: error: closed_loop.py for" in capsys.readouterr().err
    assert not (out / "verdict.json").exists()


def test_bars_from_an_older_loop_stop_the_judge_before_any_run(tmp_path: Path, monkeypatch,
                                                               capsys) -> None:
    monkeypatch.setattr(cand, "_call", lambda *a: pytest.fail("a stage ran"))
    stale = _stale_bars(tmp_path / "results")
    monkeypatch.setattr(cand, "shipped_rule", partial(cand.shipped_rule, stale))
    out = tmp_path / "cand"
    assert cand.main(["--checkpoint", "c", "--latency", "l", "--out", str(out)]) == 2
    assert "older closed loop" in capsys.readouterr().err
    assert not (out / "verdict.json").exists()
