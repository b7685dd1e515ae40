"""``make demo``: the main job on built-in simulated data.

Until the anytime runtime lands, the demo shows the data side end to end: a short simulated
drive, BEV pictures at three pillar sizes, an export in the nuScenes layout read back through
the official devkit, and a summary table.
"""

from __future__ import annotations

import time
from pathlib import Path

from mural.types import GridSpec

DEMO_RANGE = (-32.0, -32.0, -3.0, 32.0, 32.0, 3.0)
DEMO_PILLAR_SIZES = (0.25, 0.32, 0.5)


def run_demo(out: Path, num_keyframes: int = 6, seed: int = 0) -> None:
    from mural.data.nuscenes_export import export_nuscenes
    from mural.data.sim import load_recipe, simulate_scene
    from mural.data.sources import open_source, summarize
    from mural.viz import plot_bev_resolutions

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    recipe = load_recipe("demo")
    scene = simulate_scene(recipe, seed, num_keyframes, progress=True)
    t_sim = time.perf_counter() - t0

    grids = [GridSpec.pillars(DEMO_RANGE, s, stride=8) for s in DEMO_PILLAR_SIZES]
    pictures = [
        plot_bev_resolutions(frame, grids, out / f"bev_{i:02d}.png")
        for i, frame in enumerate(scene.keyframes[:: max(1, num_keyframes // 3)])
    ]

    export = export_nuscenes([scene], out / "nuscenes", version="v1.0-synth", overwrite=True)
    sweeps = recipe.keyframes.sweeps_per_keyframe
    summary = summarize(open_source(out / "nuscenes", sweeps=sweeps))
    print(summary.format_table())
    print(f"\nsimulated {num_keyframes} keyframes ({len(scene.sweeps)} sweeps) in {t_sim:.1f} s")
    print(f"nuScenes layout: {out / 'nuscenes'} (NuScenes(version={export.version!r}, dataroot=...))")
    for p in pictures:
        print(f"picture: {p}")
