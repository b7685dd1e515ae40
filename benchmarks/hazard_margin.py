"""Can a hazard's timing separate two latencies? The critical trigger shift per seed, by oracle.

For one hazard, seed and oracle latency, the critical shift is the trigger shift (metres added
to the trigger gap, as ``hazard_reaction.py --trigger-shift``) below which the oracle collides
and above which it stops; found by bisection. A single scenario design (one shift for every
seed) has a latency A stop in every seed and a latency B collide in a seed exactly when the
shift lies at or above A's largest critical shift and below that seed's B critical shift. So
the per-seed gap between the two latencies' critical shifts (the band) is the margin a redesign
could work with, and the spread of the critical shifts across seeds is what it has to beat.
The summary also gives the one trigger gap that keeps the fast oracle clear in every seed by
``--margin`` metres, and how many seeds the slow oracle collides in there.

Oracles only, no model; by default on seeds 2020-2039 (neither the evaluation's nor the
training drives'), at the 8 m/s deadline (150 ms), fixed 0.32 m's emulated latency on the
hazards (185 ms) and the finest fixed size's (250 ms). The points an oracle needs: 5 for the
merge and the jaywalker, ``--truck-points`` for the truck (docs/hazard_redesign.md says why).

    .venv/bin/python benchmarks/hazard_margin.py   # benchmarks/results/hazard_margin.{json,md}
"""

from __future__ import annotations

import argparse
import json
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from statistics import median

from hazard_reaction import out_file, tuned_scenario
from provenance import git_commit
from tqdm import tqdm

from mural.atomic import atomic_write_json, atomic_write_text
from mural.closedloop.loop import DEFAULT_LOOP, run_closed_loop
from mural.closedloop.methods import Oracle
from mural.closedloop.scenarios import (
    FIRST_SELECTION_SEED,
    HAZARD_SCENARIOS,
    build_scenario,
    scenario_sha256,
)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
MARGIN_M = 0.4  # the ego's travel in one 50 ms sweep at 8 m/s (docs/hazard_redesign.md)
TRUCK_POINTS = 200  # points of the newest sweep an oracle needs of the truck; 5 of the others


def min_points(scenario: str, truck_points: int = TRUCK_POINTS) -> int:
    return truck_points if scenario == "truck" else 5


@dataclass(frozen=True)
class Critical:
    scenario: str
    seed: int
    latency_ms: float
    shift_m: float | None  # None: no crossing inside [lo, hi]
    note: str = ""  # why shift_m is None
    gap_m: float = 0.0  # the seed's own trigger gap; gap_m + shift_m is the critical gap


@dataclass(frozen=True)
class Search:
    lo: float = -6.0
    hi: float = 3.0
    steps: int = 6

    @property
    def resolution(self) -> float:
        return (self.hi - self.lo) / 2**self.steps


# s of sim time per run: every hazard is over by then (they start at 3-5 s and clear the
# ego's lane within 5 s), and the run costs half of the scenario's 30 s limit
TIME_LIMIT = 11.0


def collides(scenario: str, seed: int, latency_ms: float, shift: float,
             truck_points: int = TRUCK_POINTS) -> bool:
    sc = replace(tuned_scenario(scenario, seed, shift), time_limit=TIME_LIMIT)
    oracle = Oracle(latency_ms / 1e3, min_points=min_points(scenario, truck_points))
    return run_closed_loop(sc, oracle, DEFAULT_LOOP)[0].hazard_collision


def bisect_shift(hit: object, search: Search) -> tuple[float | None, str]:
    """The shift where ``hit(shift)`` turns from True (below) to False (above)."""
    lo, hi = search.lo, search.hi
    if hit(hi):  # type: ignore[operator]
        return None, f"collides even at {hi:+g} m"
    if not hit(lo):  # type: ignore[operator]
        return None, f"stops even at {lo:+g} m"
    for _ in range(search.steps):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if hit(mid) else (lo, mid)  # type: ignore[operator]
    return (lo + hi) / 2, ""


def critical(task: tuple[str, int, float], search: Search,
             truck_points: int = TRUCK_POINTS) -> Critical:
    scenario, seed, latency_ms = task
    hit = partial(collides, scenario, seed, latency_ms, truck_points=truck_points)
    shift, note = bisect_shift(hit, search)
    gap = build_scenario(scenario, seed).scripted[0].trigger_gap
    return Critical(scenario, seed, latency_ms, shift, note, gap)


@dataclass(frozen=True)
class Summary:
    scenario: str
    fast_ms: float
    slow_ms: float
    seeds: int
    spread_m: float  # max - min of the fast latency's critical shifts
    median_band_m: float  # median over seeds of slow - fast critical shift
    no_band: int  # seeds whose band is below the search's resolution
    best_slow_collisions: int  # slow collisions at the least shift where fast never collides
    # the same for one trigger gap in every seed (the seeds' jitter of it taken away)
    gap_spread_m: float
    best_slow_collisions_one_gap: int
    censored: int = 0  # cells without a crossing in the search range, read as its bound
    # one gap clear of the fast oracle's largest critical gap by a margin (None: a fast cell
    # collided even at the search's largest shift, so no gap in range is known to be clear)
    fair_gap_m: float | None = None
    slow_collisions_fair_gap: int | None = None


def bounded_shift(c: Critical, search: Search) -> float:
    """A cell's critical shift; one without a crossing reads as the bound it passed ("stops
    even at lo": at most lo; "collides even at hi": at least hi), which keeps the counts
    conservative: a fast oracle read higher, a slow one lower, than it may be."""
    if c.shift_m is not None:
        return c.shift_m
    return search.lo if c.note.startswith("stops") else search.hi


def summarize(cells: list[Critical], scenario: str, fast: float, slow: float,
              search: Search, margin: float = MARGIN_M) -> Summary | None:
    by = {(c.seed, c.latency_ms): c for c in cells if c.scenario == scenario}
    seeds = sorted({s for s, _ in by})
    if not seeds or any((s, ms) not in by for s in seeds for ms in (fast, slow)):
        return None  # a latency not run on every seed
    pairs = [(by[s, fast], by[s, slow]) for s in seeds]
    shifts = [(bounded_shift(f, search), bounded_shift(w, search)) for f, w in pairs]
    gaps = [(f.gap_m + fs, w.gap_m + ws) for (f, w), (fs, ws) in zip(pairs, shifts, strict=True)]
    bands = [w - f for f, w in shifts]
    spread, best = _spread_and_best(shifts)
    censored = sum(c.shift_m is None for pair in pairs for c in pair)
    fair = fair_gap([f for f, _ in pairs], search, margin)
    return Summary(scenario, fast, slow, len(seeds), spread, median(bands),
                   sum(b < search.resolution for b in bands), best, *_spread_and_best(gaps),
                   censored, fair, None if fair is None else sum(w > fair for _, w in gaps))


def fair_gap(fast: list[Critical], search: Search, margin: float) -> float | None:
    """The one trigger gap that keeps the fast oracle clear in every seed by ``margin``: its
    largest critical gap, read at the top of its bisection interval, plus the margin, rounded
    up to 1 cm."""
    if any(c.note.startswith("collides") for c in fast):
        return None
    worst = max(c.gap_m + bounded_shift(c, search) for c in fast) + search.resolution / 2
    return math.ceil(round((worst + margin) * 100, 6)) / 100


def _spread_and_best(pairs: list[tuple[float, float]]) -> tuple[float, int]:
    """The spread of the fast critical values, and how many slow ones lie above the largest
    fast one (where one value for every seed keeps the fast oracle clear)."""
    fast = [f for f, _ in pairs]
    return max(fast) - min(fast), sum(w > max(fast) for _, w in pairs)


def markdown(cells: list[Critical], summaries: list[Summary], search: Search,
             seeds: range, points: dict[str, int], margin: float = MARGIN_M) -> str:
    lat = sorted({c.latency_ms for c in cells})
    lines = [f"Critical trigger shift (m) per seed, oracles (seeds {seeds.start}-{seeds.stop - 1}, "
             f"bisection in [{search.lo:g}, {search.hi:g}] m to {search.resolution:.2f} m): "
             "the oracle collides below it and stops above it.", ""]
    for s in dict.fromkeys(c.scenario for c in cells):
        lines += [f"**{s}** (oracle needs {points[s]} points)", "",
                  "| seed | " + " | ".join(f"{ms:g} ms" for ms in lat) + " |",
                  "|---:|" + "---:|" * len(lat)]
        for seed in seeds:
            row = {c.latency_ms: c for c in cells if c.scenario == s and c.seed == seed}
            lines.append(f"| {seed} | " + " | ".join(
                f"{row[ms].shift_m:+.2f}" if row[ms].shift_m is not None else row[ms].note
                for ms in lat) + " |")
        lines.append("")
    lines += ["Per hazard, the fast latency against each slower one: the spread of the fast "
              "critical shift over the seeds, the median band (slow minus fast critical shift), "
              "the seeds without one, and how many seeds the slow oracle collides in at the "
              "least shift that keeps the fast one clear in all; then the same for one trigger "
              "gap in every seed (the seeds' jitter of it removed), and the one gap that keeps "
              "the fast oracle clear by the margin (its largest critical gap, at the top of its "
              "bisection interval, plus the margin). A cell without a crossing (censored) reads "
              "as the search's bound it passed:", "",
              "| hazard | seeds | spread (m) | median band (m) | no band | slow collisions | "
              "spread, one gap (m) | slow collisions, one gap | censored cells | "
              f"gap with a {margin:g} m margin (m) | slow collisions there |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {m.scenario} ({m.fast_ms:g} vs {m.slow_ms:g} ms) | {m.seeds} | {m.spread_m:.2f} | "
              f"{m.median_band_m:.2f} | {m.no_band} | {m.best_slow_collisions}/{m.seeds} | "
              f"{m.gap_spread_m:.2f} | {m.best_slow_collisions_one_gap}/{m.seeds} | {m.censored} | "
              + ("none in range | |" if m.fair_gap_m is None else
                 f"{m.fair_gap_m:.2f} | {m.slow_collisions_fair_gap}/{m.seeds} |")
              for m in summaries]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default=",".join(HAZARD_SCENARIOS), help="comma-separated hazards")
    ap.add_argument("--latencies-ms", default="150,185,250",
                    help="oracle latencies, the fast one first; each other is summarized "
                    "against it (default 150,185,250)")
    ap.add_argument("--seeds", type=int, default=20, help="N seeds (default 20)")
    ap.add_argument("--first-seed", type=int, default=FIRST_SELECTION_SEED + 20,
                    help="seeds run from here (default 2020: off the evaluation and the training)")
    ap.add_argument("--lo", type=float, default=Search.lo, help="least shift searched, m")
    ap.add_argument("--hi", type=float, default=Search.hi, help="largest shift searched, m")
    ap.add_argument("--steps", type=int, default=Search.steps, help="bisection steps")
    ap.add_argument("--truck-points", type=int, default=TRUCK_POINTS,
                    help=f"points of the truck an oracle needs (default {TRUCK_POINTS}; the "
                    "shipped model first finds it at 300 or more)")
    ap.add_argument("--margin", type=float, default=MARGIN_M,
                    help=f"m the one fair gap keeps the fast oracle clear by (default {MARGIN_M})")
    ap.add_argument("--jobs", type=int, default=2, help="processes")
    ap.add_argument("--out", default=str(RESULTS / "hazard_margin"), help="writes OUT.json, OUT.md")
    ap.add_argument("--resummarize", action="store_true",
                    help="run nothing: summarize OUT.json's cells again (after a change to the "
                    "summary) and rewrite OUT.json and OUT.md")
    args = ap.parse_args()
    try:
        scenarios = args.scenarios.split(",")
        for s in scenarios:
            build_scenario(s, 0)  # a bad name fails before any work
        fast, *slower = (float(v) for v in args.latencies_ms.split(","))
    except ValueError as err:  # ScenarioError, a number that does not parse
        ap.error(f"{err} (--latencies-ms takes numbers, e.g. 150,185,250)")
    if not (args.lo < args.hi and args.steps >= 1 and slower and 0 < fast < min(slower)
            and args.truck_points >= 1):
        ap.error("need --lo < --hi, --steps >= 1, --truck-points >= 1 and at least two "
                 "latencies, the first the smallest")
    out = Path(args.out)
    if args.resummarize:
        return resummarize(out, fast, slower, args.margin)
    search, seeds = Search(args.lo, args.hi, args.steps), range(args.first_seed, args.first_seed + args.seeds)
    tasks = [(s, seed, ms) for s in scenarios for seed in seeds for ms in (fast, *slower)]
    with ProcessPoolExecutor(args.jobs) as pool:
        cells = list(tqdm(pool.map(partial(critical, search=search, truck_points=args.truck_points),
                                   tasks), total=len(tasks), desc="bisections", unit="cell"))
    write(out, {"commit": git_commit(), "search": asdict(search), "margin_m": args.margin,
                "min_points": {s: min_points(s, args.truck_points) for s in scenarios},
                "scenario_sha256": {s: [scenario_sha256(s, i) for i in seeds] for s in scenarios}},
          cells, search, seeds, fast, slower)


def write(out: Path, head: dict, cells: list[Critical], search: Search, seeds: range,
          fast: float, slower: list[float]) -> None:
    scenarios = list(dict.fromkeys(c.scenario for c in cells))
    margin = head.setdefault("margin_m", MARGIN_M)
    summaries = [m for s in scenarios for slow in slower
                 if (m := summarize(cells, s, fast, slow, search, margin))]
    atomic_write_json(out_file(out, ".json"), {
        **head, "resolution_m": search.resolution,
        "cells": [asdict(c) for c in cells], "summaries": [asdict(m) for m in summaries]})
    text = markdown(cells, summaries, search, seeds, head["min_points"], margin)
    atomic_write_text(out_file(out, ".md"), text)
    print(text)


def resummarize(out: Path, fast: float, slower: list[float], margin: float) -> None:
    """Summarize an earlier run's cells again (the bisections are the costly part; what
    they ran on, its commit and scenario digests, stays in the JSON)."""
    d = json.loads(out_file(out, ".json").read_text())
    cells = [Critical(**c) for c in d["cells"]]
    seeds = sorted({c.seed for c in cells})
    head = {k: d[k] for k in ("commit", "search", "min_points", "scenario_sha256")}
    write(out, {**head, "margin_m": margin, "summarized_at": git_commit()}, cells, Search(**d["search"]),
          range(seeds[0], seeds[-1] + 1), fast, slower)


if __name__ == "__main__":
    main()
