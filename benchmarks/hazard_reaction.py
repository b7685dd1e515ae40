"""How much reaction time does each hazard leave? Oracle collisions by latency and visibility.

A hazard scenario should test latency: a detector that sees the hazard as soon as a real one
could and answers within MURAL's budget at 8 m/s (150 ms) stops; one that answers in the
finest fixed model's time (250 ms on the emulated device) does not. Whether that holds
depends on the scenario alone, so this script measures it with oracles, no model: true boxes
of every object hit by at least ``min_points`` points of the newest sweep, after a fixed
latency, into the closed loop's tracker and planner. ``min_points`` 5 is the closed-loop
oracle; 200 stands for a detector that finds a half-hidden vehicle early (the closed loop's
model, ``mural_pp_drive``, first finds the emerging truck at 300 to 1,600 points:
``hazard_visibility_drive.json``).

``--trigger-shift M`` moves every hazard's trigger line M metres farther from the ego (the
hazard starts earlier): the knob for tuning a scenario, reported with the table. For scoping
a harder variant, ``--ego-speed V`` drives the ego at V m/s instead of the scenario's 8 (the
triggers stay where they are, so the time to react shrinks with the speed), and
``--first-seed`` moves the seeds off the evaluation's 0..N-1 (choose on other seeds).

    .venv/bin/python benchmarks/hazard_reaction.py   # benchmarks/results/hazard_reaction.{json,md}
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

from provenance import git_commit
from tqdm import tqdm

from mural.atomic import atomic_write_json, atomic_write_text
from mural.closedloop.loop import DEFAULT_LOOP, run_closed_loop
from mural.closedloop.methods import Oracle
from mural.closedloop.scenarios import HAZARD_SCENARIOS, Scenario, build_scenario, scenario_sha256

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


@dataclass(frozen=True)
class Cell:
    scenario: str
    latency_ms: float
    min_points: int
    collisions: list[int]  # seeds that collided with the hazard


def tuned_scenario(name: str, seed: int, shift: float = 0.0,
                   ego_speed: float | None = None) -> Scenario:
    """The hazard scenario with its triggers moved by ``shift`` m and, given ``ego_speed``,
    the ego started at and driven to that speed (m/s)."""
    sc = build_scenario(name, seed)
    for m in sc.scripted:
        m.trigger_gap += shift
    if ego_speed is not None:
        sc = replace(sc, target_speed=ego_speed, start=replace(sc.start, v=ego_speed))
    return sc


def out_file(out: Path, suffix: str) -> Path:
    """OUT plus a suffix: OUT is a stem, which may hold a dot (``--out runs/shift0.12``)."""
    return out.with_name(out.name + suffix)


def run_cell(spec: tuple[str, float, int], seeds: range, shift: float,
             ego_speed: float | None = None) -> Cell:
    """One hazard at one (latency ms, min points) over ``seeds``."""
    scenario, latency_ms, min_points = spec
    hit = []
    for seed in seeds:
        sc = tuned_scenario(scenario, seed, shift, ego_speed)
        metrics, _ = run_closed_loop(sc, Oracle(latency_ms / 1e3, min_points=min_points), DEFAULT_LOOP)
        if metrics.hazard_collision:
            hit.append(seed)
    return Cell(scenario, latency_ms, min_points, hit)


def table(cells: list[Cell], seeds: int) -> str:
    heads = sorted({(c.latency_ms, c.min_points) for c in cells})
    lines = ["| Hazard | " + " | ".join(f"{ms:g} ms, {mp} pts" for ms, mp in heads) + " |",
             "|---|" + "---:|" * len(heads)]
    for s in dict.fromkeys(c.scenario for c in cells):
        row = {(c.latency_ms, c.min_points): len(c.collisions) for c in cells if c.scenario == s}
        lines.append(f"| {s} | " + " | ".join(f"{row[h]}/{seeds}" for h in heads) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default=",".join(HAZARD_SCENARIOS), help="comma-separated hazards")
    ap.add_argument("--latencies-ms", default="150,250", help="oracle latencies, comma-separated")
    ap.add_argument("--min-points", default="5,200",
                    help="points of the newest sweep an object needs to be seen, comma-separated")
    ap.add_argument("--seeds", type=int, default=10, help="N seeds (default 10)")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="seeds run from here (default 0, the closed loop's evaluation seeds)")
    ap.add_argument("--ego-speed", type=float, default=None,
                    help="m/s the ego starts at and keeps (scoping only; default: the "
                    "scenario's own, 8)")
    ap.add_argument("--trigger-shift", type=float, default=0.0,
                    help="m added to every hazard's trigger gap (tuning only; 0: as defined)")
    ap.add_argument("--jobs", type=int, default=2, help="processes (one cell each at a time)")
    ap.add_argument("--out", default=str(RESULTS / "hazard_reaction"), help="writes OUT.json, OUT.md")
    args = ap.parse_args()
    scenarios = args.scenarios.split(",")
    try:
        for s in scenarios:
            build_scenario(s, 0)  # a bad name fails before any work
        grid = [(s, float(ms), int(mp)) for s in scenarios for ms in args.latencies_ms.split(",")
                for mp in args.min_points.split(",")]  # fmt: skip
    except ValueError as err:  # ScenarioError, or a number that does not parse
        ap.error(str(err))
    if args.ego_speed is not None and args.ego_speed <= 0:
        ap.error(f"--ego-speed must be positive, got {args.ego_speed}")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    work = partial(run_cell, seeds=seeds, shift=args.trigger_shift, ego_speed=args.ego_speed)
    with ProcessPoolExecutor(args.jobs) as pool:  # cells are independent; order is kept
        cells = list(tqdm(pool.map(work, grid), total=len(grid), desc="oracle cells", unit="cell"))
    out = Path(args.out)
    atomic_write_json(out_file(out, ".json"), {
        "commit": git_commit(), "seeds": args.seeds, "first_seed": args.first_seed,
        "trigger_shift_m": args.trigger_shift, "ego_speed_mps": args.ego_speed,
        "scenario_sha256": {s: [scenario_sha256(s, i) for i in seeds] for s in scenarios},
        "cells": [asdict(c) for c in cells]})
    speed = "" if args.ego_speed is None else f", ego at {args.ego_speed:g} m/s"
    text = (f"Oracle collisions with the hazard out of {args.seeds} seeds "
            f"({seeds.start}-{seeds.stop - 1}; trigger shift {args.trigger_shift:g} m{speed}), "
            "by latency and points needed to see it:\n\n"
            + table(cells, args.seeds) + "\n")
    atomic_write_text(out_file(out, ".md"), text)
    print(text)


if __name__ == "__main__":
    main()
