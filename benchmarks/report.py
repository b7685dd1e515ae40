"""Render docs/RESULTS.md from the JSON files in benchmarks/results/.

Every number in RESULTS.md comes from one of those files; a section whose file is missing
says which script writes it. Run after any benchmark:

    python benchmarks/report.py
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path

from mural.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
DOC = REPO / "docs" / "RESULTS.md"

# The paper's "impact of pillar size mismatch" row (normalized mAP of the finest-trained model).
PAPER_MISMATCH = (100.0, 78.8, 41.0, 18.0)


def _load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _machine_line(d: dict) -> str:
    m = d.get("machine", {})
    commit = d.get("commit") or d.get("git_head") or m.get("commit", "?")
    when = d.get("timestamp") or m.get("time", "?")
    return f"_Measured {when} at commit `{str(commit)[:10]}` on {m.get('platform', '?')}._"


def sim_section(d: dict) -> list[str]:
    k, s = d["keyframe"], d["sweep"]
    return [
        "## LiDAR simulator speed (`benchmarks/sim_speed.py`)",
        "",
        _machine_line(d),
        "",
        "| measure | value |",
        "|---|---|",
        f"| rays per sweep | {s['rays_per_sweep']:,} |",
        f"| points per keyframe (10 sweeps) | {k['points_per_keyframe_mean']:,.0f} |",
        f"| one sweep, CPU ms (one core) | {s['sweep_cpu_ms']:.1f} |",
        f"| rays per CPU second | {s['rays_per_cpu_s']:,.0f} |",
        f"| 10-sweep keyframe, CPU s (target {d['target_keyframe_s']} s) | {k['keyframe_cpu_s']:.3f} |",
        f"| keyframes per CPU second | {k['keyframes_per_cpu_s']:.2f} |",
        "",
        "CPU time is quoted because the shared machine's wall clock is inflated by other load.",
        "",
    ]


def voxelize_section(d: dict) -> list[str]:
    rows = ["| case | cells | ours dynamic / spconv (1 thread) | ours capped / spconv (1 thread) "
            "| ours dynamic / spconv (2 threads) |", "|---|---|---|---|---|"]
    for r in d["results"]:
        t1, t2 = r["threads_1"], r["threads_2"]
        rows.append(
            f"| {r['case']['name']} | {r['cells']:,} | {t1['ratio_ours_dynamic_over_spconv']:.2f} "
            f"| {t1['ratio_ours_capped_over_spconv']:.2f} | {t2['ratio_ours_dynamic_over_spconv']:.2f} |"
        )
    return ["## Voxelization speed (`benchmarks/voxelize.py`)", "", _machine_line(d), "",
            f"{d['points']:,} points; ratios below 1 mean ours is faster than spconv's PointToVoxel.",
            "", *rows, ""]


def sparse_section(d: dict) -> list[str]:
    rows = ["| case | active in | native / spconv forward | native / spconv fwd+bwd |",
            "|---|---|---|---|"]
    for r in d["results"]:
        f, b = r["fwd_ms"], r["fwd_bwd_ms"]
        rows.append(f"| {r['case']} | {r['active']:,} | {f['native'] / f['spconv']:.2f} "
                    f"| {b['native'] / b['spconv']:.2f} |")
    return ["## Sparse convolution backends (`benchmarks/sparse_conv.py`)", "", _machine_line(d), "",
            "spconv runs single-threaded inside its calls (its CPU scatter-add races otherwise); "
            "ratios above 1 mean spconv is faster.", "", *rows, ""]


def baselines_section(d: dict) -> list[str]:
    lines = ["## Reference baselines on the simulated val split (`benchmarks/baselines.py`)", "",
             _machine_line(d), "",
             f"Val: recipe `{d['val']['recipe']}`, {d['val']['frames']} keyframes. mAP and NDS "
             "through the nuScenes devkit's algorithms (10 classes). Simulated data on a CPU; "
             "nuScenes numbers would need the dataset and a GPU.", "",
             "| run | arch | pillar size | mAP | NDS | car AP | median total ms | training min |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in d["runs"].items():
        own = f"{r['trained_pillar_sizes'][0]:.3f}"
        e = r["eval"][own]
        lines.append(f"| {name} | {r['arch']} | {own} | {e['mAP']:.3f} | {e['NDS']:.3f} "
                     f"| {e['AP']['car']:.3f} | {e['median_total_ms']:.0f} "
                     f"| {r['training']['minutes']:.0f} |")
    mm = d["runs"].get("pp_0.250")
    if mm and len(mm["eval"]) > 1:
        base = mm["eval"]["0.250"]["mAP"] or float("nan")
        cells = " | ".join(f"{100 * v['mAP'] / base:.1f}" for v in mm["eval"].values())
        lines += ["", "Pillar size mismatch (the 0.25 m model run at other pillar sizes, "
                  "normalized mAP):", "", "| | " + " | ".join(mm["eval"]) + " |",
                  "|---" * (len(mm["eval"]) + 1) + "|", f"| ours | {cells} |",
                  "| paper (PointPillars, 4 sizes) | " + " / ".join(map(str, PAPER_MISMATCH)) + " |"]
    return [*lines, ""]


def dense_opt_section(d: dict) -> list[str]:
    rows = ["| weights | input | crop / base | patches / base | both / base | crop width |",
            "|---|---|---|---|---|---|"]
    for weights in ("random_weights", "trained_weights"):
        for name, r in d.get(weights, {}).items():
            if not isinstance(r, dict) or "ratio_crop_over_base" not in r:
                continue
            width = sum(r["crop_width_fraction"]) / len(r["crop_width_fraction"])
            rows.append(f"| {weights.split('_')[0]} | {name} | {r['ratio_crop_over_base']:.2f} "
                        f"| {r['ratio_patches_over_base']:.2f} "
                        f"| {r['ratio_crop+patches_over_base']:.2f} | {width:.2f} |")
    ckpt = d.get("checkpoint", {}).get("kind", "none")
    return ["## Dense-CNN optimisations (`benchmarks/dense_opt.py`)", "", _machine_line(d), "",
            f"Dense + post time with each optimisation over without, PointPillars-synth at "
            f"0.25 m, {d['frames']} simulated val frames; 'trained' weights: {ckpt} "
            "(rerun with the final model for the accuracy check).", "", *rows, ""]


SECTIONS: list[tuple[str, str, Callable[[dict], list[str]]]] = [
    ("baselines", "benchmarks/baselines.py", baselines_section),
    ("sim_speed", "benchmarks/sim_speed.py", sim_section),
    ("voxelize", "benchmarks/voxelize.py", voxelize_section),
    ("sparse_conv", "benchmarks/sparse_conv.py", sparse_section),
    ("dense_opt", "benchmarks/dense_opt.py", dense_opt_section),
]


def main() -> int:
    out = ["# Results", "",
           "Generated by `benchmarks/report.py` from `benchmarks/results/*.json`; do not edit by "
           "hand. Timings are ratios measured side by side in one run unless stated; the "
           "machines are shared 2-core CPUs.", ""]
    for name, script, render in SECTIONS:
        d = _load(name)
        out += render(d) if d else [f"## {name}", "", f"Not measured yet: run `{script}`.", ""]
    atomic_write_text(DOC, "\n".join(out))
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
