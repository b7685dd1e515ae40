"""What several test files share: the tiny model, the real scan's path, a one-thread fixture.

Imported as a sibling module (pytest puts tests/ on sys.path for its rootdir-style imports).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

#: ../shared beside the checkout; a user's fresh clone has none, so tests that need it skip.
SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL_SCAN = SHARED / "data" / "real" / "nuscenes_n015_LIDAR_TOP_1532402927647951.pcd.bin"

def random_points(n: int, cols: int, seed: int = 0) -> np.ndarray:
    """(n, cols) float32 normal noise: a cloud for I/O round trips."""
    return np.random.default_rng(seed).normal(size=(n, cols)).astype(np.float32)


#: A PointPillars small enough that a training step takes milliseconds (+-8 m, grids 64/32).
TINY_MODEL: dict = {
    "name": "tiny",
    "arch": "pointpillars",
    "class_names": ["car", "pedestrian"],
    "point_range": [-8, -8, -3, 8, 8, 3],
    "pillar_sizes": [0.25, 0.5],
    "pfe": {"channels": [8]},
    "bev": {"layer_nums": [1, 1, 1], "num_filters": [8, 8, 8], "num_upsample_filters": [8, 8, 8]},
    "head": {"tasks": [["car"], ["pedestrian"]], "shared_channels": 8, "head_channels": 8},
}


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny convolutions are far faster on one thread when the cores are shared."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
