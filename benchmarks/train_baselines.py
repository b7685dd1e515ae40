"""Train the reference runs on the simulated benchmark, one after another, resumably.

Each run is ``(name, config, resolutions)``; a finished run (its ``model.safetensors``
exists) is skipped, an interrupted one resumes from its last checkpoint, so re-running this
script after a stop loses nothing. The recipe of every run is its config file plus the
resolutions listed here; the run folder keeps the effective config (``run_config.json``) and
the per-step log (``log.jsonl``).

    python benchmarks/train_baselines.py --runs pp_0.250 pp_0.320 pp_0.500
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from mural.train.trainer import run_training

REPO = Path(__file__).resolve().parents[1]

RUNS: dict[str, tuple[str, list[float] | None]] = {
    # Fixed-resolution PointPillars baselines, one model per pillar size.
    "pp_0.250": ("configs/pointpillars_synth.yaml", [0.25]),
    "pp_0.320": ("configs/pointpillars_synth.yaml", [0.32]),
    "pp_0.500": ("configs/pointpillars_synth.yaml", [0.5]),
    # Finest-resolution PillarNet and CenterPoint baselines.
    "pn_0.250": ("configs/pillarnet_synth.yaml", [0.25]),
    "cp_0.250": ("configs/centerpoint_synth.yaml", [0.25]),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    p.add_argument("--out", default=str(REPO / "runs"), help="folder of run folders (default runs/)")
    args = p.parse_args(argv)
    for name in args.runs:
        config, sizes = RUNS[name]
        out = Path(args.out) / name
        if (out / "model.safetensors").exists():
            print(f"{name}: done, skipping", flush=True)
            continue
        resume = (out / "checkpoints" / "latest").exists()
        print(f"{name}: {'resuming' if resume else 'starting'} ({config}, {sizes})", flush=True)
        t0 = time.time()
        if out.exists() and not resume:
            # A run that died before its first checkpoint: nothing to keep.
            shutil.rmtree(out)
        result = run_training(REPO / config, out, resume=resume, resolutions_override=sizes,
                              progress=False)
        print(f"{name}: {result.steps} steps, {(time.time() - t0) / 60:.1f} min this call", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
