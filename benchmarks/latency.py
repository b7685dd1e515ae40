"""Latency prediction error (MURAL max-pool vs VALO history) and scheduling overhead.

1. Calibrates the model on simulated train-recipe frames (``mural.anytime.calibrate``).
2. Drives through simulated val scenes in order, each frame at every resolution in turn (as
   calibration runs its samples), after the calibration or, with ``--interleave``, one frame
   after every few calibration clouds (:class:`ValDrive`). Then the runs are replayed in
   order (:func:`replay`): the MURAL and history predictors predict each run's sparse stage
   and end-to-end time from what they had observed before it, and the history predictor
   observes it. Errors are predicted minus measured; MURAL's are also given per stage, for
   MURAL with the same samples fitted by least squares instead of Huber's loss, and for MURAL
   corrected for drift (:class:`~mural.anytime.predictors.DriftCorrected`, as the runtime
   runs it in measured timing), which learns from each run as the history predictor does.
3. Times ``choose()`` of each scheduler variant per frame; overhead is also given as a share
   of the median end-to-end time at the finest resolution.
4. Checks the host (``host_drift.py``): one val frame at the finest resolution is timed in a
   block before calibration, between calibration and the val drive, and after it. Where the
   block medians differ by more than ``--max-drift`` the JSON is still written, marked
   ``host_drift.ok: false``, and the script exits with status 3: a host that changed speed
   between the fits and the frames shows up as prediction error that no predictor could fix.
   Each block, the calibration and the val drive also record the CPU steal share (the
   hypervisor's; ``host_drift.StealMeter``).

Writes ``latency.json``, ``latency_error_cdf.png`` and the latency model (``latency_model/``, with
the calibration samples and the measured val drive, ``val_runs.jsonl``) in ``--out`` (default
``benchmarks/results``).

5. ``--rescore`` times nothing: it fits the samples in ``--out`` again with this code and
   replays the kept val drive, into ``latency_rescored.json`` (the measured run's times,
   overhead and host probes as they were). On a host whose speed rarely holds, a change of
   the fits is judged on a run that was steady, without waiting for another steady window.

    python benchmarks/latency.py --checkpoint reference/pillarnet_synth.safetensors \\
        --calib-samples 200 --threads 1 [--interleave]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mural.anytime.calibrate import (  # noqa: E402
    PASS_MERGE,
    CalibrationError,
    calibrate,
    fit_latency,
    fit_merged,
    merge_passes,
    read_samples,
)
from mural.anytime.emulate import LayerCounts, MaxPoolEmulator  # noqa: E402
from mural.anytime.latency import load_latency, model_resolutions, now_iso  # noqa: E402
from mural.anytime.predictors import (  # noqa: E402
    DriftCorrected,
    DriftTracker,
    HistoryPredictor,
    MuralPredictor,
)
from mural.anytime.runtime import RuntimeOptions, prepare_cloud  # noqa: E402
from mural.anytime.scheduler import DynamicScheduler, StaticScheduler  # noqa: E402
from mural.anytime.timing import apply_resolution, run_timed  # noqa: E402
from mural.atomic import atomic_write, atomic_write_json  # noqa: E402
from mural.data.sim import recipe_frames  # noqa: E402
from mural.models.checkpoint import build_from_checkpoint, sha256_file  # noqa: E402
from mural.models.detector import Detector  # noqa: E402
from mural.train.config import load_run_config  # noqa: E402
from mural.types import PointCloud, Resolution, StageTimes  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from baselines import machine  # noqa: E402
from host_drift import DEFAULT_TOLERANCE, HostDrift, StealMeter, probe  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"


def load_model(checkpoint: str | None, config: str, device: str = "cpu") -> tuple[Detector, str]:
    if checkpoint and Path(checkpoint).exists():
        return build_from_checkpoint(checkpoint, device), str(checkpoint)
    model = Detector(load_run_config(REPO / config).model).to(device).eval()
    return model, f"random weights from {config} (no checkpoint given or found)"


def p95_abs(errors: list[float]) -> float:
    return float(np.percentile(np.abs(errors), 95)) if errors else float("nan")


@dataclass(frozen=True)
class ValRun:
    """One val frame at one resolution, measured; it is predicted afterwards (:func:`replay`)."""

    frame: int
    res: Resolution
    times: StageTimes
    counts: list[LayerCounts]
    repeat_total: float  # s: the same frame again, right after (the host's own jitter)

    def to_json(self) -> dict:
        return {"frame": self.frame, "resolution": self.res.name, **self.times.as_ms(),
                "counts": [[c.name, c.num_in, c.num_out] for c in self.counts],
                "repeat_total_ms": 1e3 * self.repeat_total}

    @staticmethod
    def from_json(d: dict, resolutions: dict[str, Resolution]) -> ValRun:
        times = StageTimes(*(1e-3 * float(d[f"{s}_ms"]) for s in ("pfe", "sparse", "dense", "post")))
        counts = [LayerCounts(str(n), int(a), int(b)) for n, a, b in d["counts"]]
        return ValRun(int(d["frame"]), resolutions[d["resolution"]], times, counts,
                      1e-3 * float(d["repeat_total_ms"]))


class RescoreError(RuntimeError):
    """A folder that ``--rescore`` cannot score again (the message says what is missing)."""


def write_val_runs(path: Path, runs: list[ValRun], val_scenes: int, frames: int) -> None:
    """The measured val drive, so that :func:`rescore` can predict it again under a new fit."""
    header = {"val_scenes": val_scenes, "frames_per_scene": frames}
    atomic_write(path, lambda p: p.write_text(
        "".join(json.dumps(x) + "\n" for x in [header, *(r.to_json() for r in runs)])))


def read_val_runs(path: Path, resolutions: dict[str, Resolution]) -> tuple[dict, list[ValRun]]:
    if not path.is_file():
        raise RescoreError(f"{path}: no measured val drive to rescore (latency.py writes it "
                           "since 2026-12-20)")
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return lines[0], [ValRun.from_json(d, resolutions) for d in lines[1:]]


def measure_frame(model: Detector, index: int, cloud: PointCloud) -> list[ValRun]:
    """The frame at every resolution in turn, as calibration runs its samples (and as the
    runtime switches between them), so that both see the same cache state."""
    runs = []
    for res in model_resolutions(model):
        apply_resolution(model, res)
        run = run_timed(model, cloud, per_layer=True)
        counts = [LayerCounts(t.name, t.num_in, t.num_out) for t in run.layers]
        runs.append(ValRun(index, res, run.times, counts, run_timed(model, cloud).times.total))
    return runs


class ValDrive:
    """The val drive, frame by frame in order (:meth:`next_frame`). As ``calibrate(after_cloud=
    ...)`` (``--interleave``) it measures one frame after every ``every`` calibration clouds,
    so that the drive spans the calibration and a host that changes speed once,
    between the fits and the frames, changes it for both (this shared host's probe moved by
    20-90% within each 20-minute run on 2026-12-20). It does not help against swings during
    the calibration: the fits then mix the speeds and every frame is judged against the mix
    (01:11 that day: probe 226 ms before, 142 ms after; e2e p95 27% of the median at 0.25 m)."""

    def __init__(self, model: Detector, frames: list, clouds: int) -> None:
        self.model, self.frames = model, frames
        self.every = max(1, clouds // max(1, len(frames)))
        self.clouds, self.done, self.runs = 0, 0, []

    def __call__(self) -> None:
        self.clouds += 1
        if self.clouds % self.every == 0:
            self.next_frame()

    def next_frame(self) -> bool:
        if self.done >= len(self.frames):
            return False
        self.runs += measure_frame(self.model, self.done, self.frames[self.done].cloud)
        self.done += 1
        return True


def replay(runs: list[ValRun], frames, mural: MuralPredictor, history: HistoryPredictor,
           mural_ls: MuralPredictor, drift: DriftTracker) -> dict:
    """The predictors over the measured runs in their order: each predicts a run from what it
    had observed before it, then the history predictor and ``drift`` observe it (the history
    predictor's "previous frame" is the previous one at that resolution). ``mural_ls`` is MURAL
    with the same samples fitted by least squares instead of Huber's loss; ``drift`` corrects
    ``mural`` as the runtime does."""
    corrected = DriftCorrected(mural, drift)
    rec: dict[str, dict[str, list[float]]] = {r.res.name: {} for r in runs}

    def add(res: str, key: str, value: float) -> None:
        rec[res].setdefault(key, []).append(value)

    for run in runs:
        cloud, res, t = frames[run.frame].cloud, run.res, run.times
        pm, ph = mural.predict(cloud, res), history.predict(cloud, res)
        pls, pd = mural_ls.predict(cloud, res), corrected.predict(cloud, res)
        drift.record(pd, t)
        history.observe(t, run.counts, res, cloud)
        for stage in ("pfe", "sparse", "dense", "post"):
            add(res.name, f"{stage}_mural", 1e3 * (getattr(pm, stage) - getattr(t, stage)))
        add(res.name, "sparse_history", 1e3 * (ph.sparse - t.sparse))
        add(res.name, "sparse_mural_ls", 1e3 * (pls.sparse - t.sparse))
        add(res.name, "e2e_mural", 1e3 * (pm.total - t.total))
        add(res.name, "e2e_history", 1e3 * (ph.total - t.total))
        add(res.name, "e2e_mural_ls", 1e3 * (pls.total - t.total))
        add(res.name, "sparse_mural_drift", 1e3 * (pd.sparse - t.sparse))
        add(res.name, "e2e_mural_drift", 1e3 * (pd.total - t.total))
        add(res.name, "sparse_ms", 1e3 * t.sparse)
        add(res.name, "e2e_ms", 1e3 * t.total)
        add(res.name, "repeat_diff", 1e3 * (run.repeat_total - t.total))
    out: dict[str, dict] = {}
    keys = ("sparse_mural", "sparse_history", "e2e_mural", "e2e_history", "sparse_mural_ls",
            "e2e_mural_ls", "sparse_mural_drift", "e2e_mural_drift")
    for name, r in rec.items():
        med = statistics.median(r["e2e_ms"])
        out[name] = {
            "errors_ms": {k: r[k] for k in keys},
            "median_sparse_ms": statistics.median(r["sparse_ms"]),
            "median_e2e_ms": med,
            "p95_abs_error_ms": {k: p95_abs(r[k]) for k in keys},
            "e2e_mural_p95_over_median_e2e": p95_abs(r["e2e_mural"]) / med,
            "e2e_mural_drift_p95_over_median_e2e": p95_abs(r["e2e_mural_drift"]) / med,
            # p95 |t - t'| / sqrt 2 over reruns of the same frame: what even a predictor that
            # knew each frame's expected time would miss by on this host, end to end
            "e2e_noise_floor_p95_ms": p95_abs(r["repeat_diff"]) / math.sqrt(2),
            # where MURAL's end-to-end error comes from: each stage's median signed error
            "median_stage_error_ms": {s: statistics.median(r[f"{s}_mural"])
                                      for s in ("pfe", "sparse", "dense", "post")},
            "median_sparse_error_ms": {k: statistics.median(r[k])
                                       for k in ("sparse_mural", "sparse_mural_ls",
                                                 "sparse_mural_drift")},
        }
    return out


def overhead(model: Detector, frames, latency, emulator) -> dict[str, float]:
    """Median ms of one ``choose()`` per variant, at a deadline the finest fits and at one
    nothing fits (every candidate predicted), on each cloud as the runtime hands it to the
    scheduler: validated and cropped to the model's range (the detector crops it anyway)."""
    res = model_resolutions(model)
    clouds = [prepare_cloud(f.cloud, model.config.point_range).cloud for f in frames]
    variants = {
        "DS (MURAL max-pool)": DynamicScheduler(res, MuralPredictor(latency, emulator)),
        "DS (history)": DynamicScheduler(res, HistoryPredictor(latency)),
        "SS (static WCET)": StaticScheduler(latency),
    }
    result: dict[str, float] = {}
    for name, sched in variants.items():
        for label, deadline in (("finest fits", 10.0), ("nothing fits", 1e-6)):
            times = []
            for cloud in clouds:
                t0 = time.perf_counter()
                sched.choose(cloud, deadline)
                times.append(time.perf_counter() - t0)
            result[f"{name}, {label}"] = 1e3 * statistics.median(times)
    return result


def plot_cdf(results: dict, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, stage in zip(axes, ("sparse", "e2e"), strict=True):
        for rname, r in results.items():
            for method, style in (("mural", "-"), ("history", "--")):
                e = np.sort(r["errors_ms"][f"{stage}_{method}"])
                ax.plot(e, np.linspace(0, 1, len(e)), style, label=f"{method} @ {rname} m")
        ax.axvline(0, color="gray", linewidth=0.5)
        ax.set_xlabel(f"{'sparse stage' if stage == 'sparse' else 'end-to-end'}: predicted - actual (ms)")
        ax.set_ylabel("CDF")
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=str(REPO / "runs" / "pn_0.250" / "model.safetensors"))
    p.add_argument("--config", default="configs/pillarnet_synth.yaml",
                   help="used with random weights when the checkpoint does not exist")
    p.add_argument("--device", default="cpu",
                   help="cpu or cuda (default cpu; benchmarks/gpu_check.py runs it on a GPU)")
    p.add_argument("--calib-samples", type=int, default=60)
    p.add_argument("--calib-passes", type=int, default=2,
                   help=f"calibration passes ({PASS_MERGE})")
    p.add_argument("--calib-scenes", type=int, default=3)
    p.add_argument("--val-scenes", type=int, default=2)
    p.add_argument("--frames", type=int, default=10, help="keyframes per scene")
    p.add_argument("--out", type=Path, default=RESULTS,
                   help="folder for latency.json, the CDF figure and the latency model")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads (default: torch's own); the deadline sweeps and make "
                   "demo run 1, and benchmarks/thread_jitter.py compares the spread of 1 and 2")
    p.add_argument("--interleave", action="store_true",
                   help="time the val frames between calibration samples (one after every "
                   "few clouds) instead of after the calibration: the fits and the frames "
                   "then share the host's speed of the moment, which on a shared host drifts "
                   "within the run (the host probes still say by how much)")
    p.add_argument("--max-drift", type=float, default=DEFAULT_TOLERANCE,
                   help="largest change of the host probe's block median between calibration "
                   f"and validation that still counts as one host (default {DEFAULT_TOLERANCE})")
    p.add_argument("--rescore", action="store_true",
                   help="time nothing: fit the calibration samples in --out again with this "
                   "code and predict its measured val drive again, into "
                   "--out/latency_rescored.json (to judge a change of the fits on a run whose "
                   "host was steady, without timing on a host that is not)")
    args = p.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    model, source = load_model(args.checkpoint, args.config, args.device)
    if args.rescore:
        try:
            return rescore(model, args.out)
        except (RescoreError, CalibrationError, OSError, KeyError, ValueError) as err:
            print(f"latency: error: --rescore {args.out}: {err}", file=sys.stderr)
            return 2
    return measure(model, source, args)


def measure(model: Detector, source: str, args: argparse.Namespace) -> int:
    calib_frames = recipe_frames("train", args.calib_scenes, args.frames)
    val_frames = recipe_frames("val", args.val_scenes, args.frames)
    probe_res = min(model_resolutions(model), key=lambda r: r.pillar_size)
    host = HostDrift(probe_res.name, args.max_drift)
    host.blocks.append(probe(model, val_frames[0].cloud, probe_res, "before calibration"))
    path = args.out / "latency_model" / "latency.json"
    val = ValDrive(model, val_frames, args.calib_samples * args.calib_passes)
    steal = StealMeter()
    latency = calibrate(model, None, calib_frames, args.calib_samples, path, resume=False,
                        passes=args.calib_passes, after_cloud=val if args.interleave else None)
    host.phase_steal["calibration"] = steal.share()
    host.blocks.append(probe(model, val_frames[0].cloud, probe_res, "after calibration"))
    steal = StealMeter()
    with tqdm(total=len(val_frames), initial=val.done,
              desc="val drive", unit="frame", leave=False) as bar:
        while val.next_frame():
            bar.update(1)
    host.phase_steal["the val drive"] = steal.share()
    host.blocks.append(probe(model, val_frames[0].cloud, probe_res, "after the val drive"))
    write_val_runs(path.with_name("val_runs.jsonl"), val.runs, args.val_scenes, args.frames)
    emulator = MaxPoolEmulator.from_detector(model)
    results = score(model, latency, merge_passes(read_samples(path)), val.runs, val_frames,
                    emulator)
    over = overhead(model, val_frames, latency, emulator)
    finest = min(results, key=float)
    share = {k: v / results[finest]["median_e2e_ms"] for k, v in over.items()}
    plot_cdf(results, args.out / "latency_error_cdf.png")
    atomic_write_json(args.out / "latency.json", {
        "machine": machine(), "model": source, "arch": model.config.arch,
        "model_sha256": sha256_file(Path(args.checkpoint)) if Path(args.checkpoint).is_file() else None,
        "calibration": {"samples_per_resolution": args.calib_samples, "passes": args.calib_passes,
                        "pass_merge": PASS_MERGE, "frames": len(calib_frames)},
        "val_frames": len(val_frames), "interleaved": args.interleave, "resolutions": results,
        "overhead_ms": over, "overhead_share_of_finest_median_e2e": share,
        "host_drift": host.to_json(),
    })
    _print_results(results)
    print({k: round(v, 2) for k, v in over.items()})
    print(host.verdict(), file=sys.stdout if host.ok else sys.stderr)
    return 0 if host.ok else 3


def score(model: Detector, latency, merged, runs: list[ValRun], frames,
          emulator: MaxPoolEmulator) -> dict:
    """Replay the measured runs under ``latency`` (Huber fits) and a least-squares fit of the
    same samples (``merged``: :func:`merge_passes` of them)."""
    least_squares = fit_latency(model, latency.resolutions, merged, robust=False)
    return replay(runs, frames, MuralPredictor(latency, emulator), HistoryPredictor(latency),
                  MuralPredictor(least_squares, emulator),
                  DriftTracker(RuntimeOptions().drift_alpha))


def rescore(model: Detector, out: Path) -> int:
    """``--rescore``: the run in ``out`` fitted again with this code; its measurements (val
    times, overhead, host probes) stay as they were."""
    measured = json.loads((out / "latency.json").read_text())
    path = out / "latency_model" / "latency.json"
    old = load_latency(path, model, force=True)
    merged = merge_passes(read_samples(path))
    latency = fit_merged(model, old.resolutions, merged, old.passes)
    header, runs = read_val_runs(path.with_name("val_runs.jsonl"),
                                 {r.name: r for r in old.resolutions})
    frames = recipe_frames("val", header["val_scenes"], header["frames_per_scene"])
    results = score(model, latency, merged, runs, frames, MaxPoolEmulator.from_detector(model))
    measured["calibration"]["pass_merge"] = PASS_MERGE
    atomic_write_json(out / "latency_rescored.json", {
        **measured, "resolutions": results,
        "rescored": {"created": now_iso(), "from": str(out / "latency.json"),
                     "note": "fits of this code on the run's own samples; every time measured "
                     "then (val drive, overhead, host probes) as it was"}})
    _print_results(results)
    print(f"wrote {out / 'latency_rescored.json'}")
    return 0


def _print_results(results: dict) -> None:
    for name, r in results.items():
        print(name, {k: round(v, 2) for k, v in r["p95_abs_error_ms"].items()},
              f"median e2e {r['median_e2e_ms']:.1f} ms")


if __name__ == "__main__":
    sys.exit(main())
