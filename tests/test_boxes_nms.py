"""Box geometry (corners, rotated IoU, points in boxes, pose transforms) and NMS."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mural.ops.boxes import (
    bev_corners,
    count_points_in_boxes,
    points_in_boxes,
    rotated_iou_bev,
    transform_boxes,
    wrap_angle,
)
from mural.ops.nms import circle_nms, greedy_keep, rotated_nms


def box(x=0.0, y=0.0, z=0.0, l=4.0, w=2.0, h=1.5, yaw=0.0, vx=0.0, vy=0.0) -> list[float]:  # noqa: E741
    return [x, y, z, l, w, h, yaw, vx, vy]


def boxes(*rows: list[float]) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float32)


def sampled_iou(a: list[float], b: list[float], step: float = 0.02) -> float:
    """IoU estimated by counting grid samples inside each box (independent of clipping)."""
    g = torch.arange(-6, 6, step) + step / 2
    gx, gy = torch.meshgrid(g, g, indexing="ij")
    pts = torch.stack([gx.flatten(), gy.flatten(), torch.zeros(gx.numel())], dim=1)
    flat_a, flat_b = list(a), list(b)
    flat_a[2] = flat_b[2] = 0.0
    inside = points_in_boxes(pts, boxes(flat_a, flat_b))
    inter = (inside[:, 0] & inside[:, 1]).sum().item()
    union = (inside[:, 0] | inside[:, 1]).sum().item()
    return inter / union


def test_wrap_angle_keeps_sign_and_range():
    a = torch.tensor([0.5, -0.5, math.pi, -math.pi, 1.5 * math.pi, -1.5 * math.pi, 7.0])
    w = wrap_angle(a)
    assert torch.all(w > -math.pi) and torch.all(w <= math.pi)
    assert w[0] == pytest.approx(0.5) and w[1] == pytest.approx(-0.5)
    assert w[2] == pytest.approx(math.pi) and w[3] == pytest.approx(math.pi)
    assert w[4] == pytest.approx(-0.5 * math.pi) and w[5] == pytest.approx(0.5 * math.pi)
    assert torch.allclose(torch.cos(w), torch.cos(a), atol=1e-6)
    assert torch.allclose(torch.sin(w), torch.sin(a), atol=1e-6)


def test_bev_corners_axis_aligned_and_rotated():
    c = bev_corners(boxes(box(x=1, y=2, l=4, w=2)))[0]
    assert torch.allclose(c, torch.tensor([[3.0, 3.0], [-1.0, 3.0], [-1.0, 1.0], [3.0, 1.0]]))
    r = bev_corners(boxes(box(l=4, w=2, yaw=math.pi / 2)))[0]
    # After +90 degrees the front (+x) edge points along +y.
    assert torch.allclose(r[0], torch.tensor([-1.0, 2.0]), atol=1e-6)
    signed = 0.5 * sum(r[i, 0] * r[(i + 1) % 4, 1] - r[i, 1] * r[(i + 1) % 4, 0] for i in range(4))
    assert signed > 0  # counter-clockwise


def test_rotated_iou_identical_disjoint_and_rotated_square():
    a = box(x=3, y=-2, yaw=0.7)
    iou = rotated_iou_bev(
        boxes(a, box(x=30, y=30), box(l=2, w=2)), boxes(a, box(l=2, w=2, yaw=math.pi / 2))
    )
    assert iou[0, 0] == pytest.approx(1.0, abs=1e-5)
    assert iou[1, 0] == pytest.approx(0.0, abs=1e-7) and iou[1, 1] == pytest.approx(0.0, abs=1e-7)
    assert iou[2, 1] == pytest.approx(1.0, abs=1e-5)  # a square and its 90-degree copy


def test_rotated_iou_known_overlaps():
    # Axis-aligned 4 x 2 boxes 1 m apart along x: 3 x 2 overlap of a 10 m^2 union.
    iou = rotated_iou_bev(boxes(box()), boxes(box(x=1.0)))
    assert iou.item() == pytest.approx(0.6, abs=1e-5)
    # A unit square and its 45-degree copy overlap in an octagon of area 2 (sqrt 2 - 1).
    inter = 2 * (math.sqrt(2) - 1)
    iou45 = rotated_iou_bev(boxes(box(l=1, w=1)), boxes(box(l=1, w=1, yaw=math.pi / 4)))
    assert iou45.item() == pytest.approx(inter / (2 - inter), abs=1e-5)


@pytest.mark.parametrize(
    "a,b",
    [
        (box(yaw=0.3), box(x=1.2, y=0.7, yaw=-0.9)),
        (box(l=3, w=1, yaw=2.5), box(x=-0.5, y=0.4, l=2, w=2.5, yaw=1.0)),
        (box(l=5, w=1), box(l=1, w=5)),  # a cross: no corner inside the other box
    ],
)
def test_rotated_iou_matches_sampling(a, b):
    iou = rotated_iou_bev(boxes(a), boxes(b)).item()
    assert iou == pytest.approx(sampled_iou(a, b), abs=0.01)
    assert iou == pytest.approx(rotated_iou_bev(boxes(b), boxes(a)).item(), abs=1e-6)


def test_rotated_iou_is_translation_invariant_far_from_origin():
    a, b = box(yaw=0.3), box(x=1.2, y=0.7, yaw=-0.9)
    near = rotated_iou_bev(boxes(a), boxes(b)).item()
    a[0] += 95.0
    b[0] += 95.0
    a[1] -= 60.0
    b[1] -= 60.0
    assert rotated_iou_bev(boxes(a), boxes(b)).item() == pytest.approx(near, abs=1e-5)


def test_rotated_iou_pairwise_shape():
    assert rotated_iou_bev(boxes(box(), box(x=1)), boxes(box(), box(x=2), box(x=9))).shape == (2, 3)
    assert rotated_iou_bev(torch.zeros(0, 9), boxes(box())).shape == (0, 1)
    with pytest.raises(ValueError, match="shape"):
        rotated_iou_bev(torch.zeros(3, 5), boxes(box()))


def test_points_in_rotated_box():
    b = boxes(box(x=10, y=5, z=1, l=4, w=1, h=2, yaw=math.pi / 2))
    pts = torch.tensor(
        [
            [10.0, 5.0, 1.0],  # centre
            [10.0, 6.9, 1.0],  # along the (rotated) length, inside
            [11.9, 5.0, 1.0],  # along x: across the rotated box, outside
            [10.0, 5.0, 2.5],  # above
            [10.4, 3.2, 0.1],  # inside near a corner
        ]
    )
    assert points_in_boxes(pts, b)[:, 0].tolist() == [True, True, False, False, True]
    assert count_points_in_boxes(pts, b).tolist() == [3]


def _rot_z(angle: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
    pose[:3, 3] = t
    return pose


def test_transform_plus_90_degrees():
    b = np.array([box(x=1, y=0, z=0.5, yaw=0.0, vx=2.0, vy=0.0)], np.float32)
    out = transform_boxes(b, _rot_z(math.pi / 2, (10, 20, 1)))
    assert isinstance(out, np.ndarray) and out.dtype == np.float32
    np.testing.assert_allclose(out[0, :3], [10, 21, 1.5], atol=1e-5)
    np.testing.assert_allclose(out[0, 3:6], b[0, 3:6])
    assert out[0, 6] == pytest.approx(math.pi / 2, abs=1e-6)
    np.testing.assert_allclose(out[0, 7:9], [0.0, 2.0], atol=1e-6)


def test_transform_minus_90_degrees_keeps_negative_yaw():
    b = np.array([box(x=1, y=0, yaw=0.0, vx=2.0), box(yaw=-0.4, vx=0.0, vy=1.0)], np.float32)
    out = transform_boxes(b, _rot_z(-math.pi / 2))
    np.testing.assert_allclose(out[0, :2], [0, -1], atol=1e-6)
    assert out[0, 6] == pytest.approx(-math.pi / 2, abs=1e-6)
    np.testing.assert_allclose(out[0, 7:9], [0.0, -2.0], atol=1e-6)
    assert out[1, 6] == pytest.approx(-0.4 - math.pi / 2, abs=1e-6)
    np.testing.assert_allclose(out[1, 7:9], [1.0, 0.0], atol=1e-6)


def test_transform_wraps_and_round_trips():
    b = torch.tensor([box(x=3, y=-4, yaw=3.0, vx=1, vy=-2), box(yaw=-3.0)], dtype=torch.float64)
    pose = _rot_z(math.pi / 2, (1, 2, 3))
    out = transform_boxes(b, pose)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    assert out[0, 6].item() == pytest.approx(3.0 + math.pi / 2 - 2 * math.pi)
    assert torch.all(out[:, 6] > -math.pi) and torch.all(out[:, 6] <= math.pi)
    back = transform_boxes(out, np.linalg.inv(pose))
    assert torch.allclose(back, b, atol=1e-9)
    with pytest.raises(ValueError, match="4x4"):
        transform_boxes(b, np.eye(3))


def test_greedy_keep_follows_suppression_chain():
    # 0 suppresses 1, 1 would suppress 2; since 1 is gone, 2 survives.
    s = torch.zeros(3, 3, dtype=torch.bool)
    s[0, 1] = s[1, 2] = True
    assert greedy_keep(s).tolist() == [True, False, True]


def test_circle_nms_near_and_far():
    centres = torch.tensor([[0.0, 0.0], [0.5, 0.0], [10.0, 0.0]])
    scores = torch.tensor([0.3, 0.9, 0.5])
    keep = circle_nms(centres, scores, 1.0)
    assert keep.tolist() == [1, 2]  # higher of the near pair, and the far one; score order
    assert sorted(circle_nms(centres, scores, 0.1).tolist()) == [0, 1, 2]
    # The keeper's own threshold applies: box 1 (radius 0.2) does not reach box 0, whose own
    # radius would have covered box 1; box 2 (radius 12) does reach it.
    assert circle_nms(centres, scores, torch.tensor([5.0, 0.2, 5.0])).tolist() == [1, 2, 0]
    assert circle_nms(centres, scores, torch.tensor([5.0, 0.2, 12.0])).tolist() == [1, 2]
    # Boxes of different labels do not suppress each other.
    assert sorted(circle_nms(centres, scores, 1.0, labels=torch.tensor([0, 1, 0])).tolist()) == [
        0,
        1,
        2,
    ]
    assert circle_nms(centres, scores, 100.0, max_out=5).tolist() == [1]
    assert circle_nms(torch.zeros(0, 2), torch.zeros(0), 1.0).numel() == 0


def _naive_greedy(overlap: np.ndarray, scores: np.ndarray) -> list[int]:
    order = list(np.argsort(-scores, kind="stable"))
    kept: list[int] = []
    for i in order:
        if not any(overlap[j, i] for j in kept):
            kept.append(int(i))
    return kept


def test_nms_equals_sequential_greedy_on_random_boxes():
    g = torch.Generator().manual_seed(0)
    n = 60
    b = torch.zeros(n, 9)
    b[:, :2] = torch.rand(n, 2, generator=g) * 15
    b[:, 3:5] = 1 + torch.rand(n, 2, generator=g) * 3
    b[:, 5] = 1.5
    b[:, 6] = (torch.rand(n, generator=g) - 0.5) * 2 * math.pi
    scores = torch.rand(n, generator=g)
    dist = torch.cdist(b[:, :2], b[:, :2]).numpy()
    assert circle_nms(b, scores, 2.0).tolist() == _naive_greedy(dist <= 2.0, scores.numpy())
    iou = rotated_iou_bev(b, b).numpy()
    keep = rotated_nms(b, scores, 0.1)
    assert keep.tolist() == _naive_greedy(iou > 0.1, scores.numpy())
    assert 1 < len(keep) < n


def test_rotated_nms_threshold():
    b = boxes(box(), box(x=1.0), box(x=20.0))
    scores = torch.tensor([0.5, 0.8, 0.6])
    assert rotated_nms(b, scores, 0.5).tolist() == [1, 2]  # IoU 0.6 > 0.5
    assert rotated_nms(b, scores, 0.7).tolist() == [1, 2, 0]
    with pytest.raises(ValueError, match="iou_threshold"):
        rotated_nms(b, scores, 1.5)
    with pytest.raises(ValueError, match="scores"):
        rotated_nms(b, scores[:2], 0.5)
