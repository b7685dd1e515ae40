"""Batch-norm synthesis: resolutions a model was never trained at, without retraining.

The paper's "Synthesizing Additional Input Resolutions Post-Training": for every
resolution-aware BatchNorm layer, input channel and parameter (weight, bias, running mean,
running variance), fit a quadratic in the grid area (BEV cells, nx * ny) over the trained
resolutions and evaluate it at the new grids. The new slots are appended to the checkpoint's
slot table, marked synthesized; nothing else changes.

Refused: voxel models (arch centerpoint; the paper found the synthesized layers do not work
there, the 3D convolutions adapt poorly to new resolutions) unless forced; checkpoints with
shared BatchNorm (nothing per-resolution to fit); fewer than three trained resolutions (a
quadratic needs three points); grids not a whole multiple of the network stride; grids the
checkpoint already holds. Checkpoints are read with :mod:`mural.models.checkpoint`: never
unpickled, and damage is reported as its :class:`CheckpointError`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from mural.models.checkpoint import (
    CheckpointMeta,
    ResolutionMeta,
    checkpoint_paths,
    load_checkpoint,
    load_state_strict,
    resolutions_from_meta,
    save_checkpoint,
)
from mural.models.config import ModelConfig
from mural.types import GridError

#: The fitted BatchNorm tensors, in the paper's figure order.
BN_PARAMS: tuple[str, ...] = ("weight", "bias", "running_mean", "running_var")
#: A synthesized variance is kept at or above this fraction of the channel's smallest trained
#: variance (a quadratic can dip below zero between or beyond the trained points).
VARIANCE_FLOOR_FRACTION = 0.1
#: The floor for a channel whose trained variances are not positive.
MIN_VARIANCE = 1e-5

_SLOT_KEY = re.compile(r"^(?P<layer>.+)\.slots\.(?P<slot>\d+)\.(?P<param>[A-Za-z_]+)$")


class SynthesisError(ValueError):
    """A synthesis request that cannot be carried out (the message says why)."""


@dataclass
class SynthesisReport:
    source: Path
    out: Path
    trained: list[ResolutionMeta]
    added: list[ResolutionMeta]
    num_layers: int
    num_variances: int  # synthesized running-variance values
    clamped: int  # of them, raised to the floor
    clamped_by_layer: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        lines = [
            f"synthesized {len(self.added)} resolution(s) for {self.num_layers} BatchNorm layers "
            f"from {len(self.trained)} trained ones ({_sizes(self.trained)})",
        ]
        lines += [
            f"  new slot: pillar size {r.pillar_size:.6g} m, grid {r.grid[0]} x {r.grid[1]}"
            for r in self.added
        ]
        clamped = f"  clamped variances: {self.clamped} of {self.num_variances}"
        if self.clamped_by_layer:
            worst = max(self.clamped_by_layer, key=lambda k: self.clamped_by_layer[k])
            clamped += f" in {len(self.clamped_by_layer)} layer(s), most in {worst}"
        lines.append(clamped)
        lines.append(f"  wrote {self.out}")
        return "\n".join(lines)


def _sizes(rs: Sequence[ResolutionMeta]) -> str:
    return ", ".join(f"{r.pillar_size:.3f} m" for r in rs)


# ----------------------------------------------------------------------------- BN slots


def bn_slot_tensors(
    state: Mapping[str, torch.Tensor], num_slots: int, source: str
) -> dict[str, dict[str, list[torch.Tensor]]]:
    """layer name -> parameter name -> one tensor per slot, for every resolution-aware norm."""
    found: dict[str, dict[str, dict[int, torch.Tensor]]] = {}
    for key, value in state.items():
        m = _SLOT_KEY.match(key)
        if m:
            found.setdefault(m["layer"], {}).setdefault(m["param"], {})[int(m["slot"])] = value
    if not found:
        raise SynthesisError(f"{source}: no resolution-aware BatchNorm layers in the weights")
    layers: dict[str, dict[str, list[torch.Tensor]]] = {}
    for layer, params in found.items():
        layers[layer] = {}
        for param, slots in params.items():
            if sorted(slots) != list(range(num_slots)):
                raise SynthesisError(
                    f"{source}: {layer}.{param} has slots {sorted(slots)}, but the metadata "
                    f"records {num_slots} resolutions"
                )
            layers[layer][param] = [slots[i] for i in range(num_slots)]
    return layers


def grid_area(r: ResolutionMeta) -> int:
    return int(r.grid[0]) * int(r.grid[1])


# ----------------------------------------------------------------------------- the fit


def fit_quadratic(areas: np.ndarray, values: np.ndarray, new_areas: np.ndarray) -> np.ndarray:
    """Per column of ``values`` (R, C), a least-squares quadratic in ``areas`` (R,),
    evaluated at ``new_areas`` (K,); returns (K, C)."""
    # areas reach 1e6 cells: scale them so the Vandermonde columns are of similar size
    scale = float(np.max(areas))
    coeffs = np.polyfit(np.asarray(areas, np.float64) / scale, values.astype(np.float64), 2)
    return np.vander(np.asarray(new_areas, np.float64) / scale, 3) @ coeffs


def variance_floor(trained_var: np.ndarray) -> np.ndarray:
    """Per channel, the least variance a synthesized slot may have; ``trained_var`` is (R, C)."""
    smallest = trained_var.min(axis=0)
    return np.where(smallest > 0, VARIANCE_FLOOR_FRACTION * smallest, MIN_VARIANCE)


@dataclass
class _LayerFit:
    tensors: dict[str, list[torch.Tensor]]  # parameter -> one tensor per new slot
    clamped: int
    num_variances: int


def _synthesize_layer(
    params: Mapping[str, list[torch.Tensor]],
    trained: Sequence[int],
    areas: np.ndarray,
    new_areas: np.ndarray,
) -> _LayerFit:
    out: dict[str, list[torch.Tensor]] = {}
    clamped = num_var = 0
    for param, slots in params.items():
        like = slots[trained[0]]
        if param not in BN_PARAMS:
            # num_batches_tracked: a new slot has seen no batches
            out[param] = [torch.zeros_like(like) for _ in new_areas]
            continue
        values = np.stack([slots[i].double().cpu().numpy() for i in trained])
        new = fit_quadratic(areas, values, new_areas)
        if param == "running_var":
            floor = variance_floor(values)
            low = new < floor
            clamped, num_var = int(low.sum()), int(low.size)
            new = np.where(low, floor, new)
        out[param] = [torch.from_numpy(row).to(like.dtype) for row in new]
    return _LayerFit(out, clamped, num_var)


# ----------------------------------------------------------------------------- requests


def _check_model(meta: CheckpointMeta, source: str, force: bool) -> list[int]:
    """The trained slots' indices, after the refusals that depend on the model alone."""
    if meta.arch == "centerpoint" and not force:
        raise SynthesisError(
            f"{source}: arch centerpoint is voxel-based; the MURAL paper found BatchNorm "
            "synthesis does not give usable accuracy there (its sparse 3D convolutions adapt "
            "poorly to new resolutions). Use --force to synthesize anyway."
        )
    if not meta.resolution_aware_bn:
        raise SynthesisError(
            f"{source}: its BatchNorm is shared by all resolutions (trained with --shared-bn or "
            "at one resolution), so there are no per-resolution BatchNorm layers to fit"
        )
    trained = [i for i, r in enumerate(meta.resolutions) if not r.synthesized]
    if len(trained) < 3:
        raise SynthesisError(
            f"{source}: synthesis fits a quadratic per BatchNorm channel, which needs at least "
            f"three trained resolutions; this checkpoint has {len(trained)} "
            f"({_sizes([meta.resolutions[i] for i in trained])})"
        )
    return trained


def _nearest_grids(grid: int, stride: int) -> str:
    lo = (grid // stride) * stride
    options = [g for g in (lo, lo + stride) if g >= stride]
    return " or ".join(str(g) for g in options)


def new_resolutions(
    config: ModelConfig, meta: CheckpointMeta, grids: Sequence[int], source: str
) -> list[ResolutionMeta]:
    """The slots to add for grid sides ``grids`` (cells along x), validated."""
    if not grids:
        raise SynthesisError("no grids given to synthesize (e.g. --grids 240,224,96)")
    held = {int(r.grid[0]): r for r in meta.resolutions}
    stride, extent = config.total_stride, config.point_range[3] - config.point_range[0]
    added: list[ResolutionMeta] = []
    for g in grids:
        if isinstance(g, bool) or not isinstance(g, int | np.integer) or g < 1:
            raise SynthesisError(f"a grid is a positive whole number of cells, got {g!r}")
        if g % stride:
            raise SynthesisError(
                f"grid {g} is not a whole multiple of the network stride {stride}; nearest "
                f"valid grids: {_nearest_grids(g, stride)}"
            )
        if g in held:
            r = held[g]
            kind = "synthesized" if r.synthesized else "trained"
            raise SynthesisError(
                f"{source} already holds grid {g} (pillar size {r.pillar_size:.6g} m, {kind})"
            )
        if any(a.grid[0] == g for a in added):
            raise SynthesisError(f"grid {g} is asked for twice")
        try:
            spec = config.grid_for(extent / g)
        except GridError as err:
            raise SynthesisError(f"grid {g}: {err}") from None
        added.append(ResolutionMeta(float(spec.cell_size[0]), list(spec.shape), True))
    return added


# ----------------------------------------------------------------------------- entry point


def synthesize(
    checkpoint_path: str | Path, grids: Sequence[int], out_path: str | Path, force: bool = False
) -> SynthesisReport:
    """Write ``out_path``: the checkpoint with BatchNorm slots synthesized for ``grids``."""
    from mural.models.detector import Detector
    from mural.models.multires import make_multires

    src, out = checkpoint_paths(checkpoint_path)[0], checkpoint_paths(out_path)[0]
    if src.resolve() == out.resolve():
        raise SynthesisError(f"{out}: the output would overwrite the input checkpoint")
    config, state, meta = load_checkpoint(src)
    source = str(src)
    trained = _check_model(meta, source, force)
    added = new_resolutions(config, meta, grids, source)
    areas = np.array([grid_area(meta.resolutions[i]) for i in trained], np.float64)
    new_areas = np.array([grid_area(r) for r in added], np.float64)
    layers = bn_slot_tensors(state, len(meta.resolutions), source)
    new_state = dict(state)
    report = SynthesisReport(src, out, [meta.resolutions[i] for i in trained], added,
                             len(layers), 0, 0)  # fmt: skip
    first_new = len(meta.resolutions)
    for layer, params in layers.items():
        fit = _synthesize_layer(params, trained, areas, new_areas)
        for param, tensors in fit.tensors.items():
            for k, t in enumerate(tensors):
                new_state[f"{layer}.slots.{first_new + k}.{param}"] = t
        report.num_variances += fit.num_variances
        report.clamped += fit.clamped
        if fit.clamped:
            report.clamped_by_layer[layer] = fit.clamped
    all_slots = [*meta.resolutions, *added]
    model = Detector(config)
    make_multires(model, resolutions_from_meta(config, all_slots, source))
    load_state_strict(model, new_state, f"{source} with synthesized slots")
    history = [*meta.extra.get("synthesis", []), _history_entry(meta, added, report)]
    save_checkpoint(out, model, meta.extra | {"synthesis": history}, step=meta.step)
    return report


def _history_entry(meta: CheckpointMeta, added: Sequence[ResolutionMeta],
                   report: SynthesisReport) -> dict:  # fmt: skip
    return {
        "source_weights_sha256": meta.weights_sha256,
        "grids": [int(r.grid[0]) for r in added],
        "clamped_variances": report.clamped,
        "variance_floor_fraction": VARIANCE_FLOOR_FRACTION,
    }


# ----------------------------------------------------------------------------- the figure data


@dataclass
class BNParameterMeans:
    """Channel-wise means of each BatchNorm parameter, per layer and resolution slot."""

    layers: list[str]
    resolutions: list[ResolutionMeta]
    values: dict[str, np.ndarray]  # parameter -> (num_layers, num_slots)

    @property
    def areas(self) -> np.ndarray:
        return np.array([grid_area(r) for r in self.resolutions], np.int64)


def bn_parameter_means(checkpoint_path: str | Path) -> BNParameterMeans:
    """The data of the paper's BN-parameter figure for a resolution-aware checkpoint."""
    _, state, meta = load_checkpoint(checkpoint_path)
    source = str(checkpoint_paths(checkpoint_path)[0])
    if not meta.resolution_aware_bn:
        raise SynthesisError(f"{source}: its BatchNorm is shared, there is one slot per layer")
    layers = bn_slot_tensors(state, len(meta.resolutions), source)
    names = [n for n in layers if all(p in layers[n] for p in BN_PARAMS)]
    values = {
        p: np.array([[float(t.double().mean()) for t in layers[n][p]] for n in names])
        for p in BN_PARAMS
    }
    return BNParameterMeans(names, list(meta.resolutions), values)


# ----------------------------------------------------------------------------- CLI


def parse_grids(text: str) -> list[int]:
    """``"240,224,96"`` -> [240, 224, 96], with a clear error for anything else."""
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise SynthesisError(
            f"--grids takes comma-separated whole numbers of cells, got {text!r}"
        ) from None


def synthesize_command(
    ckpt: str | Path, grids: Sequence[int] | str, out: str | Path, force: bool = False
) -> SynthesisReport:
    """``mural synthesize CKPT --grids 240,224,96 --out CKPT2 [--force]``: synthesize and print
    a short report."""
    report = synthesize(ckpt, parse_grids(grids) if isinstance(grids, str) else list(grids), out,
                        force)  # fmt: skip
    print(report.summary())
    return report
