"""benchmarks/hazard_margin.py: the bisection for a critical trigger shift and its summary."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import pytest

from tests._benchmarks import load_benchmark

hazard_margin = load_benchmark("hazard_margin")
Critical, Search = hazard_margin.Critical, hazard_margin.Search
SEARCH = Search(-6.0, 3.0, 7)


def test_bisection_finds_the_crossing_to_its_resolution() -> None:
    search = Search(-6.0, 3.0, 7)
    shift, note = hazard_margin.bisect_shift(lambda s: s < -1.23, search)
    assert note == "" and abs(shift - -1.23) <= search.resolution


def test_bisection_says_when_the_range_holds_no_crossing() -> None:
    search = Search(-6.0, 3.0, 3)
    assert hazard_margin.bisect_shift(lambda s: True, search) == (None, "collides even at +3 m")
    assert hazard_margin.bisect_shift(lambda s: False, search) == (None, "stops even at -6 m")


def _cells(pairs: list[tuple[float | None, float | None]], gaps: tuple[float, ...] = ()) -> list:
    out = []
    for seed, (fast, slow) in enumerate(pairs):
        gap = gaps[seed] if gaps else 0.0
        out += [Critical("merge", seed, 150.0, fast, gap_m=gap),
                Critical("merge", seed, 185.0, slow, gap_m=gap)]
    return out


def test_summary_counts_what_one_shift_can_separate() -> None:
    # fast critical shifts -1, 0, -2: a shift of 0 or more keeps the fast oracle clear in all;
    # at 0 the slow one collides only where its critical shift is above 0 (seed 0)
    cells = _cells([(-1.0, 0.5), (0.0, 0.0), (-2.0, -0.5)])
    m = hazard_margin.summarize(cells, "merge", 150.0, 185.0, SEARCH)
    assert m.seeds == 3 and m.spread_m == pytest.approx(2.0)
    assert m.median_band_m == pytest.approx(1.5) and m.no_band == 1
    assert m.best_slow_collisions == 1


def test_one_gap_for_every_seed_takes_the_trigger_jitter_away() -> None:
    # each seed's critical shift undoes its own gap (critical gaps 10, 10, 10 when fast):
    # one gap of 10 keeps the fast oracle clear and the slow one (critical gap 10.5) hits all
    cells = _cells([(-1.0, -0.5), (0.0, 0.5), (-2.0, -1.5)], gaps=(11.0, 10.0, 12.0))
    m = hazard_margin.summarize(cells, "merge", 150.0, 185.0, SEARCH)
    assert m.spread_m == pytest.approx(2.0) and m.best_slow_collisions == 1
    assert m.gap_spread_m == pytest.approx(0.0) and m.best_slow_collisions_one_gap == 3


def test_the_fair_gap_clears_the_fast_oracles_worst_seed_by_the_margin() -> None:
    # critical gaps when fast: 10, 10.2, 9.5; the worst read at the top of its bisection
    # interval (SEARCH's 9/128 m halved) plus 0.4 m, rounded up to 1 cm: 10.64
    cells = _cells([(-1.0, -0.3), (0.2, 0.8), (-2.0, -1.2)], gaps=(11.0, 10.0, 11.5))
    m = hazard_margin.summarize(cells, "merge", 150.0, 185.0, SEARCH, margin=0.4)
    assert m.fair_gap_m == pytest.approx(10.64) and m.slow_collisions_fair_gap == 2
    assert hazard_margin.summarize(cells, "merge", 150.0, 185.0, SEARCH, 0.0).fair_gap_m == 10.24
    # a fast oracle that collides even at the largest shift leaves no gap known to be clear
    cells[2] = replace(cells[2], shift_m=None, note="collides even at +3 m")
    m = hazard_margin.summarize(cells, "merge", 150.0, 185.0, SEARCH)
    assert m.fair_gap_m is None and m.slow_collisions_fair_gap is None


def test_a_cell_without_a_crossing_reads_as_the_bound_it_passed() -> None:
    # seed 1's fast oracle stops even at the least shift searched: its critical shift is at
    # most -6, so the fast maximum stays seed 0's -1 and the slow oracle's -0.5 is counted
    cells = _cells([(-1.0, -0.5), (None, -2.0)])
    cells[2] = replace(cells[2], note="stops even at -6 m")
    m = hazard_margin.summarize(cells, "merge", 150.0, 185.0, SEARCH)
    assert m.censored == 1 and m.spread_m == pytest.approx(5.0) and m.best_slow_collisions == 1
    # a slow oracle that collides even at the largest shift is read as colliding at it
    cells = _cells([(-1.0, None)])
    cells[1] = replace(cells[1], note="collides even at +3 m")
    assert hazard_margin.summarize(cells, "merge", 150.0, 185.0, SEARCH).best_slow_collisions == 1


def test_summary_is_withheld_when_a_latency_was_not_run_on_every_seed() -> None:
    cells = _cells([(-1.0, 0.5), (0.0, 0.0)])[:-1]
    assert hazard_margin.summarize(cells, "merge", 150.0, 185.0, SEARCH) is None


def test_resummarize_rewrites_the_summary_from_the_cells_alone(tmp_path) -> None:
    cells = _cells([(-1.0, 0.5), (0.0, 0.0)])
    head = {"commit": "abc", "search": asdict(SEARCH), "min_points": {"merge": 5},
            "scenario_sha256": {"merge": ["x", "y"]}}
    hazard_margin.write(tmp_path / "m.1", head, cells, SEARCH, range(0, 2), 150.0, [185.0])
    d = json.loads((tmp_path / "m.1.json").read_text())  # a stem with a dot keeps it
    d["summaries"] = []
    (tmp_path / "m.1.json").write_text(json.dumps(d))
    hazard_margin.resummarize(tmp_path / "m.1", 150.0, [185.0], 0.5)
    d = json.loads((tmp_path / "m.1.json").read_text())
    assert d["commit"] == "abc" and d["summarized_at"] and len(d["summaries"]) == 1
    assert d["margin_m"] == 0.5
    assert d["summaries"][0]["best_slow_collisions"] == 1
    assert "| merge (150 vs 185 ms) | 2 |" in (tmp_path / "m.1.md").read_text()


def test_markdown_names_the_seeds_and_a_missing_crossing() -> None:
    cells = _cells([(-1.0, 0.5)]) + [Critical("merge", 1, 150.0, None, "stops even at -6 m"),
                                     Critical("merge", 1, 185.0, -0.25)]
    text = hazard_margin.markdown(cells, [], Search(), range(0, 2), {"merge": 7})
    assert "| 0 | -1.00 | +0.50 |" in text and "| 1 | stops even at -6 m | -0.25 |" in text
    assert "**merge** (oracle needs 7 points)" in text  # the run's own, not a default
