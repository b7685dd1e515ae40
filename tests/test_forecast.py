"""Forecasting and merging: motion in the world frame, ego motion, yaw signs, merge rules,
age limit, resets and clear errors for malformed detections."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mural.anytime.forecast import MERGE_RADIUS_M, Forecaster, ForecastError
from mural.types import NUSCENES_CLASSES, Detections

CAR = NUSCENES_CLASSES.index("car")
PED = NUSCENES_CLASSES.index("pedestrian")


def pose(x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.eye(4)
    p[:2, :2] = [[c, -s], [s, c]]
    p[:2, 3] = [x, y]
    return p


def dets(rows: list[list[float]], scores: list[float] | None = None, labels=None) -> Detections:
    boxes = np.array(rows, np.float32).reshape(-1, 9)
    k = len(boxes)
    sc = np.array(scores if scores is not None else [0.9] * k, np.float32)
    lab = np.array(labels if labels is not None else [CAR] * k, np.int64)
    return Detections(boxes, sc, lab)


def box(x: float, y: float, yaw: float = 0.0, vx: float = 0.0, vy: float = 0.0) -> list[float]:
    return [x, y, 0.0, 4.0, 2.0, 1.5, yaw, vx, vy]


def to_world(b: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (p @ np.array([b[0], b[1], b[2], 1.0]))[:2]


def test_moving_box_travels_in_world() -> None:
    f = Forecaster(max_age_s=1.0)
    start = pose(10.0, -5.0, yaw=0.6)
    f.update(dets([box(3.0, 1.0, vx=5.0)]), 0.0, start)
    now = pose(11.0, -4.0, yaw=0.7)  # the ego moved and turned a little meanwhile
    out = f.forecast(0.5, now)
    assert len(out) == 1
    travelled = to_world(out.boxes[0], now) - to_world(np.array(box(3.0, 1.0)), start)
    expected = 2.5 * np.array([math.cos(0.6), math.sin(0.6)])  # 5 m/s along the old ego x
    np.testing.assert_allclose(travelled, expected, atol=1e-4)
    # The velocity is the same world vector, now in the new ego axes.
    speed_dir = out.boxes[0, 7:9] / np.linalg.norm(out.boxes[0, 7:9])
    np.testing.assert_allclose(speed_dir, [math.cos(-0.1), math.sin(-0.1)], atol=1e-5)


def test_ego_moving_forward_shifts_static_box_back() -> None:
    f = Forecaster()
    f.update(dets([box(20.0, 3.0)]), 0.0, pose(0.0, 0.0))
    out = f.forecast(0.5, pose(10.0, 0.0))
    np.testing.assert_allclose(out.boxes[0, :2], [10.0, 3.0], atol=1e-5)


@pytest.mark.parametrize("yaw_deg", [30.0, 120.0, -150.0, -60.0, 179.0, -179.0])
def test_ego_turning_left_rotates_yaw_by_minus_90_keeping_sign(yaw_deg: float) -> None:
    f = Forecaster()
    f.update(dets([box(5.0, 0.0, yaw=math.radians(yaw_deg))]), 0.0, pose())
    out = f.forecast(0.1, pose(yaw=math.pi / 2))
    expected = (yaw_deg - 90.0 + 180.0) % 360.0 - 180.0  # wrapped into [-180, 180)
    got = math.degrees(out.boxes[0, 6])
    assert got == pytest.approx(expected, abs=1e-3)
    # The box ahead is now on the ego's right.
    np.testing.assert_allclose(out.boxes[0, :2], [0.0, -5.0], atol=1e-5)


def test_merge_keeps_current_and_drops_overlapping_forecast() -> None:
    f = Forecaster()
    current = dets([box(10.0, 0.0)], scores=[0.6])
    forecast = dets([box(10.8, 0.3)], scores=[0.95])  # 0.85 m away: the same car
    out = f.merge(current, forecast)
    assert len(out) == 1 and out.scores[0] == pytest.approx(0.6)
    np.testing.assert_allclose(out.boxes[0, :2], [10.0, 0.0])


def test_merge_needs_same_class() -> None:
    f = Forecaster()
    current = dets([box(10.0, 0.0)], labels=[PED])
    out = f.merge(current, dets([box(10.2, 0.0)], labels=[CAR]))
    assert sorted(out.labels.tolist()) == sorted([PED, CAR])


def test_non_overlapping_forecast_survives_with_decayed_score() -> None:
    f = Forecaster(score_decay=0.5)
    f.update(dets([box(30.0, 0.0)], scores=[0.8]), 0.0, pose())
    predicted = f.forecast(0.4, pose())
    assert predicted.scores[0] == pytest.approx(0.8 * 0.5**0.4, rel=1e-5)
    merged = f.merge(dets([box(10.0, 0.0)], scores=[0.5]), predicted)
    assert len(merged) == 2
    assert merged.scores.tolist() == sorted(merged.scores.tolist(), reverse=True)
    assert MERGE_RADIUS_M["car"] < 20.0


def test_age_limit_drops_old_forecasts() -> None:
    f = Forecaster(max_age_s=0.5)
    f.update(dets([box(30.0, 0.0)]), 0.0, pose())
    assert len(f.forecast(0.5, pose())) == 1
    assert len(f.forecast(0.51, pose())) == 0
    f.update(dets([box(-30.0, 0.0)]), 0.6, pose())
    assert f.num_kept == 1  # the first frame aged out


def test_newer_forecast_wins_over_older_duplicate() -> None:
    f = Forecaster(score_decay=1.0)
    f.update(dets([box(30.0, 0.0)], scores=[0.9]), 0.0, pose())
    f.update(dets([box(30.5, 0.0)], scores=[0.4]), 0.1, pose())
    out = f.forecast(0.2, pose())
    assert len(out) == 1 and out.scores[0] == pytest.approx(0.4)


def test_reset_and_automatic_resets() -> None:
    f = Forecaster(max_jump_m=20.0)
    f.update(dets([box(30.0, 0.0)]), 5.0, pose())
    f.reset()
    assert len(f.forecast(5.1, pose())) == 0
    f.update(dets([box(30.0, 0.0)]), 5.0, pose())
    assert len(f.forecast(4.0, pose())) == 0 and f.num_kept == 0  # time went backwards
    f.update(dets([box(30.0, 0.0)]), 5.0, pose())
    assert len(f.forecast(5.1, pose(x=25.0))) == 0  # the ego jumped 25 m: a new scene
    f.update(dets([box(30.0, 0.0)]), 5.0, pose())
    assert len(f.forecast(5.1, pose(x=15.0))) == 1  # 15 m is still the same drive


def test_mismatched_lengths_raise() -> None:
    f = Forecaster()
    bad = Detections(np.zeros((3, 9), np.float32), np.zeros(2, np.float32), np.zeros(3, np.int64))
    with pytest.raises(ForecastError, match="3 boxes but scores of shape"):
        f.update(bad, 0.0, pose())
    with pytest.raises(ForecastError, match="forecast"):
        f.merge(dets([box(0.0, 0.0)]), bad)
    bad_labels = Detections(np.zeros((2, 9), np.float32), np.zeros(2, np.float32), np.zeros(1, np.int64))
    with pytest.raises(ForecastError, match="labels of shape"):
        f.merge(bad_labels, dets([]))


def test_bad_values_raise() -> None:
    f = Forecaster()
    with pytest.raises(ForecastError, match="NaN"):
        f.update(dets([box(math.nan, 0.0)]), 0.0, pose())
    with pytest.raises(ForecastError, match="4x4"):
        f.update(dets([]), 0.0, np.eye(3))
    with pytest.raises(ForecastError, match="time"):
        f.forecast(math.nan, pose())
    with pytest.raises(ForecastError, match="labels must index"):
        f.update(dets([box(0.0, 0.0)], labels=[42]), 0.0, pose())
    with pytest.raises(ForecastError, match="score_decay"):
        Forecaster(score_decay=0.0)
    with pytest.raises(ForecastError, match="max_age_s"):
        Forecaster(max_age_s=-1.0)
