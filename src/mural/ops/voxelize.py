"""Points to pillars (one cell along z) or voxels, in torch only, on the points' device.

The cell of a point is ``floor((p - min) / size)`` per axis, computed in the points' dtype
(float32 for float32 points, exactly as spconv's ``PointToVoxel`` does) with the grid's bounds
and cell size rounded to that dtype. The range is half-open, ``[min, max)``: a point whose
coordinate equals ``max`` is outside. (spconv instead tests ``cell < grid side``, so a point
within a rounding error of ``max`` may land in the last cell there; we clamp to the last cell
for points below ``max`` and drop points at ``max``.)

Two modes:

- dynamic (``max_points=None``): every point in range is kept; no dense voxel tensor.
- capped (``max_points=P``, optional ``max_cells=V``): at most ``P`` points per cell and at
  most ``V`` cells per sample. When a cap binds, the kept points of a cell are its first ``P``
  points in input order, and the kept cells of a sample are its first ``V`` cells in order of
  first appearance (the rule of spconv's ``PointToVoxel``). Dropped points get cell ``-1``.

In both modes cells are ordered by sample, then by the input index of their first point, so
a sample voxelized alone gives the same cells in the same order as inside a batch.
``coords`` rows are ``(batch, z, y, x)`` int32, spconv's index order: they feed
``spconv.pytorch.SparseConvTensor(features, coords, spatial_shape, batch_size)`` directly
(for pillars use ``coords[:, [0, 2, 3]]`` with ``bev_shape`` for 2D sparse convs).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from mural.types import POINT_COLUMNS, GridSpec

#: Grids with at most this many cells (batch included) are voxelized through a flat dense
#: table (scatter + gather, fastest for pillar grids); larger ones through a sort of cell keys.
DENSE_MAX_CELLS = 1 << 22

Method = Literal["auto", "dense", "sort"]
Reduce = Literal["sum", "mean", "max"]


@dataclass(frozen=True)
class Voxelization:
    """Points grouped into the cells of ``grid``.

    ``points`` is the (N, C) concatenation of every sample's points (batch column removed);
    ``point_to_cell[i]`` indexes ``coords`` for point ``i`` (-1: outside the range or dropped
    by a cap). In capped mode ``voxels[j, :counts[j]]`` holds cell ``j``'s kept points in input
    order (zeros after them); ``point_to_row[i]`` is point ``i``'s row of
    ``voxels.view(-1, C)`` (``cell * max_points + slot``) and ``point_to_slot`` its slot.
    """

    coords: Tensor  # (M, 4) int32: batch, z, y, x
    counts: Tensor  # (M,) int32: points per cell (kept points, at most max_points)
    point_to_cell: Tensor  # (N,) int64
    points: Tensor  # (N, C) the input points
    grid: GridSpec
    batch_size: int
    voxels: Tensor | None = None  # (M, max_points, C), capped mode only
    point_to_row: Tensor | None = None  # (N,) int64 row of voxels.view(-1, C), capped mode only

    @property
    def num_cells(self) -> int:
        return int(self.coords.shape[0])

    @property
    def spatial_shape(self) -> list[int]:
        """Cells along (z, y, x): the ``spatial_shape`` of a 3D ``SparseConvTensor``."""
        nx, ny, nz = self.grid.shape
        return [nz, ny, nx]

    @property
    def bev_shape(self) -> list[int]:
        """Cells along (y, x): the ``spatial_shape`` of a 2D (pillar) ``SparseConvTensor``."""
        nx, ny, _ = self.grid.shape
        return [ny, nx]

    @property
    def point_to_slot(self) -> Tensor | None:
        """(N,) int64 row of each point within its cell's voxel (-1: none); capped mode only."""
        if self.point_to_row is None or self.voxels is None:
            return None
        return torch.where(
            self.point_to_row >= 0, self.point_to_row.remainder(self.voxels.shape[1]), -1
        )

    @property
    def kept(self) -> Tensor:
        """(K,) int64 indices of the points that have a cell, in input order."""
        return torch.nonzero(self.point_to_cell >= 0).squeeze(1)


@dataclass(frozen=True)
class Decoration:
    """Which per-point feature columns :func:`decorate` builds, in this order.

    ``raw``: the point's own C columns. ``mean_offset``: x, y, z minus the mean x, y, z of
    the cell's kept points. ``centre_offset``: x - xc, y - yc (and z - zc with ``"xyz"``)
    to the cell's geometric centre. PointPillars' paper uses raw + mean + ``"xy"`` (9 columns
    for 4-column KITTI points); OpenPCDet's PointPillars and PillarNet use ``"xyz"`` (10).
    """

    raw: bool = True
    mean_offset: bool = True
    centre_offset: Literal["xyz", "xy", "none"] = "xyz"

    def __post_init__(self) -> None:
        if self.centre_offset not in ("xyz", "xy", "none"):
            raise ValueError(
                f"Decoration.centre_offset must be 'xyz', 'xy' or 'none', got {self.centre_offset!r}"
            )

    def columns(self, num_point_columns: int) -> tuple[str, ...]:
        """Names of the output columns for points with ``num_point_columns`` columns."""
        cols: list[str] = []
        if self.raw:
            cols += [_point_column_name(i) for i in range(num_point_columns)]
        if self.mean_offset:
            cols += ["x_minus_mean", "y_minus_mean", "z_minus_mean"]
        if self.centre_offset != "none":
            cols += [f"{a}_minus_centre" for a in self.centre_offset]
        return tuple(cols)


@dataclass(frozen=True)
class PointFeatures:
    """Decorated features of the points that have a cell (K of the N input points)."""

    features: Tensor  # (K, F), dtype of the points
    cell: Tensor  # (K,) int64 index into Voxelization.coords
    point_index: Tensor  # (K,) int64 index into Voxelization.points
    columns: tuple[str, ...]  # F names


def _point_column_name(i: int) -> str:
    return POINT_COLUMNS[i] if i < len(POINT_COLUMNS) else f"col{i}"


# ---------------------------------------------------------------------------- validation


def _check_points(t: object, what: str, min_columns: int) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{what}: expected a torch.Tensor, got {type(t).__name__}")
    if t.ndim != 2 or t.shape[1] < min_columns:
        raise ValueError(
            f"{what}: expected shape (N, C) with C >= {min_columns} "
            f"({'batch, ' if min_columns == 4 else ''}x, y, z, ...), got {tuple(t.shape)}"
        )
    if not t.is_floating_point():
        raise ValueError(f"{what}: expected a floating-point tensor, got dtype {t.dtype}")
    # A sum is NaN or inf whenever an element is (and rarely on overflow): one cheap pass,
    # with the exact per-element test only when it fires.
    if t.numel() and not bool(torch.isfinite(t.sum())) and not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).any(dim=1).sum())
        raise ValueError(f"{what}: {bad} of {t.shape[0]} points have NaN or inf values")
    return t


def _check_cap(value: int | None, name: str) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"{name} must be a positive int or None, got {value!r}")


def _gather_batch(
    points: Tensor | Sequence[Tensor], batch_column: bool
) -> tuple[Tensor, Tensor | None, int]:
    """(N, C) points, (N,) int64 sample index (None: one sample), batch size."""
    if isinstance(points, Tensor):
        if not batch_column:
            return _check_points(points, "points", 3), None, 1
        t = _check_points(points, "points (batch column first)", 4)
        b = t[:, 0]
        if t.shape[0] and bool(((b < 0) | (b != torch.round(b))).any()):
            raise ValueError(
                "points: column 0 is the batch index and must hold non-negative integers; "
                f"found values such as {b[(b < 0) | (b != torch.round(b))][0].item()}"
            )
        batch = b.long()
        size = int(batch.max()) + 1 if t.shape[0] else 1
        return t[:, 1:], batch, size
    if batch_column:
        raise ValueError("batch_column=True needs one tensor; a list is already one per sample")
    items = list(points)
    if not items:
        raise ValueError("points: an empty list of samples; pass at least one (N, C) tensor")
    checked = [_check_points(p, f"points[{i}]", 3) for i, p in enumerate(items)]
    first = checked[0]
    for i, p in enumerate(checked[1:], start=1):
        if p.shape[1] != first.shape[1] or p.dtype != first.dtype or p.device != first.device:
            raise ValueError(
                f"points[{i}]: {p.shape[1]} columns, {p.dtype} on {p.device}; points[0] has "
                f"{first.shape[1]} columns, {first.dtype} on {first.device}; all must match"
            )
    lengths = torch.tensor([p.shape[0] for p in checked], device=first.device)
    batch = torch.repeat_interleave(torch.arange(len(checked), device=first.device), lengths)
    return torch.cat(checked, dim=0), batch, len(checked)


# ---------------------------------------------------------------------------- cell keys


def _cell_keys(xyz: Tensor, grid: GridSpec, batch: Tensor | None, trash: int) -> Tensor:
    """(N,) linear cell key ((b*nz + z)*ny + y)*nx + x; ``trash`` for points out of range.

    int32 when every key fits (faster to sort), else int64. Keys are computed for every point
    and out-of-range ones replaced afterwards: cheaper than selecting in-range points first.
    The (N, 3) view is copied once to (3, N): 1D passes over contiguous rows are several
    times faster on CPU than over strided columns.
    """
    ctype = xyz.dtype if xyz.dtype in (torch.float32, torch.float64) else torch.float32
    ktype = torch.int32 if trash < 2**31 - 1 else torch.int64
    rows = xyz.t().to(ctype).contiguous()
    if rows.data_ptr() == xyz.data_ptr():  # a (3, N)-major input: keep the caller's tensor
        rows = rows.clone()
    sides = grid.shape
    r, c = grid.point_range, grid.cell_size
    dev = xyz.device
    inside: Tensor | None = None
    key = batch.to(ktype, copy=True) if batch is not None else None
    for a in (2, 1, 0):
        col = rows[a]
        # 0-dim tensors of the points' dtype so the arithmetic rounds exactly as spconv's.
        lo = torch.tensor(r[a], dtype=ctype, device=dev)
        hi = torch.tensor(r[a + 3], dtype=ctype, device=dev)
        size = torch.tensor(c[a], dtype=ctype, device=dev)
        ok = (col >= lo).logical_and_(col < hi)
        inside = ok if inside is None else inside.logical_and_(ok)
        if sides[a] == 1:  # a pillar grid's z: every in-range point has index 0
            continue
        # Rounding can put a point just below max at index n: the clamp keeps [min, max) exact
        # (and keeps out-of-range values finite before the integer cast).
        q = col.sub_(lo).div_(size).floor_().clamp_(0, sides[a] - 1).to(ktype)
        key = q if key is None else key.mul_(sides[a]).add_(q)
    assert inside is not None
    if key is None:  # a 1 x 1 x 1 grid of one sample
        key = torch.zeros(xyz.shape[0], dtype=ktype, device=dev)
    return key.masked_fill_(inside.logical_not_(), trash)


# ---------------------------------------------------------------------------- grouping


@dataclass(frozen=True)
class _Groups:
    """Points grouped by cell key; cells ordered by (sample, first point)."""

    cell_key: Tensor  # (M,) int64
    counts: Tensor  # (M,) int64
    point_to_cell: Tensor | None  # (N,) int64, -1 out of range (dense grouping only)
    sorted: _SortedRuns | None = None  # sort grouping only


@dataclass(frozen=True)
class _SortedRuns:
    """Points in key order: runs of equal keys are cells (the trash run, if any, is last)."""

    perm: Tensor  # (N,) input index of each sorted point
    run: Tensor  # (N,) run of each sorted point
    starts: Tensor  # (R,) first sorted position of each run
    order: Tensor  # (M,) run of each output cell

    def point_to_cell(self, run_to_cell: Tensor) -> Tensor:
        """(N,) in input order, from a (R,) map of run to output cell (-1: none)."""
        out = torch.empty_like(self.perm)
        return out.scatter_(0, self.perm, run_to_cell.index_select(0, self.run))

    def run_to_cell(self, cell_id: Tensor) -> Tensor:
        """(R,) map of run to ``cell_id`` (M,) of its output cell; -1 for the trash run."""
        out = torch.full((self.starts.shape[0],), -1, dtype=torch.int64, device=cell_id.device)
        return out.index_copy_(0, self.order, cell_id)


def _order_cells(cell_key: Tensor, first: Tensor, cells_per_sample: int,
                 first_sorted: bool = False) -> Tensor | None:  # fmt: skip
    """Permutation of cells by (sample, input index of first point); None if the identity.

    ``first_sorted``: ``first`` is ascending, so the cells are in order already when their
    samples never decrease (always for one sample, or samples passed as a list).
    """
    if not first.numel():
        return None
    sample = torch.div(cell_key, cells_per_sample, rounding_mode="floor")
    if first_sorted and bool((sample[1:] >= sample[:-1]).all()):
        return None
    return torch.argsort(sample * (int(first.max()) + 1) + first)


def _group_dense(key: Tensor, trash: int, cells_per_sample: int) -> _Groups:
    key = key.long()
    n = key.shape[0]
    dev = key.device
    itype = torch.int32 if n < 2**31 - 1 else torch.int64
    ar = torch.arange(n, device=dev, dtype=itype)
    table = torch.full((trash + 1,), n, dtype=itype, device=dev)
    table.scatter_reduce_(0, key, ar, reduce="amin")
    table[trash] = -1  # out-of-range points form no cell
    # A point is its cell's first exactly where the table holds its own index.
    first = torch.nonzero(table.index_select(0, key) == ar).squeeze(1)
    cell_key = key.index_select(0, first)
    order = _order_cells(cell_key, first, cells_per_sample, first_sorted=True)
    if order is not None:
        cell_key = cell_key.index_select(0, order)
    m = cell_key.shape[0]
    table.index_copy_(0, cell_key, torch.arange(m, device=dev, dtype=itype))
    p2c = table.index_select(0, key).long()
    counts = torch.bincount(p2c + 1, minlength=m + 1)[1:]
    return _Groups(cell_key, counts, p2c)


def _group_sort(key: Tensor, trash: int, cells_per_sample: int) -> _Groups:
    n = key.shape[0]
    dev = key.device
    # Stable, so each run of equal keys starts at its cell's first point.
    sk, perm = torch.sort(key, stable=True)
    new = torch.ones(n, dtype=torch.bool, device=dev)
    if n > 1:
        torch.ne(sk[1:], sk[:-1], out=new[1:])
    starts = torch.nonzero(new).squeeze(1)
    runs = starts.shape[0]
    run_keys = sk.index_select(0, starts).long()
    # The trash key sorts last; its run, if present, is not a cell.
    m = runs - 1 if runs and int(run_keys[-1]) == trash else runs
    run_counts = torch.diff(starts, append=torch.tensor([n], device=dev))[:m]
    run = torch.cumsum(new, 0) - 1
    order = _order_cells(run_keys[:m], perm.index_select(0, starts[:m]), cells_per_sample)
    if order is None:
        order = torch.arange(m, device=dev)
    return _Groups(
        run_keys[:m].index_select(0, order),
        run_counts.index_select(0, order),
        None,
        _SortedRuns(perm, run, starts, order),
    )


def _decode(cell_key: Tensor, grid: GridSpec) -> Tensor:
    nx, ny, nz = grid.shape
    x = cell_key % nx
    rest = torch.div(cell_key, nx, rounding_mode="floor")
    y = rest % ny
    rest = torch.div(rest, ny, rounding_mode="floor")
    z = rest % nz
    b = torch.div(rest, nz, rounding_mode="floor")
    return torch.stack([b, z, y, x], dim=1).to(torch.int32)


# ---------------------------------------------------------------------------- public API


def voxelize(
    points: Tensor | Sequence[Tensor],
    grid: GridSpec,
    *,
    batch_column: bool = False,
    max_points: int | None = None,
    max_cells: int | None = None,
    method: Method = "auto",
) -> Voxelization:
    """Group points into the pillars or voxels of ``grid`` (see the module docstring).

    ``points``: one (N, C) tensor (one sample), a list of (N_i, C) tensors (one per sample),
    or with ``batch_column=True`` one (N, 1 + C) tensor whose column 0 is the sample index.
    Columns x, y, z come first; any dtype of floating point; NaN or inf is an error.
    ``max_points`` selects capped mode; ``max_cells`` (capped mode only) caps cells per sample.
    ``method`` picks the grouping algorithm (same result): ``"dense"`` (flat table over
    every cell), ``"sort"`` (sort of cell keys), or ``"auto"`` (dense for dynamic mode on grids
    of at most :data:`DENSE_MAX_CELLS` cells, else sort). Capped mode always sorts: it needs
    each point's rank within its cell.
    """
    _check_cap(max_points, "max_points")
    _check_cap(max_cells, "max_cells")
    if max_cells is not None and max_points is None:
        raise ValueError("max_cells needs max_points (capped mode); dynamic mode keeps all cells")
    if method not in ("auto", "dense", "sort"):
        raise ValueError(f"method must be 'auto', 'dense' or 'sort', got {method!r}")
    if not isinstance(grid, GridSpec):
        raise TypeError(f"grid: expected a mural.types.GridSpec, got {type(grid).__name__}")
    pts, batch, batch_size = _gather_batch(points, batch_column)
    nx, ny, nz = grid.shape
    per_sample = nx * ny * nz
    trash = per_sample * batch_size  # one key past the last cell of the last sample
    key = _cell_keys(pts[:, :3], grid, batch, trash)
    use_dense = method == "dense" or (
        method == "auto" and max_points is None and trash <= DENSE_MAX_CELLS
    )
    if use_dense and max_points is None:
        groups = _group_dense(key, trash, per_sample)
    else:
        groups = _group_sort(key, trash, per_sample)
    if max_points is None:
        if groups.point_to_cell is not None:
            p2c = groups.point_to_cell
        else:
            assert groups.sorted is not None
            m = groups.cell_key.shape[0]
            p2c = groups.sorted.point_to_cell(
                groups.sorted.run_to_cell(torch.arange(m, device=key.device))
            )
        return Voxelization(
            coords=_decode(groups.cell_key, grid),
            counts=groups.counts.to(torch.int32),
            point_to_cell=p2c,
            points=pts,
            grid=grid,
            batch_size=batch_size,
        )
    return _capped_result(pts, groups, grid, batch_size, max_points, max_cells)


def _capped_result(
    pts: Tensor,
    g: _Groups,
    grid: GridSpec,
    batch_size: int,
    max_points: int,
    max_cells: int | None,
) -> Voxelization:
    assert g.sorted is not None, "capped mode needs the sort grouping"
    runs = g.sorted
    dev = pts.device
    cell_key = g.cell_key
    keep_cell = torch.ones(cell_key.shape[0], dtype=torch.bool, device=dev)
    if max_cells is not None and cell_key.numel():
        # Cells are ordered by sample: a cell's rank in its sample is its position minus the
        # number of cells of earlier samples.
        per_sample = grid.shape[0] * grid.shape[1] * grid.shape[2]
        sample = torch.div(cell_key, per_sample, rounding_mode="floor")
        per = torch.bincount(sample, minlength=batch_size)
        offset = torch.cumsum(per, 0) - per
        rank = torch.arange(cell_key.shape[0], device=dev) - offset.index_select(0, sample)
        keep_cell = rank < max_cells
    new_id = torch.where(keep_cell, torch.cumsum(keep_cell, 0) - 1, -1)
    # In key order a point's slot is its distance from its run's start; its row of the flat
    # (M * max_points) voxel table is cell * max_points + slot, or -1 if dropped.
    n = runs.perm.shape[0]
    cell_sorted = runs.run_to_cell(new_id).index_select(0, runs.run)
    slot_sorted = torch.arange(n, device=dev).sub_(runs.starts.index_select(0, runs.run))
    row_sorted = cell_sorted.mul_(max_points).add_(slot_sorted)
    # Dropped: beyond the point cap, or in a dropped cell (cell -1 gives slot - P < 0 here).
    row_sorted.masked_fill_((slot_sorted >= max_points).logical_or_(row_sorted < 0), -1)
    # One scatter back to input order; from there the gather of kept points is sequential.
    row = torch.empty_like(runs.perm).scatter_(0, runs.perm, row_sorted)
    sel = torch.nonzero(row >= 0).squeeze(1)
    m = int(keep_cell.sum())
    c = pts.shape[1]
    voxels = torch.zeros((m * max_points, c), dtype=pts.dtype, device=dev)
    voxels.index_copy_(0, row.index_select(0, sel), pts.index_select(0, sel))
    p2c = torch.div(row, max_points, rounding_mode="floor")  # -1 stays -1
    return Voxelization(
        coords=_decode(cell_key[keep_cell], grid),
        counts=g.counts[keep_cell].clamp(max=max_points).to(torch.int32),
        point_to_cell=p2c,
        points=pts,
        grid=grid,
        batch_size=batch_size,
        voxels=voxels.view(m, max_points, c),
        point_to_row=row,
    )


def scatter_to_cells(values: Tensor, cell: Tensor, num_cells: int, reduce: Reduce) -> Tensor:
    """Reduce per-point ``values`` (K, F) into (num_cells, F) by ``cell`` (K,) int64.

    ``"sum"`` and ``"mean"`` use ``index_add_``; ``"max"`` uses ``scatter_reduce`` (amax);
    all are differentiable. A cell without points gets 0.
    """
    if values.ndim != 2 or cell.ndim != 1 or cell.shape[0] != values.shape[0]:
        raise ValueError(
            f"scatter_to_cells: values must be (K, F) and cell (K,); got {tuple(values.shape)} "
            f"and {tuple(cell.shape)}"
        )
    out = values.new_zeros((num_cells, values.shape[1]))
    if reduce == "max":
        index = cell.unsqueeze(1).expand_as(values)
        return out.scatter_reduce(0, index, values, reduce="amax", include_self=False)
    if reduce not in ("sum", "mean"):
        raise ValueError(f"scatter_to_cells: reduce must be 'sum', 'mean' or 'max', got {reduce!r}")
    summed = out.index_add(0, cell, values)
    if reduce == "sum":
        return summed
    n = torch.bincount(cell, minlength=num_cells).clamp_(min=1).to(values.dtype)
    return summed / n.unsqueeze(1)


def cell_centres(vox: Voxelization) -> Tensor:
    """(M, 3) x, y, z of each cell's geometric centre, float32."""
    r, c = vox.grid.point_range, vox.grid.cell_size
    dev = vox.coords.device
    lo = torch.tensor(r[:3], dtype=torch.float64, device=dev)
    size = torch.tensor(c, dtype=torch.float64, device=dev)
    xyz_index = vox.coords[:, [3, 2, 1]].to(torch.float64)
    return ((xyz_index + 0.5) * size + lo).to(torch.float32)


def decorate(vox: Voxelization, spec: Decoration | None = None) -> PointFeatures:
    """Per-point encoder inputs for the kept points (columns listed by ``spec.columns``)."""
    spec = spec or Decoration()
    kept = vox.kept
    cell = vox.point_to_cell.index_select(0, kept)
    pts = vox.points.index_select(0, kept)
    xyz = pts[:, :3]
    parts: list[Tensor] = [pts] if spec.raw else []
    if spec.mean_offset:
        mean = scatter_to_cells(xyz, cell, vox.num_cells, "mean")
        parts.append(xyz - mean.index_select(0, cell))
    if spec.centre_offset != "none":
        ncol = len(spec.centre_offset)
        centre = cell_centres(vox).to(pts.dtype).index_select(0, cell)
        parts.append(xyz[:, :ncol] - centre[:, :ncol])
    columns = spec.columns(vox.points.shape[1])
    if not parts:
        raise ValueError("Decoration selects no columns")
    return PointFeatures(torch.cat(parts, dim=1), cell, kept, columns)


def to_dense(vox: Voxelization, feats: PointFeatures) -> Tensor:
    """Place capped-mode per-point features into (M, max_points, F), zeros where empty."""
    if vox.voxels is None or vox.point_to_row is None:
        raise ValueError("to_dense needs a capped-mode Voxelization (voxelize(max_points=...))")
    m, p = vox.voxels.shape[0], vox.voxels.shape[1]
    f = feats.features
    out = f.new_zeros((m * p, f.shape[1]))
    out = out.index_copy(0, vox.point_to_row.index_select(0, feats.point_index), f)
    return out.view(m, p, f.shape[1])
