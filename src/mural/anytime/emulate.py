"""Max-pool emulation of a sparse CNN: every layer's active-site counts, without running it.

A sparse conv's output sites depend only on its input sites and its geometry (MURAL, section
"Dynamic Resolution Scheduling"): a submanifold conv keeps its input sites; a strided (regular)
conv with kernel k, stride s, padding p, dilation d makes an output site active where any input
site of its receptive field is, which is exactly a max-pool with the same k, s, p, d over the
binary occupancy grid (output shape ``floor((n + 2p - d(k-1) - 1) / s) + 1``, spconv's and
``max_pool`` with ``ceil_mode=False`` alike); an inverse conv restores the input sites of the
strided conv that shares its ``indice_key``.

The emulator is built from a backbone alone by walking ``sparse_convs(backbone)``, i.e. in
*registration* order. That equals execution order for the backbones we ship
(``PillarResBackbone``, ``VoxelResBackbone``: stages in a ModuleList run in order, each a
SparseSequential run in order, then ``conv_out``); a backbone whose forward calls its convs in
another order would be emulated wrongly, which :func:`check_against_recording` (and the tests,
against :func:`mural.ops.sparse.recording`) detects.

Occupancy grids for several resolutions are computed together from one pass over the points,
with the same float32 arithmetic as :func:`mural.ops.voxelize.voxelize`, so a point lands in
the same cell as it does in the detector and the counts are exact, not estimates.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mural.ops.sparse import ConvGeometry, sparse_convs
from mural.types import GridSpec


class EmulatorError(ValueError):
    """A backbone or input the emulator cannot handle as given."""


@dataclass(frozen=True)
class LayerCounts:
    """Active sites entering and leaving one sparse conv (batch of one)."""

    name: str
    num_in: int
    num_out: int


@dataclass(frozen=True)
class EmulatedLayer:
    """One sparse conv as the emulator sees it."""

    name: str
    kind: str  # "subm", "strided" or "inverse"
    geometry: ConvGeometry
    indice_key: str | None


def _pool_dtype(device: torch.device) -> torch.dtype:
    # float32 is the fastest max_pool input on CPU here (uint8 and float16 measured slower);
    # half halves the memory traffic on GPUs.
    return torch.float16 if device.type == "cuda" else torch.float32


class MaxPoolEmulator:
    """Per-layer active counts of a sparse backbone, from an occupancy grid."""

    def __init__(self, backbone: nn.Module) -> None:
        convs = sparse_convs(backbone)
        if not convs:
            raise EmulatorError(f"{type(backbone).__name__} has no sparse convs to emulate")
        dims = {m.ndim for _, m in convs}
        if len(dims) != 1:
            raise EmulatorError(f"{type(backbone).__name__} mixes {sorted(dims)}-D sparse convs")
        self.ndim: int = dims.pop()
        layers: list[EmulatedLayer] = []
        strided_keys: set[str] = set()
        for name, m in convs:
            kind = "subm" if m.subm else ("inverse" if m.inverse else "strided")
            if kind == "inverse" and m.indice_key not in strided_keys:
                raise EmulatorError(
                    f"layer {name}: inverse conv with indice_key {m.indice_key!r} comes before "
                    "any strided conv of that key in registration order"
                )
            if kind == "strided" and m.indice_key is not None:
                strided_keys.add(m.indice_key)
            layers.append(EmulatedLayer(name, kind, m.geometry, m.indice_key))
        self.layers: tuple[EmulatedLayer, ...] = tuple(layers)

    @staticmethod
    def from_detector(model: nn.Module) -> MaxPoolEmulator:
        backbone = getattr(model, "sparse_backbone", None)
        if backbone is None:
            raise EmulatorError(
                f"{type(model).__name__} has no sparse backbone (PointPillars): nothing to emulate"
            )
        return MaxPoolEmulator(backbone)

    @property
    def layer_names(self) -> list[str]:
        return [layer.name for layer in self.layers]

    def input_cells(self, shape: tuple[int, ...]) -> dict[str, int]:
        """Cells of each layer's input grid for an occupancy grid of ``shape``: the most
        sites a layer can ever see (an upper bound for :meth:`counts`' ``num_in``)."""
        saved: dict[str, tuple[int, ...]] = {}
        out: dict[str, int] = {}
        for layer in self.layers:
            out[layer.name] = math.prod(shape)
            if layer.kind == "inverse":
                assert layer.indice_key is not None
                shape = saved[layer.indice_key]
            elif layer.kind == "strided":
                if layer.indice_key is not None:
                    saved[layer.indice_key] = shape
                shape = layer.geometry.output_shape(shape)
        return out

    def counts(self, occupancy: torch.Tensor) -> list[LayerCounts]:
        """Counts of every layer for one sample's occupancy grid.

        ``occupancy``: (ny, nx) for 2-D backbones or (nz, ny, nx) for 3-D ones (the backbone's
        spatial_shape order), any dtype; non-zero = active.
        """
        if occupancy.ndim != self.ndim:
            raise EmulatorError(
                f"occupancy: expected a {self.ndim}-D grid for this backbone, got shape "
                f"{tuple(occupancy.shape)}"
            )
        x = (occupancy != 0).to(_pool_dtype(occupancy.device))[None, None]
        n = int(torch.count_nonzero(x))
        saved: dict[str, tuple[torch.Tensor, int]] = {}
        out: list[LayerCounts] = []
        for layer in self.layers:
            if layer.kind == "subm":
                out.append(LayerCounts(layer.name, n, n))
                continue
            if layer.kind == "inverse":
                assert layer.indice_key is not None
                y, m = saved[layer.indice_key]
            else:
                if layer.indice_key is not None:
                    saved[layer.indice_key] = (x, n)
                y = _pool(x, layer)
                m = int(torch.count_nonzero(y))
            out.append(LayerCounts(layer.name, n, m))
            x, n = y, m
        return out


def _pool(x: torch.Tensor, layer: EmulatedLayer) -> torch.Tensor:
    g = layer.geometry
    shape = tuple(x.shape[2:])
    out_shape = g.output_shape(shape)
    if min(out_shape) < 1:
        raise EmulatorError(
            f"layer {layer.name}: a grid of {shape} cells is too small for kernel "
            f"{g.kernel_size}, stride {g.stride}, padding {g.padding}, dilation {g.dilation}"
        )
    pool = F.max_pool2d if len(shape) == 2 else F.max_pool3d
    padding = g.padding
    # max_pool refuses padding above half the kernel; zeros pad the same as its -inf here,
    # since an all-padding window is inactive either way.
    if any(p > k // 2 for p, k in zip(padding, g.kernel_size, strict=True)):
        x = F.pad(x, [q for p in reversed(padding) for q in (p, p)])
        padding = (0,) * len(shape)
    y = pool(x, g.kernel_size, g.stride, padding, g.dilation, ceil_mode=False)
    assert tuple(y.shape[2:]) == out_shape, (y.shape, out_shape)
    return y


# --------------------------------------------------------------------------- occupancy


class Occupancy:
    """Occupancy grids of one sample's points, binned on demand and cached.

    The shared work (the points' columns, the in-range test of each point range) is done once
    per range; each grid then costs one pass over the points in range. Binning lazily lets
    Algorithm 1, which stops at the first resolution that fits, pay for the grids it tried
    and no more. A point counts where :func:`mural.ops.voxelize.voxelize` puts it: in the
    half-open range ``[min, max)`` on every axis, cell ``floor((p - min) / size)`` in the
    points' float32 arithmetic, clamped to the last cell.
    """

    def __init__(self, points: torch.Tensor, ndim: int = 2) -> None:
        if ndim not in (2, 3):
            raise EmulatorError(f"ndim must be 2 or 3, got {ndim}")
        if points.ndim != 2 or points.shape[1] < 3:
            raise EmulatorError(f"points: expected (N, >= 3), got shape {tuple(points.shape)}")
        self.ndim = ndim
        self._ctype = points.dtype if points.dtype in (torch.float32, torch.float64) else torch.float32
        self._rows = points[:, :3].t().to(self._ctype).contiguous()  # (3, N): faster passes
        self._in_range: dict[tuple[float, ...], torch.Tensor] = {}
        self._grids: dict[GridSpec, torch.Tensor] = {}

    def grid(self, g: GridSpec) -> torch.Tensor:
        """Bool (ny, nx) for pillars or (nz, ny, nx) for voxels."""
        occ = self._grids.get(g)
        if occ is None:
            occ = self._grids[g] = self._bin(g)
        return occ

    def _points_in(self, point_range: tuple[float, ...]) -> torch.Tensor:
        sel = self._in_range.get(point_range)
        if sel is None:
            sel = self._in_range[point_range] = self._crop(point_range)
        return sel

    def _crop(self, point_range: tuple[float, ...]) -> torch.Tensor:
        lo = torch.tensor(point_range[:3], dtype=self._ctype, device=self._rows.device)
        hi = torch.tensor(point_range[3:], dtype=self._ctype, device=self._rows.device)
        # The runtime hands over clouds already cropped to the range: two reductions prove it
        # (8x cheaper than the per-point test on 300k points, one CPU thread) and skip the copy.
        if len(self._rows[0]) == 0 or (
            bool((self._rows.amin(dim=1) >= lo).all()) and bool((self._rows.amax(dim=1) < hi).all())
        ):
            return self._rows
        inside = ((self._rows >= lo[:, None]) & (self._rows < hi[:, None])).all(dim=0)
        return self._rows[:, inside]

    def _scalar(self, v: float) -> torch.Tensor:
        # the range in the points' dtype, exactly as the voxelizer compares
        return torch.tensor(v, dtype=self._ctype, device=self._rows.device)

    def _bin(self, g: GridSpec) -> torch.Tensor:
        sel = self._points_in(tuple(g.point_range))
        nx, ny, nz = g.shape
        sides = (nx, ny, nz) if self.ndim == 3 else (nx, ny)
        cells = math.prod(sides)
        # int32 keys and a bincount: 2.5x faster than int64 keys and an index_put on 300k
        # points (one CPU thread); the keys are the same cells either way
        itype = torch.int32 if cells < 2**31 else torch.int64
        key = torch.zeros(sel.shape[1], dtype=itype, device=sel.device)
        mult = 1
        for a, side in enumerate(sides):
            q = (sel[a] - self._scalar(g.point_range[a])).div_(self._scalar(g.cell_size[a]))
            # in range, q >= 0, so truncation is floor; clamp: p < max can still round to n
            key.add_(q.to(itype).clamp_(max=side - 1), alpha=mult)
            mult *= side
        flat = torch.bincount(key, minlength=cells) > 0
        return flat.view(nz, ny, nx) if self.ndim == 3 else flat.view(ny, nx)


def occupancy_grids(
    points: torch.Tensor, grids: Sequence[GridSpec], ndim: int = 2
) -> list[torch.Tensor]:
    """Occupancy of each grid by ``points`` (N, >= 3): see :class:`Occupancy`."""
    occ = Occupancy(points, ndim)
    return [occ.grid(g) for g in grids]


def emulate_counts(
    emulator: MaxPoolEmulator, points: torch.Tensor, grids: Sequence[GridSpec]
) -> list[list[LayerCounts]]:
    """Per-layer counts at each grid, for one sample's points."""
    return [emulator.counts(o) for o in occupancy_grids(points, grids, emulator.ndim)]


def check_against_recording(
    predicted: Sequence[LayerCounts], recorded: Mapping[str, Sequence[tuple[int, int]]]
) -> list[str]:
    """Disagreements between emulated counts and :func:`recording`'s last forward (empty: none)."""
    problems = []
    for c in predicted:
        seen = recorded.get(c.name)
        if not seen:
            problems.append(f"{c.name}: not recorded (did the layer run?)")
        elif tuple(seen[-1]) != (c.num_in, c.num_out):
            problems.append(f"{c.name}: emulated {(c.num_in, c.num_out)}, ran {tuple(seen[-1])}")
    return problems
