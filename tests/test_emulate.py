"""The max-pool emulator gives exactly the active counts the sparse backend produces."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _shared import REAL_SCAN, SHARED  # noqa: F401

from mural.anytime.emulate import (
    EmulatorError,
    MaxPoolEmulator,
    Occupancy,
    check_against_recording,
    emulate_counts,
    occupancy_grids,
)
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.ops.sparse import (
    SparseConv2d,
    SparseInverseConv2d,
    SparseSequential,
    SparseTensor,
    SubMConv2d,
    recording,
)
from mural.ops.voxelize import voxelize
from mural.types import PointCloud

SIZES = [0.25, 0.4, 0.5]  # grids 128 / 80 / 64 over 32 m, all multiples of the stride 8


def tiny_config(arch: str) -> ModelConfig:
    extra = {"voxel_height": 0.2} if arch == "centerpoint" else {}
    return ModelConfig(
        name=f"tiny_{arch}",
        arch=arch,
        point_range=(-16.0, -16.0, -3.0, 16.0, 16.0, 3.0),
        pillar_sizes=SIZES,
        pfe={"channels": [8]},
        sparse={"channels": [8, 16, 16, 16]},
        bev={"layer_nums": [1], "layer_strides": [1], "num_filters": [16],
             "upsample_factors": [2.0], "num_upsample_filters": [16]},
        head={"shared_channels": 8, "head_channels": 8},
        **extra,
    )


@pytest.fixture(scope="module", params=["pillarnet", "centerpoint"])
def model(request: pytest.FixtureRequest) -> Detector:
    torch.manual_seed(0)
    return Detector(tiny_config(request.param)).eval()


def _random_cloud(seed: int, n: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    # Some points fall outside the range on every axis: they must be dropped alike.
    lo, hi = [-17, -17, -3.3, 0, 0], [17, 17, 3.3, 255, 0.4]
    pts = rng.uniform(lo, hi, (n, 5)).astype(np.float32)
    pts[: n // 4, :2] = np.round(pts[: n // 4, :2] * 4) / 4  # on cell borders exactly
    return torch.from_numpy(pts)


def _sim_cloud() -> torch.Tensor:
    from mural.data.sim import load_recipe, simulate_scene

    frame = simulate_scene(load_recipe("demo"), 3, 1).keyframes[0]
    return torch.from_numpy(frame.cloud.points)


def _real_cloud() -> torch.Tensor:
    if not REAL_SCAN.exists():
        pytest.skip(f"the real scan is not here ({REAL_SCAN}): /work/shared is absent")
    from mural.data.kitti import load_pcd_bin

    return torch.from_numpy(load_pcd_bin(REAL_SCAN).cloud.points)


def _assert_exact(model: Detector, points: torch.Tensor) -> None:
    emulator = MaxPoolEmulator.from_detector(model)
    grids = [model.config.grid_for(s) for s in SIZES]
    emulated = emulate_counts(emulator, points, grids)
    for grid, counts in zip(grids, emulated, strict=True):
        model.set_grid(grid)
        with torch.no_grad(), recording(model.sparse_backbone) as rec:
            model.run_sparse(model.run_pfe([points]))
        assert [c.name for c in counts] == list(rec), "emulated layers differ from the model's"
        assert check_against_recording(counts, rec) == [], grid.shape
        # Counts must change along the net, else the test proves little.
        assert len({c.num_out for c in counts}) > 2


@pytest.mark.parametrize("seed", [0, 1])
def test_counts_equal_recording_on_random_clouds(model: Detector, seed: int) -> None:
    _assert_exact(model, _random_cloud(seed, 4000 + 3000 * seed))


def test_counts_equal_recording_on_a_simulated_frame(model: Detector) -> None:
    _assert_exact(model, _sim_cloud())


def test_a_subset_of_the_points_bounds_every_layer_from_below(model: Detector) -> None:
    """What MuralPredictor.lower_bounds relies on: the counts of every k-th point are at most
    the counts of all of them, on every layer, and the counts at most the layer's cells."""
    emulator = MaxPoolEmulator.from_detector(model)
    points = _sim_cloud()
    for size in SIZES:
        grid = model.config.grid_for(size)
        full = Occupancy(points, emulator.ndim).grid(grid)
        cells = emulator.input_cells(tuple(full.shape))
        every = emulator.counts(full)
        for step in (2, 8, 64):
            sub = emulator.counts(Occupancy(points[::step], emulator.ndim).grid(grid))
            assert all(s.num_in <= f.num_in for s, f in zip(sub, every, strict=True))
        assert all(c.num_in <= cells[c.name] for c in every)
        assert len(set(cells.values())) > 1  # the strided layers shrink the grid


def test_counts_equal_recording_on_the_real_scan(model: Detector) -> None:
    _assert_exact(model, _real_cloud())


@pytest.mark.parametrize("ndim", [2, 3])
def test_occupancy_is_the_voxelizer_cell_set(ndim: int) -> None:
    arch = "pillarnet" if ndim == 2 else "centerpoint"
    cfg = tiny_config(arch)
    pts = _random_cloud(5, 5000)
    grids = [cfg.grid_for(s) for s in SIZES]
    for grid, occ in zip(grids, occupancy_grids(pts, grids, ndim), strict=True):
        vox = voxelize([pts], grid)
        want = torch.zeros_like(occ)
        idx = vox.coords[:, 2:] if ndim == 2 else vox.coords[:, 1:]
        want[tuple(idx.long().unbind(1))] = True
        assert torch.equal(occ, want)


def test_occupancy_of_a_cropped_cloud_equals_the_full_one() -> None:
    """The shortcut for clouds already in range (the runtime's) bins the same cells."""
    cfg = tiny_config("pillarnet")
    pts = _random_cloud(6, 5000)
    lo, hi = cfg.point_range[:3], cfg.point_range[3:]
    inside = ((pts[:, :3] >= torch.tensor(lo)) & (pts[:, :3] < torch.tensor(hi))).all(1)
    assert 0 < int(inside.sum()) < len(pts)  # the test needs points on both sides
    full, cropped = Occupancy(pts), Occupancy(pts[inside])
    for size in SIZES:
        grid = cfg.grid_for(size)
        assert torch.equal(full.grid(grid), cropped.grid(grid))
        assert full.grid(grid) is full.grid(grid)  # binned once, then cached


def test_large_padding_and_inverse_conv() -> None:
    """Padding above half the kernel (max_pool refuses it: padded explicitly) and an inverse
    conv (restores its strided conv's input sites) match the backend."""
    torch.manual_seed(0)
    net = SparseSequential(
        SubMConv2d(4, 4, 3, padding=1, indice_key="s"),
        SparseConv2d(4, 4, 3, stride=2, padding=2, indice_key="d"),
        SparseConv2d(4, 4, 3, stride=1, padding=0, dilation=2, indice_key="e"),
        SparseInverseConv2d(4, 4, 3, indice_key="e"),
        SparseInverseConv2d(4, 4, 3, indice_key="d"),
    ).eval()
    shape = (40, 37)
    occ = torch.rand(shape) < 0.05
    idx = torch.cat([torch.zeros(int(occ.sum()), 1, dtype=torch.long), occ.nonzero()], 1)
    x = SparseTensor.create(torch.randn(idx.shape[0], 4), idx, shape, 1)
    with torch.no_grad(), recording(net) as rec:
        net(x)
    counts = MaxPoolEmulator(net).counts(occ)
    assert check_against_recording(counts, rec) == []
    assert counts[-1].num_out == int(occ.sum())  # back to the input sites


def test_pointpillars_and_bad_input_are_refused() -> None:
    cfg = tiny_config("pillarnet").model_copy(update={"arch": "pointpillars", "sparse": None})
    with pytest.raises(EmulatorError, match="no sparse backbone"):
        MaxPoolEmulator.from_detector(Detector(cfg))
    emulator = MaxPoolEmulator.from_detector(Detector(tiny_config("pillarnet")))
    with pytest.raises(EmulatorError, match="2-D grid"):
        emulator.counts(torch.zeros(4, 8, 8, dtype=torch.bool))
    unpadded = MaxPoolEmulator(SparseSequential(SparseConv2d(4, 4, 5, stride=2)))
    with pytest.raises(EmulatorError, match="too small"):
        unpadded.counts(torch.zeros(3, 3, dtype=torch.bool))


def test_empty_cloud_gives_zero_counts() -> None:
    cfg = tiny_config("pillarnet")
    emulator = MaxPoolEmulator.from_detector(Detector(cfg))
    cloud = PointCloud.from_array(np.zeros((0, 5), np.float32))
    grids = [cfg.grid_for(0.5)]
    counts = emulate_counts(emulator, torch.from_numpy(cloud.points), grids)[0]
    assert all(c.num_in == c.num_out == 0 for c in counts)


def test_registration_order_is_execution_order(model: Detector) -> None:
    """The emulator walks convs in registration order; the backbones run them in that order."""
    from mural.anytime.timing import run_timed

    model.set_grid(model.config.grid_for(0.5))
    run = run_timed(model, PointCloud(_random_cloud(2, 3000).numpy()), per_layer=True)
    assert [t.name for t in run.layers] == MaxPoolEmulator.from_detector(model).layer_names
