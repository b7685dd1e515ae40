"""The ``mural`` command. Thin: parses arguments, calls the library, prints.

Every subcommand has its own ``--help``; errors the user can fix are printed as one clear
message (exit status 2), not as a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TextIO

from mural.config import ConfigError
from mural.types import GridError, GridSpec, PointCloudError

SYNTH_RANGE = (-32.0, -32.0, -3.0, 32.0, 32.0, 3.0)
DEFAULT_VIZ_SIZES = "0.25,0.32,0.5"


class UsageError(Exception):
    """A problem with what the user asked for; printed without a traceback."""


# Errors that carry a message meant for the user: printed plainly, exit status 2.
USER_ERRORS: tuple[type[BaseException], ...] = (
    UsageError,
    ConfigError,
    GridError,
    PointCloudError,
    FileNotFoundError,
    ValueError,
)


def _floats(text: str) -> list[float]:
    try:
        return [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _time_margin_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--time-margin", type=float, default=None, metavar="FRACTION",
        help="headroom the dynamic scheduler asks of the stages it predicts by per-frame fits "
        "(pfe, sparse): a resolution fits when predicted total + FRACTION x (pfe + sparse) <= "
        "time left (default: the runtime's 0.1; 0 is the paper's Algorithm 1)")


def _columns_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--columns", type=int, choices=(4, 5), default=None,
        help="floats per point in plain .bin files: 4 (x y z intensity, KITTI) or 5 (x y z "
        "intensity time_lag, as `mural data synth --format bin` writes); default: inferred "
        "from the file sizes, 4 when both fit (with a warning). Not for nuScenes folders")


def _range(text: str) -> tuple[float, ...]:
    vals = _floats(text)
    if len(vals) != 6:
        raise argparse.ArgumentTypeError(
            f"expected 6 numbers xmin,ymin,zmin,xmax,ymax,zmax; got {len(vals)}"
        )
    return tuple(vals)


# ---------------------------------------------------------------- data


def cmd_data_synth(args: argparse.Namespace) -> None:
    from mural.data.sim import load_recipe, simulate_scene

    recipe = load_recipe(args.recipe)
    seeds = [args.seed + i for i in range(args.scenes)]
    t0 = time.perf_counter()
    scenes = [
        simulate_scene(recipe, seed, args.frames, progress=not args.quiet) for seed in seeds
    ]
    out = Path(args.out)
    if args.format == "nuscenes":
        from mural.data.nuscenes_export import export_nuscenes

        export = export_nuscenes(scenes, out, version=args.version, overwrite=args.overwrite)
        print(
            f"wrote {len(scenes)} scenes ({export.samples} keyframes, {export.sweeps} sweeps) "
            f"in the nuScenes layout to {out}"
        )
        print(f"load it with NuScenes(version={export.version!r}, dataroot={str(out)!r})")
    else:
        from mural.data.kitti import write_bin

        for scene in scenes:
            for frame in scene.keyframes:
                write_bin(out / f"{frame.token}.bin", frame.cloud.points)
        print(f"wrote {sum(len(s.keyframes) for s in scenes)} .bin files (N x 5) to {out}")
    print(f"{time.perf_counter() - t0:.1f} s")


def cmd_data_info(args: argparse.Namespace) -> None:
    from mural.data.sources import open_source, summarize

    source = open_source(args.path, split=args.split, sweeps=args.sweeps, version=args.version,
                         columns=args.columns)
    print(summarize(source).format_table())


def _eval_frames(args: argparse.Namespace) -> list:
    """Frames to evaluate on: a data folder/file, or freshly simulated scenes of a recipe."""
    if args.data:
        from mural.data.sources import open_source

        return list(open_source(args.data, split=args.split, sweeps=args.sweeps,
                                columns=args.columns))
    from mural.data.sim import recipe_frames

    return recipe_frames(args.recipe, args.scenes, args.frames)


# ---------------------------------------------------------------- train / eval


def cmd_train(args: argparse.Namespace) -> None:
    from mural.train.trainer import run_training

    result = run_training(
        args.config, args.out, resume=args.resume, resolutions_override=args.resolutions,
        shared_bn=args.shared_bn, progress=not args.no_progress,
        train_overrides={"init_from": args.init_from} if args.init_from else None,
    )
    print(f"trained {result.steps} steps in {result.seconds / 60:.1f} min; model: {result.checkpoint}")


def cmd_eval(args: argparse.Namespace) -> None:
    from mural.atomic import atomic_write_json
    from mural.eval.evaluate import evaluate_model
    from mural.models.checkpoint import build_from_checkpoint

    model = build_from_checkpoint(args.checkpoint)
    sizes = args.pillar_sizes or [r.pillar_size for r in model.resolutions]
    frames = _eval_frames(args)
    if not any(f.has_annotations for f in frames):
        raise UsageError(f"{args.data}: no frame has ground-truth boxes, so there is nothing to "
                         "score; evaluate on annotated data (a nuScenes-layout folder, e.g. from "
                         "`mural data synth`), or detect on these frames with `mural run`")
    results = {}
    for size in sizes:
        run = evaluate_model(model, frames, size, progress=not args.no_progress)
        print(f"\n== pillar size {size:.3f} m ({run.seconds_per_frame * 1e3:.0f} ms/frame) ==")
        print(run.metrics.format_table())
        results[f"{size:.3f}"] = run.metrics.to_dict() | {"ms_per_frame": 1e3 * run.seconds_per_frame}
    if args.out:
        atomic_write_json(args.out, {"checkpoint": str(args.checkpoint), "frames": len(frames),
                                     "resolutions": results})
        print(f"wrote {args.out}")


def cmd_synthesize(args: argparse.Namespace) -> None:
    from mural.anytime.synthesis import synthesize_command

    synthesize_command(args.checkpoint, args.grids, args.out, args.force)


def cmd_calibrate(args: argparse.Namespace) -> None:
    from mural.anytime.calibrate import calibrate_checkpoint

    model = calibrate_checkpoint(
        args.checkpoint, args.data, args.out, args.samples, split=args.split,
        device=args.device, progress=not args.no_progress, resume=not args.no_resume,
        passes=args.passes, columns=args.columns,
    )
    print(f"wrote {args.out} ({len(model.resolutions)} resolutions)")


def cmd_run(args: argparse.Namespace) -> None:
    from mural.anytime.runtime import RuntimeOptions
    from mural.eval.deadline import run_trace

    given = {"time_margin": args.time_margin, "drift_alpha": args.drift_alpha}
    options = RuntimeOptions(**{k: v for k, v in given.items() if v is not None})
    result = run_trace(args.checkpoint, args.data, args.deadline_ms, args.trace, args.latency,
                       max_frames=args.max_frames, options=options, columns=args.columns)
    point = result.points[0]
    accuracy = (f"mAP {point.mean_ap:.4f}, NDS {point.nds:.4f}" if math.isfinite(point.mean_ap)
                else "no annotations, so no mAP")
    latency = (f"mean end-to-end {1e3 * point.mean_latency_s:.1f} ms"
               if math.isfinite(point.mean_latency_s) else "no frame ran (the trace says why)")
    print(f"{point.num_frames} frames, {point.num_missed} missed (rate {point.miss_rate:.3f}); "
          f"{accuracy}; {latency}")
    print(f"trace: {args.trace}")


def cmd_bench_deadlines(args: argparse.Namespace) -> None:
    from mural.eval.deadline import bench_deadlines

    path = bench_deadlines(
        args.checkpoint, args.data, args.deadlines, args.methods, args.out, args.timing,
        args.latency, fixed=args.fixed, period=args.period_ms / 1e3, max_frames=args.max_frames,
        emulate_device_factor=args.device_factor, seed=args.seed, time_margin=args.time_margin,
        columns=args.columns,
    )
    print(f"wrote {path} and the figures and tables beside it")


# ---------------------------------------------------------------- viz


def cmd_viz_frame(args: argparse.Namespace) -> None:
    from mural.viz import plot_bev_resolutions

    frame = _pick_frame(args)
    grids = [GridSpec.pillars(args.range, s) for s in args.pillar_sizes]
    path = plot_bev_resolutions(frame, grids, args.out)
    print(f"wrote {path}")


def _pick_frame(args: argparse.Namespace):
    if args.data:
        from mural.data.sources import open_source

        source = open_source(args.data, columns=args.columns)
        for i, frame in enumerate(source):
            if i == args.index:
                return frame
        raise UsageError(f"{args.data} has {i + 1} frames; --index {args.index} is out of range")
    from mural.data.sim import load_recipe, simulate_scene

    scene = simulate_scene(load_recipe(args.recipe), args.seed, args.index + 1)
    return scene.keyframes[args.index]


# ---------------------------------------------------------------- demo


def cmd_demo(args: argparse.Namespace) -> None:
    import dataclasses

    import torch

    from mural.demo import DemoOptions, run_demo

    if args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    model, out = Path(args.model), Path(args.out)
    opts = DemoOptions.quick(model, out, progress=True) if args.quick else DemoOptions(model, out)
    given = {"frames": args.frames, "samples": args.samples,
             "deadlines_ms": tuple(args.deadlines) if args.deadlines else None}
    run_demo(dataclasses.replace(opts, **{k: v for k, v in given.items() if v is not None}))


# ---------------------------------------------------------------- parser


def _add_data_parsers(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="make and inspect data sets").add_subparsers(
        dest="data_command", required=True, metavar="SUBCOMMAND"
    )
    synth = data.add_parser(
        "synth",
        help="simulate LiDAR scenes and write them to disk",
        description="Simulate scenes with the built-in LiDAR simulator (deterministic per seed) "
        "and write them in the nuScenes layout (loadable by nuscenes-devkit) or as .bin files.",
    )
    synth.add_argument("--recipe", default="train", help="recipe name (train, val, demo) or YAML path")
    synth.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    synth.add_argument("--frames", type=int, default=6, help="keyframes per scene (default 6)")
    synth.add_argument("--seed", type=int, default=0, help="seed of the first scene; +1 per scene")
    synth.add_argument("--format", choices=("nuscenes", "bin"), default="nuscenes")
    synth.add_argument("--version", default="v1.0-synth", help="nuScenes version folder name")
    synth.add_argument("--out", required=True, help="output folder")
    synth.add_argument("--overwrite", action="store_true", help="replace an existing export")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=cmd_data_synth)

    info = data.add_parser(
        "info",
        help="summarise a data set: frames, points, boxes per class",
        description="Summarise a nuScenes-layout folder, a folder of .bin files or one .bin file.",
    )
    info.add_argument("path", help="data folder or file")
    info.add_argument("--split", default=None, help="nuScenes split (train, val, ...); default all")
    info.add_argument("--sweeps", type=int, default=10, help="sweeps merged per keyframe (default 10)")
    info.add_argument("--version", default=None, help="nuScenes version folder when there are several")
    _columns_option(info)
    info.set_defaults(func=cmd_data_info)


def _add_train_parser(sub: argparse._SubParsersAction) -> None:
    train = sub.add_parser(
        "train",
        help="train a detector (one or several resolutions)",
        description="Train from a run config (configs/*.yaml). With several pillar sizes, each "
        "batch runs one forward per size and one optimizer step on the summed loss (MURAL's "
        "multi-resolution training). Multi-process: torchrun --nproc_per_node N -m "
        "mural.train.trainer CONFIG OUT.",
    )
    train.add_argument("config", help="run config YAML (model, train, data)")
    train.add_argument("--out", required=True, help="run folder (checkpoints, log.jsonl, model)")
    train.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    train.add_argument(
        "--resolutions", type=_floats, default=None,
        help="comma-separated pillar sizes to train together (default: the config's)",
    )
    train.add_argument("--shared-bn", action="store_true",
                       help="ablation: one BatchNorm shared by all resolutions")
    train.add_argument(
        "--init-from", metavar="CKPT", default=None,
        help="start from this single-resolution checkpoint's weights (fine-tuning; its "
        "BatchNorm is copied into every resolution slot)",
    )
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(func=cmd_train)


def _add_eval_parser(sub: argparse._SubParsersAction) -> None:
    ev = sub.add_parser(
        "eval",
        help="mAP / NDS of a checkpoint through the nuScenes devkit",
        description="Evaluate a checkpoint at each of its pillar sizes (or --pillar-sizes) with "
        "the devkit's detection metrics (mAP, TP errors, NDS). Without --data, simulated scenes "
        "of --recipe (default val) are generated.",
    )
    ev.add_argument("checkpoint", help="model .safetensors (its .json beside it)")
    ev.add_argument("--data", default=None, help="data folder or file (default: simulate)")
    ev.add_argument("--split", default=None, help="nuScenes split (e.g. val)")
    ev.add_argument("--sweeps", type=int, default=10, help="sweeps merged per keyframe")
    _columns_option(ev)
    ev.add_argument("--recipe", default="val", help="recipe when simulating (default val)")
    ev.add_argument("--scenes", type=int, default=4, help="scenes when simulating (default 4)")
    ev.add_argument("--frames", type=int, default=10, help="keyframes per simulated scene")
    ev.add_argument("--pillar-sizes", type=_floats, default=None,
                    help="comma-separated pillar sizes (default: all the checkpoint holds)")
    ev.add_argument("--out", default=None, help="write the metrics JSON here")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    ev.set_defaults(func=cmd_eval)


def _add_synthesize_parser(sub: argparse._SubParsersAction) -> None:
    syn = sub.add_parser(
        "synthesize",
        help="add resolutions never trained (batch-norm synthesis)",
        description="Fit, per BatchNorm layer, channel and parameter, a quadratic in grid area "
        "over the trained resolutions, and write a checkpoint with new slots at --grids "
        "(marked synthesized). Needs three or more trained resolutions with resolution-aware "
        "BN; refused for voxel models (CenterPoint) unless --force.",
    )
    syn.add_argument("checkpoint", help="multi-resolution model .safetensors")
    syn.add_argument("--grids", required=True,
                     help="comma-separated BEV grid sides, e.g. 240,224,96 (multiples of the stride)")
    syn.add_argument("--out", required=True, help="output .safetensors (its .json beside it)")
    syn.add_argument("--force", action="store_true", help="synthesize for voxel models too")
    syn.set_defaults(func=cmd_synthesize)


def _add_calibrate_parser(sub: argparse._SubParsersAction) -> None:
    cal = sub.add_parser(
        "calibrate",
        help="measure and fit the latency model of a checkpoint",
        description="For every resolution of the checkpoint (trained and synthesized), run "
        "--samples frames with varied load (repeated clouds, cropped range) and fit: PFE time "
        "as a quadratic in points, each sparse layer's time as a quadratic in its input active "
        "cells (both with Huber's loss, so interrupted samples do not lift the curve), dense and "
        "post p99 (dense per crop width), end-to-end p99 and minimum; voxel "
        "models also get the lookup table. Resumable; writes only beside --out.",
    )
    cal.add_argument("checkpoint", help="model .safetensors")
    cal.add_argument("--data", required=True, help="data folder or file (e.g. a mural data synth output)")
    cal.add_argument("--split", default=None, help="nuScenes split")
    _columns_option(cal)
    cal.add_argument("--out", required=True, help="latency JSON to write")
    cal.add_argument("--samples", type=int, default=200, help="samples per resolution (default 200)")
    cal.add_argument("--passes", type=int, default=2,
                     help="passes over the samples; dense and post times are each sample's "
                     "minimum over them, so that another program's burst of load does not "
                     "set their p99, and PFE and sparse times the median, so that no one "
                     "pass's host phase sets their fits (default 2; 1: one pass, as the paper)")
    cal.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    cal.add_argument("--no-resume", action="store_true", help="start over instead of resuming")
    cal.add_argument("--no-progress", action="store_true", help="no progress bar")
    cal.set_defaults(func=cmd_calibrate)


def _add_run_parser(sub: argparse._SubParsersAction) -> None:
    run = sub.add_parser(
        "run",
        help="the anytime detector on a drive under one deadline, with a per-frame trace",
        description="Run MURAL's deadline-aware runtime (dynamic scheduler, synthesized "
        "resolutions, dense-CNN optimisation, forecasting) on every frame of --data in order, "
        "each frame given --deadline-ms; writes one JSON line per frame to --trace (the chosen "
        "resolution and why, predicted and measured stage times, met or missed) and prints "
        "mAP / NDS / miss rate.",
    )
    run.add_argument("checkpoint", help="model .safetensors")
    run.add_argument("--data", required=True, help="data folder or file, frames in drive order")
    _columns_option(run)
    run.add_argument("--latency", required=True, help="latency JSON from `mural calibrate`")
    run.add_argument("--deadline-ms", type=float, required=True, help="deadline per frame (ms)")
    run.add_argument("--trace", required=True, help="per-frame JSONL trace to write")
    run.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    _time_margin_option(run)
    run.add_argument(
        "--drift-alpha", type=float, default=None, metavar="WEIGHT",
        help="scale the pfe and sparse predictions by how much slower or faster than its "
        "calibration the host ran lately, each frame weighing WEIGHT (default: the runtime's "
        "0.2; 0 turns it off, as in the paper)")
    run.set_defaults(func=cmd_run)


def _add_bench_parsers(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(
        dest="bench_command", required=True, metavar="SUBCOMMAND"
    )
    bd = bench.add_parser(
        "deadlines",
        help="open-loop accuracy under deadlines: MURAL vs fixed resolutions vs VALO",
        description="Process the drives of --data in order at a fixed period; every frame gets "
        "the deadline; a late result is discarded and the last on-time one (forecast to now "
        "where forecasting is on) stands in. Per deadline: mAP and NDS (devkit), miss rate, "
        "resolution selection rates, mean end-to-end time. Methods: mural, fixed (each trained "
        "resolution), valo, and the ablation names SS, DS, DS-APS, DS-APS-DCO, DS-APS-DCO-FRC.",
    )
    bd.add_argument("checkpoint", help="multi-resolution model .safetensors")
    bd.add_argument("--data", required=True, help="data folder or file, frames in drive order")
    _columns_option(bd)
    bd.add_argument("--latency", required=True, help="latency JSON from `mural calibrate`")
    bd.add_argument("--deadlines", default="60:240:30",
                    help="ms: start:stop:step, stop included, or a comma-separated list "
                    "(default 60:240:30)")
    bd.add_argument("--methods", type=lambda t: [m for m in t.split(",") if m],
                    default=["mural", "fixed", "valo"], help="comma-separated (default mural,fixed,valo)")
    bd.add_argument("--fixed", nargs="*", default=[], help="separately trained fixed-resolution checkpoints")
    bd.add_argument("--timing", choices=("measured", "emulated"), default="measured",
                    help="this machine's clock, or the latency model with noise (deterministic)")
    bd.add_argument("--device-factor", type=float, default=1.0,
                    help="emulated mode: scale times to emulate a slower device")
    bd.add_argument("--period-ms", type=float, default=250.0, help="frame period (default 250)")
    bd.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    bd.add_argument("--seed", type=int, default=0)
    bd.add_argument("--out", required=True, help="output folder (results.json, PNGs, tables)")
    _time_margin_option(bd)
    bd.set_defaults(func=cmd_bench_deadlines)


def _add_viz_parsers(sub: argparse._SubParsersAction) -> None:
    viz = sub.add_parser("viz", help="pictures").add_subparsers(
        dest="viz_command", required=True, metavar="SUBCOMMAND"
    )
    frame = viz.add_parser(
        "frame",
        help="BEV of one keyframe at several pillar sizes (PNG)",
        description="Draw one keyframe in bird's-eye view at several pillar sizes side by side "
        "(darkness = points per pillar) with its ground-truth boxes. Without --data, a frame "
        "is simulated.",
    )
    frame.add_argument("--data", default=None, help="data folder or file (default: simulate)")
    _columns_option(frame)
    frame.add_argument("--recipe", default="demo", help="recipe when simulating (default demo)")
    frame.add_argument("--seed", type=int, default=0)
    frame.add_argument("--index", type=int, default=0, help="frame index (default 0)")
    frame.add_argument(
        "--pillar-sizes", type=_floats, default=_floats(DEFAULT_VIZ_SIZES),
        help=f"comma-separated pillar sizes in metres (default {DEFAULT_VIZ_SIZES})",
    )
    frame.add_argument(
        "--range", type=_range, default=SYNTH_RANGE,
        help="point range xmin,ymin,zmin,xmax,ymax,zmax (default the synth range +-32 m)",
    )
    frame.add_argument("--out", default="bev.png", help="PNG path (default bev.png)")
    frame.set_defaults(func=cmd_viz_frame)


def _add_demo_parser(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser(
        "demo",
        help="the main job on built-in simulated data",
        description="With the shipped reference model: simulate a short drive (cached), "
        "calibrate the latency model on this machine (cached per model), run the open-loop "
        "deadline sweep (MURAL, each trained resolution fixed, VALO) in measured time, and "
        "write the table, results.json, figures, a per-frame MURAL trace and a BEV picture.",
    )
    demo.add_argument("--model", default="reference/mural_pp_synth.safetensors",
                      help="multi-resolution checkpoint (default "
                      "reference/mural_pp_synth.safetensors, from benchmarks/ship_models.py)")
    demo.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    demo.add_argument("--frames", type=int, default=None, help="keyframes of the drive (default 20)")
    demo.add_argument("--samples", type=int, default=None,
                      help="calibration samples per resolution (default 20)")
    demo.add_argument("--deadlines", type=_floats, default=None,
                      help="comma-separated deadlines in ms (default: 4 chosen from the calibration)")
    demo.add_argument("--quick", action="store_true",
                      help="a small run (3 frames, 3 samples, 2 deadlines), for smoke tests")
    demo.add_argument("--threads", type=int, default=1,
                      help="torch threads (default 1: on a shared machine, more threads than idle "
                      "cores made every frame about 10x slower here; the latency calibration "
                      "is cached per thread count)")
    demo.set_defaults(func=cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    from mural.closedloop.cli import add_sim_parser

    p = argparse.ArgumentParser(
        prog="mural",
        description="MURAL: anytime multi-resolution LiDAR 3D object detection. Simulate "
        "LiDAR data or read nuScenes and .bin files; train one detector for many pillar sizes "
        "and synthesize more; calibrate its latency; run it under deadlines, open loop or in "
        "a closed-loop drive; and draw what it did.",
    )
    p.add_argument(
        "--traceback", action="store_true", help="show the full traceback of errors (for bug reports)"
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    # the order here is the order of `mural --help`
    for add in (_add_data_parsers, _add_train_parser, _add_eval_parser, _add_synthesize_parser,
                _add_calibrate_parser, _add_run_parser, _add_bench_parsers, _add_viz_parsers,
                add_sim_parser, _add_demo_parser):
        add(sub)
    return p


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: TextIO | None = None, line: str | None = None) -> None:
    """Warnings as one line addressed to the user, without the source line that raised them."""
    print(f"mural: warning: {message}", file=file or sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    from mural.train.trainer import TrainingDiverged

    args = build_parser().parse_args(argv)
    func: Callable[[argparse.Namespace], None] = args.func
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            func(args)
    except (*USER_ERRORS, TrainingDiverged) as err:
        if args.traceback:
            raise
        print(f"mural: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.traceback:
            raise
        # Every write is atomic, so a stop leaves only whole files; the long commands resume.
        print("mural: interrupted; files already written are whole. `train --resume`, "
              "`calibrate` and `sim` continue where they stopped", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
