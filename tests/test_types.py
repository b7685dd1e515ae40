"""Validation of the shared types: point clouds and grids."""

from __future__ import annotations

import numpy as np
import pytest

from mural.config import ConfigError, parse_config
from mural.models.config import ModelConfig
from mural.types import GridError, GridSpec, PointCloud, PointCloudError

R = (-32.0, -32.0, -3.0, 32.0, 32.0, 3.0)


def test_nan_and_inf_rows_are_dropped_with_a_counted_warning() -> None:
    pts = np.zeros((5, 5), np.float32)
    pts[1, 0] = np.nan
    pts[3, 2] = np.inf
    with pytest.warns(UserWarning, match="dropped 2 of 5 points"):
        cloud = PointCloud.from_array(pts, source="scan.bin")
    assert cloud.num_points == 3


def test_nonfinite_can_be_rejected_instead() -> None:
    pts = np.zeros((4, 5), np.float32)
    pts[0, 0] = np.nan
    with pytest.raises(PointCloudError, match="1 of 4 points have NaN"):
        PointCloud.from_array(pts, nonfinite="raise")


@pytest.mark.parametrize("shape", [(10,), (10, 3), (10, 6), (2, 3, 5)])
def test_wrong_shape_names_the_columns(shape: tuple[int, ...]) -> None:
    with pytest.raises(PointCloudError, match=r"expected shape \(N, 4\) or \(N, 5\)"):
        PointCloud.from_array(np.zeros(shape, np.float32), source="x.bin")


def test_integer_dtype_is_refused() -> None:
    with pytest.raises(PointCloudError, match="dtype int32"):
        PointCloud.from_array(np.zeros((3, 5), np.int32))


def test_four_columns_get_zero_time_lag_and_empty_is_valid() -> None:
    cloud = PointCloud.from_array(np.ones((3, 4), np.float64))
    assert cloud.points.dtype == np.float32 and cloud.points.shape == (3, 5)
    assert (cloud.points[:, 4] == 0).all()
    assert PointCloud.from_array(np.zeros((0, 5), np.float32)).num_points == 0


def test_x_extent_of_a_cloud_and_of_an_empty_one() -> None:
    cloud = PointCloud.from_array(np.array([[3.0, 0, 0, 0], [-2.5, 1, 0, 0], [7.0, 2, 0, 0]]))
    assert cloud.x_extent == (-2.5, 7.0)
    assert PointCloud.from_array(np.zeros((0, 5), np.float32)).x_extent is None


@pytest.mark.parametrize("size", [0.0, -0.25, float("nan"), float("inf")])
def test_zero_negative_or_nonfinite_cell_size_is_refused(size: float) -> None:
    with pytest.raises(GridError, match="positive and finite"):
        GridSpec.pillars(R, size)


def test_size_that_does_not_divide_the_range_suggests_one_that_does() -> None:
    with pytest.raises(GridError, match=r"does not divide the range 64 m .* 0\.3"):
        GridSpec.pillars(R, 0.3)


def test_grid_off_the_stride_names_nearest_valid_sizes() -> None:
    with pytest.raises(GridError, match=r"multiple of the network stride 8.*0\.32 m \(200 cells\)"):
        GridSpec.pillars(R, 64 / 204, stride=8)


def test_from_grid_is_exact() -> None:
    g = GridSpec.from_grid(R, 200, stride=8)
    assert g.shape == (200, 200, 1) and g.cell_size[0] == pytest.approx(0.32)
    assert g.num_bev_cells == 40_000


def test_model_config_errors_name_the_field() -> None:
    data = {"name": "m", "arch": "pointpillars", "point_range": list(R), "pillar_sizes": [0.3]}
    with pytest.raises(ConfigError, match="pillar_sizes|0.3"):
        parse_config(data, ModelConfig, "m.yaml")
    data = {"name": "m", "arch": "pointpillars", "point_range": list(R), "pillar_sizes": [0.25],
            "colour": "red"}
    with pytest.raises(ConfigError, match="colour"):
        parse_config(data, ModelConfig, "m.yaml")
