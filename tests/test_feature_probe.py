"""mural.eval.feature_probe: sampling at centre cells, read shares, and the ridge probe."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _shared import TINY_MODEL

from mural.eval.feature_probe import (
    CentreSamples,
    centre_samples,
    probe_layer,
    read_shares,
    velocity_task,
)
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.types import Boxes, Frame, PointCloud
from tests._benchmarks import load_benchmark


def _model() -> Detector:
    torch.manual_seed(0)
    model = Detector(ModelConfig.model_validate(TINY_MODEL))
    model.set_resolution(0.25)
    return model.eval()


def _frame(boxes: list[list[float]], names: list[str], points: list[int]) -> Frame:
    cloud = np.random.default_rng(0).uniform(-7.5, 7.5, (400, 5)).astype(np.float32)
    cloud[:, 2], cloud[:, 4] = 0.0, np.repeat(np.arange(10) * 0.05, 40)
    return Frame(token="t", scene="s", timestamp=0.0, cloud=PointCloud(cloud), ego_pose=np.eye(4),
                 boxes=Boxes(np.array(boxes, np.float32), names), num_lidar_pts=np.array(points))


def _box(x: float, y: float, vx: float, vy: float) -> list[float]:
    return [x, y, 0.0, 0.8, 0.8, 1.7, 0.0, vx, vy]


def test_objects_are_sampled_at_their_centre_cells_and_the_unseen_or_off_grid_left_out() -> None:
    model = _model()
    frame = _frame([_box(2.1, -3.3, 1.5, 0.5), _box(7.9, 7.9, 0.0, 1.0),  # a corner: patch padded
                    _box(1.0, 1.0, 1.0, 0.0),  # 2 points: unseen
                    _box(20.0, 0.0, 1.0, 0.0),  # off the +-8 m grid
                    _box(-4.0, 4.0, 6.0, 0.0)],
                   ["pedestrian", "pedestrian", "pedestrian", "pedestrian", "car"], [30, 30, 2, 30, 40])
    got = centre_samples(model, frame, ["pedestrian", "car"])
    ped, car = got["pedestrian"], got["car"]
    assert (len(ped), len(car)) == (2, 1)
    np.testing.assert_allclose(ped.truth, [[1.5, 0.5], [0.0, 1.0]], atol=1e-6)
    cell = 0.25 * model.output_stride
    with torch.no_grad():
        out = model([torch.as_tensor(frame.cloud.points)])
    task = velocity_task(model, "pedestrian")
    for (x, y), head in zip([(2.1, -3.3), (7.9, 7.9)], ped.head, strict=True):
        ix, iy = math.floor((x + 8) / cell), math.floor((y + 8) / cell)
        np.testing.assert_allclose(head, out.tasks[task].regression[0, -2:, iy, ix].numpy(), atol=1e-6)
    channels = TINY_MODEL["pfe"]["channels"][-1]
    assert ped.features["encoder"].shape == (2, channels * 25)
    assert ped.features["backbone"].shape[0] == ped.features["shared"].shape[0] == 2


def test_a_class_the_head_lacks_is_an_error_naming_its_classes() -> None:
    with pytest.raises(ValueError, match="no head task for 'truck'.*car, pedestrian"):
        velocity_task(_model(), "truck")


def test_read_shares_split_the_moving_objects_by_direction() -> None:
    truth = np.array([[2.0, 0.0], [4.0, 1.0], [0.0, 1.5], [0.2, 0.1]])  # the last is too slow
    all_, along, across = read_shares(0.5 * truth, truth)
    assert (all_.moving, along.moving, across.moving) == (3, 2, 1)
    assert all_.read_share == pytest.approx(0.5) and across.read_share == pytest.approx(0.5)
    assert read_shares(np.zeros((1, 2)), np.array([[3.0, 0.0]]))[2].read_share is None


def _samples(truth: np.ndarray, features: np.ndarray) -> CentreSamples:
    return CentreSamples(truth, np.zeros_like(truth), {"layer": features})


def test_a_probe_reads_motion_the_features_hold_and_not_what_they_lack() -> None:
    rng = np.random.default_rng(1)
    truth = rng.normal(0.0, 1.5, (400, 2))
    mixing = rng.normal(size=(2, 40))
    holding = truth @ mixing + rng.normal(0.0, 0.3, (400, 40))
    fit, test = slice(0, 300), slice(300, 400)
    reading = probe_layer(_samples(truth[fit], holding[fit]), _samples(truth[test], holding[test]),
                          "layer")
    assert reading.held_out[0].read_share > 0.9
    lacking = rng.normal(size=(400, 40))
    reading = probe_layer(_samples(truth[fit], lacking[fit]), _samples(truth[test], lacking[test]),
                          "layer")
    assert abs(reading.held_out[0].read_share) < 0.3


def test_a_probe_needs_samples_to_fit_and_to_test() -> None:
    with pytest.raises(ValueError, match="2 or more fitting samples"):
        probe_layer(_samples(np.zeros((1, 2)), np.zeros((1, 3))),
                    _samples(np.zeros((4, 2)), np.zeros((4, 3))), "layer")


def test_the_benchmark_draws_a_panel_per_model_and_class(tmp_path) -> None:  # noqa: ANN001
    bench = load_benchmark("velocity_probe")
    shares = {"held_out": [{"direction": d, "moving": 4, "read_share": s}
                           for d, s in (("all", 0.2), ("along", 0.3), ("across", None))]}
    cls = {"class": "pedestrian", "head": shares, "probes": [{"layer": "shared", **shares}]}
    models = [{"label": "a", "classes": [cls, {**cls, "class": "car"}]}, {"label": "b", "classes": [cls]}]
    assert bench.plot(models, tmp_path / "p.png").stat().st_size > 0
