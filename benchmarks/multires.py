"""The paper's multi-resolution accuracy tables on the simulated benchmark.

Needs finished runs of ``benchmarks/train_baselines.py``: for each architecture ``A`` in
(pp, pn), the fixed baselines ``A_0.250``, ``A_0.320``, ``A_0.500`` (those that exist are
compared), the MURAL model ``mural_A`` (three resolutions, resolution-aware BN; else the
fine-tuned ``mural_A_ft2`` or ``mural_A_ft``) and, for the ablation, its shared-BN twin
trained by the same recipe (``mural_A_sharedbn`` or ``mural_A_sharedbn_ft``). ``--mural-run``
evaluates another MURAL run instead (the shipped models are ``mural_pp_ft2`` and
``mural_pn_ft2``). A baseline or ablation run that is no longer on disk keeps its numbers
from the existing JSON (same split; evaluation is deterministic), and the table says so
(``baseline_source``, ``ablation_mural_run``).
Writes ``benchmarks/results/multires.json`` and the BN-parameter figures
``benchmarks/results/bn_parameters.png`` (pp) and ``bn_parameters_pn.png``:

- per-resolution mAP of MURAL against the separately trained baselines;
- synthesized resolutions (``--grids``) against their trained neighbours;
- without vs with resolution-aware BN (normalized to the finest baseline);
- parameter memory of MURAL against N separate models, from the real state dicts;
- the BN-parameter figure (channel means per layer against grid area).

    python benchmarks/multires.py [--grids 224,160,104] [--archs pp] [--mural-run mural_pp_ft2]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from safetensors import safe_open

sys.path.insert(0, str(Path(__file__).resolve().parent))
from baselines import evaluate_at, machine  # noqa: E402

from mural.anytime.synthesis import bn_parameter_means, synthesize  # noqa: E402
from mural.anytime.synthesis_plot import plot_bn_parameters  # noqa: E402
from mural.atomic import atomic_write_json  # noqa: E402
from mural.data.sim import recipe_frames  # noqa: E402
from mural.models.checkpoint import build_from_checkpoint  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
SIZES = ("0.250", "0.320", "0.500")
ARCHS = ("pp", "pn")
PAPER = {
    "mural_minus_baseline_pillarnet": [0.000, 0.023, -0.007],
    "normalized_without_rabn": [75, 93, 62],
    "normalized_with_rabn": [100, 99, 88],
    "param_mib_mural_vs_one": [61.378, 61.003],
}


def param_mib(ckpt: Path) -> float:
    """MiB of every tensor in the weights file (parameters and BN buffers), as stored."""
    total = 0
    with safe_open(str(ckpt), framework="pt") as f:
        for key in f.keys():  # noqa: SIM118 - safe_open has no iterator
            t = f.get_tensor(key)
            total += t.numel() * t.element_size()
    return total / 2**20


def mean_ap_at(ckpt: Path, frames, sizes) -> dict[str, float]:
    model = build_from_checkpoint(ckpt)
    out = {}
    for size in sizes:
        out[f"{float(size):.3f}"] = float(evaluate_at(model, frames, float(size))["mAP"])
    return out


def mural_run(runs: Path, prefix: str, name: str | None = None) -> Path | None:
    """The run ``name`` where given, else the first of the from-scratch MURAL run, the twice
    and the once fine-tuned one that exists."""
    for n in [name] if name else (f"mural_{prefix}", f"mural_{prefix}_ft2", f"mural_{prefix}_ft"):
        if (runs / n / "model.safetensors").exists():
            return runs / n
    return None


def baseline_maps(prefix: str, runs: Path, frames, old: dict) -> tuple[dict, dict, Path | None]:
    """Each fixed baseline's mAP: evaluated where its run is on disk, else kept from the
    earlier table on the same split (evaluation is deterministic). Returns the mAPs, where
    each came from and the finest baseline's weights (for the parameter count) if on disk."""
    maps, source, one = {}, {}, None
    for s in SIZES:
        path = runs / f"{prefix}_{s}" / "model.safetensors"
        if path.exists():
            maps[s], source[s] = mean_ap_at(path, frames, [s])[s], "evaluated"
            one = one or path
        elif s in old.get("baseline_mAP", {}):
            maps[s] = old["baseline_mAP"][s]
            source[s] = f"kept from the table of {old.get('machine', {}).get('time', '?')}"
    return maps, source, one


def arch_tables(prefix: str, runs: Path, frames, grids: str, old: dict,
                mural_name: str | None = None) -> dict | None:  # fmt: skip
    run = mural_run(runs, prefix, mural_name)
    base_map, base_source, one = baseline_maps(prefix, runs, frames, old)
    if run is None or not base_map:
        return None
    mural = run / "model.safetensors"
    mural_map = mean_ap_at(mural, frames, SIZES)
    one_mib = param_mib(one) if one else old["param_mib"]["one_baseline"]
    table: dict = {
        "mural_run": run.name,
        "baseline_mAP": base_map,
        "baseline_source": base_source,
        "mural_mAP": mural_map,
        "mural_minus_baseline": {s: mural_map[s] - base_map[s] for s in base_map},
        "param_mib": {"mural": param_mib(mural), "one_baseline": one_mib,
                      "n_baselines": len(SIZES) * one_mib},
    }
    table["param_ratio_mural_over_one"] = table["param_mib"]["mural"] / table["param_mib"]["one_baseline"]
    table |= ablation(prefix, runs, run.name, frames, base_map, mural_map, old)
    table |= synthesized_table(prefix, mural, run / "synthesized.safetensors", frames, grids,
                               mural_map)
    return table


def ablation(prefix: str, runs: Path, run_name: str, frames, base_map: dict, mural_map: dict,
             old: dict) -> dict:  # fmt: skip
    """Without vs with resolution-aware BN, the shared-BN twin trained by the same recipe
    (mural_A -> mural_A_sharedbn, mural_A_ft -> mural_A_sharedbn_ft), normalized to the
    finest baseline; kept from the earlier table when the twin is not on disk."""
    keys = ("sharedbn_run", "normalized_without_rabn", "normalized_with_rabn", "ablation_mural_run")
    shared_name = run_name.replace(f"mural_{prefix}", f"mural_{prefix}_sharedbn", 1)
    shared = runs / shared_name / "model.safetensors"
    if not (shared.exists() and "0.250" in base_map):
        kept = {k: old[k] for k in keys if k in old}
        if kept:
            kept.setdefault("ablation_mural_run", old.get("mural_run"))
        return kept
    ref = base_map["0.250"] or float("nan")
    shared_map = mean_ap_at(shared, frames, SIZES)
    return {"sharedbn_run": shared_name, "ablation_mural_run": run_name,
            "normalized_without_rabn": {s: 100 * shared_map[s] / ref for s in SIZES},
            "normalized_with_rabn": {s: 100 * mural_map[s] / ref for s in SIZES}}


def synthesized_table(prefix: str, mural: Path, out: Path, frames, grids: str,
                      mural_map: dict[str, float]) -> dict:  # fmt: skip
    """Each synthesized resolution's mAP beside its trained neighbours' (MURAL's own)."""
    report = synthesize(mural, [int(g) for g in grids.split(",")], out)
    model = build_from_checkpoint(out)
    trained = sorted((float(s), m) for s, m in mural_map.items())
    rows = {}
    for r in (r for r in model.resolutions if r.synthesized):
        finer = [m for s, m in trained if s < r.pillar_size]
        coarser = [m for s, m in trained if s > r.pillar_size]
        rows[r.name] = {
            "grid": r.grid.shape[0],
            "mAP": float(evaluate_at(model, frames, r.pillar_size)["mAP"]),
            "finer_neighbour_mAP": finer[-1] if finer else None,
            "coarser_neighbour_mAP": coarser[0] if coarser else None,
        }
    figure = "bn_parameters.png" if prefix == "pp" else f"bn_parameters_{prefix}.png"
    plot_bn_parameters(bn_parameter_means(out), RESULTS / figure)
    return {"synthesized": rows, "synthesis_clamped_variances": report.clamped, "bn_figure": figure}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs-dir", default=str(REPO / "runs"))
    p.add_argument("--grids", default="224,160,104",
                   help="grids to synthesize (default 224,160,104: 0.286, "
                   "0.4 and 0.615 m, as shipped: two between trained grids, one beyond the coarsest)")
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--archs", default=",".join(ARCHS),
                   help="architectures to evaluate (default pp,pn); the tables of the others "
                   "are kept from the existing multires.json")
    p.add_argument("--mural-run", default=None,
                   help="the MURAL run to evaluate (one architecture only; default the first "
                   "of mural_A, mural_A_ft2, mural_A_ft on disk)")
    args = p.parse_args(argv)
    archs = [a for a in args.archs.split(",") if a]
    if bad := set(archs) - set(ARCHS):
        p.error(f"--archs: unknown {sorted(bad)}; choose from {', '.join(ARCHS)}")
    if args.mural_run and len(archs) != 1:
        p.error("--mural-run names one architecture's run: give --archs too")
    frames = recipe_frames("val", args.scenes, args.frames)
    out = RESULTS / "multires.json"
    old = earlier_tables(out, len(frames))
    tables = {a: t for a, t in old.items() if a not in archs}
    for a in archs:
        table = arch_tables(a, Path(args.runs_dir), frames, args.grids, old.get(a, {}),
                            args.mural_run)
        if table is not None:
            tables[a] = table | {"machine": machine()}
    missing = [a for a in ARCHS if a not in tables]
    if len(missing) == len(ARCHS):
        print("no architecture has all its runs yet: train them with benchmarks/train_baselines.py")
        return 1
    atomic_write_json(out, {"machine": machine(), "val_frames": len(frames), "paper": PAPER,
                            "tables": {a: tables[a] for a in ARCHS if a in tables},
                            "missing": missing})
    print(f"wrote {out}")
    return 0


def earlier_tables(path: Path, val_frames: int) -> dict:
    """The tables of an earlier run on the same split, each with its machine."""
    if not path.exists():
        return {}
    old = json.loads(path.read_text())
    if old.get("val_frames") != val_frames:
        return {}  # another split size: the tables would not compare
    return {a: t | {"machine": t.get("machine", old["machine"])} for a, t in old["tables"].items()}


if __name__ == "__main__":
    sys.exit(main())
