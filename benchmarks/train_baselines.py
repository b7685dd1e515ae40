"""Train the reference runs on the simulated benchmark, one after another, resumably.

Each run is ``(name, config, resolutions)``; a finished run (its ``model.safetensors``
exists) is skipped, an interrupted one resumes from its last checkpoint, so re-running this
script after a stop loses nothing. The recipe of every run is its config file plus the
resolutions listed here; the run folder keeps the effective config (``run_config.json``) and
the per-step log (``log.jsonl``).

    python benchmarks/train_baselines.py --runs pp_0.250 pp_0.320 pp_0.500 mural_pp
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from mural.train.trainer import run_training

REPO = Path(__file__).resolve().parents[1]

RUNS: dict[str, tuple[str, list[float] | None, bool]] = {
    # name: (config, pillar sizes trained together, shared BN). In priority order.
    # Fixed-resolution PointPillars baselines, one model per pillar size.
    "pp_0.250": ("configs/pointpillars_synth.yaml", [0.25], False),
    "pp_0.320": ("configs/pointpillars_synth.yaml", [0.32], False),
    "pp_0.500": ("configs/pointpillars_synth.yaml", [0.5], False),
    # MURAL: one model for all three (resolution-aware BN), and the shared-BN ablation.
    "mural_pp": ("configs/pointpillars_synth.yaml", [0.25, 0.32, 0.5], False),
    "mural_pp_sharedbn": ("configs/pointpillars_synth.yaml", [0.25, 0.32, 0.5], True),
    # PillarNet: baselines and MURAL; CenterPoint at its finest.
    "pn_0.250": ("configs/pillarnet_synth.yaml", [0.25], False),
    "pn_0.320": ("configs/pillarnet_synth.yaml", [0.32], False),
    "pn_0.500": ("configs/pillarnet_synth.yaml", [0.5], False),
    "mural_pn": ("configs/pillarnet_synth.yaml", [0.25, 0.32, 0.5], False),
    "mural_pn_sharedbn": ("configs/pillarnet_synth.yaml", [0.25, 0.32, 0.5], True),
    "cp_0.250": ("configs/centerpoint_synth.yaml", [0.25], False),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    p.add_argument("--out", default=str(REPO / "runs"), help="folder of run folders (default runs/)")
    args = p.parse_args(argv)
    for name in args.runs:
        config, sizes, shared_bn = RUNS[name]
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
                              shared_bn=shared_bn, progress=False)
        print(f"{name}: {result.steps} steps, {(time.time() - t0) / 60:.1f} min this call", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
