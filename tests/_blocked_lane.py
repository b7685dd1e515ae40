"""A test scene for the closed loop (one car in the ego's lane of a straight street), and run
records made on such scenes as the runner writes them."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from mural.closedloop.loop import DEFAULT_LOOP, LoopConfig, run_closed_loop
from mural.closedloop.motion import Scripted
from mural.closedloop.route import Route
from mural.closedloop.runner import loop_dict
from mural.closedloop.scenarios import EGO_Y, Scenario
from mural.closedloop.vehicle import from_centre
from mural.data.sim.world import CLASS_MEAN_SIZE, Motion, RoadLayout, World, make_target


def blocked_lane(obstacle_x: float = 40.0, speed: float = 8.0, time_limit: float = 6.0,
                 seed: int = 0, appear_gap: float | None = None) -> Scenario:
    """A straight street with one stopped car in the ego's lane ``obstacle_x`` ahead; with
    ``appear_gap`` it waits 10 m to the right and jumps into the lane (in 50 ms) when the ego
    comes within that many metres."""
    road = RoadLayout(-60.0, 160.0, 6.0, 4.0, 3.5, 1)
    motion: object = Motion(obstacle_x, EGO_Y, 0.0)
    scripted = []
    if appear_gap is not None:
        motion = Scripted((obstacle_x, EGO_Y - 10.0), 0.0, np.array([0.0, 0.05]),
                          np.array([[0.0, 0.0], [0.0, 10.0]]), trigger_gap=appear_gap)
        scripted = [motion]
    car = make_target(0, "car", CLASS_MEAN_SIZE["car"], motion, "stopped")  # type: ignore[arg-type]
    return Scenario("blocked", "hazard", seed, World(road, [car]),
                    Route.straight(0.0, EGO_Y, 0.0, 100.0), from_centre(0.0, EGO_Y, 0.0, speed),
                    speed, time_limit, (0,), scripted)  # type: ignore[arg-type]


def record(scenario: Scenario, method: Any, config: LoopConfig = DEFAULT_LOOP) -> dict[str, Any]:
    """A run record as the runner writes it (metrics, trace, loop), through JSON as the
    report reads it."""
    metrics, trace = run_closed_loop(scenario, method, config)
    return json.loads(json.dumps({"metrics": metrics.to_dict(), "trace": trace.to_dict(),
                                  "loop": loop_dict(config)}))
