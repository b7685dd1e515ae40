"""Judge a closed-loop candidate (a model, profile or loop setting) by the project's protocol.

Every candidate since 2026-12-22 was judged this way, by hand; this is the one command for it.
Each stage is a ``benchmarks/closed_loop.py`` call (MURAL, emulated latency; finished runs are
kept under ``OUT/work``, so a stopped judgement resumes):

1. **selection**: the hazards (truck, merge, jaywalker) on seeds 2010-2029 and dense urban on
   2000-2009, seeds that neither the evaluation nor the training drives use. It passes when
   every dense-urban run completed, their median is within 10% of the shipped setup's and
   the hazards collide fewer times than the shipped setup's; both bars come from the
   shipped setup's committed runs on these seeds (:data:`SHIPPED_ON_SELECTION`).
2. **evaluation**, only after a pass: the hazards on seeds 0-9, and dense urban on seeds 0-9
   for MURAL and the finest fixed size of the same checkpoint and profile. The candidate
   ships when it collides in none of the 30 hazard runs and its dense-urban median is within
   1.15x the finest fixed size's (issue 7's targets).
3. **more hazards**, after a pass too: seeds 10-29, for the candidate's total over all 150
   hazard runs, the number that separates candidates (30 runs alone do not).

Writes ``OUT/{haz,dense,eval_haz,eval_dense,more_haz}.json`` (each stage's ``closed_loop.json``,
the files the report reads) and ``OUT/verdict.json``, and prints the verdict; the runs, the
stages' own reports (tables, pictures) and logs go under ``--work`` (default ``OUT/work``,
which git ignores). Write the rule down before the first run: the bars
here are fixed, so a candidate cannot be judged by bars chosen after seeing it.

    .venv/bin/python benchmarks/closed_loop_candidate.py --checkpoint runs/RUN/synth8.safetensors \\
        --latency benchmarks/results/stage_mix_recal/profile_b_eight_slots.json --force-latency \\
        --vel-sigma 2.567545307631307 --out benchmarks/results/RUN_selection [-- --score-noise]

About 40 minutes on the two cores here with ``--jobs 2`` (60 + 30 + 60 hazard runs of 10-25 s
each, 30 dense-urban runs of about 40 s; the selection stage alone took 15 minutes on
2026-12-25, on the second hazard redesign).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

from mural.atomic import atomic_write_bytes, atomic_write_json
from mural.closedloop.runner import RECORD_VERSION
from mural.closedloop.scenarios import FIRST_SELECTION_SEED

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shipped_setup import VEL_SIGMA  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
HAZARDS = "truck,merge,jaywalker"
# The shipped setup's own selection runs, made again on the corrected loop (RECORD_VERSION 6)
# and the second hazard redesign (docs/hazard_redesign.md). Before: drive5hl_eight_selection/
# (drive5hl's judgement, on the old loop), and association_selection/base_* (the previous model).
SHIPPED_ON_SELECTION = ("shipped_selection/haz", "shipped_selection/dense")
DENSE_MARGIN = 1.10  # the selection's dense-urban bar over the shipped setup's median
SHIP_RATIO = 1.15  # issue 7: MURAL's dense-urban median over the finest fixed size's


@dataclass(frozen=True)
class Stage:
    """One closed_loop.py call: its file name in OUT, methods, scenarios and seeds."""

    name: str
    methods: str
    scenarios: str
    first_seed: int
    seeds: int

    def chunks(self, parts: int) -> list[tuple[int, int]]:
        """(first seed, seeds) of up to ``parts`` runs that share the work and split the seeds."""
        parts = max(1, min(parts, self.seeds))
        size, extra = divmod(self.seeds, parts)
        out, first = [], self.first_seed
        for i in range(parts):
            n = size + (i < extra)
            out.append((first, n))
            first += n
        return out


def stages(finest: str) -> dict[str, list[Stage]]:
    return {
        # seeds that neither training (FIRST_TRAINING_SEED on) nor the evaluation use
        "selection": [Stage("haz", "mural", HAZARDS, FIRST_SELECTION_SEED + 10, 20),
                      Stage("dense", "mural", "dense_urban", FIRST_SELECTION_SEED, 10)],
        "evaluation": [Stage("eval_haz", "mural", HAZARDS, 0, 10),
                       Stage("eval_dense", f"mural,fixed:{finest}", "dense_urban", 0, 10)],
        "more": [Stage("more_haz", "mural", HAZARDS, 10, 20)],
    }


class StageError(RuntimeError):
    """A closed_loop.py call that failed (the message names its log)."""


class StaleBarsError(RuntimeError):
    """The committed runs the bars come from were made on an older closed loop."""


@dataclass(frozen=True)
class Rule:
    dense_median_s: float  # selection: every dense run completed with at most this median
    hazard_collisions: int  # selection: fewer collisions than this over its 60 runs
    ship_ratio: float = SHIP_RATIO


def shipped_rule(results: Path = RESULTS) -> Rule:
    """The selection bars from the shipped setup's committed runs on the selection seeds;
    runs of an older loop (``RECORD_VERSION``) set no bar for a candidate run on this one."""
    haz, dense = (json.loads((results / f"{name}.json").read_text())
                  for name in SHIPPED_ON_SELECTION)
    for name, run in zip(SHIPPED_ON_SELECTION, (haz, dense), strict=True):
        if run.get("record_version") != RECORD_VERSION:
            raise StaleBarsError(
                f"the shipped setup's selection runs, benchmarks/results/{name}.json, were "
                f"made on an older closed loop (record version {run.get('record_version', '5 or older')}, "
                f"now {RECORD_VERSION}): run them again on this one (closed_loop.py with the "
                f"shipped setup, --methods mural --scenarios {','.join(run['scenarios'])} "
                f"--first-seed {run['first_seed']} --seeds {run['seeds']}) before judging a "
                "candidate against them")
    return Rule(DENSE_MARGIN * dense["methods"]["mural"]["dense"]["median_time_s"],
                int(haz["methods"]["mural"]["hazard"]["collisions"]))


def _mural(run: dict, kind: str) -> dict:
    return run["methods"]["mural"][kind]


def selection_passes(rule: Rule, haz: dict, dense: dict) -> bool:
    d = _mural(dense, "dense")
    return (d["completed"] == d["runs"] and d["median_time_s"] <= rule.dense_median_s
            and _mural(haz, "hazard")["collisions"] < rule.hazard_collisions)


def ships(rule: Rule, eval_haz: dict, eval_dense: dict) -> bool:
    ratio = eval_dense["checks"].get("mural_over_finest_median_time")
    return (_mural(eval_haz, "hazard")["collisions"] == 0 and ratio is not None
            and ratio <= rule.ship_ratio)


def _hazard_line(run: dict) -> str:
    h = _mural(run, "hazard")
    per = ", ".join(f"{s} {c['collisions']}/{c['runs']}"
                    for s, c in sorted(h.get("per_scenario", {}).items()))
    return f"{h['collisions']}/{h['runs']}" + (f" ({per})" if per else "")


def verdict(rule: Rule, got: dict[str, dict]) -> dict:
    """What the stages run so far say, by ``rule``."""
    out: dict = {"rule": asdict(rule)}
    if "haz" in got and "dense" in got:
        d = _mural(got["dense"], "dense")
        out["selection"] = {"hazards": _hazard_line(got["haz"]),
                            "dense": f"{d['completed']}/{d['runs']} completed, median "
                                     f"{d['median_time_s']:.2f} s",
                            "passed": selection_passes(rule, got["haz"], got["dense"])}
    if "eval_haz" in got and "eval_dense" in got:
        ratio = got["eval_dense"]["checks"].get("mural_over_finest_median_time")
        out["evaluation"] = {"hazards": _hazard_line(got["eval_haz"]),
                             "dense_ratio": ratio,
                             "ships": ships(rule, got["eval_haz"], got["eval_dense"])}
    hazard_runs = [got[k] for k in ("haz", "eval_haz", "more_haz") if k in got]
    if len(hazard_runs) == 3:
        hs = [_mural(r, "hazard") for r in hazard_runs]
        out["total"] = f"{sum(h['collisions'] for h in hs)}/{sum(h['runs'] for h in hs)}"
    return out


def _call(stage: Stage, first: int, seeds: int, work: Path, common: Sequence[str],
          report: bool) -> None:
    cmd = [sys.executable, str(ROOT / "benchmarks" / "closed_loop.py"), *common,
           "--methods", stage.methods, "--scenarios", stage.scenarios,
           "--first-seed", str(first), "--seeds", str(seeds),
           "--work", str(work / "runs" / stage.name),
           "--out", str(work / "reports" / (stage.name if report else f".{stage.name}_{first}"))]
    with (work / "logs" / f"{stage.name}_{first}_{seeds}.log").open("w") as log:
        # one torch thread each: the processes run side by side and do not fight over cores
        code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                               env=os.environ | {"OMP_NUM_THREADS": "1"})
    if code:
        raise StageError(f"closed_loop.py for {stage.name} seeds {first}-{first + seeds - 1} "
                           f"exited with status {code}; its log: {log.name}")


def run_step(step: list[Stage], out: Path, work: Path, common: Sequence[str],
             jobs: int) -> dict[str, dict]:
    """Every stage of a step, its seeds split over ``jobs`` processes; then each stage's own
    report over all its seeds (its runs are all there by then: only the tables are written)."""
    calls = [(s, first, n) for s in step for first, n in s.chunks(jobs)]
    with ThreadPoolExecutor(jobs) as pool:
        for f in [pool.submit(_call, s, first, n, work, common, False) for s, first, n in calls]:
            f.result()
    got = {}
    for s in step:
        _call(s, s.first_seed, s.seeds, work, common, True)
        text = (work / "reports" / s.name / "closed_loop.json").read_bytes()
        atomic_write_bytes(out / f"{s.name}.json", text)
        got[s.name] = json.loads(text)
    for tmp in (work / "reports").glob(".*"):
        shutil.rmtree(tmp, ignore_errors=True)
    return got


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="the candidate's .safetensors")
    ap.add_argument("--latency", required=True, help="its latency profile")
    ap.add_argument("--force-latency", action="store_true",
                    help="the profile was measured on other weights of the same model")
    ap.add_argument("--vel-sigma", default=repr(VEL_SIGMA),
                    help="the tracker's velocity noise, m/s (default: the shipped model's "
                    "measured 2.57, so that a candidate is judged by its detector alone)")
    ap.add_argument("--finest", default="0.25", help="the fixed size of the evaluation's dense "
                    "urban (default 0.25)")
    ap.add_argument("--jobs", type=int, default=2, help="closed-loop processes at once, one "
                    "torch thread each (default 2)")
    ap.add_argument("--out", required=True, help="results folder (e.g. benchmarks/results/X)")
    ap.add_argument("--work", default=None, help="runs, stage reports and logs (default OUT/work)")
    ap.add_argument("loop_args", nargs=argparse.REMAINDER,
                    help="after --: more closed_loop.py options for every stage (a setting)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.jobs < 1:
        raise SystemExit(f"--jobs must be at least 1, got {args.jobs}")
    extra = [a for a in args.loop_args if a != "--"]
    common = ["--checkpoint", args.checkpoint, "--latency", args.latency,
              "--vel-sigma", args.vel_sigma, *(["--force-latency"] if args.force_latency else []),
              *extra]
    out = Path(args.out)
    work = Path(args.work) if args.work else out / "work"
    for folder in (out, work / "logs"):
        folder.mkdir(parents=True, exist_ok=True)
    try:
        rule = shipped_rule()
    except StaleBarsError as err:
        print(f"closed_loop_candidate: error: {err}", file=sys.stderr)
        return 2
    plan, got = stages(args.finest), {}
    try:
        got |= run_step(plan["selection"], out, work, common, args.jobs)
        result = verdict(rule, got)
        if result["selection"]["passed"]:
            got |= run_step(plan["evaluation"] + plan["more"], out, work, common, args.jobs)
            result = verdict(rule, got)
    except StageError as err:
        print(f"closed_loop_candidate: error: {err}", file=sys.stderr)
        return 2
    atomic_write_json(out / "verdict.json", result)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
