"""Speed of the LiDAR simulator on one core: single sweep, rays/s, and 10-sweep keyframes/s.

The process is pinned to one CPU (``os.sched_setaffinity``, where the OS has it) and numpy's
thread pools are held to one thread, so embree's build threads and BLAS share that one core.
Every time is reported twice: wall clock (``*_ms`` / ``*_s``) and the process's CPU time
(``*_cpu_ms`` / ``*_cpu_s``). On a shared machine the wall clock includes waiting for the
core; the CPU time is what one free core would take (on an idle machine the two agree).
Reported, all from the same run and the same recipe:

- ``sweep_ms``: median time of one sweep (moving the meshes + casting the rays), with the
  static mesh layer already built, and the same with the static layer rebuilt every sweep
  (``sweep_cold_ms``: what a closed loop that rebuilds everything each sweep would pay);
- ``rays_per_s``: rays of a sweep / ``sweep_ms``;
- ``reference``: in the same run, the reference case of docs/DESIGN.md (one combined mesh of
  120 car-sized boxes rebuilt and cast with the same rays), and the ratios of our sweep and
  keyframe to it, which transfer between machines better than milliseconds do;
- ``keyframe_s`` and ``keyframes_per_s``: wall time per annotated keyframe with
  ``sweeps_per_keyframe`` sweeps each, keyframes ``keyframe_interval`` sweeps apart
  (so each keyframe costs that many sweep casts plus merging and annotation), world
  generation excluded and timed on its own (``world_s``).

- ``baseline`` (with ``--baseline SRC``, a directory holding another version of the
  ``mural`` package, e.g. an older checkout's ``src``): keyframe timing of both versions in
  alternating child processes (ours, baseline, ours, ...), each pinned to the same core, and
  the median of the per-round ratios ours / baseline.

    .venv/bin/python benchmarks/sim_speed.py [--recipe train] [--keyframes 6] [--baseline SRC]
writes benchmarks/results/sim_speed.json (atomically).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from datetime import UTC, datetime  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

try:  # a dependency of scikit-learn (nuscenes-devkit); the env variables above suffice without
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    from contextlib import nullcontext as threadpool_limits  # type: ignore[assignment]

from mural.atomic import atomic_write_json  # noqa: E402
from mural.data.sim.lidar import Lidar  # noqa: E402
from mural.data.sim.recipe import load_recipe  # noqa: E402
from mural.data.sim.scene import generate_world, iter_frames  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import git_commit  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "sim_speed.json"


def pin_one_core() -> str:
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity on this OS)"
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return f"pinned to cpu {cpu}"


def time_sweeps(recipe_name: str, seed: int, sweeps: int) -> dict[str, float]:
    recipe = load_recipe(recipe_name)
    rate = recipe.sensor.rate_hz
    world, ego = generate_world(recipe, seed, duration=sweeps / rate)
    lidar = Lidar(recipe.sensor)
    warm, cold, points, triangles = [], [], [], []
    for j in range(sweeps + 1):
        t = j / rate
        pose = ego.pose_at(t)
        for rebuild, bucket in ((False, warm), (True, cold)):
            if rebuild:
                world._static = None  # force the static layer to be rebuilt this sweep
            t0, c0 = time.perf_counter(), time.process_time()
            scene = world.cast_scene(t, pose[:2, 3], recipe.sensor.max_range)
            scan = lidar.cast(scene, pose, np.random.default_rng([seed, j]))
            if j:  # the first sweep builds the static layer and warms caches
                bucket.append((time.perf_counter() - t0, time.process_time() - c0))
        points.append(len(scan.points))
        triangles.append([len(layer.faces) for layer in scene.layers])
    wall, cpu = (statistics.median(x) for x in zip(*warm, strict=True))
    cold_wall, cold_cpu = (statistics.median(x) for x in zip(*cold, strict=True))
    return {
        "rays_per_sweep": lidar.num_rays,
        "points_per_sweep_mean": float(np.mean(points)),
        "triangles_static_dynamic_mean": np.mean(triangles, axis=0).tolist(),
        "objects_in_world": len(world.objects),
        "sweep_ms": 1e3 * wall,
        "sweep_cpu_ms": 1e3 * cpu,
        "sweep_cold_ms": 1e3 * cold_wall,
        "sweep_cold_cpu_ms": 1e3 * cold_cpu,
        "rays_per_s": lidar.num_rays / wall,
        "rays_per_cpu_s": lidar.num_rays / cpu,
    }


def time_reference(recipe_name: str, repeats: int = 10) -> dict[str, float]:
    """120 boxes in one mesh, rebuilt and cast every sweep (the DESIGN.md measurement)."""
    import trimesh

    from mural.data.sim.geometry import pose_from_xyz_yaw
    from mural.data.sim.lidar import CastScene, MeshLayer

    recipe = load_recipe(recipe_name)
    rng = np.random.default_rng(0)
    boxes = [trimesh.creation.box(extents=(4.6, 1.9, 1.7)) for _ in range(120)]
    for b in boxes:
        b.apply_translation((rng.uniform(-60, 60), rng.uniform(-60, 60), 0.85))
    mesh = trimesh.util.concatenate(boxes)
    lidar = Lidar(recipe.sensor)
    pose = pose_from_xyz_yaw(0.0, 0.0, recipe.sensor.height, 0.0)
    times = []
    for _ in range(repeats + 1):
        t0, c0 = time.perf_counter(), time.process_time()
        layer = MeshLayer(np.array(mesh.vertices), np.array(mesh.faces),
                          np.repeat(np.arange(120), 12))  # fmt: skip
        scene = CastScene([layer], np.full(120, 0.3), lambda xy: np.full(len(xy), 0.1))
        lidar.cast(scene, pose, rng)
        times.append((time.perf_counter() - t0, time.process_time() - c0))
    wall, cpu = (statistics.median(x) for x in zip(*times[1:], strict=True))
    return {"reference_sweep_ms": 1e3 * wall, "reference_sweep_cpu_ms": 1e3 * cpu}


def time_keyframes(recipe_name: str, seed: int, keyframes: int) -> dict[str, float]:
    recipe = load_recipe(recipe_name)
    kf = recipe.keyframes
    n_sweeps = kf.sweeps_per_keyframe + (keyframes - 1) * kf.keyframe_interval
    t0, c0 = time.perf_counter(), time.process_time()
    generate_world(recipe, seed, (n_sweeps - 1) / recipe.sensor.rate_hz)
    world_s, world_cpu = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    frames = list(iter_frames(recipe, [seed], keyframes))
    # the first keyframe casts sweeps_per_keyframe sweeps, each later one keyframe_interval
    per = (time.perf_counter() - t0 - world_s) / len(frames)
    per_cpu = (time.process_time() - c0 - world_cpu) / len(frames)
    return {
        "sweeps_per_keyframe": kf.sweeps_per_keyframe,
        "keyframe_interval": kf.keyframe_interval,
        "keyframes": len(frames),
        "boxes_per_keyframe_mean": float(np.mean([len(f.boxes) for f in frames])),
        "points_per_keyframe_mean": float(np.mean([f.cloud.num_points for f in frames])),
        "world_s": world_s,
        "world_cpu_s": world_cpu,
        "keyframe_s": per,
        "keyframe_cpu_s": per_cpu,
        "keyframes_per_s": 1.0 / per,
        "keyframes_per_cpu_s": 1.0 / per_cpu,
    }


def time_against_baseline(args: argparse.Namespace) -> dict[str, object]:
    """Keyframe CPU time of this version and of ``args.baseline``, alternating child runs."""
    times: dict[str, list[float]] = {"ours": [], "baseline": []}
    for _ in range(args.rounds):
        for label, src in (("ours", ROOT / "src"), ("baseline", args.baseline)):
            env = {**os.environ, "PYTHONPATH": str(Path(src).resolve())}
            cmd = [sys.executable, __file__, "--keyframes-json", "--recipe", args.recipe,
                   "--seed", str(args.seed), "--keyframes", str(args.keyframes)]  # fmt: skip
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            times[label].append(json.loads(out.stdout.strip().splitlines()[-1])["keyframe_cpu_s"])
    ratios = [o / b for o, b in zip(times["ours"], times["baseline"], strict=True)]
    return {
        "baseline_src": str(args.baseline),
        "rounds": args.rounds,
        "keyframe_cpu_s": times,
        "ratio_ours_over_baseline_median": statistics.median(ratios),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recipe", default="train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sweeps", type=int, default=20, help="sweeps timed one by one")
    ap.add_argument("--keyframes", type=int, default=6)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--baseline", type=Path, default=None,
                    help="directory holding another version of the mural package to time too")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds with --baseline")
    ap.add_argument("--keyframes-json", action="store_true",
                    help="only time keyframes and print them as one JSON line (child runs)")
    args = ap.parse_args()
    if args.baseline is not None and not (args.baseline / "mural" / "__init__.py").is_file():
        ap.error(f"--baseline {args.baseline}: no mural package there (expected mural/__init__.py)")
    pinned = pin_one_core()
    if args.keyframes_json:
        with threadpool_limits(1):
            print(json.dumps(time_keyframes(args.recipe, args.seed, args.keyframes)))
        return
    with threadpool_limits(1):
        sweeps = time_sweeps(args.recipe, args.seed, args.sweeps)
        frames = time_keyframes(args.recipe, args.seed, args.keyframes)
        ref = time_reference(args.recipe)
    ref["sweep_over_reference_cpu"] = sweeps["sweep_cpu_ms"] / ref["reference_sweep_cpu_ms"]
    ref["keyframe_over_reference_cpu"] = (
        1e3 * frames["keyframe_cpu_s"] / ref["reference_sweep_cpu_ms"]
    )
    payload = {
        "benchmark": "sim_speed",
        "recipe": args.recipe,
        "seed": args.seed,
        "sweep": sweeps,
        "keyframe": frames,
        "reference": ref,
        "target_keyframe_s": 0.3,
        "baseline": time_against_baseline(args) if args.baseline is not None else None,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "affinity": pinned,
            "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
            "python": sys.version.split()[0],
            "numpy": np.__version__,
        },
        "commit": git_commit(),
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    atomic_write_json(args.out, payload)
    print(json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()
