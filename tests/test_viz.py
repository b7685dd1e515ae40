"""BEV pictures: the counts under them and the detection picture's edge cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mural.types import Boxes, Detections, Frame, GridSpec, PointCloud, Resolution
from mural.viz import bev_counts, plot_detections

PNG = b"\x89PNG\r\n\x1a\n"
GRID = GridSpec((-8.0, -8.0, -3.0, 8.0, 8.0, 3.0), (0.5, 0.5, 6.0))


def _frame() -> Frame:
    pts = np.array([[0.1, 0.1, 0.0, 1.0], [0.2, 0.3, 0.0, 1.0], [-7.9, 7.9, 0.0, 1.0],
                    [8.0, 0.0, 0.0, 1.0]], np.float32)  # the last is on the upper edge: outside
    box = np.array([[2.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.3, 0.0, 0.0]], np.float32)
    return Frame("t", "s", 0.0, PointCloud.from_array(pts), np.eye(4), Boxes(box, ["car"]))


def test_bev_counts_follow_the_half_open_cell_rule() -> None:
    counts = bev_counts(_frame().cloud.points, GRID)
    assert counts.shape == (32, 32) and counts.sum() == 3
    assert counts[16, 16] == 2 and counts[31, 0] == 1


@pytest.mark.parametrize("num_detections", [0, 2])
def test_detection_picture_is_written_with_or_without_detections(
    tmp_path: Path, num_detections: int
) -> None:
    boxes = np.tile(_frame().boxes.data, (num_detections, 1))
    det = Detections(boxes, np.array([0.9, 0.1][:num_detections], np.float32),
                     np.zeros(num_detections, np.int64))
    out = plot_detections(_frame(), det, Resolution(GRID), "title", tmp_path / "d.png")
    assert out.read_bytes()[:8] == PNG
