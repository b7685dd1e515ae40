"""Render docs/RESULTS.md from the JSON files in benchmarks/results/.

Every number in RESULTS.md comes from one of those files; a section whose file is missing
says which script writes it. Run after any benchmark:

    python benchmarks/report.py
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from collections.abc import Callable
from functools import partial
from pathlib import Path

from mural.anytime.runtime import RuntimeOptions
from mural.atomic import atomic_write_text
from mural.eval.plots import ablation_table

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
DOC = REPO / "docs" / "RESULTS.md"

# The closed-loop tables of the model shipped before drive5hl (reference/mural_pp_drive.safetensors
# as committed at 69a68e1): every tracker, planner and model candidate was judged against them.
PREVIOUS = "closed_loop_69a68e1"
PREVIOUS_MODEL = "`reference/mural_pp_drive.safetensors@69a68e1`, shipped before drive5hl"
# The main closed-loop tables of drive5hl as they were before the loop's delivery fix
# (RECORD_VERSION 6) and the hazard redesign (docs/hazard_redesign.md), both after 796c89f.
OLD_LOOP = "closed_loop_796c89f"
OLD_LOOP_TITLE = " before the loop fix and the hazard redesign (796c89f)"
# The same three on the corrected loop with the first hazard redesign's gaps (landed at
# 2505318), before the second redesign moved the truck's and the jaywalker's
# (docs/hazard_redesign.md); their dense-urban and merge runs are the current tables' own.
FIRST_REDESIGN = "closed_loop_2505318"
FIRST_REDESIGN_TITLE = " with the first hazard redesign (2505318)"


def _model_change() -> str:
    """Which closed-loop sections mean which model, with each one's sha256 as its tables
    record it (the main table's and the previous model's)."""
    def sha(name: str) -> str:
        return ((_load(name) or {}).get("setup", {}).get("checkpoint_sha256") or "?")[:8]

    return ("The closed-loop model `reference/mural_pp_drive.safetensors` is drive5hl since "
            f"2026-12-25 (sha256 {sha('closed_loop')}...; `reference/README.md`). The sections "
            "headed \"Closed-loop driving\", \"Closed-loop hazards on seeds 10-29\" and "
            "\"Hazard collisions link by link\" without a model named were run with it. Every "
            "other closed-loop section measured before that date means the model shipped before "
            "it wherever it says `reference/mural_pp_drive.safetensors` or \"the shipped model\" "
            f"(sha256 {sha(f'{PREVIOUS}/closed_loop')}...: `git show 69a68e1:reference/"
            "mural_pp_drive.safetensors`); each results JSON records its checkpoint's sha256. "
            "Those three sections were also run after the closed loop's delivery fix and the "
            "second hazard redesign (`docs/hazard_redesign.md`); the sections titled "
            f"\"{OLD_LOOP_TITLE.strip()}\" hold the same three as they were before the fix, "
            f"those titled \"{FIRST_REDESIGN_TITLE.strip()}\" as they were on the corrected "
            "loop before the second redesign, and every other closed-loop section ran on the "
            "loop before the fix.")


# The paper's "impact of pillar size mismatch" row (normalized mAP of the finest-trained model).
PAPER_MISMATCH = (100.0, 78.8, 41.0, 18.0)


def _load(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _machine_line(d: dict) -> str:
    m = d.get("machine", {})
    commit = d.get("commit") or d.get("git_head") or m.get("commit", "?")
    when = d.get("timestamp") or m.get("time", "?")
    return f"_Measured {when} at commit {_commit(commit)} on {m.get('platform', '?')}._"


def _commit(commit: object) -> str:
    """A short commit; one measured with uncommitted code changes says so."""
    sha = str(commit)
    return f"`{sha[:10]}`" + (" plus uncommitted changes" if sha.endswith("+dirty") else "")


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
             "nuScenes numbers would need the dataset and a GPU. Training minutes: the sum of "
             "every step as it ran (inflated by whatever shared the 2 cores) and steps x the "
             "median step.", "",
             "| run | arch | pillar size | mAP | NDS | car AP | median total ms | training min "
             "(sum of steps) | training min (steps x median step) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in d["runs"].items():
        own = f"{r['trained_pillar_sizes'][0]:.3f}"
        e = r["eval"][own]
        lines.append(f"| {name} | {r['arch']} | {own} | {e['mAP']:.3f} | {e['NDS']:.3f} "
                     f"| {e['AP']['car']:.3f} | {e['median_total_ms']:.0f} "
                     f"| {r['training']['minutes']:.0f} "
                     f"| {_f(r['training'].get('minutes_at_median_step'), '.0f')} |")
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
    accuracy = ["| input | mAP without | mAP with both | difference | frames with identical "
                "detections |", "|---|---|---|---|---|"]
    for name, r in d.get("trained_weights", {}).items():
        if name.startswith("accuracy_"):
            accuracy.append(f"| {name.removeprefix('accuracy_')} | {r['map_base']:.4f} "
                            f"| {r['map_optimised']:.4f} | {r['map_difference']:+.2g} "
                            f"| {r['frames_with_identical_detections']}/{d['frames']} |")
    acc = ["Trained weights, devkit mAP with and without both optimisations (target: within "
           "0.005):", "", *accuracy, ""] if len(accuracy) > 2 else []
    return ["## Dense-CNN optimisations (`benchmarks/dense_opt.py`)", "", _machine_line(d), "",
            f"Dense + post time with each optimisation over without, PointPillars-synth at "
            f"0.25 m, {d['frames']} simulated val frames; 'trained' weights: {ckpt}.", "",
            *rows, "", *acc]


def _f(x: float | None, fmt: str = ".3f") -> str:
    return "n/a" if x is None else format(x, fmt)


def multires_section(d: dict) -> list[str]:
    paper = d["paper"]
    lines = ["## Multi-resolution MURAL against separate models (`benchmarks/multires.py`)", "",
             f"Simulated val split, {d['val_frames']} keyframes; mAP "
             "through the devkit's algorithms.", ""]
    for arch, t in d["tables"].items():
        sizes = list(t["mural_mAP"])
        lines += [f"### {arch} (MURAL run `{t['mural_run']}`)", ""]
        lines += [_machine_line(t if "machine" in t else d), ""]  # tables may differ in age
        lines += ["| pillar size | baseline mAP | MURAL mAP | MURAL - baseline | paper (PillarNet) |",
                  "|---|---|---|---|---|"]
        for i, s in enumerate(sizes):
            b = t["baseline_mAP"].get(s)
            diff = t["mural_minus_baseline"].get(s)
            lines.append(f"| {s} | {_f(b)} | {t['mural_mAP'][s]:.3f} | {_f(diff, '+.3f')} "
                         f"| {paper['mural_minus_baseline_pillarnet'][i]:+.3f} |")
        kept = sorted({v for v in t.get("baseline_source", {}).values() if v != "evaluated"})
        if kept:
            lines += ["", "Baselines whose runs are no longer on disk: " + "; ".join(kept)
                      + " (same split, deterministic evaluation)."]
        pm = t["param_mib"]
        lines += ["", f"Parameters: MURAL {pm['mural']:.3f} MiB against {pm['one_baseline']:.3f} "
                  f"MiB for one baseline ({t['param_ratio_mural_over_one']:.4f} x; "
                  f"{len(sizes)} separate models: {pm['n_baselines']:.3f} MiB). Paper: "
                  f"{paper['param_mib_mural_vs_one'][0]} vs 6 x {paper['param_mib_mural_vs_one'][1]} MiB.",
                  ""]
        if "normalized_without_rabn" in t:
            lines += [f"Without resolution-aware BN: run `{t.get('sharedbn_run', 'n/a')}` against "
                      f"`{t.get('ablation_mural_run', t['mural_run'])}` (same recipe, one "
                      "BatchNorm for every pillar size); normalized to the 0.25 m baseline.", "", "| normalized mAP | " + " | ".join(sizes) + " | paper |",
                      "|---" * (len(sizes) + 2) + "|"]
            for key in ("normalized_without_rabn", "normalized_with_rabn"):
                cells = " | ".join(f"{t[key][s]:.0f}" for s in sizes)
                lines.append(f"| {key.split('_', 1)[1].replace('_', ' ')} | {cells} "
                             f"| {' / '.join(map(str, paper[key]))} |")
            lines.append("")
        if "synthesized" in t:
            lines += ["Synthesized resolutions (BN parameters from a quadratic in grid area; "
                      f"`benchmarks/results/{t.get('bn_figure', 'bn_parameters.png')}`):", "",
                      "| pillar size | grid | mAP | finer trained | coarser trained |",
                      "|---|---|---|---|---|"]
            for name, r in t["synthesized"].items():
                lines.append(f"| {name} | {r['grid']} | {r['mAP']:.3f} "
                             f"| {_f(r['finer_neighbour_mAP'])} | {_f(r['coarser_neighbour_mAP'])} |")
            lines += ["", f"Variances clamped positive: {t['synthesis_clamped_variances']}.", ""]
    if d.get("missing"):
        lines += [f"Not yet trained: {', '.join(d['missing'])} (see benchmarks/train_baselines.py).", ""]
    return lines


#: latency.json files from before it recorded ``calibration.pass_merge``
OLD_PASS_MERGE = "dense and post: each sample's minimum over them; PFE and sparse: the first pass's"


def latency_section(d: dict) -> list[str]:
    lines = ["## Latency prediction and scheduling overhead (`benchmarks/latency.py`)", "",
             _machine_line(d), "", f"Model: {d['model']} ({d['arch']}); calibration "
             f"{d['calibration']['samples_per_resolution']} samples per resolution on train "
             f"frames in {d['calibration'].get('passes', 1)} pass(es) ("
             f"{d['calibration'].get('pass_merge', OLD_PASS_MERGE)}); "
             f"{d['val_frames']} val frames per resolution"
             f"{' timed between calibration samples (`--interleave`)' if d.get('interleaved') else ''}"
             "; torch on "
             f"{d.get('machine', {}).get('threads', '?')} thread(s). p95 of |predicted - "
             "measured| in ms (`benchmarks/results/latency_error_cdf.png`). Dense error: median of "
             "predicted (the stage's calibration p99) - measured, how far the p99 stands above "
             "the typical dense time; noise floor: p95 of |rerun - run| / sqrt 2 of one frame's "
             "end-to-end time, what even a perfect predictor would miss by (over the median "
             "e2e: the least share of it the e2e MURAL p95 could reach on this host).", "",
             *_host_drift_lines(d, "the errors below measure the host, not the predictor"),
             "| resolution | sparse MURAL | sparse history | e2e MURAL | e2e history "
             "| median e2e ms | e2e MURAL p95 / median e2e | dense error ms | noise floor ms "
             "| noise floor / median e2e |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in d["resolutions"].items():
        e = r["p95_abs_error_ms"]
        dense = r.get("median_stage_error_ms", {}).get("dense")
        floor = r.get("e2e_noise_floor_p95_ms")
        lines.append(f"| {name} | {e['sparse_mural']:.1f} | {e['sparse_history']:.1f} "
                     f"| {e['e2e_mural']:.1f} | {e['e2e_history']:.1f} | {r['median_e2e_ms']:.0f} "
                     f"| {r['e2e_mural_p95_over_median_e2e']:.3f} | {_f(dense, '.1f')} "
                     f"| {_f(floor, '.1f')} "
                     f"| {_f(None if floor is None else floor / r['median_e2e_ms'], '.3f')} |")
    lines += _fit_loss_table(d)
    lines += _drift_table(d)
    lines += ["", "| scheduler variant | median ms per frame | share of finest median e2e |",
              "|---|---|---|"]
    for k, v in d["overhead_ms"].items():
        lines.append(f"| {k} | {v:.2f} | {100 * d['overhead_share_of_finest_median_e2e'][k]:.1f}% |")
    return [*lines, "", "Paper: DS overhead 3.23 ms for PillarNet on a Jetson Orin.", ""]


def _host_drift_lines(d: dict, consequence: str) -> list[str]:
    """The host probe's verdict (``benchmarks/host_drift.py``); runs made before it had none."""
    h = d.get("host_drift")
    if h is None:
        return ["Host probe: not recorded (this run predates `benchmarks/host_drift.py`).", ""]
    meds = ", ".join(f"{b['label']} {b['median_ms']:.1f} ms{_steal(b.get('steal_share'))}"
                     for b in h["blocks"])
    verdict = "steady" if h["ok"] else f"**DRIFTED: {consequence}**"
    lines = [f"Host probe ({h['resolution']} m, one val frame end to end): {meds}; drift "
             f"{100 * h['drift']:.1f}% against a tolerance of {100 * h['tolerance']:.0f}%: {verdict}."]
    if phases := h.get("phase_steal"):
        lines.append("CPU steal (the hypervisor's share of the VM's CPU time): " + ", ".join(
            f"{_pct(v)} over {k}" for k, v in phases.items()) + ".")
    return [*lines, ""]


def _steal(share: float | None) -> str:
    """A probe block's steal share (runs before it was recorded have none)."""
    return "" if share is None else f" (steal {_pct(share)})"


def _fit_loss_table(d: dict) -> list[str]:
    """MURAL's errors with its quadratics fitted by Huber's loss (used) and by least squares."""
    rows = [(n, r) for n, r in d["resolutions"].items() if "median_sparse_error_ms" in r]
    if not rows:
        return []
    lines = ["", "MURAL's fits, Huber's loss (used) against least squares, on the same samples and "
             "frames: p95 |error| and median signed error (predicted - measured) in ms.", "",
             "| resolution | sparse p95 Huber | sparse p95 least squares | sparse median Huber "
             "| sparse median least squares | e2e p95 Huber | e2e p95 least squares |",
             "|---|---|---|---|---|---|---|"]
    for name, r in rows:
        e, m = r["p95_abs_error_ms"], r["median_sparse_error_ms"]
        lines.append(f"| {name} | {e['sparse_mural']:.1f} | {e['sparse_mural_ls']:.1f} "
                     f"| {m['sparse_mural']:+.1f} | {m['sparse_mural_ls']:+.1f} "
                     f"| {e['e2e_mural']:.1f} | {e['e2e_mural_ls']:.1f} |")
    return lines


def _drift_table(d: dict) -> list[str]:
    """MURAL's errors with and without the drift correction the runtime applies."""
    rows = [(n, r) for n, r in d["resolutions"].items()
            if "e2e_mural_drift_p95_over_median_e2e" in r]
    if not rows:
        return []
    lines = ["", "MURAL without and with the drift correction (`DriftCorrected`, the "
             "runtime's `drift_alpha`, on in its measured timing: pfe and sparse scaled by how "
             "much slower or faster than the fits recent runs were), on the same frames: "
             "sparse p95 |error| and "
             "median signed error in ms, end-to-end p95 |error| as a share of the median "
             "end-to-end.", "",
             "| resolution | sparse p95 | sparse p95 drift-corrected | sparse median "
             "| sparse median drift-corrected | e2e p95 / median e2e "
             "| drift-corrected e2e p95 / median e2e |",
             "|---|---|---|---|---|---|---|"]
    for name, r in rows:
        e, m = r["p95_abs_error_ms"], r["median_sparse_error_ms"]
        lines.append(f"| {name} | {e['sparse_mural']:.1f} | {e['sparse_mural_drift']:.1f} "
                     f"| {m['sparse_mural']:+.1f} | {m['sparse_mural_drift']:+.1f} "
                     f"| {r['e2e_mural_p95_over_median_e2e']:.3f} "
                     f"| {r['e2e_mural_drift_p95_over_median_e2e']:.3f} |")
    return lines


def malloc_policy_section(d: dict) -> list[str]:
    lines = ["## Frame-time jitter from the C allocator (`benchmarks/malloc_policy.py`)", "",
             _machine_line(d), "", f"Model: {d['checkpoint']}; the full runtime over a "
             f"simulated val drive, deadlines {d['deadlines_ms']} ms in turn, in fresh processes "
             "with glibc's default malloc policy (off) and with `keep_freed_memory` (on), "
             "alternating. Per resolution MURAL chose: pfe ms, pfe prediction error (measured - "
             "predicted, p95; the latency file was calibrated with the policy on), minor page "
             "faults per frame.", "",
             "| resolution | policy | frames | pfe median | pfe p95 | pfe error p95 "
             "| faults median | faults p95 |", "|---|---|---|---|---|---|---|---|"]
    for policy in ("off", "on"):
        for res, r in d["policies"][policy].items():
            lines.append(
                f"| {res} | {policy} | {r['frames']} | {r['pfe_ms']['median']:.1f} "
                f"| {r['pfe_ms']['p95']:.1f} | {r['pfe_error_ms']['p95']:.1f} "
                f"| {r['faults']['median']:.0f} | {r['faults']['p95']:.0f} |")
    return [*lines, ""]


def thread_jitter_section(d: dict) -> list[str]:
    lines = ["## Frame-time spread on one and two torch threads (`benchmarks/thread_jitter.py`)",
             "", _machine_line(d), "", f"Model: {d['checkpoint']} at {d['resolution']} m; the "
             f"same val frames end to end, in blocks of {d['block']} runs alternating between "
             "thread counts. On a shared 2-core machine this spread bounds how well a latency "
             "prediction can do, and which count is steadier changes with the host's load; the "
             "latency benchmark, the deadline sweeps and `make demo` run one thread.", "",
             "| threads | runs | median ms | p5 ms | p95 ms | p95 / median |",
             "|---|---|---|---|---|---|"]
    for n, r in d["threads"].items():
        lines.append(f"| {n} | {r['runs']} | {r['median_ms']:.1f} | {r['p5_ms']:.1f} "
                     f"| {r['p95_ms']:.1f} | {r['p95_over_median']:.2f} |")
    return [*lines, ""]


def host_watch_section(d: dict) -> list[str]:
    s = d["summary"]
    rho = s["spearman_median_vs_steal"]
    steal = s["mean_steal_share"]
    minutes = d["blocks"][-1]["minute"] if d["blocks"] else 0.0
    return ["## The host's speed and its CPU steal (`benchmarks/host_watch.py`)", "",
            _machine_line(d), "",
            f"Model: {d['checkpoint']} at {d['resolution']} m, one val frame end to end, "
            f"{d['runs_per_block']} runs a block, blocks back to back for {minutes:.1f} minutes "
            f"({d['threads']} torch thread(s)). Steal: of the VM's CPU time in the block, the "
            "part the hypervisor gave to other guests.", "",
            "| blocks | fastest ms | slowest ms | slowest / fastest | mean steal | max steal "
            "| rank correlation, median vs steal |", "|---|---|---|---|---|---|---|",
            f"| {s['blocks']} | {s['fastest_ms']:.1f} | {s['slowest_ms']:.1f} "
            f"| {s['slowest_over_fastest']:.2f} | {_pct(steal)} | {_pct(s['max_steal_share'])} "
            f"| {'n/a' if rho is None else f'{rho:.2f}'} |", "",
            "Figure: `benchmarks/results/host_watch.png` (block median and steal over time).", ""]


def _pct(share: float | None) -> str:
    return "n/a" if share is None else f"{100 * share:.1f}%"


def deadlines_section(d: dict, folder: str) -> list[str]:
    ds = [f"{x:.0f} ms" for x in d["deadlines_ms"]]
    ref = d["reference"]
    timing = "" if d["timing"] == "measured" else f", {d['timing']} timing"
    lines = [f"## Open loop under deadlines, {d['arch']}{timing} (`benchmarks/deadlines.py`)", "",
             f"_Measured {d['created']}"
             + (f" at commit {_commit(d['commit'])}" if d.get("commit") else "")
             + f" on {d['machine'].get('platform', '?')}, "
             f"{d['machine'].get('torch_threads')} torch threads._", "",
             f"{d['num_frames']} simulated val keyframes in drive order, one every "
             f"{1e3 * d['period_s']:.0f} ms of scene time, {d['timing']} timing; a late result "
             "is discarded and the last on-time one (forecast where forecasting is on) stands "
             f"in. Reference (100): {ref['method']} with no deadline, mAP {_f(ref['mean_ap'])}."
             + (f" Fixed baselines: {d['fixed_source']}." if d.get("fixed_source") else ""),
             "", *(_host_drift_lines(d, "the misses below measure the host as much as the "
                                        "scheduler") if d["timing"] == "measured" else []),
             "mAP per deadline:", "", "| method | " + " | ".join(ds) + " |",
             "|---" * (len(ds) + 1) + "|"]
    for m in d["methods"]:
        lines.append(f"| {m['method']} | " + " | ".join(_f(p["mean_ap"]) for p in m["points"]) + " |")
    lines += ["", "Miss rate (%) and mean end-to-end ms:", "", "| method | " + " | ".join(ds) + " |",
              "|---" * (len(ds) + 1) + "|"]
    for m in d["methods"]:
        lines.append(f"| {m['method']} | " + " | ".join(
            f"{100 * p['miss_rate']:.0f}% / {_f(p['mean_latency_s'] and 1e3 * p['mean_latency_s'], '.0f')}"
            for p in m["points"]) + " |")
    mural = next((m for m in d["methods"] if m["method"] == "mural"), None)
    if mural:
        lines += ["", "Resolutions MURAL chose (share of frames):", ""]
        for p in mural["points"]:
            sel = ", ".join(f"{k} m {100 * v:.0f}%" for k, v in sorted(p["selection"].items()))
            lines.append(f"- {1e3 * p['deadline_s']:.0f} ms: {sel}")
    lines += late_frames_table(d.get("mural_late_frames") or {})
    lines += ["", "Ablation (paper: SS, DS, DS-APS, DS-APS-DCO, DS-APS-DCO-FRC):", "",
              ablation_table(d).strip()]
    return [*lines, "", f"Figures: `benchmarks/results/{folder}/accuracy_vs_deadline.png`, "
            "`selection_rates.png`; tables `ablation.md`, `miss_rates.md` beside them.", ""]


def runtime_ab_section(d: dict) -> list[str]:
    """MURAL runtime variants side by side in measured timing."""
    default = RuntimeOptions().to_dict()
    opts = {n: {k: v for k, v in o.items() if v != default.get(k)} for n, o in d["variants"].items()}
    deadlines = [q["deadline_s"] for q in d["results"][0]["points"]]
    lines = ["## Runtime variants side by side, measured (`benchmarks/runtime_ab.py`)", "",
             f"_{d['created']}, {_commit(d['commit'])}, {d['threads']} thread(s), "
             f"`{d['checkpoint']}`, {d['num_frames']} val frames; every variant on every frame, "
             "interleaved, with one latency file: mAP / miss rate per deadline. Across a row "
             "is a setting's effect under the same host; between columns the host's phase "
             "changes too._", "",
             "| variant | " + " | ".join(f"{1e3 * x:.0f} ms" for x in deadlines) + " |",
             "|---" * (len(deadlines) + 1) + "|"]
    for r in d["results"]:
        changed = ", ".join(f"{k}={v}" for k, v in opts.get(r["method"], {}).items())
        cells = " | ".join(f"{q['mean_ap']:.3f} / {q['miss_rate']:.2f}" for q in r["points"])
        lines.append(f"| {r['method']}{f' ({changed})' if changed else ''} | {cells} |")
    return [*lines, ""]


def late_frames_table(late: dict) -> list[str]:
    """MURAL's late frames per deadline, from the sweep's per-frame traces."""
    if not late:
        return []
    lines = ["", "MURAL's late frames (from the per-frame traces): median measured - predicted "
             "ms per stage over them; 'nothing fit': the coarsest ran as no resolution was "
             "predicted to fit.", "",
             "| deadline | late | nothing fit | median ms late | pfe | sparse | dense | post |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for ms, x in late.items():
        over = x["median_over_ms"]
        lines.append(f"| {ms} ms | {x['late']} | {x['nothing_fit']} | "
                     f"{_f(x['median_late_by_ms'], '.1f')} | "
                     + " | ".join(_f(over[st], "+.1f") for st in ("pfe", "sparse", "dense", "post"))
                     + " |")
    return lines


def _closed_loop_tables(path: Path) -> list[str]:
    """A closed_loop.md's tables, their headings one level down to sit under a section's."""
    lines = path.read_text().strip().splitlines()
    return [("###" + ln[2:]) if ln.startswith("## ") else ln for ln in lines
            if not ln.startswith("# ")]


def closed_loop_section(d: dict, folder: str = "", title: str = "") -> list[str]:
    # The tables are rendered by the benchmark itself (mural.closedloop.report) from the same
    # records as closed_loop.json; repeated here so RESULTS.md is the one page to read.
    setup = d.get("setup", {})
    body = _closed_loop_tables(RESULTS / folder / "closed_loop.md")
    return [f"## Closed-loop driving{title} (`benchmarks/closed_loop.py`)", "",
            f"_Measured {d['created']}; {d['seeds']} seed(s) per hazard scenario, "
            f"{d.get('dense_seeds', d['seeds'])} in dense urban, methods "
            f"{', '.join(d['methods_run'])}; emulated detection latency._", "",
            f"Model `{setup.get('checkpoint')}`; `fixed:SIZE` is the same model held at one "
            "trained pillar size (not a separately trained model). The tracker weighs the "
            f"detector's velocities with a noise of {_f(setup.get('detector_vel_sigma'), '.2f')} "
            "m/s (the model's measured mAVE; `n/a`: the tracker's own 1 m/s). Simulated worlds, "
            "detectors trained on simulated data; a real vehicle or AWSIM/Autoware as in the "
            "paper would need those.", "", *body, "", *_spelled_out_targets(d), "",
            f"Picture strip of one run: `{(RESULTS / folder / 'closed_loop_strip.png').relative_to(REPO)}`; latency per "
            "method: `closed_loop_latency.png`.", ""]


def _spelled_out_targets(d: dict) -> list[str]:
    """The issue's own form of "no fixed size is good at both", recomputed from the table's
    rows, so that tables written before the check existed show it too."""
    from mural.closedloop.report import target_checks

    c = target_checks(d["methods"])
    if "finest_fixed_collides" not in c or "coarsest_fixed_stalls_or_slow" not in c:
        return []
    return [f"The issue spells the fixed sizes' target out as: the finest collides in the "
            f"hazards ({c['finest_fixed_collides']}) and the coarsest stalls or is slow in dense "
            f"urban, over 1.15x the finest ({c['coarsest_fixed_stalls_or_slow']}). "
            f"`no_fixed_good_at_both` asks the same of every fixed size "
            f"({c['no_fixed_good_at_both']}; good at both: "
            f"{', '.join(c['fixed_good_at_both']) or 'none'})."]


def closed_loop_more_section(d: dict, folder: str, main_name: str = "closed_loop",
                             title: str = "") -> list[str]:
    """The closed loop's hazards on more seeds than the evaluation's ten, same setup."""
    tables = (RESULTS / folder / "closed_loop.md").read_text().strip().splitlines()
    body = [line for line in tables if not line.startswith(("# ", "## ", "- ", "Targets:"))]
    body = [line for i, line in enumerate(body) if line or (i and body[i - 1])]  # one blank
    while body and not body[-1]:
        body.pop()
    last = d["first_seed"] + d["seeds"] - 1
    lines = [f"## Closed-loop hazards on seeds {d['first_seed']}-{last}{title} "
             "(`benchmarks/closed_loop.py`)", "",
             f"_Measured {d['created']}; the evaluation's setup (model "
             f"`{d['setup'].get('checkpoint')}`, profile `{d['setup'].get('latency_file')}`, "
             f"emulated latency) on the {d['seeds']} seeds after its ten, for how often each "
             "method collides: hazard scenarios only, so the dense-urban columns are empty._",
             "", *body]
    main = _load(main_name)
    if main and main.get("first_seed") == 0 and main.get("seeds") == d["first_seed"]:
        both = {m: (main["methods"][m]["hazard"]["collisions"] + x["hazard"]["collisions"],
                    main["methods"][m]["hazard"]["runs"] + x["hazard"]["runs"])
                for m, x in d["methods"].items() if m in main["methods"]}
        lines += ["", f"With the evaluation's seeds 0-{d['first_seed'] - 1} (the table above), "
                  f"hazard collisions over seeds 0-{last}, with 95% Wilson intervals of the rate: "
                  f"{', '.join(f'{m} {_rate_with_interval(*kn)}' for m, kn in both.items())}."]
        if "mural" in both:
            if fixed := {m: kn for m, kn in both.items() if m.startswith("fixed:")}:
                lines += ["", _fisher_against({**fixed, "mural": both["mural"]}, "mural",
                                              "MURAL's")]
            (k, n), target_runs = both["mural"], main["methods"]["mural"]["hazard"]["runs"]
            clear = (1 - k / n) ** target_runs
            verdict = ("meeting it with confidence needs a rate several times lower, not one "
                       "lucky set of seeds" if clear < 0.5 else
                       "at this rate the target is met more often than not, and missed often "
                       "enough that one set of seeds shows little either way")
            lines += ["", f"At MURAL's rate over these {n} runs, {k}/{n}, a set of "
                      f"{target_runs} runs with no collision (the "
                      f"target, on seeds 0-{d['first_seed'] - 1}) comes about {clear:.0%} of the "
                      f"time: {verdict}."]
    return [*lines, ""]


def collision_anatomy_section(d: dict, title: str = "") -> list[str]:
    """Each hazard collision's chain (mural.closedloop.anatomy), counted by verdict per
    method, and MURAL's listed one by one."""
    from mural.closedloop.anatomy import STOPPED_LATE, VERDICTS, verdict_counts
    from mural.closedloop.report import collision_rows

    last = d["first_seed"] + d["seeds"] - 1
    lines = [f"## Hazard collisions link by link, seeds {d['first_seed']}-{last}{title} "
             "(`benchmarks/closed_loop.py`, `mural.closedloop.anatomy`)", "",
             f"_Measured {d['created']}; the evaluation's setup (model "
             f"`{d['setup'].get('checkpoint')}`, profile `{d['setup'].get('latency_file')}`, "
             "emulated latency), hazards only. Each collision's chain: the hazard's manoeuvre "
             "starts; a box first lies on it (within 2 m) in a run of frames the tracker "
             "would confirm, and reaches the tracker after the job's latency; the tracker can "
             "confirm it at the run's second delivery; the planner first commands a stop. "
             "The verdict names the first link from which a full brake (7 m/s^2) could no "
             "longer have stopped the ego within what it drove before the hit: `detected too "
             "late`, `confirmed too late`, or, when the confirmation still left room, `tracked "
             "in time, stopped late` (the time went in reading the track as a conflict). The "
             "check leaves the hazard's motion as it was, so room to stop is necessary for "
             "avoiding the hit, not sufficient._", "",
             "| method | collisions | " + " | ".join(VERDICTS) +
             " | median delivery to stop (s) |", "|---|---:|" + "---:|" * len(VERDICTS) + "---:|"]
    rows = d["collisions"]
    counts = verdict_counts(rows)
    none = dict.fromkeys(VERDICTS, 0)
    for m, x in d["methods"].items():
        waits = [a["stop_at"] - a["delivered_at"] for a in rows if a["method"] == m
                 and a["stop_at"] is not None and a["delivered_at"] is not None]
        lines.append(f"| {m} | {x['hazard']['collisions']}/{x['hazard']['runs']} | "
                     + " | ".join(map(str, counts.get(m, none).values()))
                     + f" | {_f(statistics.median(waits) if waits else None, '.2f')} |")
    lines += ["", "Collisions that came after a confirmed track with room to stop: "
              + ", ".join(f"{m} {counts.get(m, none)[STOPPED_LATE]} of "
                          f"{x['hazard']['collisions']}" for m, x in d["methods"].items()) + "."]
    mural = [a for a in rows if a["method"] == "mural"]
    reads = [a.get("read_as") or "unknown" for a in mural if a["verdict"] == STOPPED_LATE]
    if reads:
        lines += ["", "How the planner read the hazard's track on most plan steps from its "
                  "confirmation to the stop, in MURAL's collisions of that kind: "
                  + ", ".join(f"{r} {reads.count(r)}" for r in dict.fromkeys(reads))
                  + " (held still: the walking-pace rule, or a vehicle's speed within its "
                  "noise; moving clear: extrapolated, but not into the corridor)."]
    if mural:
        lines += ["", "MURAL's collisions (s of sim time; brake / left: the metres a full "
                  "brake from that link needs, and what the ego drove from it to the hit):", "",
                  *collision_rows(mural)]
    return [*lines, ""]


def hazard_evidence_section(d: dict, name: str) -> list[str]:
    """What the boxes and the tracks said of the hazard before the stop, hit or not
    (mural.closedloop.evidence), per scenario and outcome; the script's picture beside its
    JSON (``name``.png)."""
    lines = [f"## What the detector said of the hazard, {d['method']} "
             "(`benchmarks/hazard_evidence.py`)", "",
             f"_Measured {d['created']}; every hazard run of `{d['method']}` in "
             f"`{d['results']}`, run again with `mural.closedloop.evidence.EvidenceLog` "
             "watching (each ended as its results say). Per run, from the hazard's start to "
             "the planner's first stop for its track (or the hit), the medians over its "
             "delivered results: how much farther from the ego's path the box on the hazard "
             "stood than the truth at its keyframe (lag; negative: nearer, as a truck boxed by "
             "the front it has out of the alley), and the speed towards the path of "
             "the truth, of the detector's own velocity and of the confirmed track the planner "
             "read. The table gives the medians of those over the runs._", "",
             "| scenario | outcome | runs | never stopped for it | start to stop (s) | box lag (m) "
             "| true towards path (m/s) | detector's (m/s) | track's (m/s) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for key, g in d["by_outcome"].items():
        scenario, outcome = key.split(" ", 1)
        lines.append(f"| {scenario} | {outcome} | {g['runs']} | {g['never_reacted']} | "
                     f"{_f(g['reaction_s'], '.2f')} | {_f(g['lag_m'], '.2f')} | "
                     f"{_f(g['true_toward'], '.2f')} | {_f(g['box_toward'], '.2f')} | "
                     f"{_f(g['track_toward'], '.2f')} |")
    shares = [g["box_toward"] / g["true_toward"] for g in d["by_outcome"].values()
              if g["box_toward"] is not None and g["true_toward"]]
    if shares:
        lines += ["", f"Per row, the detector's speed towards the path was {min(shares):.0%} to "
                  f"{max(shares):.0%} of the truth's."]
    if (RESULTS / f"{name}.png").exists():
        lines += ["", "Each collision's evidence (truth, boxes at their keyframes, the track "
                  "at each delivery; green: the stop for it, red: the hit):", "",
                  f"![the hazard's offset from the path and speed towards it before each "
                  f"collision](../benchmarks/results/{name}.png)"]
    return [*lines, ""]


def velocity_reading_section(d: dict, name: str = "velocity_reading",
                             title: str = "How the detector reads motion along the road and "
                             "across it") -> list[str]:
    """How each model reads moving objects' velocity, along the sensor's x and across it."""
    lines = [f"## {title} (`benchmarks/velocity_reading.py`)", "",
             f"_Measured {d['created']} on {d['frames']} keyframes of `{d['cache']}` at "
             f"{d['pillar_size']} m. Every moving object (at least "
             f"{d['rule']['min_speed']} m/s, {d['rule']['min_points']} points) with the nearest "
             f"detection of its class scored {d['rule']['min_score']} or more within "
             f"{d['rule']['max_dist']} m; along: moving mostly along the sensor's x. Read share: "
             "the detector's velocity along the true one over the true speed (1: right, 0: "
             "still), median over the objects found; error: median |predicted - true|; "
             "silent: found objects whose velocity is its branch's output bias alone (every "
             "hidden unit off around the peak: no gradient reaches the branch from them)._", "",
             "| model | class | direction | moving | found | silent | true speed (m/s) "
             "| read share | error (m/s) |", "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for m in d["models"]:
        for r in m["readings"]:
            lines.append(f"| {m['label']} | {r['name']} | {r['direction']} | {r['moving']} | "
                         f"{r['found']} | {r['silent']} | {_f(r['true_speed'], '.2f')} | "
                         f"{_f(r['read_share'], '.2f')} | {_f(r['error'], '.2f')} |")
    if (RESULTS / f"{name}.png").exists():
        lines += ["", "![read share per class and direction, one bar per model]"
                  f"(../benchmarks/results/{name}.png)"]
    return [*lines, ""]


def _share_cells(reading: dict) -> list[str]:
    """Held-out read shares (all, along, across) of a head or probe reading, as table cells."""
    by = {r["direction"]: r for r in reading["held_out"]}
    return [f"{_f(by[d]['read_share'], '.2f')} ({by[d]['moving']})" for d in ("all", "along", "across")]


def velocity_probe_section(d: dict, name: str = "velocity_probe",
                           title: str = "Does the head or the features limit the motion read?"
                           ) -> list[str]:
    """The head's velocity reading against linear probes on each layer, on held-out frames."""
    lines = [f"## {title} (`benchmarks/velocity_probe.py`)",
             "", f"_Measured {d['created']} at {d['pillar_size']} m. Each model's maps sampled "
             "at the centre cells of the annotated objects (5 or more points) of "
             f"{d['frames']} keyframes of `{d['fit_cache']}`, where a ridge probe per layer "
             "(penalty by leave-one-out there) is fitted to the true velocity, then read on "
             f"{d['frames']} keyframes of `{d['test_cache']}`. head: the model's own velocity at "
             "the same cells; encoder: a 5x5 patch of the encoder's BEV map; backbone: the BEV "
             "backbone's output, the head's input; shared: the head's shared conv, every "
             "branch's input. Cells: median read share on the held-out frames (1: right, 0: "
             "still), moving objects in brackets._", "",
             "| model | class | reading | all | along | across |", "|---|---|---|---:|---:|---:|"]
    for m in d["models"]:
        for c in m["classes"]:
            readings = [("head", c["head"])] + [(f"probe: {p['layer']}", p) for p in c["probes"]]
            for reading, r in readings:
                lines.append(f"| {m['label']} | {c['class']} | {reading} | "
                             + " | ".join(_share_cells(r)) + " |")
    if (RESULTS / f"{name}.png").exists():
        lines += ["", "![held-out read share: the head's own and each layer's probe]"
                  f"(../benchmarks/results/{name}.png)"]
    return [*lines, ""]


def _rate_with_interval(k: int, n: int) -> str:
    """``k/n (rate %, low-high %)``: the 95% Wilson score interval, which stays inside 0-100%
    and is not degenerate at 0 collisions, as the normal approximation is."""
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    return f"{k}/{n} ({k / n:.0%}, {ci.low:.0%}-{ci.high:.0%})"


def _hazard_cells(hazard: dict) -> tuple[list[str], str]:
    """A hazard summary's collisions per scenario (jaywalker, merge, truck) and its most-used
    size with its share of the frames."""
    per = hazard["per_scenario"]
    cells = [f"{per[k]['collisions']}/{per[k]['runs']}" for k in ("jaywalker", "merge", "truck")]
    size, share = max(hazard["resolution_share"].items(), key=lambda kv: kv[1])
    return cells, f"{size} m ({share:.0%})"


def _dense_cells(dense: dict) -> str:
    """A dense-urban summary's completed runs, median time (s) and FP rate (%) as table cells."""
    fp = dense.get("fp_rate")
    return (f"{dense['completed']}/{dense['runs']} | {_f(dense['median_time_s'], '.2f')} | "
            f"{_f(None if fp is None else 100 * fp, '.1f')}")


def own_vel_sigma_section(d: dict) -> list[str]:
    """The shipped model on the evaluation's seeds with its own measured velocity noise (the
    CLI's default), beside the main table's judged setting."""
    dense = _load("drive5hl_measured_sigma/eval_dense") or {"methods": {}, "checks": {}}
    main = _load("closed_loop") or {"setup": {}}
    h, dn = d["methods"]["mural"]["hazard"], dense["methods"].get("mural", {}).get("dense", {})
    return ["## Closed loop: the shipped model with its own measured velocity noise "
            "(`benchmarks/closed_loop.py --vel-sigma measured`)", "",
            f"_Measured {d['created']}; seeds 0-9, MURAL (and fixed 0.25 m in dense urban), the "
            f"main table's setup but the tracker's detector-velocity noise at the model's own "
            f"mAVE, {_f(d['setup'].get('detector_vel_sigma'), '.2f')} m/s (the main table: "
            f"{_f(main['setup'].get('detector_vel_sigma'), '.2f')}, the value every candidate was "
            "judged with)._", "",
            "| hazards | jaywalker / merge / truck | dense completed | dense median (s) | "
            "dense FP (%) | over fixed 0.25 m |", "|---" * 6 + "|",
            f"| {h['collisions']}/{h['runs']} | {' / '.join(_hazard_cells(h)[0])} | "
            f"{_dense_cells(dn) if dn else 'not run | - | -'} | "
            f"{_f(dense['checks'].get('mural_over_finest_median_time'), '.2f')} |", ""]


def aps_ab_section(d: dict) -> list[str]:
    """MURAL's hazards under one profile, with and without two more synthesized sizes."""
    folder = RESULTS / "closed_loop_aps_ab"
    lines = ["## Closed loop: two more synthesized sizes, one profile (`benchmarks/closed_loop.py`)",
             "", "_MURAL only, hazards, emulated latency. `eight`: `mural synthesize "
             "reference/mural_pp_drive.safetensors --grids 192,184` (0.333 and 0.348 m added), "
             "calibrated with `mural calibrate --samples 100 --passes 3` "
             "(`stage_mix_recal/profile_b_eight_slots.json`); `six`: the previous model on the "
             "same profile restricted to its six sizes (`stage_mix_recal/profile_b.json`, "
             "`--force-latency`). Seeds 0-9 (`eval`) and 10-29 (`more`)._", "",
             "| model | seeds | jaywalker | merge | truck | all | hazard latency (ms) | "
             "most-used size |", "|---" * 8 + "|"]
    for name in ("six_eval", "six_more", "eight_eval", "eight_more"):
        path = folder / f"{name}.json"
        if not path.exists():
            continue
        h = json.loads(path.read_text())["methods"]["mural"]["hazard"]
        cells, most_used = _hazard_cells(h)
        model, seeds = name.split("_")
        lines.append(f"| {model} | {seeds} | {' | '.join(cells)} | {h['collisions']}/{h['runs']} "
                     f"| {h['mean_latency_ms']:.1f} | {most_used} |")
    return [*lines, ""]


ASSOCIATION_CANDIDATES = (
    ("base", "the previous model's six sizes, its profile", "none"),
    ("assoc", "the previous model's six sizes, its profile", "0.1"),
    ("eight_assoc", "eight sizes (`--grids 192,184`), `profile_b_eight_slots.json`", "0.1"),
    ("confirm", "the previous model's six sizes, its profile",
     "0.1, confirming only (`--tentative-confirms-only`)"),
)


def association_section(d: dict) -> list[str]:
    """MURAL on selection seeds with and without the tracker's second association."""
    folder = RESULTS / "association_selection"
    lines = ["## Closed loop: the tracker's second association, chosen on selection seeds "
             "(`benchmarks/closed_loop.py`)", "",
             "_MURAL only, emulated latency, score threshold 0.3. Boxes scoring under it but at "
             "least the association score update tracks left unmatched (ByteTrack's second "
             "stage) and never start one. Hazards on seeds 2010-2029 (2000-2009 had been spent "
             "choosing the planner: the previous setup collides in none of their 30 runs), "
             "dense urban on 2000-2009; neither the evaluation's seeds nor the training "
             "drives'. Each row is `closed_loop.py --methods mural --association-score S` "
             "with the model and profile named._", "",
             "| candidate | model and profile | association score | dense completed | dense "
             "median (s) | dense FP (%) | hazards | jaywalker | merge | truck | most-used size |",
             "|---" * 11 + "|"]
    for tag, model, score in ASSOCIATION_CANDIDATES:
        haz_path, dense_path = folder / f"{tag}_haz.json", folder / f"{tag}_dense.json"
        if not haz_path.exists() or not dense_path.exists():
            continue
        h = json.loads(haz_path.read_text())["methods"]["mural"]["hazard"]
        dense = json.loads(dense_path.read_text())["methods"]["mural"]["dense"]
        cells, most_used = _hazard_cells(h)
        lines.append(f"| {tag} | {model} | {score} | {_dense_cells(dense)} | "
                     f"{h['collisions']}/{h['runs']} | {' | '.join(cells)} | {most_used} |")
    return [*lines, "", "The library default stays off (`DEFAULT_ASSOCIATION_SCORE = None`): "
            "the weak boxes kept clutter tracks alive in dense urban, and the ego stood behind "
            "them for longer (or for good, with eight sizes).", ""]


SETTING_PROBES = (  # (hazard runs, dense runs, the setting)
    ("association_selection/base_haz", "association_selection/base_dense", "the previous shipped setup"),
    ("young_hits_selection/haz", "young_hits_selection/dense",
     "`--young-hits 4`: young vehicle tracks not held still by their speed noise"),
    ("detector_velocity_selection/haz", "detector_velocity_selection/dense",
     "`--no-detector-velocity`: the filter measures positions only"),
    ("score_noise_selection/nsa_haz", "score_noise_selection/nsa_dense",
     "`--score-noise`: a box's measurement noise times 1 - its score (StrongSORT's NSA "
     "Kalman filter)"),
    ("score_noise_selection/nsa_eq_haz", "score_noise_selection/nsa_eq_dense",
     "`--score-noise --score-noise-ref 0.65`: the same, rescaled so that a box scoring 0.65 "
     "keeps the plain filter's noise (weaker ones get more, more confident ones less)"),
    ("score_noise_selection/nsa_pos_haz", "score_noise_selection/nsa_pos_dense",
     "`--score-noise --score-noise-positions-only`: positions only, velocities keep the "
     "measured noise"),
    ("pedestrian_threshold_selection/ped25_haz", "pedestrian_threshold_selection/ped25_dense",
     "`--score-threshold 0.3,pedestrian=0.25`"),
    ("pedestrian_threshold_selection/ped20_haz", "pedestrian_threshold_selection/ped20_dense",
     "`--score-threshold 0.3,pedestrian=0.2`"),
    ("mural_trained_selection/haz", "mural_trained_selection/dense",
     "`--methods mural:trained`: the scheduler over the trained sizes only (synthesized "
     "ones left out)"),
    ("drive5_selection/haz", "drive5_selection/dense",
     "`--checkpoint runs/mural_pp_drive5/synth.safetensors --force-latency`: the model "
     "retrained (`train_baselines.py --runs mural_pp_drive5`, then `mural synthesize --grids "
     "224,160,104` as the previous one), the previous setup otherwise"),
    ("drive54_selection/haz", "drive54_selection/dense",
     "`--checkpoint runs/mural_pp_drive54/synth.safetensors --force-latency`: drive5 with "
     "0.4 m trained as well (`train_baselines.py --runs mural_pp_drive54`, then `mural "
     "synthesize --grids 224,104`), the previous setup otherwise"),
    ("drive5_eight_selection/haz", "drive5_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive5/synth8.safetensors --latency "
     "stage_mix_recal/profile_b_eight_slots.json --force-latency`: drive5 with the previous model's "
     "eight sizes' slots (`mural synthesize --grids 224,160,104,192,184`) on their profile"),
    ("drive6_eight_selection/haz", "drive6_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive6/synth8.safetensors`, `profile_b_eight_slots.json`: "
     "drive5 after a second cycle at half the LR (`train_baselines.py --runs "
     "mural_pp_drive6`), the eight sizes of drive5's row"),
    ("drive7_eight_selection/haz", "drive7_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive7/synth8.safetensors`, `profile_b_eight_slots.json`: "
     "drive5 after a second cycle at half the LR on 24 new drives of each hazard (seeds "
     "1024-1047; `train_baselines.py --runs mural_pp_drive7`), the eight sizes of drive5's "
     "row"),
    ("soup67_eight_selection/haz", "soup67_eight_selection/dense",
     "`--checkpoint runs/soup67/synth8.safetensors`, `profile_b_eight_slots.json`: the "
     "average of drive6's and drive7's weights (`benchmarks/average_weights.py`, a model "
     "soup), the eight sizes of drive5's row"),
    ("accel6_selection/haz", "accel6_selection/dense",
     "`--accel-sigma 6`: the tracker's process noise (white acceleration) 6 m/s^2 instead of "
     "3, so that a track's velocity follows a manoeuvre's start sooner"),
    ("per_class_vel_selection/haz", "per_class_vel_selection/dense",
     "`--vel-sigma measured-per-class`: the tracker weighs each box's velocity by its "
     "class's measured AVE (on the same val keyframes as `measured`, recorded in the runs' "
     "setup) instead of the mean over classes"),
    ("soup567_eight_selection/haz", "soup567_eight_selection/dense",
     "`--checkpoint runs/soup567/synth8.safetensors`, `profile_b_eight_slots.json`: the "
     "average of drive5's, drive6's and drive7's weights, the eight sizes of drive5's row"),
    ("drive5v_eight_selection/haz", "drive5v_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive5v/synth8.safetensors`, `profile_b_eight_slots.json`: "
     "drive6 with the velocity weighted as the box in the loss (`train_baselines.py --runs "
     "mural_pp_drive5v`: code weights 1 for all ten channels), the eight sizes of drive5's row"),
    ("drive5r_eight_selection/haz", "drive5r_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive5r/synth8.safetensors`, `profile_b_eight_slots.json`: "
     "drive5v with the training's global rotation drawn over the full circle (`train_baselines.py "
     "--runs mural_pp_drive5r`), the eight sizes of drive5's row"),
    ("drive5h_eight_selection/haz", "drive5h_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive5h/synth8.safetensors`, `profile_b_eight_slots.json`: "
     "drive5v's head trained one more epoch with the encoder and backbone frozen "
     "(`train_baselines.py --runs mural_pp_drive5h`), the eight sizes of drive5's row"),
    ("drive5l_eight_selection/haz", "drive5l_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive5l/synth8.safetensors`, `profile_b_eight_slots.json`: "
     "drive5v with a 0.1 LeakyReLU slope in the head's attribute branches "
     "(`train_baselines.py --runs mural_pp_drive5l`), the eight sizes of drive5's row"),
    ("drive5h2_eight_selection/haz", "drive5h2_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive5h2/synth8.safetensors`, `profile_b_eight_slots.json`: "
     "drive5h's head trained two more epochs with the encoder and backbone frozen "
     "(`train_baselines.py --runs mural_pp_drive5h2`), the eight sizes of drive5's row"),
    ("drive5hl_eight_selection/haz", "drive5hl_eight_selection/dense",
     "`--checkpoint runs/mural_pp_drive5hl/synth8.safetensors`, `profile_b_eight_slots.json`: "
     "drive5h2 with drive5l's leak, its head trained two more epochs with the encoder and "
     "backbone frozen (`train_baselines.py --runs mural_pp_drive5hl`), the eight sizes of "
     "drive5's row"),
    ("along_velocity_selection/haz", "along_velocity_selection/dense",
     "`--velocity-along-only`: the tracker measures only the detector velocity's component "
     "along the ego's heading, the motion across it comes from the positions (the model "
     "reads crossing motion as still: `hazard_evidence.py`)"),
)


def _mural_of(run: dict) -> dict:
    """The MURAL row of a MURAL-only run: ``mural``, else ``mural:trained``."""
    methods = run["methods"]
    return methods["mural"] if "mural" in methods else methods["mural:trained"]


def setting_probes_section(d: dict) -> list[str]:
    """Tracker and planner settings tried on the selection seeds, beside the setup shipped then."""
    lines = ["## Closed loop: tracker, planner and threshold settings tried on the selection seeds "
             "(`benchmarks/closed_loop.py`)", "",
             "_MURAL only, the previous model (unless a row names another) and its profile "
             "(`closed_loop_latency_profile.json`), emulated latency; hazards "
             "on seeds 2010-2029, dense urban on 2000-2009, as in the association's selection. "
             "None of them is on by default._", "",
             "| setting | hazards | jaywalker | merge | truck | dense completed | dense median "
             "(s) | dense FP (%) |", "|---" * 8 + "|"]
    rows = []  # (setting, hazard summary, dense summary)
    for haz_name, dense_name, what in SETTING_PROBES:
        haz, dense = _load(haz_name), _load(dense_name)
        if not haz or not dense:
            continue
        h, dn = _mural_of(haz)["hazard"], _mural_of(dense)["dense"]
        rows.append((what, h, dn))
        cells, _ = _hazard_cells(h)
        lines.append(f"| {what} | {h['collisions']}/{h['runs']} | {' | '.join(cells)} | "
                     f"{_dense_cells(dn)} |")
    return [*lines, "", *_probe_verdict(rows), *_score_noise_eval_lines()]


def _probe_verdict(rows: list[tuple[str, dict, dict]]) -> list[str]:
    """Which settings pass the selection rule (the first row is the previous shipped setup): every
    dense-urban run completed, its median within 10% of that setup's, and fewer hazard
    collisions than it."""
    if not rows:
        return []
    _, h0, d0 = rows[0]
    passed = [what for what, h, dn in rows[1:]
              if dn["completed"] == dn["runs"] and dn["median_time_s"] <= 1.1 * d0["median_time_s"]
              and h["collisions"] < h0["collisions"]]
    return ["The rule for a setting to go on to the evaluation's seeds: every dense-urban run "
            "completed, the median within 10% of the previous shipped setup's, then fewer hazard "
            f"collisions than its {h0['collisions']}/{h0['runs']}. Passed: "
            f"{'; '.join(passed) if passed else 'none'}.", ""]


def _score_noise_eval_lines() -> list[str]:
    """Dense urban on the evaluation's seeds with ``--score-noise``, beside the main table."""
    nsa, base = _load("score_noise_selection/nsa_eval_dense"), _load(f"{PREVIOUS}/closed_loop")
    if not nsa or not base:
        return []

    (m1, f1), (m0, f0) = [[d["methods"][m]["dense"]["median_time_s"] for m in ("mural", "fixed:0.25")]
                          for d in (nsa, base)]
    verdict = "meets" if nsa["checks"]["mural_within_15pct_of_finest"] else "misses"
    return [f"`--score-noise` (positions and velocities) on the evaluation's seeds 0-9, dense "
            f"urban only "
            f"(`closed_loop.py --score-noise --methods mural,fixed:0.25 --scenarios "
            f"dense_urban`): median {m1:.2f} s for MURAL and {f1:.2f} s for fixed 0.25 m, "
            f"{nsa['checks']['mural_over_finest_median_time']:.2f}x; without it (the main "
            f"table) {m0:.2f} s and {f0:.2f} s, {base['checks']['mural_over_finest_median_time']:.2f}x:"
            f" with it MURAL {verdict} the target of 15%.", ""]


def _ratio(row: dict, key: str) -> str:
    """``key`` of ``row`` out of its runs; ``not run`` without runs."""
    return f"{row[key]}/{row['runs']}" if row.get("runs") else "not run"


def association_eval_section(d: dict) -> list[str]:
    """The evaluation's seeds with the second association on, beside the table without it."""
    folder = RESULTS / "association_selection"
    without = _load(f"{PREVIOUS}/closed_loop") or {"methods": {}}
    dense_path = folder / "eval_dense.json"
    dense = json.loads(dense_path.read_text())["methods"] if dense_path.exists() else {}
    lines = ["## Closed loop: the evaluation's seeds with the second association "
             "(`benchmarks/closed_loop.py --association-score 0.1`)", "",
             f"_Measured {d['created']}; seeds 0-9, the evaluation's setup otherwise. It ran "
             "while the selection above did, so its first dense-urban runs were seen before "
             "the choice. `without`: the main closed-loop table. Dense urban was run for "
             "MURAL and the finest fixed size only; the oracles have no weak boxes._", "",
             "| method | hazards with | hazards without | dense completed with | dense median "
             "with (s) | dense completed without | dense median without (s) |", "|---" * 7 + "|"]
    for m, x in d["methods"].items():
        h, old = x["hazard"], without["methods"].get(m, {})
        oh, od, nd = old.get("hazard", {}), old.get("dense", {}), dense.get(m, {}).get("dense", {})
        lines.append(f"| {m} | {h['collisions']}/{h['runs']} | {_ratio(oh, 'collisions')} | "
                     f"{_ratio(nd, 'completed')} | {_f(nd.get('median_time_s'), '.2f')} | "
                     f"{_ratio(od, 'completed')} | {_f(od.get('median_time_s'), '.2f')} |")
    more, before = _load("association_selection/eval_more_haz"), _load(f"{PREVIOUS}/seeds10_29/closed_loop")
    if more and before:
        h, b = more["methods"]["mural"]["hazard"], before["methods"]["mural"]["hazard"]
        cells, _ = _hazard_cells(h)
        lines += ["", f"MURAL on seeds {more['first_seed']}-{more['first_seed'] + more['seeds'] - 1} "
                  f"with 0.1: {h['collisions']}/{h['runs']} (jaywalker, merge, truck: "
                  f"{', '.join(cells)}); without: {b['collisions']}/{b['runs']}."]
    return [*lines, ""]


def pedestrian_threshold_eval_section(d: dict) -> list[str]:
    """The evaluation's seeds with the pedestrian threshold chosen on the selection seeds,
    beside the main table (its hazard and dense JSONs hold whichever methods had finished)."""
    haz = d["methods"]
    dense_run = _load("pedestrian_threshold_selection/eval_dense") or {"methods": {}, "checks": {}}
    dense = dense_run["methods"]
    main = (_load(f"{PREVIOUS}/closed_loop") or {"methods": {}})["methods"]
    lines = [f"## Closed loop: the evaluation's seeds with `--score-threshold {d['setup']['score_threshold']}`"
             " (`benchmarks/closed_loop.py`)", "",
             f"_Measured {d['created']}; seeds 0-9, the evaluation's setup otherwise, after the "
             "choice on the selection seeds (the section of settings tried). `without`: the "
             "main closed-loop table; `not run`: not finished when the report was written._", "",
             "| method | hazards with | hazards without | jaywalker / merge / truck with | dense "
             "completed with | dense median with (s) | dense median without (s) |",
             "|---" * 7 + "|"]
    for m in dict.fromkeys([*haz, *dense]):
        h, dn = haz.get(m, {}).get("hazard", {}), dense.get(m, {}).get("dense", {})
        old = main.get(m, {})
        cells = " / ".join(_hazard_cells(h)[0]) if h.get("runs") else "not run"
        lines.append(f"| {m} | {_ratio(h, 'collisions')} | "
                     f"{_ratio(old.get('hazard', {}), 'collisions')} | {cells} | "
                     f"{_ratio(dn, 'completed')} | {_f(dn.get('median_time_s'), '.2f')} | "
                     f"{_f(old.get('dense', {}).get('median_time_s'), '.2f')} |")
    ratio = dense_run["checks"].get("mural_over_finest_median_time")
    if ratio is not None:
        lines += ["", f"MURAL's dense-urban median over the finest fixed size's with it: "
                  f"{ratio:.2f}x (target: within 1.15x)."]
    return [*lines, ""]


RETRAINED = (  # (the model as the table names it, its results folder)
    ("mural_pp_drive5", "drive5_selection"),
    ("mural_pp_drive54", "drive54_selection"),
    ("mural_pp_drive5, eight sizes (`synth8`, `profile_b_eight_slots.json`)",
     "drive5_eight_selection"),
    ("mural_pp_drive6, eight sizes (`synth8`, `profile_b_eight_slots.json`)",
     "drive6_eight_selection"),
    ("mural_pp_drive7, eight sizes (`synth8`, `profile_b_eight_slots.json`)",
     "drive7_eight_selection"),
    ("soup of drive6 and drive7, eight sizes (`synth8`, `profile_b_eight_slots.json`)",
     "soup67_eight_selection"),
    ("soup of drive5, drive6 and drive7, eight sizes (`synth8`, `profile_b_eight_slots.json`)",
     "soup567_eight_selection"),
    ("the previous model, the tracker's process noise doubled (`--accel-sigma 6`)",
     "accel6_selection"),
    ("the previous model, the detector's velocity measured along the ego's heading only "
     "(`--velocity-along-only`)", "along_velocity_selection"),
    ("mural_pp_drive5v (drive6, velocity weighted as the box), eight sizes (`synth8`, "
     "`profile_b_eight_slots.json`)", "drive5v_eight_selection"),
    ("mural_pp_drive5r (drive5v, rotations over the full circle), eight sizes (`synth8`, "
     "`profile_b_eight_slots.json`)", "drive5r_eight_selection"),
    ("mural_pp_drive5h (drive5v, its head trained again with the backbone frozen), eight sizes "
     "(`synth8`, `profile_b_eight_slots.json`)", "drive5h_eight_selection"),
    ("mural_pp_drive5l (drive5v, a leak in the head's attribute branches), eight sizes "
     "(`synth8`, `profile_b_eight_slots.json`)", "drive5l_eight_selection"),
    ("mural_pp_drive5h2 (drive5h, its head trained two more epochs), eight sizes "
     "(`synth8`, `profile_b_eight_slots.json`)", "drive5h2_eight_selection"),
    ("mural_pp_drive5hl (drive5h2 with the leak, its head trained two more epochs), eight "
     "sizes (`synth8`, `profile_b_eight_slots.json`)", "drive5hl_eight_selection"),
)


def retrained_eval_section(d: dict) -> list[str]:
    """The retrained drive models that passed the selection rule, on the evaluation's seeds,
    beside the one shipped before drive5hl (the main table for seeds 0-9, the seeds 10-29 table for the rest)."""
    parts = ("haz", "eval_haz", "more_haz", "eval_dense")
    loaded = [(name, [_load(f"{folder}/{part}") for part in parts]) for name, folder in RETRAINED]
    runs = [(name, sel, haz, more, dense or {"methods": {}, "checks": {}})
            for name, (sel, haz, more, dense) in loaded if haz]
    previous = _load(f"{PREVIOUS}/closed_loop") or {"methods": {}, "checks": {}}
    selection = _load("association_selection/base_haz")
    previous_more = _load(f"{PREVIOUS}/seeds10_29/closed_loop")
    when = ", ".join(f"{name} {haz['created']}" for name, _, haz, _, _ in runs)
    lines = ["## Closed loop: the retrained drive models (and other candidates) on the "
             "evaluation's seeds (`benchmarks/closed_loop.py --checkpoint "
             "runs/RUN/synth*.safetensors --force-latency`, `benchmarks/closed_loop_candidate.py`)",
             "",
             f"_Measured {when}; MURAL (and, in dense urban, fixed 0.25 m of the same "
             "checkpoint and profile), the setup shipped then otherwise (the previous model's "
             "profile, `closed_loop_latency_profile.json`, unless the row names another), each after passing the "
             "selection rule (the section of settings tried). The rule set before these runs "
             "was to ship one only with no hazard collision on seeds 0-9 and dense urban "
             "within 1.15x: drive5hl was the first to meet it and is the shipped model since "
             f"2026-12-25; `previous`: {PREVIOUS_MODEL}. Total: the hazard collisions over the "
             "selection seeds and both evaluation sets._", "",
             "| model | hazards 0-9 | jaywalker / merge / truck | hazards 10-29 | total | dense "
             "completed | dense median (s) | dense FP (%) | fixed 0.25 m dense median (s) | "
             "ratio |", "|---" * 10 + "|"]
    totals: dict[str, tuple[int, int]] = {}
    for name, sel, haz, haz_more, dn in [*runs, ("previous", selection, previous, previous_more,
                                                 previous)]:
        h = _mural_of(haz)["hazard"]
        hm = _mural_of(haz_more)["hazard"] if haz_more else {}
        total = _hazard_total([sel, haz, haz_more]) if sel and haz_more else "n/a"
        if sel and haz_more:
            totals[name] = _hazard_counts([sel, haz, haz_more])
        md = dn["methods"].get("mural", {}).get("dense", {})
        fd = dn["methods"].get("fixed:0.25", {}).get("dense", {})
        ratio = dn["checks"].get("mural_over_finest_median_time")
        lines.append(f"| {name} | {_ratio(h, 'collisions')} | {' / '.join(_hazard_cells(h)[0])} | "
                     f"{_ratio(hm, 'collisions')} | {total} | "
                     f"{_dense_cells(md) if md else 'not run | - | -'} | "
                     f"{_f(fd.get('median_time_s'), '.2f')} | {_f(ratio, '.2f')} |")
    if "previous" in totals and len(totals) > 1:
        lines += ["", _fisher_against(totals, "previous")]
    return [*lines, ""]


def _hazard_counts(runs: list[dict]) -> tuple[int, int]:
    """MURAL's hazard collisions and runs over several runs."""
    hazards = [_mural_of(r)["hazard"] for r in runs]
    return sum(h["collisions"] for h in hazards), sum(h["runs"] for h in hazards)


def _hazard_total(runs: list[dict]) -> str:
    """MURAL's hazard collisions over several runs, as ``collisions/runs``."""
    return "{}/{}".format(*_hazard_counts(runs))


def _fisher_against(totals: dict[str, tuple[int, int]], reference: str,
                    label: str | None = None) -> str:
    """Each total's two-sided Fisher exact p against ``reference``'s (called ``label``,
    default "the REFERENCE model's"), as one sentence."""
    from scipy.stats import fisher_exact

    k0, n0 = totals[reference]
    label = label or f"the {reference} model's"
    ps = {name: fisher_exact([[k, n - k], [k0, n0 - k0]]).pvalue
          for name, (k, n) in totals.items() if name != reference}
    return (f"Each total against {label} {k0}/{n0} by Fisher's exact test "
            "(two-sided): " + "; ".join(f"{name} p = {p:.2f}" for name, p in ps.items())
            + (". None differs at the 5% level." if all(p >= 0.05 for p in ps.values())
               else "."))


def mural_trained_eval_section(d: dict) -> list[str]:
    """``mural:trained`` on the evaluation's seeds, beside the main table's MURAL and fixed
    sizes (the same checkpoint and setup)."""
    dense = _load("mural_trained_selection/eval_dense") or {"methods": {}}
    more = _load("mural_trained_selection/more_haz")
    main = (_load(f"{PREVIOUS}/closed_loop") or {"methods": {}})["methods"]
    lines = ["## Closed loop: the evaluation's seeds with the synthesized sizes left out "
             "(`benchmarks/closed_loop.py --methods mural:trained`)", "",
             f"_Measured {d['created']}; seeds 0-9, the evaluation's setup, after the choice on "
             "the selection seeds (the section of settings tried); the other rows are the main "
             "closed-loop table's. Ratio: dense-urban median over fixed 0.25 m's (target: "
             "within 1.15x)._", "",
             "| method | hazards | jaywalker / merge / truck | dense completed | dense median (s) "
             "| dense FP (%) | ratio |", "|---" * 7 + "|"]
    rows = {"mural:trained": {"hazard": d["methods"]["mural:trained"]["hazard"],
                              "dense": dense["methods"].get("mural:trained", {}).get("dense", {})},
            **{m: main[m] for m in ("mural", "fixed:0.25", "fixed:0.32", "fixed:0.5") if m in main}}
    finest = main.get("fixed:0.25", {}).get("dense", {}).get("median_time_s")
    for m, x in rows.items():
        h, dn = x["hazard"], x["dense"]
        ratio = dn["median_time_s"] / finest if dn.get("median_time_s") and finest else None
        lines.append(f"| {m} | {_ratio(h, 'collisions')} | {' / '.join(_hazard_cells(h)[0])} | "
                     f"{_dense_cells(dn) if dn else 'not run | - | -'} | {_f(ratio, '.3f')} |")
    before = _load(f"{PREVIOUS}/seeds10_29/closed_loop")
    if more and before:
        h, b = more["methods"]["mural:trained"]["hazard"], before["methods"]["mural"]["hazard"]
        lines += ["", f"Seeds {more['first_seed']}-{more['first_seed'] + more['seeds'] - 1}: "
                  f"{h['collisions']}/{h['runs']} (jaywalker / merge / truck "
                  f"{' / '.join(_hazard_cells(h)[0])}); `mural` {b['collisions']}/{b['runs']} "
                  f"({' / '.join(_hazard_cells(b)[0])})."]
    return [*lines, ""]


def score_threshold_section(d: dict) -> list[str]:
    """The closed loop's score threshold, chosen on seeds the evaluation does not use."""
    seeds = d["seeds"]
    sizing = {"latest": "latest yaw", "narrowest": "least-reaching recent yaw (`still_narrowest_yaw`)"}
    yaw = sizing.get(d.get("still_yaw", "latest"), d.get("still_yaw"))
    scope = " (ahead of the bumper, not oncoming)" if d.get("hold_ahead_only") else ""
    hold = f", stop hold {d['stop_hold']:g} s{scope}" if d.get("stop_hold") else ""
    creep = (f"creeping past still vehicles beside the lane at {d['creep_speed']:g} m/s"
             if d.get("creep_speed") else "stopping for still vehicles beside the lane (no creep)")
    lines = [f"## Closed-loop score threshold: still vehicles sized by their {yaw}, {creep}{hold} "
             "(`benchmarks/score_threshold.py`)", "",
             f"_Measured {d['created']}; method {d['method']}, seeds {seeds[0]}-{seeds[-1]} "
             "(not the evaluation's 0-9, not the drive model's training drives); emulated "
             f"latency. Rule: {d['rule']}._", "",
             "| threshold | dense completed | dense median time (s) | dense FP rate (%) "
             "| hazard collisions | truck | merge | jaywalker |", "|---" * 8 + "|"]
    for t, r in d["thresholds"].items():
        dense, haz = r["dense"], r["hazard"]
        per = haz.get("per_scenario", {})
        cells = [f"{per[s]['collisions']}/{per[s]['runs']}" if s in per else "n/a"
                 for s in ("truck", "merge", "jaywalker")]
        lines.append(f"| {t} | {_dense_cells(dense)} "
                     f"| {haz['collisions']}/{haz['runs']} | {' | '.join(cells)} |")
    return [*lines, "", f"Chosen: {d['chosen']}; the library default (`DEFAULT_SCORE`): "
            f"{d['default_score']}.", ""]


def hazard_visibility_section(d: dict) -> list[str]:
    """Detection delay from each hazard's emergence, per resolution, latency set aside."""
    sizes = sorted({s for run in d["runs"] for s in run["reaction"]})
    which = ", synthesized sizes too" if d.get("sizes") == "all" else ""
    lines = [f"## Hazard visibility: `{d['checkpoint']}`{which} (`benchmarks/hazard_visibility.py`)",
             "",
             f"Seconds from a hazard's emergence to its first detection (score at least "
             f"{d['score_threshold']}, centre within {d['match_dist_m']} m), the model run with "
             "no latency on every keyframe of a 50 ms oracle drive; `never`: not detected.", "",
             "| scenario | seed | emerges at (s) | " + " | ".join(f"{s} m" for s in sizes) + " |",
             "|---" * (len(sizes) + 3) + "|"]
    for run in d["runs"]:
        r = run["reaction"]
        delays = [_f(r[s]["delay_s"], ".1f").replace("n/a", "never") for s in sizes]
        lines.append(f"| {run['scenario']} | {run['seed']} | {_f(r[sizes[0]]['emerged_at'], '.1f')} "
                     f"| {' | '.join(delays)} |")
    scenarios = sorted({run["scenario"] for run in d["runs"]})
    if len(d["runs"]) > 2 * len(scenarios):  # enough seeds for a summary row per scenario
        lines += ["", "Per scenario, the median delay over the seeds (a `never` counts as the "
                  "longest) and how many seeds never detected it:", "",
                  "| scenario | " + " | ".join(f"{s} m" for s in sizes) + " |",
                  "|---" * (len(sizes) + 1) + "|"]
        for name in scenarios:
            runs = [run["reaction"] for run in d["runs"] if run["scenario"] == name]
            cells = []
            for size in sizes:
                delays = [r[size]["delay_s"] for r in runs]
                never = sum(x is None for x in delays)
                med = statistics.median([math.inf if x is None else x for x in delays])
                cells.append(("never" if math.isinf(med) else f"{med:.2f} s") + f" ({never} never)")
            lines.append(f"| {name} | {' | '.join(cells)} |")
    return [*lines, ""]


def cut_in_section(d: dict) -> list[str]:
    """How soon each resolution reads the merge car's cut-in, latency set aside."""
    synth = set(d["synthesized"])
    # a retrained model's run is its own section, named for it
    model = "" if d["checkpoint"].startswith("reference/") else f", `{d['checkpoint']}`"
    lines = [f"## Cut-in reading per resolution: `merge` (`benchmarks/cut_in.py`{model})", "",
             f"`{d['checkpoint']}` run with no latency at every resolution on each keyframe of "
             f"the cut-in ({len(d['runs'])} seeds of a 50 ms oracle drive); the highest-scoring "
             f"detection at least {d['score_threshold']} within {d['radius_m']} m of the car. "
             f"Read delay: from the cut's start until a detection stands {d['read_shift_m']} m "
             "out of the car's lane (the truth needs about 0.2 s); lag: median true minus "
             "detected offset towards the ego's lane; flipped: heading more than 90 degrees off.",
             "", "| resolution | median read delay (s) | worst (s) | lag (m) | flipped (%) "
             "| missed (%) |", "|---" * 6 + "|"]
    for res, x in d["summary"].items():
        name = f"{res} m" + (" (synthesized)" if res in synth else "")
        worst = max(x["read_delay_s"]) if x["read_delay_s"] else None
        lines.append(f"| {name} | {_f(x['median_read_delay_s'], '.2f')} | {_f(worst, '.2f')} | "
                     f"{_f(x['lag_m'], '.2f')} | {_f(None if x['flipped'] is None else 100 * x['flipped'], '.0f')} | "
                     f"{_f(None if x['missed'] is None else 100 * x['missed'], '.0f')} |")
    return [*lines, ""]


def cut_in_speed_section(d: dict) -> list[str]:
    """The ego's speed when the merge car starts to cut in, per closed-loop method."""
    lines = ["## Speed at the cut-in: `merge` (`benchmarks/cut_in_speed.py`)", "",
             f"_Commit {d['commit']}; `{d['checkpoint']}`, the closed loop's setup (emulated "
             f"latency, `closed_loop_latency_profile.json`), seeds 0-{max(r['seed'] for r in d['runs'])}. "
             "The car cuts in once the ego is a set "
             "gap behind it, so a method that has already slowed (for anything) meets it with "
             "more room, whatever its reading of the cut itself._", "",
             "| method | collisions | median speed at the cut (m/s) | at full speed |",
             "|---|---|---|---|"]
    for m, x in d["summary"].items():
        lines.append(f"| {m} | {x['collisions']}/{x['runs']} | "
                     f"{_f(x['median_speed_at_cut_mps'], '.1f')} | {x['at_full_speed']}/{x['runs']} |")
    return [*lines, ""]


def hazard_reaction_section(d: dict, name: str = "hazard_reaction", title: str = "") -> list[str]:
    """Oracle collisions per hazard by latency and points needed: what each hazard tests."""
    table = (RESULTS / f"{name}.md").read_text().strip()
    return [f"## Hazard reaction time{title} (`benchmarks/hazard_reaction.py`)", "",
            f"_Commit {d.get('commit')}; no model: true boxes after a fixed latency. A hazard "
            "tests latency where the 150 ms column (MURAL's budget at 8 m/s) has no collision "
            "and the 250 ms one (the finest fixed size on the emulated device) has some._", "",
            table, ""]


def hazard_margin_section(d: dict) -> list[str]:
    """Critical trigger shifts by oracle: whether any timing of the hazards separates two
    latencies (docs/hazard_redesign.md's bar), and the check of the timing chosen from them."""
    table = (RESULTS / "hazard_margin.md").read_text().strip()
    lines = ["## Can harder hazards separate 150 ms from 185 ms? (`benchmarks/hazard_margin.py`)",
             "", f"_Commit {_commit(d.get('commit'))}, on the hazards as they were before the "
             "redesign; no model. The rule, written before this ran: `docs/hazard_redesign.md`. "
             "Its bar, per hazard: one timing at which the 150 ms oracle collides in none of the "
             "seeds and the 185 ms one in at least half._", "", table, ""]
    verdicts = [f"{m['scenario']} {m['best_slow_collisions_one_gap']}/{m['seeds']} "
                f"({'meets' if 2 * m['best_slow_collisions_one_gap'] >= m['seeds'] else 'misses'})"
                for m in d["summaries"] if m["slow_ms"] == 185.0]
    return [*lines, "With one trigger gap for every seed, at the least gap that keeps the 150 ms "
            "oracle clear in every seed, the 185 ms oracle collides in: " + "; ".join(verdicts)
            + ". The truck and the jaywalker started at such a gap (`scenarios.TRUCK_GAP`, "
            "`JAYWALKER_GAP`) until the second redesign (the next section); the merge keeps "
            "its seed-drawn one. The chosen gaps run by "
            "`benchmarks/hazard_reaction.py --first-seed 2020 --seeds 20 --latencies-ms "
            "150,185,250` (the merge's row there is for one gap of 7.98 m for every seed, "
            "which was not kept: its 150 ms oracle collided):", "",
            *_check_tables("hazard_redesign_check", ("truck", "merge_one_gap_jaywalker"),
                           heads=False), ""]


def shipped_selection_section(d: dict) -> list[str]:
    """The shipped setup on the selection seeds: the bars `closed_loop_candidate.py` judges a
    candidate by (fewer hazard collisions, dense urban within 10% of this median)."""
    runs = {"hazards": d, "dense urban": _load("shipped_selection/dense")}
    measured = "; ".join(f"{k} {r['created']}, seeds {r['first_seed']}-{r['first_seed'] + r['seeds'] - 1}"
                         for k, r in runs.items() if r)
    body = [ln for name in ("haz", "dense")
            for ln in _closed_loop_tables(RESULTS / "shipped_selection" / f"{name}.md")]
    return ["## The shipped setup on the selection seeds: a candidate's bars "
            "(`benchmarks/closed_loop.py`)", "",
            f"_Measured {measured}: the main table's setup, MURAL only, on the corrected loop "
            "and the second hazard redesign. `benchmarks/closed_loop_candidate.py` reads its "
            "bars from these two._", "", *body, ""]


def hazard_margin2_section(d: dict) -> list[str]:
    """The second redesign: the gap that keeps a deadline-meeting oracle clear by a margin,
    and its check at that gap and at the gap less the margin (docs/hazard_redesign.md)."""
    table = (RESULTS / "hazard_margin2.md").read_text().strip()
    return ["## The second hazard redesign: a margin for a detector that meets the deadline "
            "(`benchmarks/hazard_margin.py`)", "",
            f"_Commit {_commit(d.get('commit'))}; no model. The rule, written before this ran: "
            "`docs/hazard_redesign.md`, \"Second redesign\". Seeds 2060-2099 on the corrected "
            "loop, the truck's oracle needing 300 points of it. The chosen gap is the table's "
            f"last-but-one column ({d.get('margin_m', 0.4):g} m margin): now `scenarios.TRUCK_GAP` "
            "and `JAYWALKER_GAP`. The bisection's shifts are from the gaps it ran on, the first "
            "redesign's (22.75 m and 18.78 m); the check below ran on the chosen gaps, so its "
            "shift 0 is the chosen gap._", "", table, "",
            "The check (`benchmarks/hazard_reaction.py --first-seed 2060 --seeds 40`, at the "
            "chosen gaps, and for 150 ms at the gaps less 0.4 m; the rule's bar: 150 ms collides "
            "in none, 250 ms in at least half), each table under the line naming its seeds and "
            "shift:", "",
            *_check_tables("hazard_redesign2_check",
                           ("truck", "truck_minus0.4", "jaywalker", "jaywalker_minus0.4")), ""]


def _check_tables(folder: str, names: tuple[str, ...], heads: bool = True) -> list[str]:
    """The tables of ``hazard_reaction.py`` runs, one after another, each under its own
    first line (which says its seeds and trigger shift) where ``heads``."""
    out: list[str] = []
    for name in names:
        lines = (RESULTS / folder / f"{name}.md").read_text().splitlines()
        out += ([lines[0], ""] if heads else []) + [ln for ln in lines if ln.startswith("|")] + [""]
    return out[:-1]


def stage_mix_section(d: dict) -> list[str]:
    """Per-stage predictions of the closed loop's emulated device at every resolution."""
    from stage_mix import StageRow, table  # a sibling script (benchmarks/ is on the path)

    rows = [StageRow(**r) for r in d["rows"]]
    coarsest = [r.over_finest for r in rows if r.resolution == rows[-1].resolution]
    return ["## The closed loop's emulated device, stage by stage (`benchmarks/stage_mix.py`)", "",
            f"_{_commit(d.get('commit'))}; profile `{d['latency']}` ({d['latency_device']}), "
            f"scaled by {d['device_factor']:.3f} so that the finest size takes "
            f"{d['finest_latency_ms']:g} ms on dense urban's start keyframe without the dense "
            "crop, as the fixed baselines run it._", "",
            "MURAL's scheduler's prediction per stage (ms, the dense stage cropped as its "
            "runtime crops it) on each scenario's start keyframe; `/ finest`: the total as a "
            "share of the finest size's on the same keyframe.", "", table(rows), "",
            f"The coarsest size costs {min(coarsest):.2f} of the finest here; the paper's closed "
            f"loop ran its coarsest fixed PillarNet at {d['paper_coarsest_over_finest']:.2f} of "
            "its finest (average latencies). One factor keeps the calibrating device's stage "
            "mix, so a profile calibrated on a GPU (`benchmarks/gpu_check.py`) would show "
            "whether a GPU's mix spreads the sizes as far (the what-if device further down "
            "assumes one that does).", "", *_recalibrations(d)]


def what_if_section(d: dict) -> list[str]:
    """The closed loop on a what-if device (stage_mix.py --stage-factors), beside the table on
    the calibrated profile."""
    from stage_mix import StageRow, table

    folder = RESULTS / "stage_mix_whatif"
    mix = json.loads((folder / "stage_mix_pfe_post_0.25.json").read_text())
    rows = [StageRow(**r) for r in mix["rows"] if r["scenario"] == "dense_urban"]
    named = ", ".join(f"{k} x{v:g}" for k, v in mix["stage_factors"].items() if v != 1)
    calibrated = _load(f"{PREVIOUS}/closed_loop") or {"methods": {}}
    lines = ["## Closed loop on a what-if device: PFE and post at a quarter "
             "(`benchmarks/stage_mix.py --stage-factors`, `benchmarks/closed_loop.py`)", "",
             f"_Measured {d['created']}; an assumption, not a measurement: the committed "
             f"profile `{mix['what_if_of']}` with {named} (`{mix['latency']}`), as a GPU might "
             "shrink voxelization, PFN and NMS against the convolutions; the closed loop scales "
             "it so that the finest size still takes 250 ms. Seeds 0-9, the evaluation's setup "
             "otherwise; `calibrated`: the main closed-loop table._", "",
             "Its scheduler's prediction per stage on dense urban's start keyframe (ms), as "
             "in the section above:", "", table(rows), "",
             "| method | hazards | calibrated | jaywalker | merge | truck | hazard latency (ms) "
             "| most-used size | dense completed | dense median (s) | calibrated (s) |",
             "|---" * 11 + "|"]
    for m, x in d["methods"].items():
        h, dense = x["hazard"], x["dense"]
        old = calibrated["methods"].get(m, {})
        cells, most_used = _hazard_cells(h)
        lines.append(f"| {m} | {h['collisions']}/{h['runs']} | "
                     f"{_ratio(old.get('hazard', {}), 'collisions')} | {' | '.join(cells)} | "
                     f"{h['mean_latency_ms']:.1f} | {most_used} | {_ratio(dense, 'completed')} | "
                     f"{_f(dense.get('median_time_s'), '.2f')} | "
                     f"{_f(old.get('dense', {}).get('median_time_s'), '.2f')} |")
    c = d["checks"]
    lines += ["", f"The targets on this device: MURAL free of hazard collisions: "
              f"{c['mural_no_hazard_collision']}; its dense-urban median "
              f"{c['mural_over_finest_median_time']:.2f}x the finest fixed size's (within 15%: "
              f"{c['mural_within_15pct_of_finest']}); fixed sizes at least as good as MURAL at "
              f"both: {', '.join(c['fixed_at_least_as_good_as_mural']) or 'none'}."]
    more = _load("stage_mix_whatif/more_haz")
    if more:
        h = more["methods"]["mural"]["hazard"]
        cells, most_used = _hazard_cells(h)
        lines += ["", f"MURAL on seeds {more['first_seed']}-{more['first_seed'] + more['seeds'] - 1}"
                  f" on the what-if device: {h['collisions']}/{h['runs']} (jaywalker, merge, "
                  f"truck: {', '.join(cells)}; most-used size {most_used})."]
    return [*lines, ""]


def _recalibrations(committed: dict) -> list[str]:
    """The same keyframe under other calibrations of the same architecture (this host)."""
    from stage_mix import StageRow

    files = sorted((RESULTS / "stage_mix_recal").glob("stage_mix_*.json"))
    if not files:
        return []
    lines = ["Other calibrations of the same architecture on this host, dense urban's start "
             "keyframe, each scaled the same way (`benchmarks/results/stage_mix_recal/`):", "",
             "| profile | passes | 0.320 m (ms) | coarsest / finest |", "|---|---:|---:|---:|"]
    for d in [committed, *(json.loads(f.read_text()) for f in files)]:
        rows = [StageRow(**r) for r in d["rows"] if r["scenario"] == "dense_urban"]
        mid = next(r.total_ms for r in rows if r.resolution == "0.320")
        profile = json.loads((REPO / d["latency"]).read_text())
        passes = profile.get("passes", 1)
        lines.append(f"| `{d['latency']}` ({profile['created'][:10]}) | {passes} | {mid:.1f} | "
                     f"{rows[-1].over_finest:.2f} |")
    return [*lines, "", "At 8 m/s the budget is 150 ms: whether 0.32 m fits it on this keyframe "
            "depends on which calibration the emulated device comes from.", ""]


def _side_by_side(script: str, section: Callable[..., list[str]], name: str, title: str,
                  *runs: str) -> tuple[str, str, Callable[[dict], list[str]]]:
    """A SECTIONS entry for one more run of a per-model benchmark (velocity_reading,
    velocity_probe) on training runs' eight-size checkpoints, written to its own file."""
    models = " ".join(f"{run}=runs/mural_pp_{run}/synth8.safetensors" for run in runs)
    command = f"benchmarks/{script}.py {models} --out benchmarks/results/{name}.json"
    return name, command, partial(section, name=name, title=title)


def _kept_tables(folder: str, title: str, what: str) -> list[tuple[str, str, Callable[[dict], list[str]]]]:
    """The three main closed-loop sections (seeds 0-9, seeds 10-29, the anatomy) as kept in
    ``folder`` from an earlier model, loop or scenario version."""
    return [(f"{folder}/closed_loop", f"(the main table {what})",
             partial(closed_loop_section, folder=folder, title=title)),
            (f"{folder}/seeds10_29/closed_loop", f"(seeds 10-29 {what})",
             partial(closed_loop_more_section, folder=f"{folder}/seeds10_29",
                     main_name=f"{folder}/closed_loop", title=title)),
            (f"{folder}/collision_anatomy/closed_loop", f"(the anatomy {what})",
             partial(collision_anatomy_section, title=title))]


SECTIONS: list[tuple[str, str, Callable[[dict], list[str]]]] = [
    ("baselines", "benchmarks/baselines.py", baselines_section),
    ("sim_speed", "benchmarks/sim_speed.py", sim_section),
    ("voxelize", "benchmarks/voxelize.py", voxelize_section),
    ("sparse_conv", "benchmarks/sparse_conv.py", sparse_section),
    ("dense_opt", "benchmarks/dense_opt.py", dense_opt_section),
    ("multires", "benchmarks/multires.py", multires_section),
    ("latency", "benchmarks/latency.py", latency_section),
    ("malloc_policy", "benchmarks/malloc_policy.py", malloc_policy_section),
    ("thread_jitter", "benchmarks/thread_jitter.py", thread_jitter_section),
    ("host_watch", "benchmarks/host_watch.py --minutes 15 --out benchmarks/results",
     host_watch_section),
    # the figures of a sweep lie in the folder named like its JSON (deadlines.py --out)
    ("deadlines_pp", "benchmarks/deadlines.py", partial(deadlines_section, folder="deadlines_pp")),
    ("deadlines_pn", "benchmarks/deadlines.py --mural reference/pillarnet_synth.safetensors",
     partial(deadlines_section, folder="deadlines_pn")),
    ("deadlines_pp_emulated", "benchmarks/deadlines.py --timing emulated --out "
     "benchmarks/results/deadlines_pp_emulated --latency-dir benchmarks/results/deadlines_pp/latency "
     "--threads 1 --calib-samples 100 (auto_deadlines.json copied from deadlines_pp/)",
     partial(deadlines_section, folder="deadlines_pp_emulated")),
    ("deadlines_pn_emulated", "benchmarks/deadlines.py --mural "
     "reference/pillarnet_synth.safetensors --timing emulated --out "
     "benchmarks/results/deadlines_pn_emulated --latency-dir benchmarks/results/deadlines_pn/latency "
     "--threads 1 --calib-samples 100 --deadlines 100:220:30",
     partial(deadlines_section, folder="deadlines_pn_emulated")),
    ("runtime_ab_pp", "benchmarks/runtime_ab.py --deadlines 80,100,120,140,150 --variants mural "
     "w30:overrun_window=30 w100:overrun_window=100 m20:time_margin=0.2", runtime_ab_section),
    ("closed_loop", "benchmarks/closed_loop.py", closed_loop_section),
    ("closed_loop_seeds10_29/closed_loop", "benchmarks/closed_loop.py --scenarios "
     "truck,merge,jaywalker --first-seed 10 --seeds 20 --work W --out "
     "benchmarks/results/closed_loop_seeds10_29",
     partial(closed_loop_more_section, folder="closed_loop_seeds10_29")),
    ("collision_anatomy/closed_loop", "benchmarks/closed_loop.py --scenarios truck,merge,jaywalker "
     "--methods mural,fixed:0.25,fixed:0.32,fixed:0.5 --seeds 30 --work W --out "
     "benchmarks/results/collision_anatomy", collision_anatomy_section),
    ("shipped_selection/haz", "benchmarks/closed_loop.py (the main table's setup) --methods mural "
     "--scenarios truck,merge,jaywalker --first-seed 2010 --seeds 20, then --scenarios "
     "dense_urban --first-seed 2000 --seeds 10; each closed_loop.json copied to "
     "benchmarks/results/shipped_selection/{haz,dense}.json", shipped_selection_section),
    *_kept_tables(OLD_LOOP, OLD_LOOP_TITLE, "before the loop fix"),
    *_kept_tables(FIRST_REDESIGN, FIRST_REDESIGN_TITLE, "with the first redesign's gaps"),
    ("drive5hl_measured_sigma/eval_haz", "benchmarks/closed_loop.py (the main table's "
     "setup, --vel-sigma measured, --methods mural; dense urban with fixed:0.25 too)",
     own_vel_sigma_section),
    *_kept_tables(PREVIOUS, f" with {PREVIOUS_MODEL}", f"with {PREVIOUS_MODEL}"),
    ("hazard_evidence", "benchmarks/hazard_evidence.py --checkpoint "
     "reference/mural_pp_drive.safetensors --latency "
     "benchmarks/results/closed_loop_latency_profile.json --vel-sigma 2.567545307631307",
     partial(hazard_evidence_section, name="hazard_evidence")),
    ("hazard_evidence_fixed_0.25", "benchmarks/hazard_evidence.py (as above) --method fixed:0.25 "
     "--out benchmarks/results/hazard_evidence_fixed_0.25.json",
     partial(hazard_evidence_section, name="hazard_evidence_fixed_0.25")),
    ("velocity_reading", "benchmarks/velocity_reading.py shipped=reference/mural_pp_drive.safetensors "
     "drive6=runs/mural_pp_drive6/synth8.safetensors drive5v=runs/mural_pp_drive5v/synth8.safetensors "
     "drive5r=runs/mural_pp_drive5r/synth8.safetensors drive5h=runs/mural_pp_drive5h/synth8.safetensors",
     velocity_reading_section),
    _side_by_side("velocity_reading", velocity_reading_section, "velocity_reading_drive5l",
                  "The attribute leak's candidate (drive5l) beside drive6", "drive6", "drive5l"),
    _side_by_side("velocity_reading", velocity_reading_section, "velocity_reading_drive5h2",
                  "Two more head-only epochs (drive5h2) beside drive5h", "drive5h", "drive5h2"),
    _side_by_side("velocity_reading", velocity_reading_section, "velocity_reading_drive5hl",
                  "The leak on drive5h2's head (drive5hl) beside drive5h2", "drive5h2", "drive5hl"),
    ("velocity_probe", "benchmarks/velocity_probe.py shipped=reference/mural_pp_drive.safetensors "
     "drive6=runs/mural_pp_drive6/synth8.safetensors drive5v=runs/mural_pp_drive5v/synth8.safetensors "
     "drive5h=runs/mural_pp_drive5h/synth8.safetensors",
     velocity_probe_section),
    _side_by_side("velocity_probe", velocity_probe_section, "velocity_probe_drive5h2",
                  "Two more head-only epochs (drive5h2) against the probes", "drive5h", "drive5h2"),
    ("stage_mix", "benchmarks/stage_mix.py", stage_mix_section),
    ("closed_loop_aps_ab/six_eval", "benchmarks/closed_loop.py (see the section)", aps_ab_section),
    ("stage_mix_whatif/eval", "benchmarks/closed_loop.py --latency "
     "benchmarks/results/stage_mix_whatif/profile_pfe_post_0.25.json --methods "
     "mural,fixed:0.25,fixed:0.32,fixed:0.5", what_if_section),
    ("association_selection/base_haz", "benchmarks/closed_loop.py (see the section)",
     association_section),
    ("association_selection/eval_haz", "benchmarks/closed_loop.py --association-score 0.1 "
     "--scenarios truck,merge,jaywalker --methods mural,fixed:0.25,fixed:0.32,fixed:0.5",
     association_eval_section),
    ("young_hits_selection/haz", "benchmarks/closed_loop.py --young-hits 4 (see the section)",
     setting_probes_section),
    ("pedestrian_threshold_selection/eval_haz", "benchmarks/closed_loop.py --score-threshold "
     "0.3,pedestrian=0.25 (hazards and dense urban written apart, see the section)",
     pedestrian_threshold_eval_section),
    ("mural_trained_selection/eval_haz", "benchmarks/closed_loop.py --methods mural:trained "
     "(see the section)", mural_trained_eval_section),
    ("drive5_selection/eval_haz", "benchmarks/closed_loop.py --checkpoint "
     "runs/mural_pp_drive5/synth.safetensors --force-latency (see the section)",
     retrained_eval_section),
    ("score_threshold", "benchmarks/score_threshold.py --stop-hold 0", score_threshold_section),
    ("score_threshold_hold_ahead", "benchmarks/score_threshold.py --thresholds 0.3 0.4 --out "
     "benchmarks/results/score_threshold_hold_ahead.json", score_threshold_section),
    ("score_threshold_hold", "benchmarks/score_threshold.py --thresholds 0.3 --hold-anywhere "
     "--out benchmarks/results/score_threshold_hold.json", score_threshold_section),
    ("score_threshold_nocreep", "benchmarks/score_threshold.py --stop-hold 0 --creep-speed 0 "
     "--out benchmarks/results/score_threshold_nocreep.json", score_threshold_section),
    ("score_threshold_narrowest", "benchmarks/score_threshold.py --still-yaw narrowest "
     "--stop-hold 0 --creep-speed 0 --out benchmarks/results/score_threshold_narrowest.json",
     score_threshold_section),
    ("cut_in_speed", "benchmarks/cut_in_speed.py", cut_in_speed_section),
    ("hazard_reaction", "benchmarks/hazard_reaction.py", hazard_reaction_section),
    ("hazard_reaction_truck_points", "benchmarks/hazard_reaction.py --scenarios truck "
     "--latencies-ms 150 --min-points 200,300,600 --seeds 30 --out "
     "benchmarks/results/hazard_reaction_truck_points",
     partial(hazard_reaction_section, name="hazard_reaction_truck_points",
             title=": the truck at 150 ms by the points a detector needs")),
    (f"{FIRST_REDESIGN}/hazard_reaction", "(benchmarks/hazard_reaction.py, the first redesign's gaps)",
     partial(hazard_reaction_section, name=f"{FIRST_REDESIGN}/hazard_reaction",
             title=FIRST_REDESIGN_TITLE)),
    (f"{FIRST_REDESIGN}/hazard_reaction_truck_points", "(the same, the truck by points)",
     partial(hazard_reaction_section, name=f"{FIRST_REDESIGN}/hazard_reaction_truck_points",
             title=": the truck at 150 ms by the points a detector needs," + FIRST_REDESIGN_TITLE)),
    ("hazard_reaction_eval150", "benchmarks/hazard_reaction.py --scenarios merge,jaywalker "
     "--latencies-ms 150 --min-points 5 --seeds 30 --out benchmarks/results/hazard_reaction_eval150",
     partial(hazard_reaction_section, name="hazard_reaction_eval150",
             title=": a detector meeting the deadline on the evaluation's seeds 0-29")),
    ("hazard_margin", "benchmarks/hazard_margin.py --lo -5.5 --hi 4.5 --steps 6",
     hazard_margin_section),
    ("hazard_margin2", "benchmarks/hazard_margin.py --scenarios truck,jaywalker --latencies-ms "
     "150,185 --first-seed 2060 --seeds 40 --lo -4 --hi 4 --steps 6 --truck-points 300 --out "
     "benchmarks/results/hazard_margin2", hazard_margin2_section),
    ("hazard_visibility", "benchmarks/hazard_visibility.py --checkpoint "
     "reference/mural_pp_synth.safetensors", hazard_visibility_section),
    ("hazard_visibility_drive", "benchmarks/hazard_visibility.py --checkpoint "
     "reference/mural_pp_drive.safetensors --out benchmarks/results/hazard_visibility_drive.json",
     hazard_visibility_section),
    ("hazard_visibility_sizes", "benchmarks/hazard_visibility.py --checkpoint "
     "reference/mural_pp_drive.safetensors --scenarios truck,jaywalker --seeds 10 --sizes all "
     "--out benchmarks/results/hazard_visibility_sizes.json", hazard_visibility_section),
    ("cut_in", "benchmarks/cut_in.py --checkpoint reference/mural_pp_drive.safetensors",
     cut_in_section),
    ("drive54_selection/cut_in", "benchmarks/cut_in.py --checkpoint "
     "runs/mural_pp_drive54/synth.safetensors --out "
     "benchmarks/results/drive54_selection/cut_in.json", cut_in_section),
]


def main() -> int:
    out = ["# Results", "",
           "Generated by `benchmarks/report.py` from `benchmarks/results/*.json`; do not edit by "
           "hand. Timings are ratios measured side by side in one run unless stated; the "
           "machines are shared 2-core CPUs.", "", _model_change(), ""]
    for name, script, render in SECTIONS:
        d = _load(name)
        out += render(d) if d else [f"## {name}", "", f"Not measured yet: run `{script}`.", ""]
    atomic_write_text(DOC, "\n".join(out))
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
