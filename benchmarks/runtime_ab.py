"""Runtime options side by side, in measured timing: does a setting trade misses for accuracy?

The deadline sweeps (``deadlines.py``) compare methods; this compares variants of the MURAL
runtime itself (``RuntimeOptions`` fields, e.g. the overrun window or the base margin), on the
same val drive and the same latency file, interleaved frame by frame
(:func:`mural.eval.deadline.run_deadline_benchmarks`) so that every variant sees the same host.
On this shared 2-core host the speed of a frame changes by up to 1.5x from one frame to the
next, and by more between minutes, so two variants run minutes apart cannot be compared; run
side by side, their difference is the setting's, even when the host as a whole drifted.

Each variant is ``NAME`` or ``NAME:FIELD=VALUE[,FIELD=VALUE...]``; ``mural`` alone is the
default runtime. The model is calibrated first (as ``deadlines.py`` does, cached by the
weights' hash in ``--latency-dir``). Writes one JSON: per variant and deadline the mAP, NDS,
miss rate and resolution selection.

    .venv/bin/python benchmarks/runtime_ab.py --checkpoint reference/mural_pp_synth.safetensors \\
        --deadlines 120,140,150 --variants mural w100:overrun_window=100 m20:time_margin=0.2 \\
        --out benchmarks/results/runtime_ab_pp.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from datetime import UTC, datetime
from pathlib import Path

import torch
from deadlines import calibrated_latency  # the same calibration as the sweeps'
from provenance import git_commit, repo_path

from mural.anytime.runtime import AnytimeDetector, RuntimeOptions, RuntimeOptionsError
from mural.atomic import atomic_write_json
from mural.data.sim import recipe_frames
from mural.eval.deadline import (
    machine_info,
    model_max_dist,
    parse_deadlines_ms,
    run_deadline_benchmarks,
)
from mural.models.checkpoint import build_from_checkpoint, sha256_file

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"


def parse_variant(text: str) -> tuple[str, RuntimeOptions]:
    """``"w100:overrun_window=100,time_margin=0.2"`` -> (name, options); values are read as
    the field's type. Unknown fields and bad values are errors that say which."""
    name, _, spec = text.partition(":")
    if not name:
        raise ValueError(f"variant {text!r}: give a name before the ':'")
    fields = {f.name for f in dataclasses.fields(RuntimeOptions)}
    kw: dict[str, object] = {}
    for item in filter(None, spec.split(",")):
        key, eq, value = item.partition("=")
        if not eq or key not in fields:
            raise ValueError(f"variant {name!r}: {item!r} is not FIELD=VALUE with FIELD one of "
                             f"{sorted(fields)}")
        kw[key] = _value(name, key, value)
    try:
        return name, RuntimeOptions(**kw)  # type: ignore[arg-type]
    except RuntimeOptionsError as err:
        raise ValueError(f"variant {name!r}: {err}") from None


BOOLEANS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _value(variant: str, key: str, text: str) -> object:
    """``text`` as the type of ``RuntimeOptions``' field ``key``."""
    kind = type(getattr(RuntimeOptions(), key))
    try:
        return BOOLEANS[text.lower()] if kind is bool else kind(text)
    except (KeyError, ValueError):
        raise ValueError(f"variant {variant!r}: {key}={text!r}, expected {kind.__name__}") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=REPO / "reference" / "mural_pp_synth.safetensors")
    p.add_argument("--deadlines", default="120,140,150",
                   help="ms: comma-separated, or start:stop:step (inclusive)")
    p.add_argument("--variants", nargs="+", default=["mural", "w100:overrun_window=100"],
                   help="NAME or NAME:FIELD=VALUE,... (RuntimeOptions fields)")
    p.add_argument("--scenes", type=int, default=10, help="val scenes of 10 keyframes")
    p.add_argument("--calib-samples", type=int, default=100)
    p.add_argument("--calib-passes", type=int, default=2)
    p.add_argument("--latency-dir", type=Path, default=RESULTS / "runtime_ab" / "latency")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS / "runtime_ab_pp.json")
    args = p.parse_args(argv)
    try:
        variants = [parse_variant(v) for v in args.variants]
        deadlines = parse_deadlines_ms(args.deadlines)
    except ValueError as err:
        p.error(str(err))
    torch.set_num_threads(args.threads)
    model = build_from_checkpoint(args.checkpoint)
    val = recipe_frames("val", args.scenes, 10)
    latency = calibrated_latency(model, args.checkpoint, recipe_frames("train", 2, 10),
                                 args.calib_samples, args.latency_dir, args.calib_passes)
    methods = [AnytimeDetector(model, latency, o, name=n) for n, o in variants]

    def report(deadline: float, points: list) -> None:  # each deadline takes minutes
        print(f"{1e3 * deadline:.0f} ms:", ", ".join(
            f"{m.name} mAP {q.mean_ap:.3f} miss {q.miss_rate:.2f}"
            for m, q in zip(methods, points, strict=True)), flush=True)

    results = run_deadline_benchmarks(methods, val, deadlines, max_dist=model_max_dist(model),
                                      on_deadline=report)
    atomic_write_json(args.out, {
        "benchmark": "runtime_ab", "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "commit": git_commit(), "machine": machine_info(), "threads": args.threads,
        "checkpoint": repo_path(args.checkpoint), "checkpoint_sha256": sha256_file(args.checkpoint),
        "latency_created": latency.created, "num_frames": len(val),
        "variants": {n: o.to_dict() for n, o in variants},
        "results": [r.to_dict() for r in results],
    })
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
