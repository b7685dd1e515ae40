"""FrameDataset: ground-truth filtering, augmentation consistency, determinism, frame cache."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from mural.data.dataset import (
    AugmentConfig,
    DatasetError,
    FrameDataset,
    augment,
    cache_frames,
    cache_key,
    collate,
    flip_x,
    flip_y,
    load_cached,
    load_frame,
    random_frames,
    rotate_z,
    save_frame,
    training_boxes,
)
from mural.ops.boxes import count_points_in_boxes
from mural.types import Boxes, Frame, PointCloud

CLASSES = ("car", "pedestrian")


def _counts(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    return count_points_in_boxes(torch.from_numpy(points), torch.from_numpy(boxes)).numpy()


def _heading_vs_velocity(boxes: np.ndarray) -> np.ndarray:
    """Angle of the velocity relative to the heading, wrapped to [-pi, pi)."""
    rel = np.arctan2(boxes[:, 8], boxes[:, 7]) - boxes[:, 6]
    return (rel + np.pi) % (2 * np.pi) - np.pi


def test_augmentation_keeps_points_inside_their_boxes() -> None:
    frame = random_frames(1, seed=3, points_per_box=80)[0]
    boxes = frame.boxes.data
    # shrink boxes a little: points on a face may move out by rounding
    inner = boxes.copy()
    inner[:, 3:6] *= 0.98
    before = _counts(frame.cloud.points, inner)
    assert before.min() > 0
    cfg = AugmentConfig()
    for k in range(8):
        pts, bxs = augment(frame.cloud.points, inner, cfg, np.random.default_rng(k))
        assert not np.allclose(pts[:, :2], frame.cloud.points[:, :2])  # it did move them
        np.testing.assert_array_equal(_counts(pts, bxs), before)


def test_rotation_turns_centres_yaw_and_velocity_together() -> None:
    pts = np.array([[1.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
    box = np.array([[1.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0, 3.0, 0.0]], np.float32)
    rotate_z(pts, box, math.pi / 2)
    np.testing.assert_allclose(pts[0, :2], [0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(box[0, [0, 1, 6, 7, 8]], [0.0, 1.0, math.pi / 2, 0.0, 3.0], atol=1e-6)


def test_flips_mirror_heading_and_velocity() -> None:
    box = np.array([[2.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.3, 1.0, 2.0]], np.float32)
    pts = box[:, :5].copy()
    b = box.copy()
    flip_x(pts, b)  # y -> -y
    np.testing.assert_allclose(b[0, [0, 1, 6, 7, 8]], [2.0, -1.0, -0.3, 1.0, -2.0], atol=1e-6)
    b = box.copy()
    flip_y(pts, b)  # x -> -x
    np.testing.assert_allclose(b[0, [0, 1, 7, 8]], [-2.0, 1.0, -1.0, 2.0], atol=1e-6)
    # heading mirrored: the unit vector (cos, sin) of yaw has its x negated
    np.testing.assert_allclose(
        [math.cos(b[0, 6]), math.sin(b[0, 6])], [-math.cos(0.3), math.sin(0.3)], atol=1e-6
    )


def test_rotation_and_scale_keep_velocity_relative_to_heading() -> None:
    frame = random_frames(1, seed=5)[0]
    cfg = AugmentConfig(flip_x=False, flip_y=False, scale=(1.2, 1.2))
    _, bxs = augment(frame.cloud.points, frame.boxes.data, cfg, np.random.default_rng(0))
    rel0 = _heading_vs_velocity(frame.boxes.data)
    rel1 = _heading_vs_velocity(bxs)
    np.testing.assert_allclose(np.cos(rel1 - rel0), 1.0, atol=1e-5)
    speed0 = np.hypot(frame.boxes.data[:, 7], frame.boxes.data[:, 8])
    np.testing.assert_allclose(np.hypot(bxs[:, 7], bxs[:, 8]), 1.2 * speed0, rtol=1e-5)
    np.testing.assert_allclose(bxs[:, 3:6], 1.2 * frame.boxes.data[:, 3:6], rtol=1e-5)
    assert np.all((bxs[:, 6] >= -math.pi) & (bxs[:, 6] < math.pi))


def test_items_are_deterministic_per_seed_epoch_index() -> None:
    frames = random_frames(3, seed=1)
    a = FrameDataset(frames, CLASSES, AugmentConfig(), seed=7)
    b = FrameDataset(frames, CLASSES, AugmentConfig(), seed=7)
    assert torch.equal(a[1].points, b[1].points)
    assert torch.equal(a[1].boxes, b[1].boxes)
    first = a[1].points.clone()
    a.set_epoch(1)
    assert not torch.equal(a[1].points, first)
    assert not torch.equal(a[0].points, a[1].points[: len(a[0].points)])
    plain = FrameDataset(frames, CLASSES, None)
    np.testing.assert_array_equal(plain[2].points.numpy(), frames[2].cloud.points)


def test_training_boxes_drop_empty_boxes_and_unknown_classes() -> None:
    frame = random_frames(1, seed=2, boxes_per_frame=3)[0]
    frame.boxes.names[:] = ["car", "bus", "pedestrian"]
    frame.num_lidar_pts = np.array([5, 9, 0])
    boxes, names = training_boxes(frame, CLASSES)
    assert names == ["car"]
    np.testing.assert_array_equal(boxes, frame.boxes.data[:1])
    # without per-box counts the points are counted: an empty box far away is dropped
    far = np.array([[30.0, 30.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]], np.float32)
    frame.boxes = Boxes(np.concatenate([frame.boxes.data, far]), ["car", "car", "car", "car"])
    frame.num_lidar_pts = np.zeros(0, np.int64)
    _, names = training_boxes(frame, CLASSES)
    assert names == ["car", "car", "car"]


def test_sample_and_collate_keep_variable_sizes() -> None:
    frames = random_frames(2, seed=0, background_points=100)
    frames[1] = random_frames(1, seed=9, background_points=250)[0]
    ds = FrameDataset(frames, CLASSES, AugmentConfig())
    batch = collate([ds[0], ds[1]])
    assert len(batch) == 2
    assert [p.shape[0] for p in batch.points] == [frames[0].cloud.num_points, frames[1].cloud.num_points]
    assert all(p.dtype == torch.float32 and p.shape[1] == 5 for p in batch.points)
    assert all(b.shape == (3, 9) and b.dtype == torch.float32 for b in batch.boxes)
    assert batch.tokens == [f.token for f in frames]


def test_empty_dataset_is_refused() -> None:
    with pytest.raises(DatasetError, match="no frames"):
        FrameDataset([], CLASSES)


def test_augment_config_rejects_unknown_and_bad_fields() -> None:
    with pytest.raises(ValidationError, match="flip_z"):
        AugmentConfig.model_validate({"flip_z": True})
    with pytest.raises(ValidationError, match="scale"):
        AugmentConfig(scale=(1.1, 0.9))


def _full_frame() -> Frame:
    f = random_frames(1, seed=4)[0]
    f.attributes = ["vehicle.moving", "", "pedestrian.standing"]
    f.instance_ids = ["ïd-1", "id-2", "id-3"]
    f.visibility = np.array([1.0, 0.5, 0.25], np.float32)
    f.ego_pose = np.array([[1, 0, 0, 10.5], [0, 1, 0, -3.25], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    return f


def test_cache_round_trip_keeps_every_field(tmp_path) -> None:
    frames = [_full_frame(), Frame("empty", "s", 1.0, PointCloud(np.zeros((0, 5), np.float32)), np.eye(4))]
    cache_frames(frames, tmp_path / "c", key={"recipe": "x"})
    loaded = load_cached(tmp_path / "c")
    assert len(loaded) == 2
    assert cache_key(tmp_path / "c") == {"recipe": "x"}
    for a, b in zip(frames, loaded, strict=True):
        assert (a.token, a.scene, a.timestamp, a.index_in_scene) == (b.token, b.scene, b.timestamp, b.index_in_scene)
        np.testing.assert_array_equal(a.cloud.points, b.cloud.points)
        np.testing.assert_array_equal(a.ego_pose, b.ego_pose)
        np.testing.assert_array_equal(a.boxes.data, b.boxes.data)
        assert a.boxes.names == b.boxes.names
        assert a.attributes == b.attributes
        assert a.instance_ids == b.instance_ids
        np.testing.assert_array_equal(a.num_lidar_pts, b.num_lidar_pts)
        np.testing.assert_array_equal(a.visibility, b.visibility)
    # allow_pickle=False reads every file: no object arrays were written
    for f in (tmp_path / "c").glob("*.npz"):
        with np.load(f, allow_pickle=False) as z:
            assert all(z[k].dtype != object for k in z.files)


def test_cache_errors_name_the_folder_or_file(tmp_path) -> None:
    with pytest.raises(DatasetError, match="index.json missing"):
        load_cached(tmp_path)
    assert cache_key(tmp_path) is None
    path = save_frame(tmp_path / "f.npz", _full_frame())
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DatasetError, match="f.npz"):
        load_frame(path)
    cache_frames(random_frames(2), tmp_path / "c")
    (tmp_path / "c" / "frame_000001.npz").unlink()
    with pytest.raises(DatasetError, match="missing files"):
        load_cached(tmp_path / "c")
