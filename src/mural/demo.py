"""``make demo``: the main job on built-in simulated data with the shipped reference model.

Steps, each timed and printed:

1. simulate a short drive (recipe ``demo``), export it in the nuScenes layout to
   ``OUT/nuscenes`` and read it back through the devkit (the benchmark runs on what the devkit
   reads); a second run only reads it back;
2. calibrate the latency model on this machine with a few samples, cached in
   ``OUT/latency/`` under the model's hash (a latency profile belongs to one machine and one
   set of weights);
3. the open-loop deadline sweep in measured timing: MURAL, every trained resolution as a fixed
   model, and VALO, at a few deadlines chosen from the calibration so that the finest fixed
   model misses at the tightest;
4. the table, ``results.json``, the figures (accuracy vs deadline, selection rates), a per-frame
   trace of MURAL at one deadline and a BEV picture of one frame with its detections.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from mural.types import Frame

DEFAULT_MODEL = Path("reference/mural_pp_synth.safetensors")
DEMO_RECIPE = "demo"
METHODS = ("mural", "fixed", "valo")
PERIOD = 0.25  # seconds between frames (nuScenes keyframes)
NUM_DEADLINES = 4
SCORE_TO_DRAW = 0.3
NUSCENES_VERSION = "v1.0-synth"
DRIVE_KEY = "drive_key.json"  # beside the export: what it was simulated from

T = TypeVar("T")


class DemoError(ValueError):
    """A demo that cannot start (the message says what to do)."""


@dataclass(frozen=True)
class DemoOptions:
    model: Path = DEFAULT_MODEL
    out: Path = Path("demo_out")
    frames: int = 20
    samples: int = 20  # calibration samples per resolution
    deadlines_ms: tuple[float, ...] | None = None  # None: chosen from the calibration
    num_deadlines: int = NUM_DEADLINES  # when chosen from the calibration
    seed: int = 0
    progress: bool = True

    @staticmethod
    def quick(model: Path = DEFAULT_MODEL, out: Path = Path("demo_out"),
              progress: bool = False) -> DemoOptions:
        """A run small enough for a test: 3 frames, 3 calibration samples, 2 deadlines."""
        return DemoOptions(model, out, frames=3, samples=3, num_deadlines=2, progress=progress)

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise DemoError(f"--frames must be at least 1, got {self.frames}")
        if self.samples < 3:
            raise DemoError(f"calibration needs at least 3 samples, got {self.samples}")
        if self.num_deadlines < 1:
            raise DemoError(f"at least one deadline is needed, got {self.num_deadlines}")


@dataclass
class DemoReport:
    """What the demo wrote and how long each step took."""

    out: Path
    results: dict[str, Any]
    table: str
    files: dict[str, Path] = field(default_factory=dict)
    steps: list[tuple[str, float]] = field(default_factory=list)


# ----------------------------------------------------------------------------- inputs


def resolve_model(path: str | Path) -> Path:
    """The model's weights path, relative to the current directory; a clear error if absent."""
    p = Path(path).expanduser()
    if p.suffix != ".safetensors":
        p = p.with_name(p.name + ".safetensors")
    if not p.is_file():
        raise DemoError(
            f"model {p.resolve()} not found. Build the reference models with "
            "`python benchmarks/ship_models.py` (from the repository root, after training), "
            "or pass --model PATH to a multi-resolution checkpoint (.safetensors with its .json)"
        )
    return p


def drive_frames(num_frames: int, seed: int, folder: Path, progress: bool) -> list[Frame]:
    """The first ``num_frames`` keyframes of one demo drive: simulated once, exported in the
    nuScenes layout to ``folder`` and read back through the devkit (a check of the export;
    the benchmark runs on what the devkit reads). A second call with the same arguments
    only reads back."""
    from mural.atomic import atomic_write_json
    from mural.data.nuscenes_export import export_nuscenes
    from mural.data.sim import load_recipe, simulate_scene
    from mural.data.sources import open_source

    recipe = load_recipe(DEMO_RECIPE)
    scene_seed = recipe.first_seed + seed
    key = {"recipe": recipe.model_dump(mode="json"), "seed": scene_seed, "frames": num_frames}
    marker = folder / DRIVE_KEY
    if not (marker.is_file() and _read_key(marker) == key):
        marker.unlink(missing_ok=True)  # written last: no marker, no complete export
        scene = simulate_scene(recipe, scene_seed, num_frames, progress=progress)
        export_nuscenes([scene], folder, version=NUSCENES_VERSION, overwrite=True)
        atomic_write_json(marker, key)
    sweeps = recipe.keyframes.sweeps_per_keyframe
    return list(open_source(folder, sweeps=sweeps, version=NUSCENES_VERSION))


def _read_key(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def calibrated_latency(model: Any, frames: Sequence[Frame], samples: int, folder: Path,
                       progress: bool) -> tuple[Any, Path, bool]:  # fmt: skip
    """(latency model, its file, whether it came from the cache)."""
    from mural.anytime.calibrate import calibrate
    from mural.anytime.latency import LatencyFileError, load_latency, model_hash

    path = folder / f"latency_{model_hash(model)[:16]}_{samples}.json"
    if path.is_file():
        try:
            cached = load_latency(path, model)
        except LatencyFileError:
            cached = None  # damaged or from an older schema: measure again
        if cached is not None and _measured_here(cached, model):
            return cached, path, True
    # A finished file that fails the checks was measured elsewhere: its raw samples must not
    # be resumed from either. Dense crop widths on 5 samples, not 10: the budget is minutes.
    latency = calibrate(model, None, frames, samples, path, progress=progress, plots=False,
                        resume=not path.is_file(), dense_width_samples=min(5, samples))
    return latency, path, False


def _measured_here(latency: Any, model: Any) -> bool:
    """Whether a cached profile was measured by this mural on this device at this thread
    count: a profile is a property of the code and the machine, not only of the weights."""
    import torch

    import mural
    from mural.anytime.latency import device_description
    from mural.anytime.timing import model_device

    return (latency.mural_version == mural.__version__
            and latency.device == device_description(model_device(model))
            and latency.torch_threads == torch.get_num_threads())


def auto_deadlines(latency: Any, count: int = NUM_DEADLINES, period: float = PERIOD
                   ) -> list[float]:  # fmt: skip
    """``count`` deadlines (s), evenly spaced: from half the finest trained resolution's
    fastest calibrated run (so the finest fixed model misses there) to 1.2 x its p99 (so it
    mostly meets it), capped at the frame period."""
    trained = [e for e in latency.entries if not e.resolution.synthesized] or latency.entries
    finest = min(trained, key=lambda e: e.resolution.pillar_size)
    hi = min(period, max(1.2 * finest.e2e_p99, 1e-3))
    lo = min(0.5 * finest.e2e_min, 0.5 * hi)
    ds = [lo + (hi - lo) * i / max(1, count - 1) for i in range(count)]
    # whole 5 ms read better; below 20 ms (a tiny model) that would move them too far
    q = 0.005 if lo >= 0.02 else 1e-4
    return [min(period, round(d / q) * q) for d in ds]


# ----------------------------------------------------------------------------- the sweep


def sweep(model: Any, latency: Any, frames: Sequence[Frame], deadlines: Sequence[float],
          trace_deadline: float, trace_path: Path, seed: int,
          progress: bool) -> dict[str, Any]:  # fmt: skip
    """Every method at every deadline (measured timing), as ``bench_results`` reports it,
    the methods interleaved frame by frame so they share the machine's load, with a
    progress bar and a trace of MURAL at ``trace_deadline``."""
    from tqdm import tqdm

    from mural.eval.deadline import (
        build_methods,
        check_deadlines,
        empty_result,
        model_max_dist,
        point_of,
        reference_map,
        results_document,
        run_protocols,
    )
    from mural.eval.trace import TraceWriter, trace_record

    ds = check_deadlines(deadlines, PERIOD)
    max_dist = model_max_dist(model)
    methods = build_methods(model, latency, METHODS, "measured", seed=seed)
    runs = [empty_result(m, PERIOD) for m in methods]
    with tqdm(total=len(ds), desc="deadline sweep", unit="deadline",
              disable=not progress) as bar, TraceWriter(trace_path) as trace:  # fmt: skip
        for d in ds:
            protocols = run_protocols(methods, frames, d, seed=seed)
            for m, run, result in zip(methods, protocols, runs, strict=True):
                result.points.append(point_of(m, frames, d, run, max_dist))
                if m.name == "mural" and math.isclose(d, trace_deadline):
                    for f, r, used, out in zip(frames, run.results, run.used, run.outputs,
                                               strict=True):
                        trace.write(trace_record(f.token, f.scene, f.timestamp, m.name, r,
                                                 used, len(out)))
            bar.update(1)
    return results_document([r.to_dict() for r in runs], ds, frames, "measured", PERIOD,
                            reference_map(model, frames, max_dist))


def format_table(results: dict[str, Any]) -> str:
    """Per method and deadline: mAP, NDS, miss rate, mean end-to-end ms, resolutions run."""
    head = (f"{'method':<12} {'deadline':>8} {'mAP':>7} {'NDS':>7} {'miss':>6} {'e2e ms':>7}  "
            "resolutions run (share of frames)")
    lines = [head, "-" * len(head)]
    for m in results["methods"]:
        for p in m["points"]:
            sel = ", ".join(f"{r} {100 * s:.0f}%" for r, s in
                            sorted(p["selection"].items(), key=lambda kv: float(kv[0])))
            e2e = p["mean_latency_s"]
            lines.append(
                f"{m['method']:<12} {1e3 * p['deadline_s']:>6.0f}ms {_num(p['mean_ap']):>7} "
                f"{_num(p['nds']):>7} {100 * p['miss_rate']:>5.0f}% "
                f"{'-' if e2e is None else f'{1e3 * e2e:.0f}':>7}  {sel or '-'}"
            )
    ref = results.get("reference") or {}
    lines.append(f"no deadline, {ref.get('method', 'finest fixed')}: mAP {_num(ref.get('mean_ap'))}"
                 f", NDS {_num(ref.get('nds'))}")
    return "\n".join(lines)


def _num(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.4f}"


# ----------------------------------------------------------------------------- the picture


def busiest_frame(frames: Sequence[Frame]) -> int:
    """The frame with the most annotated boxes (the most to look at)."""
    return int(np.argmax([len(f.boxes) for f in frames]))


def plot_detections(frame: Frame, model: Any, latency: Any, deadline: float,
                    path: Path) -> Path:  # fmt: skip
    """BEV of ``frame`` at the resolution MURAL runs under ``deadline``: ground truth and
    detections (score >= SCORE_TO_DRAW)."""
    from mural.anytime.runtime import AnytimeDetector
    from mural.viz import plot_detections as plot

    det = AnytimeDetector(model, latency, name="mural")
    result = det.detect(frame.cloud, deadline, now=frame.timestamp, ego_pose=frame.ego_pose)
    res = result.resolution or model.resolutions[0]
    kind = "synthesized" if res.synthesized else "trained"
    met = "met" if result.deadline_met else "missed"
    title = (f"{frame.token}: MURAL under {1e3 * deadline:.0f} ms ran {res.name} m ({kind}), "
             f"{1e3 * result.latency:.0f} ms, {met}")
    return plot(frame, result.detections, res, title, path, min_score=SCORE_TO_DRAW)


# ----------------------------------------------------------------------------- the job


class _Steps:
    """Times each step and prints it as it finishes."""

    def __init__(self) -> None:
        self.done: list[tuple[str, float]] = []

    def run(self, name: str, fn: Callable[[], T]) -> T:
        t0 = time.perf_counter()
        out = fn()
        seconds = time.perf_counter() - t0
        self.done.append((name, seconds))
        print(f"[{seconds:6.1f} s] {name}", flush=True)
        return out


def run_demo(opts: DemoOptions) -> DemoReport:
    """The demo (see the module doc); prints as it goes and returns what it wrote."""
    from mural.atomic import atomic_write_json, atomic_write_text
    from mural.data.sources import summarize
    from mural.eval.plots import write_outputs
    from mural.models.checkpoint import build_from_checkpoint

    t_start = time.perf_counter()
    weights = resolve_model(opts.model)
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    steps = _Steps()
    model = steps.run(f"load {weights}", lambda: build_from_checkpoint(weights))
    _describe_model(model)
    frames = steps.run(
        f"drive: {opts.frames} keyframes (recipe {DEMO_RECIPE}), nuScenes layout, read back",
        lambda: drive_frames(opts.frames, opts.seed, out / "nuscenes", opts.progress))
    print(summarize(frames).format_table())
    latency, lat_path, cached = steps.run(
        f"calibrate: {opts.samples} samples x {len(model.resolutions)} resolutions",
        lambda: calibrated_latency(model, frames, opts.samples, out / "latency", opts.progress))
    if cached:
        print(f"           (cached: {lat_path})")
    deadlines = ([d * 1e-3 for d in opts.deadlines_ms] if opts.deadlines_ms
                 else auto_deadlines(latency, opts.num_deadlines))
    trace_deadline = deadlines[len(deadlines) // 2]
    print(f"deadlines: {', '.join(f'{1e3 * d:.0f}' for d in deadlines)} ms "
          f"(frame period {1e3 * PERIOD:.0f} ms)")
    trace_path = out / f"trace_mural_{1e3 * trace_deadline:.0f}ms.jsonl"
    results = steps.run(
        f"deadline sweep: {', '.join(METHODS)} x {len(deadlines)} deadlines x {len(frames)} frames",
        lambda: sweep(model, latency, frames, deadlines, trace_deadline, trace_path, opts.seed,
                      opts.progress))
    index = busiest_frame(frames)
    bev = steps.run("BEV picture", lambda: plot_detections(
        frames[index], model, latency, trace_deadline, out / "bev_detections.png"))
    figures = steps.run("figures", lambda: write_outputs(results, out))
    table = format_table(results)
    results["demo"] = {"model": str(weights), "latency": str(lat_path), "latency_cached": cached,
                       "trace_deadline_ms": 1e3 * trace_deadline,
                       "steps_s": {n: round(s, 2) for n, s in steps.done},
                       "total_s": round(time.perf_counter() - t_start, 2)}
    files = {"results": atomic_write_json(out / "results.json", results),
             "table": atomic_write_text(out / "table.txt", table + "\n"),
             "trace": trace_path, "bev": bev, "latency": lat_path,
             "nuscenes": out / "nuscenes"}
    files |= {p.stem: p for p in figures}
    print()
    print(table)
    _check_tightest(results)
    print()
    for name, path in files.items():
        print(f"{name:>22}: {path}")
    print(f"\ndemo done in {time.perf_counter() - t_start:.1f} s")
    return DemoReport(out, results, table, files, steps.done)


def _describe_model(model: Any) -> None:
    sizes = ", ".join(f"{r.name}{'*' if r.synthesized else ''}" for r in model.resolutions)
    print(f"           {model.config.name} ({model.config.arch}); pillar sizes {sizes} m "
          "(* synthesized)")


def _check_tightest(results: dict[str, Any]) -> None:
    """Say so when the sweep does not show what it is for: the finest fixed model late at the
    tightest deadline."""
    fixed = [m for m in results["methods"] if m["method"].startswith("fixed-")]
    if not fixed:
        return
    finest = min(fixed, key=lambda m: float(m["method"].split("-", 1)[1]))
    first = min(finest["points"], key=lambda p: p["deadline_s"])
    if first["miss_rate"] == 0:
        print(f"note: {finest['method']} met every frame even at "
              f"{1e3 * first['deadline_s']:.0f} ms; pass tighter --deadlines to see it miss")
