"""benchmarks/hazard_reaction.py: the scoping knobs on a hazard scenario."""

from __future__ import annotations

import pytest

from mural.closedloop.scenarios import build_scenario
from tests._benchmarks import load_benchmark

hazard_reaction = load_benchmark("hazard_reaction")


def test_defaults_leave_the_scenario_as_built() -> None:
    built, tuned = build_scenario("merge", 3), hazard_reaction.tuned_scenario("merge", 3)
    assert tuned.target_speed == built.target_speed == 8.0
    assert tuned.start == built.start
    assert [m.trigger_gap for m in tuned.scripted] == [m.trigger_gap for m in built.scripted]


def test_shift_moves_the_triggers_and_speed_sets_the_ego() -> None:
    built = build_scenario("truck", 2)
    tuned = hazard_reaction.tuned_scenario("truck", 2, shift=-1.5, ego_speed=10.0)
    assert [m.trigger_gap for m in tuned.scripted] == pytest.approx(
        [m.trigger_gap - 1.5 for m in built.scripted])
    assert tuned.target_speed == 10.0 and tuned.start.v == 10.0
    assert (tuned.start.x, tuned.start.y) == (built.start.x, built.start.y)
