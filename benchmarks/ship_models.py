"""Build the shipped reference models in ``reference/`` from finished training runs.

For each shipped model the newest finished run it is built from (``RUN/model.safetensors``,
made by ``benchmarks/train_baselines.py``) is copied, with BatchNorm slots synthesized
(:mod:`mural.anytime.synthesis`) where the model allows it: for a resolution-aware model with
three or more trained pillar sizes, one between each pair of neighbouring trained sizes
(their geometric mean) and one coarser than the coarsest (x 1.28), each snapped to a grid that
is a whole multiple of the network stride. PointPillars 0.25 / 0.32 / 0.5 m gets 0.286, 0.400
and 0.615 m (grids 224, 160, 104). A model may name more sizes: the closed-loop one adds
0.333 and 0.348 m (grids 192, 184), the sizes its latency profile and results were measured at.

Writes ``OUT/NAME.{safetensors,json}`` per model (at most 10 MB each, else it stops and says
so), ``OUT/MANIFEST.json`` (files, hashes, sizes, resolutions, the training recipe and its
wall time) and ``OUT/README.md`` generated from the manifest. A missing run is skipped with a
message; the MURAL PointPillars model is required.

    python benchmarks/ship_models.py [--runs runs/] [--out reference/]
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import repo_path  # noqa: E402
from train_baselines import RUNS, Run  # noqa: E402

from mural.anytime.synthesis import synthesize  # noqa: E402
from mural.atomic import atomic_write_bytes, atomic_write_json, atomic_write_text
from mural.models.checkpoint import (
    CheckpointMeta,
    ResolutionMeta,
    checkpoint_paths,
    load_checkpoint,
    load_meta,
    sha256_file,
)
from mural.models.config import ModelConfig
from mural.train.log import TrainingLog, TrainingLogError, read_training_log

REPO = Path(__file__).resolve().parents[1]
MAX_BYTES = 10_000_000  # per weights file: the models are committed to git
#: Ratio of the synthesized slot coarser than the coarsest trained one.
COARSE_FACTOR = 1.28
MANIFEST_VERSION = 1


class ShipError(RuntimeError):
    """A reference model that cannot be built (the message names the run and why)."""


@dataclass(frozen=True)
class Shipped:
    """One shipped model: its file stem, the runs it may come from (first found wins), and
    pillar sizes synthesized beyond the usual ones (those its latency profile and shipped
    results were measured at)."""

    name: str
    runs: tuple[str, ...]
    required: bool = False
    description: str = ""
    extra_sizes: tuple[float, ...] = ()


SHIPPED: tuple[Shipped, ...] = (
    Shipped("mural_pp_synth", ("mural_pp", "mural_pp_ft2", "mural_pp_ft"), True,
            "MURAL PointPillars: one set of weights for 0.25 / 0.32 / 0.5 m pillars "
            "(resolution-aware BatchNorm), plus synthesized resolutions"),
    Shipped("mural_pp_drive", ("mural_pp_drive5hl",), False,
            "MURAL PointPillars for the closed loop: the train recipe plus keyframes of oracle "
            "drives through the closed-loop scenarios (seeds 1000-1023; evaluation uses 0-29), "
            "its head then trained alone with a leak in its attribute branches "
            "(train_baselines.py: mural_pp_drive5hl and the runs it starts from); eight sizes, "
            "0.333 and 0.348 m synthesized beyond the usual three",
            extra_sizes=(0.333, 0.348)),
    Shipped("pillarnet_synth", ("mural_pn", "mural_pn_ft2", "mural_pn_ft", "pn_0.250"), False,
            "PillarNet (sparse 2-D pillar backbone): MURAL multi-resolution from the first of "
            "mural_pn, mural_pn_ft2, mural_pn_ft that is trained, else the fixed 0.25 m baseline"),
    Shipped("centerpoint_synth", ("mural_cp_ft", "cp_0.250"), False,
            "CenterPoint (voxel-based, sparse 3-D backbone): MURAL multi-resolution from "
            "mural_cp_ft where it is trained, else 0.25 m only; BatchNorm synthesis does not "
            "apply to voxel models"),
)


# ----------------------------------------------------------------------------- grids


def _snap(config: ModelConfig, target: float, allowed: range, held: set[int]) -> int | None:
    """The stride-multiple grid in ``allowed`` whose pillar size is nearest ``target``."""
    stride, extent = config.total_stride, config.point_range[3] - config.point_range[0]
    base = int(extent / target) // stride * stride
    options = [g for g in (base - stride, base, base + stride, base + 2 * stride)
               if g in allowed and g not in held and g >= stride]  # fmt: skip
    return min(options, key=lambda g: abs(extent / g - target)) if options else None


def synthesis_grids(config: ModelConfig, trained: list[ResolutionMeta],
                    held: list[ResolutionMeta], extra: tuple[float, ...] = ()) -> list[int]:  # fmt: skip
    """Grid sides to synthesize: between each pair of neighbouring trained sizes, one
    coarser than the coarsest (see the module doc), then the free grid nearest each of the
    ``extra`` pillar sizes."""
    by_size = sorted(trained, key=lambda r: r.pillar_size)  # finest first
    sizes = [r.pillar_size for r in by_size]
    grids = [int(r.grid[0]) for r in by_size]
    taken = {int(r.grid[0]) for r in held}
    out: list[int] = []
    for i in range(len(by_size) - 1):
        between = range(grids[i + 1] + 1, grids[i])  # strictly between the neighbours
        g = _snap(config, math.sqrt(sizes[i] * sizes[i + 1]), between, taken)
        if g is not None:
            out.append(g)
            taken.add(g)
    g = _snap(config, sizes[-1] * COARSE_FACTOR, range(1, grids[-1]), taken)
    if g is not None:
        out.append(g)
        taken.add(g)
    for size in extra:
        if (g := _snap(config, size, range(1, grids[0] + 1), taken)) is not None:
            out.append(g)
            taken.add(g)
    return out


def can_synthesize(meta: CheckpointMeta) -> str | None:
    """None when BN synthesis applies to this checkpoint, else why not."""
    trained = [r for r in meta.resolutions if not r.synthesized]
    if meta.arch == "centerpoint":
        return "voxel model (synthesis does not transfer to sparse 3-D convolutions)"
    if not meta.resolution_aware_bn:
        return "shared BatchNorm (no per-resolution slots to fit)"
    if len(trained) < 3:
        return f"{len(trained)} trained resolution(s); synthesis needs three"
    return None


# ----------------------------------------------------------------------------- recipe


def _training_log(path: Path) -> TrainingLog:
    try:
        return read_training_log(path)
    except TrainingLogError as err:
        raise ShipError(str(err)) from None


def recipe_of(run: str, run_dir: Path, meta: CheckpointMeta,
              recipes: dict[str, Run]) -> dict[str, Any]:  # fmt: skip
    log = _training_log(run_dir / "log.jsonl")
    recipe = recipes.get(run)
    init_from = recipe.init_from if recipe else None
    run_config = _read_json(run_dir / "run_config.json")
    data = run_config.get("data", {})
    train = run_config.get("train", {})
    trained = [r.pillar_size for r in meta.resolutions if not r.synthesized]
    out = {
        "run": run,
        "config": recipe.config if recipe else None,
        "resolutions": recipe.sizes if recipe else trained,
        "shared_bn": recipe.shared_bn if recipe else not meta.resolution_aware_bn,
        "init_from": init_from,
        "steps": int(meta.step or log.steps),
        "epochs": train.get("epochs"),
        "batch_size": train.get("batch_size"),
        "lr": train.get("lr"),
        "data": {k: data.get(k) for k in ("recipe", "seeds", "keyframes_per_scene", "sweeps",
                                          "extra_caches")},
        "train_seconds": round(log.train_seconds, 1),
        "elapsed_seconds": round(log.elapsed_seconds, 1),
        "command": retrain_command(run, recipes),
    }
    init_log = run_dir.parent / str(init_from) / "log.jsonl"
    if init_from and init_log.is_file():
        # a fine-tuned model's cost includes the run it started from
        out["init_train_seconds"] = round(_training_log(init_log).train_seconds, 1)
    return out


def retrain_command(run: str, recipes: dict[str, Run]) -> str:
    """The shell line that rebuilds ``run``: the recordings of its chain's frame caches, then
    the chain's training runs."""
    chain = run_chain(run, recipes)
    # runs of one chain often share their recordings: each is made once
    records = dict.fromkeys(c for name in chain if name in recipes
                            for c in recipes[name].record_commands())
    return " && ".join([*records, "python benchmarks/train_baselines.py --runs " + " ".join(chain)])


def run_chain(run: str, recipes: dict[str, Run]) -> list[str]:
    """``run`` after the runs it starts from, in training order."""
    chain = [run]
    while (r := recipes.get(chain[0])) and r.init_from and not r.starts_from_file:
        chain.insert(0, r.init_from)
    return chain


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ShipError(f"{path}: not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ShipError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ShipError(f"{path}: expected a JSON object")
    return data


# ----------------------------------------------------------------------------- building


@dataclass
class Entry:
    """One model of the manifest."""

    name: str
    file: str
    meta_file: str
    sha256: str
    size_bytes: int
    arch: str
    description: str
    resolutions: list[dict[str, Any]]
    synthesis: str  # what was synthesized, or why nothing was
    recipe: dict[str, Any]
    created: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def find_run(runs: Path, spec: Shipped) -> tuple[str, Path] | None:
    for name in spec.runs:
        if (runs / name / "model.safetensors").is_file():
            return name, runs / name
    return None


def _stage(src: Path, staging: Path, grids: list[int]) -> Path:
    """The checkpoint in ``staging``: synthesized at ``grids``, or copied as it is."""
    out = staging / "model"
    if grids:
        synthesize(src, grids, out)
    else:
        for a, b in zip(checkpoint_paths(src), checkpoint_paths(out), strict=True):
            shutil.copyfile(a, b)
    load_checkpoint(out)  # the hash in its JSON matches the weights
    return out


def check_size(path: Path, what: str, limit: int = MAX_BYTES) -> int:
    """The size of ``path`` in bytes; :class:`ShipError` naming ``what`` if over ``limit``."""
    size = path.stat().st_size
    if size > limit:
        raise ShipError(
            f"{what}: weights of {size / 1e6:.2f} MB, over the {limit / 1e6:g} MB limit for a "
            "model committed to git; nothing written for it (ship a smaller config)"
        )
    return size


def build_one(spec: Shipped, run: str, run_dir: Path, out: Path,
              recipes: dict[str, Run], limit: int = MAX_BYTES) -> Entry:  # fmt: skip
    src = run_dir / "model.safetensors"
    config, _, meta = load_checkpoint(src)
    why_not = can_synthesize(meta)
    grids = [] if why_not else synthesis_grids(
        config, [r for r in meta.resolutions if not r.synthesized], meta.resolutions,
        spec.extra_sizes)
    if spec.required and (why_not or len(grids) < 3):
        raise ShipError(f"{src}: {spec.name} needs at least 3 synthesized resolutions; "
                        f"{why_not or f'only {len(grids)} valid grids found'}")
    with tempfile.TemporaryDirectory(dir=out, prefix=".staging-") as tmp:
        staged = _stage(src, Path(tmp), grids)
        weights, meta_json = checkpoint_paths(staged)
        size = check_size(weights, f"{spec.name} (from {src})", limit)
        final_w, final_m = checkpoint_paths(out / spec.name)
        atomic_write_bytes(final_w, weights.read_bytes())
        atomic_write_bytes(final_m, meta_json.read_bytes())
    shipped = load_meta(final_w)
    return Entry(
        name=spec.name, file=final_w.name, meta_file=final_m.name, sha256=sha256_file(final_w),
        size_bytes=size, arch=shipped.arch, description=spec.description,
        resolutions=[_resolution(r) for r in shipped.resolutions],
        synthesis=(f"synthesized grids {grids}" if grids else
                   f"none: {why_not or 'no free grid between or beyond the trained ones'}"),
        recipe=recipe_of(run, run_dir, meta, recipes),
    )


def _resolution(r: ResolutionMeta) -> dict[str, Any]:
    return {"pillar_size": round(r.pillar_size, 6), "grid": list(r.grid),
            "kind": "synthesized" if r.synthesized else "trained"}


# ----------------------------------------------------------------------------- outputs


def manifest(entries: list[Entry], skipped: list[str]) -> dict[str, Any]:
    return {
        "manifest_version": MANIFEST_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "rebuild": "python benchmarks/ship_models.py --runs runs --out reference",
        "max_bytes": MAX_BYTES,
        "models": [asdict(e) for e in entries],
        "skipped": skipped,
    }


def readme(man: dict[str, Any]) -> str:
    lines = [
        "# Reference models",
        "",
        "Generated by `benchmarks/ship_models.py` from `MANIFEST.json`; do not edit by hand.",
        "Weights are safetensors with a JSON beside them (config, resolution slots, hash);",
        "load one with `mural.models.checkpoint.build_from_checkpoint(PATH)` or pass it to",
        "`mural demo --model PATH`. Trained on the built-in simulator on a 2-core CPU.",
        "",
        f"Rebuild (after the training runs): `{man['rebuild']}`",
        "",
    ]
    for m in man["models"]:
        r = m["recipe"]
        hours = r["train_seconds"] / 3600
        lines += [
            f"## {m['name']}", "", m["description"] + ".", "",
            f"- file: `{m['file']}` ({m['size_bytes'] / 1e6:.2f} MB, "
            f"sha256 `{m['sha256'][:16]}...`)",
            f"- arch: {m['arch']}; run `{r['run']}`, config `{r['config']}`",
            f"- trained: pillar sizes {r['resolutions']} together, "
            f"{'shared' if r['shared_bn'] else 'resolution-aware'} BatchNorm, {r['steps']} steps "
            f"({r['epochs']} epochs, batch {r['batch_size']}, peak LR {r.get('lr')}), "
            f"{hours:.2f} h of training "
            f"({r['elapsed_seconds'] / 3600:.2f} h wall clock)",
            f"- data: simulator recipe `{r['data'].get('recipe')}`, "
            f"seeds {r['data'].get('seeds')}, "
            f"{r['data'].get('keyframes_per_scene')} keyframes per scene"
            + (f", plus the frame caches {', '.join(repo_path(Path(c)) for c in extra)}"
               if (extra := r["data"].get("extra_caches")) else ""),
            f"- BatchNorm synthesis: {m['synthesis']}",
            *([f"- started from the final weights of run `{r['init_from']}`"
               + (f" ({r['init_train_seconds'] / 3600:.2f} h of training)"
                  if "init_train_seconds" in r else "")] if r.get("init_from") else []),
            f"- retrain: `{r['command']}`",
            "",
            "| pillar size (m) | grid | slot |",
            "|---:|---|---|",
        ]
        lines += [f"| {x['pillar_size']:.3f} | {x['grid'][0]} x {x['grid'][1]} | {x['kind']} |"
                  for x in m["resolutions"]]
        lines.append("")
    if man["skipped"]:
        lines += ["## Not built", ""] + [f"- {s}" for s in man["skipped"]] + [""]
    return "\n".join(lines)


def ship(runs: Path, out: Path, limit: int = MAX_BYTES, specs: tuple[Shipped, ...] = SHIPPED,
         only: set[str] | None = None) -> dict[str, Any]:  # fmt: skip
    """Build every model whose run exists (with ``only``: just those, keeping the others'
    files and manifest entries as they are); write the manifest and README; return it."""
    if not runs.is_dir():
        raise ShipError(f"{runs}: no runs folder (train first: "
                        "python benchmarks/train_baselines.py)")
    if only and (unknown := only - {s.name for s in specs}):
        raise ShipError(f"unknown model {sorted(unknown)}; shipped: {[s.name for s in specs]}")
    out.mkdir(parents=True, exist_ok=True)
    recipes = RUNS
    kept = _kept_entries(out, {s.name for s in specs} - only) if only else {}
    entries: list[Entry] = []
    skipped: list[str] = []
    for spec in specs:
        if spec.name in kept:
            entries.append(kept[spec.name])
            continue
        if only and spec.name not in only:
            msg = (f"{spec.name}: not rebuilt (--only) and not kept: its file is missing or "
                   f"differs from the manifest; rebuild it with --only {spec.name}")
            print(msg, flush=True)
            skipped.append(msg)
            continue
        found = find_run(runs, spec)
        if found is None:
            msg = (f"{spec.name}: no finished run among {', '.join(spec.runs)} in {repo_path(runs)} "
                   f"(no model.safetensors); skipped")
            if spec.required:
                how = " or ".join(f"--runs {r}" for r in spec.runs)
                raise ShipError(msg.replace("; skipped", "; train one with python "
                                            f"benchmarks/train_baselines.py {how}"))
            print(msg, flush=True)
            skipped.append(msg)
            continue
        run, run_dir = found
        entry = build_one(spec, run, run_dir, out, recipes, limit)
        print(f"{spec.name}: from {repo_path(run_dir)} ({entry.size_bytes / 1e6:.2f} MB; "
              f"{entry.synthesis})", flush=True)
        entries.append(entry)
    man = manifest(entries, skipped)
    atomic_write_json(out / "MANIFEST.json", man)
    atomic_write_text(out / "README.md", readme(man))
    print(f"wrote {out / 'MANIFEST.json'} and {out / 'README.md'}", flush=True)
    return man


def refresh_commands(out: Path, recipes: dict[str, Run] = RUNS) -> dict[str, Any]:
    """Rewrite each shipped model's retrain command from the recipes, and the README; the
    weights and everything measured about them stay as they are (the command is derived from
    the recipes, not from the training run)."""
    path = out / "MANIFEST.json"
    if not path.is_file():
        raise ShipError(f"{path}: no manifest to refresh (ship the models first)")
    man = _read_json(path)
    for m in man["models"]:
        m["recipe"]["command"] = retrain_command(m["recipe"]["run"], recipes)
    atomic_write_json(path, man)
    atomic_write_text(out / "README.md", readme(man))
    print(f"wrote {path} and {out / 'README.md'} (commands only)", flush=True)
    return man


def _kept_entries(out: Path, names: set[str]) -> dict[str, Entry]:
    """The existing manifest's entries for ``names`` whose files are still there unchanged."""
    path = out / "MANIFEST.json"
    if not path.is_file():
        return {}
    kept = {}
    for m in _read_json(path).get("models", []):
        if m["name"] in names and sha256_file(out / m["file"]) == m["sha256"]:
            kept[m["name"]] = Entry(**m)
    return kept


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", default=str(REPO / "runs"),
                   help="folder of run folders (default runs/)")
    p.add_argument("--out", default=str(REPO / "reference"),
                   help="output folder (default reference/)")
    p.add_argument("--only", default=None,
                   help="comma-separated models to rebuild; the others stay as shipped")
    p.add_argument("--refresh-commands", action="store_true",
                   help="only rewrite the manifest's retrain commands (from the recipes in "
                        "train_baselines.py) and the README; no runs needed, weights untouched")
    args = p.parse_args(argv)
    only = {n for n in args.only.split(",") if n} if args.only else None
    try:
        if args.refresh_commands:
            refresh_commands(Path(args.out))
        else:
            ship(Path(args.runs), Path(args.out), only=only)
    except (ShipError, ValueError) as err:
        print(f"ship_models: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
