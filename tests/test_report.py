"""benchmarks/report.py: sections render what their JSON holds (pass merge, noise floor, steal, more seeds)."""

from __future__ import annotations

import json
from pathlib import Path

from _benchmarks import load_benchmark

from mural.anytime.calibrate import PASS_MERGE

report = load_benchmark("report")
COMMITTED = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "latency.json"


def test_latency_section_names_the_pass_merge_of_its_file() -> None:
    d = json.loads(COMMITTED.read_text())
    d["calibration"].pop("pass_merge", None)
    old = "\n".join(report.latency_section(d))
    assert "PFE and sparse: the first pass's" in old
    d["calibration"]["pass_merge"] = PASS_MERGE
    new = "\n".join(report.latency_section(d))
    assert PASS_MERGE in new and "the first pass's" not in new


def test_latency_table_gives_the_noise_floor_as_a_share_of_the_median() -> None:
    """The least e2e p95 share a predictor could reach on that host, beside the one it did."""
    d = json.loads(COMMITTED.read_text())
    name, r = next(iter(d["resolutions"].items()))
    row = next(line for line in report.latency_section(d) if line.startswith(f"| {name} |"))
    want = r["e2e_noise_floor_p95_ms"] / r["median_e2e_ms"]
    assert row.rstrip(" |").endswith(f"{want:.3f}")


def test_host_lines_give_the_cpu_steal_where_the_run_recorded_it() -> None:
    block = {"label": "before calibration", "at": "t", "median_ms": 150.0, "runs_ms": [150.0]}
    d = {"host_drift": {"resolution": "0.250", "tolerance": 0.05, "drift": 0.0, "ok": True,
                        "blocks": [block]}}
    assert not any("steal" in line for line in report._host_drift_lines(d, "why"))  # older run
    block["steal_share"] = 0.031
    d["host_drift"]["phase_steal"] = {"calibration": 0.2, "the val drive": None}
    text = "\n".join(report._host_drift_lines(d, "why"))
    assert "before calibration 150.0 ms (steal 3.1%)" in text
    assert "20.0% over calibration" in text and "n/a over the val drive" in text


def test_host_watch_section_reads_its_summary() -> None:
    d = {"machine": {"platform": "p", "cpu_count": 2, "torch": "t", "torch_threads": 1},
         "checkpoint": "c", "resolution": "0.250", "runs_per_block": 15, "threads": 1,
         "blocks": [{"minute": 0.0}, {"minute": 14.9}],
         "summary": {"blocks": 2, "fastest_ms": 150.0, "slowest_ms": 210.0,
                     "slowest_over_fastest": 1.4, "mean_steal_share": 0.021,
                     "max_steal_share": 0.05, "spearman_median_vs_steal": None}}
    row = next(line for line in report.host_watch_section(d) if line.startswith("| 2 |"))
    assert row == "| 2 | 150.0 | 210.0 | 1.40 | 2.1% | 5.0% | n/a |"


def test_more_seeds_section_adds_its_collisions_to_the_evaluations(tmp_path, monkeypatch) -> None:
    (tmp_path / "more").mkdir()
    (tmp_path / "more" / "closed_loop.md").write_text(
        "## Closed loop\n\n| Method | Collisions |\n|---|---|\n| mural | 2/6 |\n\n\nTargets:\n\n"
        "- mural_no_hazard_collision: False\n")
    (tmp_path / "closed_loop.json").write_text(json.dumps({
        "first_seed": 0, "seeds": 10,
        "methods": {"mural": {"hazard": {"collisions": 1, "runs": 30}}}}))
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    d = {"first_seed": 10, "seeds": 2, "created": "now", "setup": {"checkpoint": "c"},
         "methods": {"mural": {"hazard": {"collisions": 2, "runs": 6}},
                     "fixed:9": {"hazard": {"collisions": 0, "runs": 6}}}}
    text = "\n".join(report.closed_loop_more_section(d, "more"))
    assert "seeds 10-11" in text and "| mural | 2/6 |" in text
    assert "Targets" not in text and "\n\n\n" not in text
    # only methods the evaluation ran too are summed
    # the 95% Wilson interval of 3/36 is 2.9%-21.8%, worked by hand
    assert "over seeds 0-11, with 95% Wilson intervals of the rate: mural 3/36 (8%, 3%-22%).\n" in text
    # fixed:9 ran only here, so it has no 0-11 total to test against
    assert "Fisher" not in text
    # 30 clear runs at 3/36: (33/36) ** 30 = 0.074
    assert "a set of 30 runs with no collision" in text and "comes about 7% of the time" in text
    assert "several times lower" in text
    # with no collision at all a clear set is certain, and the verdict says so
    d["methods"]["mural"]["hazard"]["collisions"] = 0
    (tmp_path / "closed_loop.json").write_text(json.dumps({
        "first_seed": 0, "seeds": 10,
        "methods": {"mural": {"hazard": {"collisions": 0, "runs": 30}},
                    "fixed:9": {"hazard": {"collisions": 0, "runs": 30}}}}))
    text = "\n".join(report.closed_loop_more_section(d, "more"))
    assert "comes about 100% of the time: at this rate the target is met more often" in text
    assert ("Each total against MURAL's 0/36 by Fisher's exact test (two-sided): fixed:9 p = 1.00. "
            "None differs at the 5% level.") in text


def test_aps_section_gives_each_runs_collisions_and_most_used_size(tmp_path, monkeypatch) -> None:
    (tmp_path / "closed_loop_aps_ab").mkdir()
    hazard = {"runs": 30, "collisions": 2, "mean_latency_ms": 151.0,
              "resolution_share": {"0.250": 0.2, "0.333": 0.8},
              "per_scenario": {k: {"collisions": c, "runs": 10}
                               for k, c in (("jaywalker", 2), ("merge", 0), ("truck", 0))}}
    (tmp_path / "closed_loop_aps_ab" / "eight_eval.json").write_text(
        json.dumps({"methods": {"mural": {"hazard": hazard}}}))
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    rows = [line for line in report.aps_ab_section({}) if line.startswith("| eight")]
    assert rows == ["| eight | eval | 2/10 | 0/10 | 0/10 | 2/30 | 151.0 | 0.333 m (80%) |"]


def _hazard(collisions: int) -> dict:
    return {"runs": 30, "collisions": collisions, "mean_latency_ms": 150.0,
            "resolution_share": {"0.400": 0.6, "0.250": 0.4},
            "per_scenario": {k: {"collisions": c, "runs": 10}
                             for k, c in (("jaywalker", collisions), ("merge", 0), ("truck", 0))}}


def test_association_section_skips_candidates_without_both_runs(tmp_path, monkeypatch) -> None:
    folder = tmp_path / "association_selection"
    folder.mkdir()
    dense = {"runs": 10, "completed": 9, "median_time_s": 41.25, "fp_rate": 0.15}
    (folder / "assoc_haz.json").write_text(json.dumps({"methods": {"mural": {"hazard": _hazard(2)}}}))
    (folder / "assoc_dense.json").write_text(json.dumps({"methods": {"mural": {"dense": dense}}}))
    (folder / "base_haz.json").write_text(json.dumps({"methods": {"mural": {"hazard": _hazard(3)}}}))
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    rows = [line for line in report.association_section({}) if line.startswith("| ")][1:]
    assert rows == ["| assoc | the previous model's six sizes, its profile | 0.1 | 9/10 | 41.25 | 15.0 | "
                    "2/30 | 2/10 | 0/10 | 0/10 | 0.400 m (60%) |"]


def test_association_eval_section_sets_each_method_beside_the_main_table(tmp_path,
                                                                         monkeypatch) -> None:
    main = {"methods": {"mural": {"hazard": _hazard(1),
                                  "dense": {"runs": 10, "completed": 10, "median_time_s": 42.0}}}}
    (tmp_path / report.PREVIOUS).mkdir()
    (tmp_path / report.PREVIOUS / "closed_loop.json").write_text(json.dumps(main))
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    d = {"created": "now", "methods": {"mural": {"hazard": _hazard(2)},
                                       "fixed:0.5": {"hazard": _hazard(0)}}}
    rows = [line for line in report.association_eval_section(d) if line.startswith("| ")][1:]
    assert rows == ["| mural | 2/30 | 1/30 | not run | n/a | 10/10 | 42.00 |",
                    "| fixed:0.5 | 0/30 | not run | not run | n/a | not run | n/a |"]


def test_association_eval_section_adds_the_more_seeds_line_when_both_runs_exist(
        tmp_path, monkeypatch) -> None:
    (tmp_path / "association_selection").mkdir()
    (tmp_path / report.PREVIOUS / "seeds10_29").mkdir(parents=True)
    more = {"first_seed": 10, "seeds": 20, "methods": {"mural": {"hazard": _hazard(1)}}}
    (tmp_path / "association_selection" / "eval_more_haz.json").write_text(json.dumps(more))
    before = {"methods": {"mural": {"hazard": _hazard(3)}}}
    (tmp_path / report.PREVIOUS / "seeds10_29" / "closed_loop.json").write_text(json.dumps(before))
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    lines = report.association_eval_section({"created": "now", "methods": {}})
    assert ("MURAL on seeds 10-29 with 0.1: 1/30 (jaywalker, merge, truck: 1/10, 0/10, 0/10); "
            "without: 3/30.") in lines


def test_what_if_section_sets_each_method_beside_the_calibrated_table(tmp_path,
                                                                      monkeypatch) -> None:
    folder = tmp_path / "stage_mix_whatif"
    folder.mkdir()
    row = {"scenario": "dense_urban", "resolution": "0.250", "synthesized": False, "points": 9,
           "pfe_ms": 1.0, "sparse_ms": 2.0, "dense_ms": 3.0, "post_ms": 4.0, "total_ms": 10.0,
           "over_finest": 1.0, "pfe_post_share": 0.5}
    (folder / "stage_mix_pfe_post_0.25.json").write_text(json.dumps({
        "rows": [row, {**row, "scenario": "merge"}], "latency": "what_if.json",
        "what_if_of": "calibrated.json",
        "stage_factors": {"pfe": 0.25, "sparse": 1.0, "dense": 1.0, "post": 0.25}}))
    main = {"methods": {"mural": {"hazard": _hazard(1),
                                  "dense": {"runs": 10, "completed": 10, "median_time_s": 42.0}}}}
    (tmp_path / report.PREVIOUS).mkdir()
    (tmp_path / report.PREVIOUS / "closed_loop.json").write_text(json.dumps(main))
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    checks = {"mural_no_hazard_collision": False, "mural_over_finest_median_time": 1.2345,
              "mural_within_15pct_of_finest": False,
              "fixed_at_least_as_good_as_mural": ["fixed:0.5"]}
    methods = {"mural": {"hazard": _hazard(4),
                         "dense": {"runs": 10, "completed": 9, "median_time_s": 45.5}},
               "fixed:0.5": {"hazard": _hazard(0), "dense": {}}}
    d = {"created": "now", "checks": checks, "methods": methods}
    lines = report.what_if_section(d)
    text = "\n".join(lines)
    assert "with pfe x0.25, post x0.25" in text
    assert not any(line.startswith("| merge |") for line in lines)  # dense urban's mix only
    assert "median 1.23x the finest fixed size's (within 15%: False); fixed sizes at least as " \
        "good as MURAL at both: fixed:0.5." in text
    rows = [line for line in lines if line.startswith(("| mural", "| fixed"))]
    assert rows == ["| mural | 4/30 | 1/30 | 4/10 | 0/10 | 0/10 | 150.0 | 0.400 m (60%) | 9/10 "
                    "| 45.50 | 42.00 |",
                    "| fixed:0.5 | 0/30 | not run | 0/10 | 0/10 | 0/10 | 150.0 | 0.400 m (60%) "
                    "| not run | n/a | n/a |"]


def test_visibility_section_summarizes_each_scenario_once_there_are_enough_seeds() -> None:
    def run(scenario: str, delays: dict) -> dict:
        return {"scenario": scenario, "seed": 0,
                "reaction": {s: {"delay_s": x, "emerged_at": 1.0} for s, x in delays.items()}}

    d = {"checkpoint": "c", "score_threshold": 0.3, "match_dist_m": 2.0,
         "runs": [run("truck", {"0.250": x, "0.400": y})
                  for x, y in ((0.5, 0.1), (None, 0.2), (0.9, None))]}
    lines = report.hazard_visibility_section(d)
    assert "| truck | 0.90 s (1 never) | 0.20 s (1 never) |" in lines
    assert not any("Per scenario" in line for line in report.hazard_visibility_section(
        {**d, "runs": d["runs"][:2]}))


def test_setting_probes_section_lists_the_settings_whose_runs_both_exist(tmp_path,
                                                                         monkeypatch) -> None:
    dense = {"runs": 10, "completed": 10, "median_time_s": 39.5, "fp_rate": 0.14}
    for folder in ("association_selection", "young_hits_selection"):
        (tmp_path / folder).mkdir()
    (tmp_path / "association_selection" / "base_haz.json").write_text(
        json.dumps({"methods": {"mural": {"hazard": _hazard(3)}}}))
    (tmp_path / "association_selection" / "base_dense.json").write_text(
        json.dumps({"methods": {"mural": {"dense": dense}}}))
    (tmp_path / "young_hits_selection" / "haz.json").write_text(
        json.dumps({"methods": {"mural": {"hazard": _hazard(1)}}}))  # its dense run is missing
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    rows = [line for line in report.setting_probes_section({}) if line.startswith("| ")][1:]
    assert rows == ["| the previous shipped setup | 3/30 | 3/10 | 0/10 | 0/10 | 10/10 | 39.50 | 14.0 |"]


def test_fisher_sentence_says_when_no_total_differs_from_the_reference() -> None:
    close = report._fisher_against({"a": (6, 150), "shipped": (13, 150)}, "shipped")
    assert "shipped model's 13/150" in close and "a p = 0.15" in close
    assert close.endswith("None differs at the 5% level.")
    far = report._fisher_against({"b": (0, 150), "shipped": (30, 150)}, "shipped")
    assert "b p = 0.00" in far and "None differs" not in far


def test_velocity_probe_section_gives_the_head_and_each_probe_per_direction() -> None:
    shares = {"held_out": [{"direction": "all", "moving": 3, "read_share": 0.5},
                           {"direction": "along", "moving": 2, "read_share": 0.25},
                           {"direction": "across", "moving": 1, "read_share": None}]}
    d = {"created": "t", "pillar_size": 0.25, "frames": 10, "fit_cache": "a", "test_cache": "b",
         "models": [{"label": "m", "classes": [{"class": "pedestrian", "head": shares,
                                                "probes": [{"layer": "backbone", **shares}]}]}]}
    rows = [line for line in report.velocity_probe_section(d) if line.startswith("| m |")]
    assert rows == ["| m | pedestrian | head | 0.50 (3) | 0.25 (2) | n/a (1) |",
                    "| m | pedestrian | probe: backbone | 0.50 (3) | 0.25 (2) | n/a (1) |"]


def test_own_vel_sigma_section_sets_the_run_beside_the_judged_noise(tmp_path, monkeypatch) -> None:
    (tmp_path / "drive5hl_measured_sigma").mkdir()
    dense = {"methods": {"mural": {"dense": {"runs": 10, "completed": 9, "median_time_s": 33.5,
                                             "fp_rate": 0.087}}},
             "checks": {"mural_over_finest_median_time": 1.0712}}
    (tmp_path / "drive5hl_measured_sigma" / "eval_dense.json").write_text(json.dumps(dense))
    (tmp_path / "closed_loop.json").write_text(json.dumps({"setup": {"detector_vel_sigma": 2.5}}))
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    d = {"created": "now", "setup": {"detector_vel_sigma": 1.766},
         "methods": {"mural": {"hazard": _hazard(2)}}}
    text = "\n".join(report.own_vel_sigma_section(d))
    assert "own mAVE, 1.77 m/s (the main table: 2.50," in text
    assert "| 2/30 | 2/10 / 0/10 / 0/10 | 9/10 | 33.50 | 8.7 | 1.07 |" in text


def test_hazard_margin_section_judges_the_bar_with_one_gap_against_185_ms_only() -> None:
    d = json.loads((COMMITTED.parent / "hazard_margin.json").read_text())
    line = next(x for x in report.hazard_margin_section(d) if x.startswith("With one trigger"))
    for m in d["summaries"]:
        if m["slow_ms"] == 185.0:
            verdict = "meets" if 2 * m["best_slow_collisions_one_gap"] >= m["seeds"] else "misses"
            assert f"{m['scenario']} {m['best_slow_collisions_one_gap']}/{m['seeds']} ({verdict})" in line
    assert line.count("/20 (") == 3  # the 250 ms rows are not judged against the bar
