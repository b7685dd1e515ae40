"""Tests of mural.ops.voxelize: spconv equality, range edges, caps, batches, decoration."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _shared import REAL_SCAN as SCAN  # noqa: F401

from mural.ops.voxelize import (
    Decoration,
    cell_centres,
    decorate,
    scatter_to_cells,
    to_dense,
    voxelize,
)
from mural.types import GridSpec

RANGE = (-10.0, -8.0, -3.0, 10.0, 8.0, 1.0)
PILLARS = GridSpec(RANGE, (0.5, 0.5, 4.0))
VOXELS = GridSpec(RANGE, (0.5, 0.5, 0.25))


def random_points(n: int, seed: int, columns: int = 5) -> torch.Tensor:
    """Points over a box 20% larger than RANGE, so some fall outside."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor(RANGE[:3]) * 1.2
    hi = torch.tensor(RANGE[3:]) * 1.2
    pts = torch.rand(n, columns, generator=gen)
    pts[:, :3] = lo + pts[:, :3] * (hi - lo)
    return pts


def spconv_cells(pts: torch.Tensor, grid: GridSpec, max_points: int, max_cells: int):
    from spconv.pytorch.utils import PointToVoxel

    ptv = PointToVoxel(
        vsize_xyz=list(grid.cell_size),
        coors_range_xyz=list(grid.point_range),
        num_point_features=pts.shape[1],
        max_num_voxels=max_cells,
        max_num_points_per_voxel=max_points,
    )
    return ptv(pts)


def as_map(coords_zyx: torch.Tensor, counts: torch.Tensor) -> dict[tuple[int, ...], int]:
    return {tuple(c): int(n) for c, n in zip(coords_zyx.tolist(), counts.tolist(), strict=True)}


# ---------------------------------------------------------------------------- spconv equality


@pytest.mark.parametrize("grid", [PILLARS, VOXELS], ids=["pillars", "voxels"])
@pytest.mark.parametrize(
    "caps", [(64, 100_000), (3, 100_000), (5, 150)], ids=["loose", "pts", "both"]
)
def test_capped_matches_spconv_on_random_points(grid: GridSpec, caps: tuple[int, int]) -> None:
    pts = random_points(20_000, seed=1)
    max_points, max_cells = caps
    ref_vox, ref_idx, ref_num = spconv_cells(pts, grid, max_points, max_cells)
    ours = voxelize(pts, grid, max_points=max_points, max_cells=max_cells)
    assert as_map(ours.coords[:, 1:], ours.counts) == as_map(ref_idx, ref_num)
    # Same rule for which cells and points are kept, so even the order and the voxels agree.
    assert torch.equal(ours.coords[:, 1:], ref_idx)
    assert torch.equal(ours.voxels, ref_vox)


@pytest.mark.skipif(not SCAN.exists(), reason=f"real nuScenes scan not found at {SCAN}")
@pytest.mark.parametrize(
    "cell", [(0.2, 0.2, 8.0), (0.1, 0.1, 0.2)], ids=["pillars_0.2", "voxels_0.1x0.1x0.2"]
)
def test_capped_matches_spconv_on_real_scan(cell: tuple[float, float, float]) -> None:
    pts = torch.from_numpy(np.fromfile(SCAN, dtype=np.float32).reshape(-1, 5))
    grid = GridSpec((-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), cell)
    ref_vox, ref_idx, ref_num = spconv_cells(pts, grid, 10, 40_000)
    ours = voxelize(pts, grid, max_points=10, max_cells=40_000)
    assert ours.num_cells > 1000
    assert as_map(ours.coords[:, 1:], ours.counts) == as_map(ref_idx, ref_num)
    assert torch.equal(ours.voxels, ref_vox)
    dynamic = voxelize(pts, grid)
    capped_counts = dynamic.counts.clamp(max=10)
    assert as_map(dynamic.coords[:, 1:], capped_counts) == as_map(ref_idx, ref_num)


# ---------------------------------------------------------------------------- modes agree


@pytest.mark.parametrize("grid", [PILLARS, VOXELS], ids=["pillars", "voxels"])
def test_dynamic_equals_capped_when_caps_do_not_bind(grid: GridSpec) -> None:
    pts = random_points(5_000, seed=2)
    dyn = voxelize(pts, grid)
    cap = voxelize(pts, grid, max_points=int(dyn.counts.max()), max_cells=dyn.num_cells)
    assert torch.equal(dyn.coords, cap.coords)
    assert torch.equal(dyn.counts, cap.counts)
    assert torch.equal(dyn.point_to_cell, cap.point_to_cell)


@pytest.mark.parametrize("grid", [PILLARS, VOXELS], ids=["pillars", "voxels"])
def test_dense_and_sort_methods_agree(grid: GridSpec) -> None:
    pts = [random_points(3_000, seed=3), random_points(2_000, seed=4)]
    a = voxelize(pts, grid, method="dense")
    b = voxelize(pts, grid, method="sort")
    assert torch.equal(a.coords, b.coords)
    assert torch.equal(a.counts, b.counts)
    assert torch.equal(a.point_to_cell, b.point_to_cell)


def test_point_to_cell_points_into_the_right_cell() -> None:
    pts = random_points(4_000, seed=5)
    vox = voxelize(pts, VOXELS)
    kept = vox.kept
    lo = torch.tensor(RANGE[:3])
    size = torch.tensor(VOXELS.cell_size)
    xyz_index = torch.floor((pts[kept, :3] - lo) / size).long()
    zyx = vox.coords[vox.point_to_cell[kept], 1:].long()
    assert torch.equal(zyx, xyz_index.flip(1))
    assert int(vox.counts.sum()) == kept.numel()
    inside = ((pts[:, :3] >= lo) & (pts[:, :3] < torch.tensor(RANGE[3:]))).all(1)
    assert torch.equal(vox.point_to_cell >= 0, inside)


# ---------------------------------------------------------------------------- edge cases


@pytest.mark.parametrize("caps", [{}, {"max_points": 4, "max_cells": 10}], ids=["dyn", "cap"])
def test_empty_cloud_gives_zero_cells(caps: dict[str, int]) -> None:
    vox = voxelize(torch.zeros(0, 5), PILLARS, **caps)
    assert vox.coords.shape == (0, 4) and vox.coords.dtype == torch.int32
    assert vox.counts.shape == (0,) and vox.point_to_cell.shape == (0,)
    if caps:
        assert vox.voxels is not None and vox.voxels.shape == (0, 4, 5)


@pytest.mark.parametrize("caps", [{}, {"max_points": 4}], ids=["dyn", "cap"])
def test_all_points_outside_give_zero_cells(caps: dict[str, int]) -> None:
    pts = random_points(100, seed=6)
    pts[:, 0] = 50.0 + pts[:, 0]
    vox = voxelize(pts, PILLARS, **caps)
    assert vox.num_cells == 0
    assert bool((vox.point_to_cell == -1).all())


def test_range_is_half_open() -> None:
    lo, hi = torch.tensor(RANGE[:3]), torch.tensor(RANGE[3:])
    below_hi = torch.nextafter(hi, lo)
    pts = torch.stack([lo, hi, below_hi, torch.nextafter(lo, lo - 1)])
    pts = torch.cat([pts, torch.zeros(4, 2)], dim=1)
    for caps in ({}, {"max_points": 2}):
        vox = voxelize(pts, VOXELS, **caps)
        p2c = vox.point_to_cell
        assert p2c[1] == -1 and p2c[3] == -1, "max and below min are outside"
        assert vox.coords[p2c[0], 1:].tolist() == [0, 0, 0]
        nx, ny, nz = VOXELS.shape
        assert vox.coords[p2c[2], 1:].tolist() == [nz - 1, ny - 1, nx - 1]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_points_are_rejected(bad: float) -> None:
    pts = random_points(10, seed=7)
    pts[3, 1] = bad
    pts[5, 4] = bad
    with pytest.raises(ValueError, match=r"points: 2 of 10 points have NaN or inf"):
        voxelize(pts, PILLARS)


def test_bad_shapes_and_dtypes_are_rejected() -> None:
    with pytest.raises(ValueError, match=r"C >= 3.*\(10, 2\)"):
        voxelize(torch.zeros(10, 2), PILLARS)
    with pytest.raises(ValueError, match="floating-point.*int64"):
        voxelize(torch.zeros(10, 4, dtype=torch.int64), PILLARS)
    with pytest.raises(ValueError, match=r"points\[1\]"):
        voxelize([torch.zeros(3, 5), torch.zeros(3, 4)], PILLARS)
    with pytest.raises(ValueError, match="batch index"):
        voxelize(torch.tensor([[0.5, 0.0, 0.0, 0.0]]), PILLARS, batch_column=True)
    with pytest.raises(ValueError, match="max_points"):
        voxelize(torch.zeros(1, 3), PILLARS, max_points=0)
    with pytest.raises(ValueError, match="max_cells needs max_points"):
        voxelize(torch.zeros(1, 3), PILLARS, max_cells=5)


# ---------------------------------------------------------------------------- caps


def test_point_cap_keeps_first_points_in_input_order() -> None:
    gen = torch.Generator().manual_seed(8)
    pts = torch.rand(10, 4, generator=gen) * 0.4 + 0.05  # ten points in one 0.5 m cell
    vox = voxelize(pts, PILLARS, max_points=3)
    assert vox.num_cells == 1 and vox.counts.tolist() == [3]
    assert vox.voxels is not None and torch.equal(vox.voxels[0], pts[:3])
    assert vox.point_to_cell.tolist() == [0, 0, 0] + [-1] * 7
    assert vox.point_to_slot is not None and vox.point_to_slot[:3].tolist() == [0, 1, 2]


def test_cell_cap_keeps_cells_in_order_of_first_appearance() -> None:
    # Points visit cells x = 5, 1, 5, 3, 1, 7: first appearances 5, 1, 3, 7.
    xs = torch.tensor([5, 1, 5, 3, 1, 7], dtype=torch.float32) * 0.5 + 0.25 + RANGE[0]
    pts = torch.stack([xs, torch.zeros(6), torch.zeros(6)], dim=1)
    vox = voxelize(pts, PILLARS, max_points=8, max_cells=2)
    assert vox.coords[:, 3].tolist() == [5, 1]
    assert vox.counts.tolist() == [2, 2]
    assert vox.point_to_cell.tolist() == [0, 1, 0, -1, 1, -1]
    again = voxelize(pts, PILLARS, max_points=8, max_cells=2)
    assert torch.equal(vox.voxels, again.voxels)


# ---------------------------------------------------------------------------- batches


def test_batch_list_matches_samples_alone_and_batch_column() -> None:
    samples = [random_points(3_000, seed=9), random_points(1_500, seed=10)]
    batched = voxelize(samples, VOXELS, max_points=4, max_cells=300)
    assert batched.batch_size == 2
    offset = 0
    for b, pts in enumerate(samples):
        alone = voxelize(pts, VOXELS, max_points=4, max_cells=300)
        mine = batched.coords[:, 0] == b
        assert torch.equal(batched.coords[mine, 1:], alone.coords[:, 1:])
        assert torch.equal(batched.counts[mine], alone.counts)
        p2c = batched.point_to_cell[offset : offset + len(pts)]
        first_cell = int(torch.nonzero(mine)[0])
        expected = torch.where(alone.point_to_cell >= 0, alone.point_to_cell + first_cell, -1)
        assert torch.equal(p2c, expected)
        offset += len(pts)
    # Interleave the samples' rows at random, each sample's own row order kept.
    gen = torch.Generator().manual_seed(11)
    labels = torch.cat([torch.full((len(p),), b) for b, p in enumerate(samples)])
    seq = labels[torch.randperm(len(labels), generator=gen)]
    shuffled_rows = torch.empty(len(labels), 6)
    for b, p in enumerate(samples):
        shuffled_rows[seq == b] = torch.cat([torch.full((len(p), 1), float(b)), p], 1)
    assert not torch.equal(seq, labels)
    col = voxelize(shuffled_rows, VOXELS, batch_column=True, max_points=4, max_cells=300)
    assert torch.equal(col.coords, batched.coords)
    assert torch.equal(col.counts, batched.counts)


def test_batch_column_is_removed_from_points() -> None:
    pts = torch.tensor([[0.0, 1.0, 1.0, 0.0, 7.0], [2.0, 1.0, 1.0, 0.0, 9.0]])
    vox = voxelize(pts, PILLARS, batch_column=True)
    assert vox.batch_size == 3 and vox.points.shape == (2, 4)
    assert sorted(vox.coords[:, 0].tolist()) == [0, 2]


# ---------------------------------------------------------------------------- grid shapes


def test_pillar_and_voxel_grid_shapes() -> None:
    pts = random_points(2_000, seed=12)
    pil = voxelize(pts, PILLARS)
    vox = voxelize(pts, VOXELS)
    assert pil.spatial_shape == [1, 32, 40] and pil.bev_shape == [32, 40]
    assert vox.spatial_shape == [16, 32, 40]
    assert bool((pil.coords[:, 1] == 0).all())
    assert int(vox.coords[:, 1].max()) > 0
    for v in (pil, vox):
        assert bool((v.coords[:, 1:] >= 0).all())
        assert bool((v.coords[:, 1:] < torch.tensor(v.spatial_shape, dtype=torch.int32)).all())
    # Each pillar is the union of the voxels in its column.
    pil_map = as_map(pil.coords[:, 2:], pil.counts)
    col = torch.zeros(32 * 40, dtype=torch.int64)
    col.index_add_(0, (vox.coords[:, 2] * 40 + vox.coords[:, 3]).long(), vox.counts.long())
    assert {(int(k) // 40, int(k) % 40): int(col[k]) for k in torch.nonzero(col)[:, 0]} == pil_map


def test_feeds_spconv_sparse_tensor() -> None:
    import spconv.pytorch as spconv

    vox = voxelize([random_points(500, seed=13), random_points(500, seed=14)], VOXELS)
    t = spconv.SparseConvTensor(
        torch.ones(vox.num_cells, 2), vox.coords, vox.spatial_shape, vox.batch_size
    )
    dense = t.dense()
    assert dense.shape == (2, 2, *vox.spatial_shape)
    assert int(dense[:, 0].sum()) == vox.num_cells


# ---------------------------------------------------------------------------- features


@pytest.mark.parametrize("caps", [{}, {"max_points": 3}], ids=["dyn", "cap"])
def test_decoration_offsets(caps: dict[str, int]) -> None:
    pts = random_points(3_000, seed=15)
    vox = voxelize(pts, PILLARS, **caps)
    feats = decorate(vox)
    assert feats.features.shape == (int(vox.counts.sum()), 11)
    assert len(feats.columns) == 11 and feats.columns[5] == "x_minus_mean"
    assert torch.equal(feats.features[:, :5], pts[feats.point_index])
    mean_off = feats.features[:, 5:8]
    per_cell = scatter_to_cells(mean_off, feats.cell, vox.num_cells, "sum")
    assert float(per_cell.abs().max()) < 1e-4
    assert float(mean_off.abs().max()) > 0.01  # offsets are not trivially zero
    centre_off = feats.features[:, 8:11]
    half = torch.tensor(PILLARS.cell_size) / 2
    assert bool((centre_off.abs() <= half + 1e-5).all())
    centres = cell_centres(vox)
    assert torch.allclose(centres[feats.cell] + centre_off, pts[feats.point_index, :3], atol=1e-5)


def test_decoration_column_choices() -> None:
    vox = voxelize(random_points(500, seed=16, columns=4), PILLARS)
    paper = decorate(vox, Decoration(centre_offset="xy"))
    assert paper.features.shape[1] == 9
    assert paper.columns[-2:] == ("x_minus_centre", "y_minus_centre")
    assert Decoration(raw=False, centre_offset="none").columns(4) == (
        "x_minus_mean",
        "y_minus_mean",
        "z_minus_mean",
    )
    with pytest.raises(ValueError, match="centre_offset"):
        Decoration(centre_offset="z")


def test_to_dense_reproduces_the_voxel_tensor() -> None:
    vox = voxelize(random_points(3_000, seed=17), VOXELS, max_points=2, max_cells=200)
    raw = decorate(vox, Decoration(mean_offset=False, centre_offset="none"))
    assert torch.equal(to_dense(vox, raw), vox.voxels)
    with pytest.raises(ValueError, match="capped-mode"):
        to_dense(voxelize(random_points(10, seed=1), VOXELS), raw)


def test_scatter_to_cells_against_a_loop_and_gradients() -> None:
    gen = torch.Generator().manual_seed(18)
    values = torch.randn(50, 3, generator=gen, requires_grad=True)
    cell = torch.randint(0, 6, (50,), generator=gen)
    cell[cell == 4] = 5  # cell 4 stays empty
    for reduce in ("sum", "mean", "max"):
        out = scatter_to_cells(values, cell, 6, reduce)
        for j in range(6):
            rows = values[cell == j]
            if len(rows) == 0:
                expected = torch.zeros(3)
            else:
                expected = {"sum": rows.sum(0), "mean": rows.mean(0), "max": rows.max(0).values}[
                    reduce
                ]
            assert torch.allclose(out[j], expected, atol=1e-6), (reduce, j)
    scatter_to_cells(values, cell, 6, "max").sum().backward()
    assert values.grad is not None
    assert float(values.grad.sum()) == pytest.approx(5 * 3)  # one max per non-empty cell/column
    with pytest.raises(ValueError, match="reduce"):
        scatter_to_cells(values, cell, 6, "median")  # type: ignore[arg-type]


@pytest.mark.parametrize("layout", ["row_major", "column_major", "float64", "float16"])
def test_input_layouts_and_dtypes_give_the_same_cells_and_leave_input_intact(layout: str) -> None:
    pts = random_points(2_000, seed=19)
    ref = voxelize(pts, VOXELS, max_points=3)
    if layout == "column_major":
        other = pts.t().contiguous().t()
    elif layout == "float64":
        other = pts.double()
    elif layout == "float16":
        other = (pts * 4).round() / 4 + 0.1  # values exact in half precision, off cell edges
        other = other.half()
        ref = voxelize(other.float(), VOXELS, max_points=3)
    else:
        other = pts.clone()
    before = other.clone()
    vox = voxelize(other, VOXELS, max_points=3)
    assert torch.equal(other, before), "voxelize must not modify its input"
    assert torch.equal(vox.coords, ref.coords) and torch.equal(vox.counts, ref.counts)
    assert vox.voxels is not None and vox.voxels.dtype == other.dtype
