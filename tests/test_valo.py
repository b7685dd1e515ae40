"""VALO-style input slicing: tiles advance and wrap, the cloud is cropped, forecasts fill."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _tiny_runtime import RANGE, build_tiny, random_cloud

from mural.anytime.latency import LatencyModel
from mural.baselines.valo import DEFAULT_TILES, Valo, tile_index, tile_prefixes
from mural.models.detector import Detector
from mural.types import Detections, PointCloud


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Detector, LatencyModel]:
    return build_tiny(tmp_path_factory.mktemp("valo"))


def test_tile_index_covers_the_range() -> None:
    x = np.array([-16.0, -14.01, -14.0, 0.0, 15.99, 16.0])
    t = tile_index(x, -16.0, 16.0, 16)
    assert t.tolist() == [0, 0, 1, 8, 15, 15]


def test_prefixes_start_after_the_last_tile_and_wrap() -> None:
    occupied = np.zeros(6, dtype=bool)
    occupied[[0, 2, 5]] = True
    prefixes = tile_prefixes(occupied, last=2)
    # Order after tile 2: 3 4 5 0 1 2; non-empty ones end the prefixes, largest first.
    assert prefixes == [(3, 4, 5, 0, 1, 2), (3, 4, 5, 0), (3, 4, 5)]


def test_tiles_advance_and_wrap(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    valo = Valo(model, lat, timing="emulated", noise_sigma=0.0)
    cloud = random_cloud(4000, 1)  # every tile occupied
    assert len(valo.detect(cloud, 100.0, now=-0.25).tiles) == DEFAULT_TILES  # learns counts
    tiles = tile_index(cloud.points[:, 0], RANGE[0], RANGE[3], DEFAULT_TILES)
    quarter = PointCloud(np.ascontiguousarray(cloud.points[tiles < 4]))
    deadline = 1.01 * valo.predictor.predict(quarter, cloud.num_points).total  # about 4 tiles
    seen: list[tuple[int, ...]] = []
    for i in range(12):
        r = valo.detect(cloud, deadline, now=0.25 * i)
        assert r.ran and 1 <= len(r.tiles) < DEFAULT_TILES
        if seen:
            assert r.tiles[0] == (seen[-1][-1] + 1) % DEFAULT_TILES  # starts after the last
        seen.append(r.tiles)
    covered = {t for tiles in seen for t in tiles}
    assert covered == set(range(DEFAULT_TILES))
    # Wrapped past tile 15 back to tile 0: within a frame, or at a frame boundary (when the
    # prefix length divides 16 the wrap falls between frames).
    assert any(0 in t for t in seen[1:])


def test_loose_deadline_processes_every_tile(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    r = Valo(model, lat, timing="emulated").detect(random_cloud(3000, 2), 100.0, now=0.0)
    assert sorted(r.tiles) == list(range(DEFAULT_TILES)) and r.deadline_met


def test_plan_crops_the_cloud_to_the_chosen_tiles(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    valo = Valo(model, lat, timing="emulated")
    cloud = random_cloud(4000, 3)
    plan = valo.plan(cloud, 0.3 * valo.predictor.predict(cloud, cloud.num_points).total)
    tiles = tile_index(plan.cloud.points[:, 0], RANGE[0], RANGE[3], DEFAULT_TILES)
    assert set(tiles.tolist()) <= set(plan.tiles)
    inside = np.isin(tile_index(cloud.points[:, 0], RANGE[0], RANGE[3], DEFAULT_TILES),
                     plan.tiles)
    assert plan.cloud.num_points == int(inside.sum()) < cloud.num_points
    # planned from per-tile sums, predicted as the cropped cloud itself would be
    assert plan.predicted == valo.predictor.predict(plan.cloud, cloud.num_points)


def test_empty_tiles_are_skipped_over(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    pts = random_cloud(3000, 4).points.copy()
    pts[:, 0] = np.where(pts[:, 0] < 0, -15.0, 15.0)  # only tiles 0 and 15 hold points
    valo = Valo(model, lat, timing="emulated")
    r = valo.detect(PointCloud(pts), 1e-4, now=0.0)  # nothing fits: one non-empty tile
    assert r.tiles[-1] == 0 and not r.deadline_met
    r2 = valo.detect(PointCloud(pts), 1e-4, now=0.25)
    assert r2.tiles[0] == 1 and r2.tiles[-1] == 15  # empty tiles 1..14 ride along for free


def test_forecasts_fill_only_skipped_tiles(tiny: tuple[Detector, LatencyModel]) -> None:
    model, lat = tiny
    valo = Valo(model, lat, timing="emulated")
    names = tuple(model.head.class_names)
    boxes = np.zeros((3, 9), np.float32)
    boxes[:, 0] = [-15.0, 0.5, 15.0]  # tiles 0, 8, 15
    boxes[:, 3:6] = [4.0, 2.0, 1.5]
    fc = Detections(boxes, np.array([0.9, 0.8, 0.7], np.float32), np.zeros(3, np.int64), names)
    kept = valo._in_skipped(fc, processed=(8, 9))
    assert kept.boxes[:, 0].tolist() == [-15.0, 15.0]


def test_valo_never_raises_on_bad_frames(tiny: tuple[Detector, LatencyModel],
                                         tmp_path: Path) -> None:
    model, lat = tiny
    valo = Valo(model, lat, timing="emulated")
    assert valo.detect(np.zeros((0, 5), np.float32), 0.1, now=0).reason == "empty cloud"
    far = random_cloud(100).points + np.float32(200)
    assert "no points in range" in valo.detect(far, 0.1, now=0.25).reason
