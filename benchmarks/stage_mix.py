"""What the closed loop's emulated device spends per stage, at every resolution.

The closed loop scales one latency profile (a `mural calibrate` of its model) by one factor,
so that the finest resolution takes ``--finest-latency-ms`` on the reference keyframe without
the dense crop (as the fixed baselines run), as the paper emulated an Orin. One factor keeps
the calibrating device's stage mix: where PFE and post do not shrink with the grid (a CPU),
the coarsest resolution costs a large share of the finest, and the deadline at 8 m/s (150
ms) admits only coarse ones. This script prints that mix: for each scenario's start keyframe
(seed 0, the ego standing; by default dense urban's, on which the factor is set, and
merge's), the scheduler's prediction per stage at every resolution of the checkpoint (the
dense stage cropped as the runtime crops it), each total as a share of the finest, and PFE +
post as a share of each total. Run it on a profile calibrated on a GPU (`mural calibrate --device cuda`,
`benchmarks/gpu_check.py`) to see whether a GPU's mix spreads the sizes as the paper's did
(its closed loop: coarsest fixed PillarNet 99.9 ms against the finest's 247.8 ms on average,
0.40; a per-run average there, a per-keyframe prediction here).

    .venv/bin/python benchmarks/stage_mix.py --checkpoint reference/mural_pp_drive.safetensors \\
        --latency benchmarks/results/closed_loop_latency_profile.json

writes ``benchmarks/results/stage_mix.json`` (``--out``; the committed one is of the model
shipped before drive5hl, ``git show 69a68e1:reference/mural_pp_drive.safetensors``; the
default profile now is the closed loop's eight-size one, which needs ``--force-latency``).

Until such a calibration exists, ``--stage-factors`` writes a what-if device down: the
profile with each named stage's times multiplied (``pfe=0.25,post=0.25``: voxelization, PFN
and NMS at a quarter of their share here, the rest unchanged), saved to ``--profile-out`` for
``benchmarks/closed_loop.py --latency`` and printed the same way. It is an assumption, not a
measurement: the closed loop rescales it so that the finest size still takes 250 ms.

    .venv/bin/python benchmarks/stage_mix.py --stage-factors pfe=0.25,post=0.25 \
        --profile-out benchmarks/results/stage_mix_whatif/profile_pfe_post_0.25.json \
        --out benchmarks/results/stage_mix_whatif/stage_mix_pfe_post_0.25.json
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mural.atomic import atomic_write_json
from mural.eval.deadline import machine_info
from mural.types import STAGES, StageTimes

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import git_commit, repo_path  # noqa: E402
from shipped_setup import PROFILE  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
SCENARIOS = ("dense_urban", "merge")  # the device factor's keyframe, and the cut-in's
PAPER_COARSEST_OVER_FINEST = 99.9 / 247.8  # its closed loop's average latencies


@dataclass(frozen=True)
class StageRow:
    scenario: str
    resolution: str
    synthesized: bool
    points: int
    pfe_ms: float
    sparse_ms: float
    dense_ms: float
    post_ms: float
    total_ms: float
    over_finest: float  # this total / the finest resolution's on the same keyframe
    pfe_post_share: float  # (pfe + post) / total


def stage_rows(detector: Any, scenario: str, cloud: Any) -> list[StageRow]:
    """The scheduler's per-stage prediction for ``cloud`` at each of ``detector``'s
    resolutions, finest first."""
    from mural.anytime.runtime import prepare_cloud

    prep = prepare_cloud(cloud, detector.model.config.point_range)
    if prep.cloud is None:
        raise SystemExit(f"{scenario}: the start keyframe has no points in range ({prep.reason})")
    preds = [(r, detector.scheduler.predictor.predict(prep.cloud, r))
             for r in detector.resolutions]
    finest = preds[0][1].total
    return [StageRow(scenario, r.name, r.synthesized, prep.cloud.points.shape[0], 1e3 * p.pfe,
                     1e3 * p.sparse, 1e3 * p.dense, 1e3 * p.post, 1e3 * p.total,
                     p.total / finest, (p.pfe + p.post) / p.total)
            for r, p in preds]


def table(rows: list[StageRow]) -> str:
    lines = ["| scenario | size | pfe | sparse | dense | post | total (ms) | / finest | pfe+post |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        mark = " (synth.)" if r.synthesized else ""
        lines.append(f"| {r.scenario} | {r.resolution}{mark} | {r.pfe_ms:.1f} | {r.sparse_ms:.1f} "
                     f"| {r.dense_ms:.1f} | {r.post_ms:.1f} | {r.total_ms:.1f} "
                     f"| {r.over_finest:.2f} | {r.pfe_post_share:.0%} |")
    return "\n".join(lines)


def parse_stage_factors(spec: str) -> StageTimes:
    """``pfe=0.25,post=0.25`` as per-stage ratios (an unnamed stage: 1)."""
    factors = dict.fromkeys(STAGES, 1.0)
    for part in (x for x in spec.split(",") if x):
        name, _, value = part.partition("=")
        if name not in factors:
            raise argparse.ArgumentTypeError(f"unknown stage {name!r}: use {', '.join(STAGES)}")
        try:
            factors[name] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{part!r}: expected STAGE=RATIO") from None
        if not factors[name] > 0:
            raise argparse.ArgumentTypeError(f"{part!r}: a stage's ratio must be positive")
    return StageTimes(**factors)


def write_what_if(latency_path: Path, factors: StageTimes, out: Path) -> Path:
    """The profile at ``latency_path`` with its stages scaled by ``factors``, saved to ``out``."""
    from mural.anytime.latency import load_latency, save_latency
    from mural.anytime.runtime import scale_stages

    latency = load_latency(latency_path)
    named = ", ".join(f"{s} x{getattr(factors, s):g}" for s in STAGES if getattr(factors, s) != 1)
    return save_latency(out, scale_stages(latency, factors, f"{latency.device}; what-if: {named}"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=ROOT / "reference" / "mural_pp_drive.safetensors")
    p.add_argument("--latency", type=Path,
                   default=PROFILE,
                   help="latency profile of the checkpoint's architecture (`mural calibrate`)")
    p.add_argument("--force-latency", action="store_true",
                   help="accept a profile measured on other weights of the same model")
    p.add_argument("--finest-latency-ms", type=float, default=250.0,
                   help="the closed loop's emulated device: the finest size takes this long on "
                   "the reference keyframe (default 250; 0: the profile's own times)")
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--stage-factors", type=parse_stage_factors, default=None,
                   help="a what-if device: STAGE=RATIO,... multiplies those stages' times "
                   "(stages: pfe, sparse, dense, post); needs --profile-out")
    p.add_argument("--profile-out", type=Path, default=None,
                   help="where --stage-factors writes the what-if profile")
    p.add_argument("--out", type=Path, default=RESULTS / "stage_mix.json")
    args = p.parse_args(argv)
    if (args.stage_factors is None) != (args.profile_out is None):
        p.error("--stage-factors and --profile-out go together")

    from mural.anytime.latency import LatencyFileError
    from mural.anytime.runtime import AnytimeDetector, RuntimeOptions
    from mural.closedloop.runner import load_sim_setup, reference_cloud
    from mural.models.checkpoint import CheckpointError

    try:  # the closed loop's own setup: the same factor from the same keyframe
        profile = args.latency if args.stage_factors is None else write_what_if(
            args.latency, args.stage_factors, args.profile_out)
        setup = load_sim_setup(args.checkpoint, profile, "emulated",
                               finest_ms=args.finest_latency_ms or None,
                               force_latency=args.force_latency)
    except (OSError, CheckpointError, LatencyFileError) as err:
        sys.exit(f"stage_mix: error: {err}")
    latency, factor = setup.latency, setup.device_factor
    detector = AnytimeDetector(setup.model, latency, RuntimeOptions(
        timing="emulated", forecasting=False, emulate_device_factor=factor))
    rows = [row for name in args.scenarios.split(",")
            for row in stage_rows(detector, name, reference_cloud(name))]
    print(f"profile {profile} ({latency.device}), device factor {factor:.3f}")
    print(table(rows))
    coarsest = [r.over_finest for r in rows if r.resolution == rows[-1].resolution]
    print(f"coarsest / finest: {min(coarsest):.2f}-{max(coarsest):.2f} "
          f"(the paper's closed loop: {PAPER_COARSEST_OVER_FINEST:.2f})")
    atomic_write_json(args.out, {
        "benchmark": "stage_mix", "commit": git_commit(), "machine": machine_info(),
        "checkpoint": repo_path(args.checkpoint), "latency": repo_path(profile),
        "what_if_of": None if args.stage_factors is None else repo_path(args.latency),
        "stage_factors": None if args.stage_factors is None else asdict(args.stage_factors),
        "latency_device": latency.device, "device_factor": factor,
        "finest_latency_ms": args.finest_latency_ms,
        "paper_coarsest_over_finest": PAPER_COARSEST_OVER_FINEST,
        "rows": [asdict(r) for r in rows]})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
