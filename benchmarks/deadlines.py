"""Open-loop accuracy under deadlines: MURAL against fixed-resolution models and VALO, and the
paper's ablation (SS, DS, DS-APS, DS-APS-DCO, DS-APS-DCO-FRC), on a simulated val drive.

Every model is calibrated first on train-recipe frames (never the val drive), on this
machine, cached beside the results (``--out``/latency/); then each method runs the open-loop
protocol of :mod:`mural.eval.deadline` at every deadline, in measured timing (or, with
``--timing emulated``, with each frame's time drawn from the latency files). The
methods run interleaved frame by frame, so that in measured timing they all see the same
machine load (run one after another, minutes apart, they would not); each deadline's points
are written as soon as it finishes (``--out``/points/) and skipped on a rerun, so a stop
loses at most one deadline. Writes ``OUT.json`` (default
``benchmarks/results/deadlines_pp.json``) and the figures and tables of
:func:`mural.eval.plots.write_outputs` in ``OUT/``.

Measured timing is this machine's clock: run it on an otherwise idle machine, or the
latencies (and so the misses) include whatever else ran. The synth models take far longer on
a 2-core CPU than the paper's on a Jetson, so by default (``--deadlines auto``) the sweep is
placed on this machine's own scale: five deadlines from just over the 95th percentile of the
end-to-end time on val frames of the MURAL runtime held at its coarsest resolution (a
synthesized one) to just over the median of its finest trained one's
(:func:`auto_deadlines_ms`), and the frame period is the largest deadline (at least the
250 ms default) so that no deadline exceeds it. The deadlines are kept in ``OUT/auto_deadlines.json`` per set of weights.

    python benchmarks/deadlines.py --mural reference/mural_pp_synth.safetensors \\
        --fixed runs/pp_0.250/model.safetensors runs/pp_0.320/model.safetensors
    python benchmarks/deadlines.py --mural reference/pillarnet_synth.safetensors \\
        --fixed runs/pn_0.250/model.safetensors runs/pn_0.320/model.safetensors \\
        runs/pn_0.500/model.safetensors --out benchmarks/results/deadlines_pn --threads 1
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from host_drift import DEFAULT_TOLERANCE, HostDrift, ProbeBlock, probe
from provenance import git_commit
from torch import nn

from mural.anytime.calibrate import calibrate, samples_path
from mural.anytime.latency import LatencyModel, model_resolutions
from mural.anytime.runtime import AnytimeDetector, RuntimeOptions
from mural.anytime.scheduler import sort_finest_first
from mural.atomic import atomic_write_json
from mural.baselines.fixed import fixed_detector
from mural.data.sim import recipe_frames
from mural.eval.deadline import (
    DEFAULT_PERIOD,
    build_methods,
    check_deadlines,
    empty_result,
    model_max_dist,
    parse_deadlines_ms,
    reference_map,
    results_document,
    run_deadline_benchmarks,
    spread_ms,
    warm_up,
)
from mural.eval.plots import write_outputs
from mural.eval.trace import TraceWriter
from mural.models.checkpoint import build_from_checkpoint, sha256_file
from mural.types import Frame

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
# "mural" is the full runtime, i.e. the ablation's last row: not run twice.
METHODS = ("mural", "valo", "SS", "DS", "DS-APS", "DS-APS-DCO")


def _latency_path(checkpoint: Path, folder: Path) -> Path:
    # keyed by the weights' hash: a retrained model is recalibrated, not mixed up
    return folder / f"{sha256_file(checkpoint.with_suffix('.safetensors'))[:12]}.json"


def calibrated_latency(model: nn.Module, checkpoint: Path, frames: list[Frame], samples: int,
                       folder: Path, passes: int) -> LatencyModel:
    """The model's latency file in ``folder`` (keyed by its weights), calibrated on ``frames``
    where missing or unfinished."""
    return calibrate(model, None, frames, samples, _latency_path(checkpoint, folder),
                     resume=True, plots=False, passes=passes)


def _samples_size(latency_file: Path) -> int | None:
    """Bytes of the calibration's samples file (None: none), to tell whether a call timed."""
    path = samples_path(latency_file)
    return path.stat().st_size if path.exists() else None


def _calibration_probe(probe_block: Callable[[str], ProbeBlock], path: Path,
                       calibrated_now: bool) -> ProbeBlock | None:
    """The host probe of the time the MURAL model was calibrated, kept beside its latency
    file: taken now if it was calibrated now, else read back (None: calibrated before the
    probe existed)."""
    if calibrated_now:
        block = probe_block("after calibration")
        atomic_write_json(path, asdict(block))
        return block
    return ProbeBlock(**json.loads(path.read_text())) if path.exists() else None


def sweep(methods: list, frames: list[Frame], deadlines: list[float], period: float,
          max_dist: float, folder: Path, checkpoints: dict[str, str],
          calibrated: list[str], probe_block: Callable[[str], ProbeBlock] | None = None,
          ) -> tuple[list[dict], list[ProbeBlock]]:
    """Every method at every deadline, interleaved frame by frame so that all of them see the
    same machine load; each deadline's points are saved as it finishes and skipped on a
    rerun with the same methods, options, weights (``checkpoints``: path -> sha256) and
    latency files (``calibrated``: their creation times); the per-frame traces of every
    method go to ``traces/`` beside ``folder``. With ``probe_block`` (measured timing) the
    host probe runs before and after each deadline and is kept with its points; returned
    are the results and every kept deadline's probe blocks."""
    names = [m.name for m in methods]
    path = {d: folder / f"{1e3 * d:.0f}ms.json" for d in deadlines}
    options = {m.name: empty_result(m, period).options for m in methods}
    same = {"methods": names, "checkpoints": checkpoints, "options": options,
            "calibrated": calibrated}

    before: list[ProbeBlock] = []

    def save(d: float, points: list) -> None:
        blocks = [*before, probe_block(f"after {1e3 * d:.0f} ms")] if probe_block else []
        atomic_write_json(path[d], {**same, "points": [p.to_dict() for p in points],
                                    "host_probe": [asdict(b) for b in blocks]})
        print(f"{1e3 * d:.0f} ms done", flush=True)

    def saved(d: float) -> bool:
        return path[d].exists() and _kept_matches(json.loads(path[d].read_text()), same)

    for d in [d for d in deadlines if not saved(d)]:
        before[:] = [probe_block(f"before {1e3 * d:.0f} ms")] if probe_block else []
        # the per-frame trace says which stage ran over on a miss (traces/ is not committed)
        with TraceWriter(folder.parent / "traces" / f"{1e3 * d:.0f}ms.jsonl") as trace:
            run_deadline_benchmarks(methods, frames, [d], period, max_dist=max_dist,
                                    trace=trace, on_deadline=save)
    kept = {d: json.loads(path[d].read_text()) for d in deadlines}
    out = []
    for i, m in enumerate(methods):
        head = empty_result(m, period).to_dict()
        head["points"] = [kept[d]["points"][i] for d in deadlines]
        out.append(head)
    return out, [ProbeBlock(**b) for d in deadlines for b in kept[d].get("host_probe", [])]


def _kept_matches(kept: dict, same: dict) -> bool:
    """Whether a kept file was made with ``same``'s settings. Checkpoints ({path: sha256})
    match by their hashes alone: the same weights under another spelling of their path (the
    default --mural is absolute, the documented command relative) are the same sweep."""
    for key, value in same.items():
        if key == "checkpoints":
            if sorted(kept.get(key, {}).values()) != sorted(value.values()):
                return False
        elif kept.get(key) != value:
            return False
    return True


# what auto_deadlines_ms times; kept deadlines placed another way are measured again
AUTO_TIMED = ("runtime at one resolution, interleaved with the other models, after warm-up; "
              "from 1.1 x p95 of the coarsest")


def auto_deadlines_ms(model: nn.Module, frames: list[Frame], others: list[nn.Module],
                      count: int = 5) -> list[float]:
    """``count`` deadlines (ms, rounded to 10) from 1.1 x the 95th percentile of the
    end-to-end time on ``frames`` of the model's coarsest resolution (synthesized ones
    included) to 1.15 x the median of its finest trained one's, over which the fixed models
    go from missing to fitting. Below the first, even the coarsest resolution misses often,
    and every method only measures that floor (1.2 x its median, as first placed, left
    10-15 % of the frames over it here).

    Each is timed as the sweep will run it: in the runtime (cloud validation and forecasting
    add 10-18 ms to the bare PointPillars model here), with each of ``others`` run on the
    frame just before (in the sweep the methods take turns, and the model that ran last has
    the caches; alone, the coarsest PointPillars resolution took about 67 ms a frame, in the
    sweep about 80, 2026-12-15)."""
    coarsest = sort_finest_first(list(model.resolutions))[-1]  # type: ignore[attr-defined]
    finest = sort_finest_first([r for r in model.resolutions  # type: ignore[attr-defined]
                                if not r.synthesized])[0]
    rivals = [fixed_detector(m) for m in others]  # as the sweep runs them
    fine, coarse = (_runtime_latencies(AnytimeDetector(model, None, resolutions=[res]),
                                       frames, rivals) for res in (finest, coarsest))
    lo, hi = 1.1 * float(np.percentile(coarse, 95)), 1.15 * statistics.median(fine)
    return spread_ms(lo, hi, count)


def _runtime_latencies(runtime: AnytimeDetector, frames: list[Frame],
                       others: list[AnytimeDetector]) -> list[float]:
    def run(r: AnytimeDetector, f: Frame) -> float:
        return r.detect(f.cloud, 10.0, now=f.timestamp, ego_pose=f.ego_pose).latency

    warm_up([runtime, *others], frames[:3], 10.0)
    runtime.reset(seed=0)
    times = []
    for f in frames:
        for other in others:
            run(other, f)
        times.append(run(runtime, f))
    return times


def _auto_deadlines_kept(model: nn.Module, others: list[nn.Module], frames: list[Frame],
                         path: Path, checkpoints: dict[str, str]) -> list[float]:
    """:func:`auto_deadlines_ms`, measured once per set of weights and kept in ``path``: a
    rerun after a stop must resume the same sweep, not one placed by a new, noisy timing."""
    same = {"checkpoints": checkpoints, "timed": AUTO_TIMED}
    if path.exists():
        kept = json.loads(path.read_text())
        if _kept_matches(kept, same):
            return [float(d) for d in kept["deadlines_ms"]]
    deadlines = auto_deadlines_ms(model, frames, others)
    atomic_write_json(path, {**same, "deadlines_ms": deadlines})
    return deadlines


def late_frames(trace: Path, method: str = "mural") -> dict:
    """What ran over on ``method``'s late frames in one deadline's trace: how many, how many
    ran the coarsest resolution because nothing fit, and per stage the median of measured -
    predicted ms over them (host slow-downs show as every stage over; a bad fit as one)."""
    rows = [json.loads(line) for line in trace.read_text().splitlines() if line.strip()]
    late = [r for r in rows if r["method"] == method and not r["met"] and r["predicted"]]
    over = {st: [r["measured"][f"{st}_ms"] - r["predicted"][f"{st}_ms"] for r in late]
            for st in ("pfe", "sparse", "dense", "post")}
    return {"late": len(late), "nothing_fit": sum("nothing fit" in r["reason"] for r in late),
            "median_over_ms": {st: statistics.median(v) if v else None for st, v in over.items()},
            "median_late_by_ms": statistics.median([r["latency_ms"] - r["deadline_ms"]
                                                    for r in late]) if late else None}


def _fixed_label(model: nn.Module) -> str:
    (res,) = [r for r in model.resolutions if not r.synthesized]  # type: ignore[attr-defined]
    return f"fixed-{res.name}"


def _checked_deadlines(spec: str | list[float]) -> tuple[list[float], float]:
    """The sweep's deadlines (s, checked) and its frame period: the default, or the longest
    deadline where that is longer."""
    deadlines = parse_deadlines_ms(spec)
    period = max(DEFAULT_PERIOD, max(deadlines))
    return check_deadlines(deadlines, period), period


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mural", type=Path, default=REPO / "reference" / "mural_pp_synth.safetensors",
                   help="the multi-resolution checkpoint (trained + synthesized slots)")
    p.add_argument("--fixed", type=Path, nargs="*", default=None,
                   help="separately trained single-resolution checkpoints (default: "
                   "runs/pp_0.250, pp_0.320, pp_0.500 where they exist; with none, the MURAL "
                   "checkpoint held at each trained slot)")
    p.add_argument("--deadlines", default="auto",
                   help="ms: start:stop:step (inclusive), a comma-separated list, or auto "
                   "(see above)")
    p.add_argument("--scenes", type=int, default=10,
                   help="val scenes (default 10: 100 keyframes, so that a 1%% miss rate is "
                   "one frame)")
    p.add_argument("--frames", type=int, default=10, help="keyframes per val scene")
    p.add_argument("--calib-scenes", type=int, default=2)
    p.add_argument("--calib-samples", type=int, default=40,
                   help="calibration samples per resolution (default 40; the p99s of so few "
                   "are close to their maximum, so on a noisy host use more)")
    p.add_argument("--calib-passes", type=int, default=2,
                   help="calibration passes (default 2, see mural calibrate --passes)")
    p.add_argument("--out", type=Path, default=RESULTS / "deadlines_pp",
                   help="folder for per-method results, latency files, figures and tables")
    p.add_argument("--methods", nargs="+", default=list(METHODS),
                   help=f"besides the fixed models (default: {' '.join(METHODS)})")
    p.add_argument("--timing", choices=("measured", "emulated"), default="measured",
                   help="measured: this machine's clock (default); emulated: each frame's time "
                   "drawn from the latency files with noise, deterministic and blind to the "
                   "host's load (the models still run for their detections)")
    p.add_argument("--latency-dir", type=Path, default=None,
                   help="where the latency files are cached (default OUT/latency); an emulated "
                   "sweep can reuse a measured sweep's, e.g. benchmarks/results/deadlines_pn/latency")
    p.add_argument("--device", default="cpu",
                   help="cpu or cuda (default cpu; benchmarks/gpu_check.py runs it on a GPU)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads (default: torch's own; on a machine shared with another "
                   "job, 1, or the job and the benchmark slow each other down many times over)")
    p.add_argument("--max-drift", type=float, default=DEFAULT_TOLERANCE,
                   help="measured timing: the largest change of the host probe's block median "
                   "(calibration, before and after each deadline) that still counts as one "
                   f"host (default {DEFAULT_TOLERANCE}); beyond it the exit status is 3")
    return p


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    if args.deadlines != "auto":
        try:  # before minutes of calibration, not after
            _checked_deadlines(args.deadlines)
        except ValueError as err:
            p.error(f"--deadlines: {err}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    fixed = args.fixed if args.fixed is not None else [
        c for s in ("0.250", "0.320", "0.500")
        if (c := REPO / "runs" / f"pp_{s}" / "model.safetensors").exists()
    ]
    model = build_from_checkpoint(args.mural, args.device)
    val = recipe_frames("val", args.scenes, args.frames)
    calib = recipe_frames("train", args.calib_scenes, args.frames)
    latency_dir = args.latency_dir or args.out / "latency"
    mural_latency = _latency_path(args.mural, latency_dir)
    before = _samples_size(mural_latency)
    latency = calibrated_latency(model, args.mural, calib, args.calib_samples, latency_dir,
                       args.calib_passes)
    calibrated_now = _samples_size(mural_latency) != before  # timed now, not reused or refitted
    probe_res = min(model_resolutions(model), key=lambda r: r.pillar_size)
    host = HostDrift(probe_res.name, args.max_drift)
    probe_block = (None if args.timing == "emulated" else
                   lambda label: probe(model, val[0].cloud, probe_res, label))
    calib_block = (_calibration_probe(probe_block, mural_latency.with_suffix(".host_probe.json"),
                                      calibrated_now) if probe_block else None)
    fixed_models = []
    for ck in fixed:
        m = build_from_checkpoint(ck, args.device)
        lat = calibrated_latency(m, ck, calib, args.calib_samples, latency_dir, args.calib_passes)
        fixed_models.append((_fixed_label(m), m, lat))
    shas = {str(c): sha256_file(Path(c)) for c in [args.mural, *fixed]}
    spec = (_auto_deadlines_kept(model, [m for _, m, _ in fixed_models], val[: 2 * args.frames],
                                 args.out / "auto_deadlines.json", shas)
            if args.deadlines == "auto" else args.deadlines)
    ds, period = _checked_deadlines(spec)
    print("deadlines (ms):", [round(1e3 * d) for d in ds], f"period {1e3 * period:.0f} ms")
    # Without separately trained checkpoints, "fixed" is the MURAL model held at each trained
    # slot: the same network at the same size, so the same time, and more accurate than a
    # separate model at 0.25 and 0.32 m here (docs/RESULTS.md), a harder rival, not an easier one.
    names = [*args.methods, "fixed"]
    methods = build_methods(model, latency, names, args.timing, fixed_models=fixed_models)
    done, swept = sweep(methods, val, ds, period, model_max_dist(model), args.out / "points",
                        shas, [latency.created, *(lat.created for _, _, lat in fixed_models)],
                        probe_block)
    host.blocks = [b for b in (calib_block, *swept) if b is not None]
    finest = fixed_models[0][1] if fixed_models else model
    results = results_document(
        done, ds, val, args.timing, period, reference_map(finest, val, model_max_dist(model)),
        arch=model.config.arch, commit=git_commit(), mural_checkpoint=str(args.mural),
        fixed_checkpoints=[str(c) for c in fixed],
        fixed_source="separately trained checkpoints" if fixed else
        "the MURAL checkpoint held at each trained slot (no separate checkpoints given)",
        # paths get new weights when a model is re-shipped; the hashes say which were measured
        checkpoint_sha256=shas,
        calibration={"scenes": args.calib_scenes, "samples": args.calib_samples,
                     "passes": args.calib_passes, "recipe": "train"},
        time_margin=RuntimeOptions().time_margin,
        mural_late_frames={f"{1e3 * d:.0f}": late_frames(t) for d in ds
                           if (t := args.out / "traces" / f"{1e3 * d:.0f}ms.jsonl").exists()},
        host_drift=host.to_json() if probe_block else None,
    )
    atomic_write_json(args.out.with_suffix(".json"), results)
    for path in write_outputs(results, args.out):
        print(f"wrote {path}")
    if probe_block is None:
        return 0
    print(host.verdict("the misses measure the host as much as the scheduler"),
          file=sys.stdout if host.ok else sys.stderr)
    return 0 if host.ok else 3


if __name__ == "__main__":
    sys.exit(main())
