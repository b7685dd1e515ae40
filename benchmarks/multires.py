"""The paper's multi-resolution accuracy tables on the simulated benchmark.

Needs finished runs of ``benchmarks/train_baselines.py``: for each architecture ``A`` in
(pp, pn), the fixed baselines ``A_0.250``, ``A_0.320``, ``A_0.500`` (those that exist are
compared), the MURAL model ``mural_A`` (three resolutions, resolution-aware BN; else the
fine-tuned ``mural_A_ft``) and, for the ablation, its shared-BN twin trained by the same
recipe (``mural_A_sharedbn`` or ``mural_A_sharedbn_ft``).
Writes ``benchmarks/results/multires.json`` and the BN-parameter figures
``benchmarks/results/bn_parameters.png`` (pp) and ``bn_parameters_pn.png``:

- per-resolution mAP of MURAL against the separately trained baselines;
- synthesized resolutions (``--grids``) against their trained neighbours;
- without vs with resolution-aware BN (normalized to the finest baseline);
- parameter memory of MURAL against N separate models, from the real state dicts;
- the BN-parameter figure (channel means per layer against grid area).

    python benchmarks/multires.py [--grids 224,160,104] [--archs pn]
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
from mural.data.sim import iter_frames, load_recipe, recipe_seeds  # noqa: E402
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


def mural_run(runs: Path, prefix: str) -> Path | None:
    """The from-scratch MURAL run where it exists, else the fine-tuned one."""
    for name in (f"mural_{prefix}", f"mural_{prefix}_ft"):
        if (runs / name / "model.safetensors").exists():
            return runs / name
    return None


def arch_tables(prefix: str, runs: Path, frames, grids: str) -> dict | None:
    run = mural_run(runs, prefix)
    bases = {s: runs / f"{prefix}_{s}" / "model.safetensors" for s in SIZES}
    bases = {s: b for s, b in bases.items() if b.exists()}
    if run is None or not bases:
        return None
    mural = run / "model.safetensors"
    base_map = {s: mean_ap_at(p, frames, [s])[s] for s, p in bases.items()}
    mural_map = mean_ap_at(mural, frames, SIZES)
    one = bases.get("0.250") or next(iter(bases.values()))
    table: dict = {
        "mural_run": run.name,
        "baseline_mAP": base_map,
        "mural_mAP": mural_map,
        "mural_minus_baseline": {s: mural_map[s] - base_map[s] for s in base_map},
        "param_mib": {"mural": param_mib(mural), "one_baseline": param_mib(one),
                      "n_baselines": len(SIZES) * param_mib(one)},
    }
    table["param_ratio_mural_over_one"] = table["param_mib"]["mural"] / table["param_mib"]["one_baseline"]
    # the ablation trained by the same recipe: mural_A -> mural_A_sharedbn, mural_A_ft ->
    # mural_A_sharedbn_ft
    shared_name = run.name.replace(f"mural_{prefix}", f"mural_{prefix}_sharedbn", 1)
    shared = runs / shared_name / "model.safetensors"
    if shared.exists() and "0.250" in base_map:
        table["sharedbn_run"] = shared_name
        ref = base_map["0.250"] or float("nan")
        shared_map = mean_ap_at(shared, frames, SIZES)
        table["normalized_without_rabn"] = {s: 100 * shared_map[s] / ref for s in SIZES}
        table["normalized_with_rabn"] = {s: 100 * mural_map[s] / ref for s in SIZES}
    table |= synthesized_table(prefix, mural, run / "synthesized.safetensors", frames, grids,
                               mural_map)
    return table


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
    args = p.parse_args(argv)
    archs = [a for a in args.archs.split(",") if a]
    if bad := set(archs) - set(ARCHS):
        p.error(f"--archs: unknown {sorted(bad)}; choose from {', '.join(ARCHS)}")
    recipe = load_recipe("val")
    frames = list(iter_frames(recipe, recipe_seeds(recipe, args.scenes), args.frames))
    out = RESULTS / "multires.json"
    tables = kept_tables(out, archs, len(frames))
    for a in archs:
        table = arch_tables(a, Path(args.runs_dir), frames, args.grids)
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


def kept_tables(path: Path, archs: list[str], val_frames: int) -> dict:
    """The tables of architectures not evaluated now, from an earlier run on the same split."""
    if not path.exists():
        return {}
    old = json.loads(path.read_text())
    if old.get("val_frames") != val_frames:
        return {}  # another split size: the tables would not compare
    return {a: t | {"machine": t.get("machine", old["machine"])}
            for a, t in old["tables"].items() if a not in archs}


if __name__ == "__main__":
    sys.exit(main())
