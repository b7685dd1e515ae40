"""mural.eval.velocity: which objects count, which detection is on each, and the readings."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _shared import TINY_MODEL

from mural.eval.velocity import MatchRule, MovingObject, moving_objects, summarize_velocity
from mural.models.config import ModelConfig
from mural.models.detector import Detector
from mural.models.heads import CenterHead, CenterHeadConfig
from mural.models.multires import ResolutionError
from mural.types import Boxes, Detections, Frame, PointCloud
from tests._benchmarks import load_benchmark

CLASSES = ("car", "pedestrian")


def _box(x: float, y: float, vx: float, vy: float) -> list[float]:
    return [x, y, 0.0, 4.0, 2.0, 1.5, 0.0, vx, vy]


def _frame(boxes: list[list[float]], names: list[str], points: list[int]) -> Frame:
    return Frame(token="t", scene="s", timestamp=0.0, cloud=PointCloud(np.zeros((1, 5), np.float32)),
                 ego_pose=np.eye(4), boxes=Boxes(np.array(boxes, np.float32), names),
                 num_lidar_pts=np.array(points, np.int64))


def _dets(boxes: list[list[float]], labels: list[int], scores: list[float]) -> Detections:
    return Detections(np.array(boxes, np.float32).reshape(-1, 9), np.array(scores, np.float32),
                      np.array(labels, np.int64), CLASSES)


def test_only_moving_seen_objects_count_and_each_takes_the_nearest_detection_of_its_class() -> None:
    frame = _frame([_box(10, 0, 8, 0), _box(0, 5, 0.1, 0), _box(5, 5, 0, 2), _box(20, 0, 5, 0)],
                   ["car", "car", "pedestrian", "car"], [50, 50, 50, 2])
    dets = _dets([_box(10.5, 0, 7, 1), _box(10.2, 0, 1, 1),  # two cars on the first: the nearer
                  _box(5, 5, 0, 0.5),  # a car on the pedestrian: not its class
                  _box(20, 0, 5, 0)], [0, 0, 0, 0], [0.9, 0.9, 0.9, 0.9])
    objects = moving_objects(frame, dets)
    assert [(o.name, o.predicted) for o in objects] == [("car", (1.0, 1.0)), ("pedestrian", None)]
    assert [o.direction for o in objects] == ["along", "across"]


def test_weak_or_far_detections_are_misses() -> None:
    frame = _frame([_box(10, 0, 8, 0)], ["car"], [50])
    assert moving_objects(frame, _dets([_box(10, 0, 8, 0)], [0], [0.2]))[0].predicted is None
    assert moving_objects(frame, _dets([_box(12, 0, 8, 0)], [0], [0.9]))[0].predicted is None
    loose = MatchRule(max_dist=3.0, min_score=0.1)
    assert moving_objects(frame, _dets([_box(12, 0, 8, 0)], [0], [0.2]), loose)[0].predicted == (8.0, 0.0)


def test_a_velocity_equal_to_its_branchs_bias_is_silent() -> None:
    frame = _frame([_box(10, 0, 8, 0), _box(0, 5, 0, 2)], ["car", "pedestrian"], [50, 50])
    dets = _dets([_box(10, 0, 0.25, 0.5), _box(0, 5, 0.25, 0.5)], [0, 1], [0.9, 0.9])
    car, ped = moving_objects(frame, dets, silent_velocity={"car": (0.25, 0.5)})
    assert car.silent and not ped.silent
    assert summarize_velocity([car, ped])[0].silent == 1


def test_a_source_without_point_counts_counts_every_box() -> None:
    frame = _frame([_box(10, 0, 8, 0)], ["car"], [])
    assert len(moving_objects(frame, _dets([], [], []))) == 1


def test_readings_give_the_share_of_the_true_velocity_read_per_class_and_direction() -> None:
    objects = [MovingObject("car", (8.0, 0.0), (4.0, 3.0)),  # half along the truth, 3 m/s off it
               MovingObject("car", (10.0, 0.0), (5.0, 0.0)),
               MovingObject("car", (0.0, 6.0), (0.0, 0.0)),  # crossing, read as still
               MovingObject("pedestrian", (1.0, 0.0), None)]
    along, across, ped = summarize_velocity(objects)
    assert (along.name, along.direction, along.moving, along.found) == ("car", "along", 2, 2)
    assert along.read_share == pytest.approx(0.5)
    assert along.true_speed == pytest.approx(9.0)
    assert along.error == pytest.approx((5.0 + 5.0) / 2)
    assert (across.direction, across.read_share, across.error) == ("across", 0.0, 6.0)
    assert (ped.moving, ped.found, ped.silent, ped.read_share) == (1, 0, 0, None)


def test_the_benchmark_labels_models_and_draws_its_chart(tmp_path) -> None:  # noqa: ANN001
    bench = load_benchmark("velocity_reading")
    assert bench.parse_model("a=runs/x/model.safetensors") == ("a", "runs/x/model.safetensors")
    assert bench.parse_model("runs/mural_pp_drive6/synth8.safetensors")[0] == "mural_pp_drive6"
    assert bench.parse_model("reference/mural_pp_drive.safetensors")[0] == "mural_pp_drive"
    reading = {"name": "car", "direction": "along", "read_share": 0.8}
    models = [{"label": "a", "readings": [reading]},
              {"label": "b", "readings": [reading, {**reading, "direction": "across", "read_share": None}]}]
    assert bench.plot(models, tmp_path / "v.png").stat().st_size > 0


def test_the_silent_velocity_is_each_tasks_velocity_bias() -> None:
    class Model(torch.nn.Module):
        def __init__(self, head: CenterHead) -> None:
            super().__init__()
            self.head = head

    head = CenterHead(CenterHeadConfig(in_channels=8, shared_channels=8, head_channels=8,
                                       tasks=(("car",), ("pedestrian", "bicycle"))))
    torch.nn.init.constant_(head.attribute_heads[1]["vel"][-1].bias, 0.5)
    silent = load_benchmark("velocity_reading").silent_velocities(Model(head))
    assert silent == {"car": (0.0, 0.0), "pedestrian": (0.5, 0.5), "bicycle": (0.5, 0.5)}


def test_the_benchmark_runs_a_slot_of_the_model_or_names_them() -> None:
    bench = load_benchmark("velocity_reading")
    model = Detector(ModelConfig.model_validate(TINY_MODEL))
    assert bench.slot_size(model, 0.5) == 0.5
    with pytest.raises(ResolutionError, match="0.250, 0.500"):
        bench.slot_size(model, 0.3)
